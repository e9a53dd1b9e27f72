//! Tracking accuracy on a synthetic loop at any frame size: renders an `office` (or `corridor`) loop, runs the
//! tracker, prints the ATE, the statistics and the frames whose motion from the frame before is furthest from the
//! truth (a single bad alignment shows there as one or two large entries, drift as many small ones).
//! Run: `cargo run --release -p matfusion-slam --example quarter_drift -- [WIDTH HEIGHT FRAMES]` (default
//! 320 240 300); environment: `LOOPS=1` loop closure on, `CORRIDOR=1`, `SEED=N` (31), `NOCROSS=1` no cross-check of
//! RANSAC-started alignments against the prediction.
use matfusion_core::{Pose, RgbdFrame, StampedPose, Trajectory};
use matfusion_eval::absolute_trajectory_error;
use matfusion_slam::{run_sequence, Slam, SlamConfig};
use matfusion_synth::{PathKind, Preset, Sequence, SynthConfig, TextureLibrary, TextureSearch};
use std::error::Error;

fn main() -> Result<(), Box<dyn Error>> {
    let arg = |k: usize, default: usize| std::env::args().nth(k).and_then(|v| v.parse().ok()).unwrap_or(default);
    let (width, height, frames) = (arg(1, 320) as u32, arg(2, 240) as u32, arg(3, 300));
    let set = |name: &str| std::env::var(name).is_ok_and(|v| v == "1");
    let preset = if set("CORRIDOR") { Preset::Corridor } else { Preset::Office };
    let seed = std::env::var("SEED").ok().and_then(|v| v.parse().ok()).unwrap_or(31);
    let library = TextureLibrary::load(&TextureSearch::default());
    let mut config = SynthConfig { preset, seed, frames, width, height, ..Default::default() };
    config.path.kind = PathKind::Loop;
    let sequence = Sequence::new(&config, &library)?;
    let rendered: Vec<RgbdFrame> = (0..frames).map(|i| sequence.rgbd_frame(i)).collect::<Result<_, _>>()?;
    let truth: Vec<Pose> = rendered
        .iter()
        .enumerate()
        .map(|(i, f)| f.ground_truth.ok_or_else(|| format!("synthetic frame {i} has no ground truth")))
        .collect::<Result<_, _>>()?;
    let ground_truth = Trajectory::new(
        rendered
            .iter()
            .zip(&truth)
            .map(|(f, &world_from_camera)| StampedPose { timestamp: f.timestamp, world_from_camera })
            .collect(),
    );
    let mut slam_config = SlamConfig::default();
    slam_config.loops.enabled = set("LOOPS");
    if set("NOCROSS") {
        slam_config.tracking.cross_check_m = f64::INFINITY;
        slam_config.tracking.cross_check_deg = f64::INFINITY;
    }
    let mut slam = Slam::new(slam_config, *sequence.camera())?;
    let report = run_sequence(&mut slam, frames, |i| Ok::<_, String>(rendered[i].clone()), |_| {})?;
    let estimate = Trajectory::new(
        report
            .trajectory
            .iter()
            .map(|&(_, timestamp, world_from_camera)| StampedPose { timestamp, world_from_camera })
            .collect(),
    );
    let ate = absolute_trajectory_error(&ground_truth, &estimate, 0.02, false)?;
    println!("{width}x{height}, {frames} frames: ATE {:.2} mm", ate.translation.rmse * 1e3);
    println!("{:?}", report.stats);
    // Steps between consecutive tracked frames only (a lost frame has no entry).
    let mut errors: Vec<(f64, usize)> = report
        .trajectory
        .windows(2)
        .filter(|pair| pair[1].0 == pair[0].0 + 1)
        .map(|pair| {
            let i = pair[1].0;
            let true_step = truth[i - 1].inverse() * truth[i];
            let step = pair[0].2.inverse() * pair[1].2;
            ((true_step.inverse() * step).translation.vector.norm() * 1e3, i)
        })
        .collect();
    errors.sort_by(|a, b| b.0.total_cmp(&a.0));
    let worst: Vec<String> = errors.iter().take(8).map(|(mm, i)| format!("frame {i}: {mm:.1} mm")).collect();
    println!("largest frame-to-frame errors: {}", worst.join(", "));
    Ok(())
}
