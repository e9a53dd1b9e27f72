//! Tracking and loop closure on synthetic loops (the camera returns to its start) at quarter size (320×240, which
//! keeps the tests short; the full-size figures are in `benches/slam.rs`).

mod common;

use matfusion_core::{RgbdFrame, StampedPose, Trajectory};
use matfusion_slam::{run_sequence, Slam, SlamConfig, SlamStats};
use matfusion_synth::{PathKind, Preset, Sequence, SynthConfig, TextureLibrary, TextureSearch};

/// Runs the tracker (with or without loop closure) on a rendered loop of `frames` quarter-size frames; returns each
/// run's ATE (metres) and statistics.
fn synthetic_loop(preset: Preset, seed: u64, frames: usize, runs: &[bool]) -> Vec<(f64, SlamStats)> {
    let library = TextureLibrary::load(&TextureSearch::default());
    let mut config = SynthConfig { preset, seed, frames, width: 320, height: 240, ..Default::default() };
    config.path.kind = PathKind::Loop;
    let sequence = Sequence::new(&config, &library).unwrap();
    let rendered: Vec<RgbdFrame> = (0..frames).map(|i| sequence.rgbd_frame(i).unwrap()).collect();
    let ground_truth = Trajectory::new(
        rendered
            .iter()
            .map(|f| StampedPose { timestamp: f.timestamp, world_from_camera: f.ground_truth.unwrap() })
            .collect(),
    );
    runs.iter()
        .map(|&loops| {
            let mut slam_config = SlamConfig::default();
            slam_config.loops.enabled = loops;
            let mut slam = Slam::new(slam_config, *sequence.camera()).unwrap();
            let report = run_sequence(&mut slam, frames, |i| Ok::<_, String>(rendered[i].clone()), |_| {}).unwrap();
            assert_eq!(report.trajectory.len(), frames, "{:?}", report.stats);
            (common::ate_m(&ground_truth, &report.trajectory), report.stats)
        })
        .collect()
}

#[test]
fn loop_closure_reduces_drift_on_a_synthetic_loop() {
    let runs = synthetic_loop(Preset::Office, 31, 600, &[true, false]);
    let ((with_loops, stats), (without, _)) = (&runs[0], &runs[1]);
    assert!(stats.loop_closures > 0, "{stats:?}");
    // Measured: 1.03 mm with loop closure, 2.25 mm without (before the pyramid kept its coarsest level at 40
    // pixels: 0.30 m without loop closure).
    let message = format!("ATE {with_loops:.5} m with loop closure, {without:.5} m without ({stats:?})");
    assert!(*with_loops < 0.8 * without, "{message}");
    assert!(*with_loops < 0.005, "{message}");
}

#[test]
fn fast_motion_on_small_frames_keeps_every_frame_near_the_truth() {
    // The same loop in half the frames: twice the motion per frame. Measured: 1.27 mm without loop closure. Before,
    // frames were aligned down to 20×15 pixels and single frames jumped by 13–27 cm (0.139 m); with the pyramid
    // fixed but without the cross-check of RANSAC-started alignments against the prediction, 0.211 m.
    let (ate, stats) = synthetic_loop(Preset::Office, 31, 300, &[false]).remove(0);
    assert!(ate < 0.005, "ATE {ate:.5} m ({stats:?})");
}

#[test]
fn aliased_closures_along_a_corridor_are_rejected() {
    // A corridor repeats its doors: at full size (seed 33, 600 frames) four closures one period (0.9 m) off passed
    // the motion gate and pulled the trajectory 0.22 m off (2.2 mm without loop closure); the gate on the chain's
    // own covariance rejects them (0.76 mm with loop closure). Measured here, at quarter size: 1.29 mm with loop
    // closure, 1.76 mm without; 3.97 mm with loop closure before the gate.
    let runs = synthetic_loop(Preset::Corridor, 33, 600, &[true, false]);
    let ((with_loops, stats), (without, _)) = (&runs[0], &runs[1]);
    let message = format!("ATE {with_loops:.5} m with loop closure, {without:.5} m without ({stats:?})");
    assert!(with_loops < without, "{message}");
}
