//! `matfusion slam DATASET --out traj.txt`: RGB-D SLAM over a dataset folder, TUM trajectory out.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use matfusion_core::{StampedPose, Trajectory};
use matfusion_eval::{absolute_trajectory_error, relative_pose_error};
use matfusion_io::atomic::check_output_file;
use matfusion_io::write_tum_trajectory;
use matfusion_slam::{run_sequence, RunReport, Slam, SlamConfig};

use super::{progress_bar, warn_skipped_frames};

/// Arguments of `slam`.
#[derive(clap::Args)]
pub struct Args {
    /// The dataset.
    #[command(flatten)]
    input: super::DatasetArgs,
    /// Where to write the trajectory (TUM format: timestamp tx ty tz qx qy qz qw, `world_from_camera`).
    #[arg(long)]
    out: PathBuf,
    /// SLAM settings (TOML; every field optional, see `SlamConfig`).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Turn loop closure off (odometry against keyframes only).
    #[arg(long)]
    no_loops: bool,
    /// Track only the first N frames.
    #[arg(long)]
    max_frames: Option<usize>,
}

/// Reads a SLAM configuration file.
pub fn read_config(path: &Path) -> Result<SlamConfig> {
    let text = std::fs::read_to_string(path).with_context(|| format!("{}: cannot read", path.display()))?;
    let config: SlamConfig = toml::from_str(&text).map_err(|e| {
        let message = format!("not a SLAM configuration: {}", e.message());
        matfusion_core::Error::parse_at(path, &text, e.span().map(|s| s.start), message)
    })?;
    config.validate().with_context(|| path.display().to_string())?;
    Ok(config)
}

/// Runs SLAM on the dataset and writes the trajectory.
pub fn run(args: &Args) -> Result<()> {
    let mut config = match &args.config {
        Some(path) => read_config(path)?,
        None => SlamConfig::default(),
    };
    if args.no_loops {
        config.loops.enabled = false;
    }
    check_output_file(&args.out)?;
    let dataset = args.input.open()?;
    let frames = args.max_frames.map_or(dataset.len(), |n| n.min(dataset.len()));
    let mut slam = Slam::new(config, dataset.header().camera)?;
    let bar = progress_bar(frames, "tracking");
    let report = run_sequence(&mut slam, frames, |i| dataset.frame(i), |_| bar.inc(1));
    bar.finish_and_clear();
    let report = report.with_context(|| args.input.dataset.display().to_string())?;
    warn_skipped_frames(&report.unreadable, "counted in `unreadable_frames`");
    let poses: Vec<StampedPose> = report
        .trajectory
        .iter()
        .map(|&(_, timestamp, world_from_camera)| StampedPose { timestamp, world_from_camera })
        .collect();
    write_tum_trajectory(&args.out, &poses)?;
    print_report(&report);
    if let Some(ground_truth) = &dataset.header().ground_truth {
        let estimate = Trajectory::new(poses);
        let ate = absolute_trajectory_error(ground_truth, &estimate, 0.02, false)?;
        let rpe = relative_pose_error(ground_truth, &estimate, 0.02, 1)?;
        println!("ate_rmse_m: {:.6}", ate.translation.rmse);
        println!("rpe_trans_rmse_m: {:.6}", rpe.translation.rmse);
        println!("rpe_rot_rmse_deg: {:.6}", rpe.rotation_deg.rmse);
    }
    Ok(())
}

fn print_report(report: &RunReport) {
    let s = &report.stats;
    // Every frame of the run, as `run` counts them (the tracker's count leaves out the unreadable ones).
    println!("frames: {}", s.frames + report.unreadable.len());
    println!("tracked_frames: {}", report.trajectory.len());
    println!("keyframes: {}", s.keyframes);
    println!("loop_closures: {}", s.loop_closures);
    println!("local_edges: {}", s.local_edges);
    println!("keyframes_reused: {}", s.keyframes_reused);
    println!("keyframes_promoted: {}", s.keyframes_promoted);
    println!("lost_frames: {}", s.lost_frames);
    println!("skipped_frames: {}", s.skipped_frames);
    println!("unreadable_frames: {}", report.unreadable.len());
    println!("relocalisations: {}", s.relocalisations);
    println!("ransac_initialised: {}", s.ransac_initialised);
    println!("cross_checks: {}", s.cross_checks);
    println!("ms_per_frame: {:.2}", report.median_ms());
    println!("ms_per_frame_mean: {:.2}", report.mean_ms());
    println!("fps: {:.1}", report.fps());
}
