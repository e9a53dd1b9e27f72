//! Loop closure on a synthetic loop (the camera returns to its start): it must reduce the trajectory error.

mod common;

use matfusion_core::{RgbdFrame, StampedPose, Trajectory};
use matfusion_slam::{run_sequence, Slam, SlamConfig};
use matfusion_synth::{PathKind, Preset, Sequence, SynthConfig, TextureLibrary, TextureSearch};

#[test]
fn loop_closure_reduces_drift_on_a_synthetic_loop() {
    // Quarter-size frames keep the test short; the full-size figures are in `benches/slam.rs`.
    let library = TextureLibrary::load(&TextureSearch::default());
    let mut config =
        SynthConfig { preset: Preset::Office, seed: 31, frames: 300, width: 320, height: 240, ..Default::default() };
    config.path.kind = PathKind::Loop;
    let sequence = Sequence::new(&config, &library).unwrap();
    let frames: Vec<RgbdFrame> = (0..config.frames).map(|i| sequence.rgbd_frame(i).unwrap()).collect();
    let ground_truth = Trajectory::new(
        frames
            .iter()
            .map(|f| StampedPose { timestamp: f.timestamp, world_from_camera: f.ground_truth.unwrap() })
            .collect(),
    );
    let run = |loops: bool| {
        let mut slam_config = SlamConfig::default();
        slam_config.loops.enabled = loops;
        let mut slam = Slam::new(slam_config, *sequence.camera()).unwrap();
        let report = run_sequence(&mut slam, frames.len(), |i| Ok::<_, String>(frames[i].clone()), |_| {}).unwrap();
        assert_eq!(report.trajectory.len(), frames.len(), "{:?}", report.stats);
        (common::ate_m(&ground_truth, &report.trajectory), report.stats)
    };
    let (with_loops, stats) = run(true);
    let (without, _) = run(false);
    assert!(stats.loop_closures > 0, "{stats:?}");
    // Measured: 0.102 m with loop closure, 0.139 m without (with residuals weighted by depth noise; uniform
    // weights gave 0.051 and 0.115 m at this quarter size, and worse figures at full size and on TUM).
    assert!(with_loops < 0.8 * without, "ATE {with_loops:.4} m with loop closure, {without:.4} m without ({stats:?})");
}
