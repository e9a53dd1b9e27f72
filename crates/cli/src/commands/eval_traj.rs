//! `matfusion eval-traj GT EST`.

use std::path::PathBuf;

use anyhow::Result;
use matfusion_eval::{absolute_trajectory_error, relative_pose_error};
use matfusion_io::read_tum_trajectory;

/// Arguments of `eval-traj`.
#[derive(clap::Args)]
pub struct Args {
    /// Ground-truth trajectory (TUM format: timestamp tx ty tz qx qy qz qw).
    gt: PathBuf,
    /// Estimated trajectory (TUM format).
    est: PathBuf,
    /// Frame distance of the relative pose error.
    #[arg(long, default_value_t = 1)]
    delta: usize,
    /// Largest timestamp difference that associates two poses, seconds.
    #[arg(long, default_value_t = 0.02, value_parser = super::non_negative_number)]
    max_diff: f64,
    /// Align with scale (Sim(3)), for monocular estimates.
    #[arg(long)]
    scale: bool,
}

/// Prints ATE and RPE.
pub fn run(args: &Args) -> Result<()> {
    let gt = read_tum_trajectory(&args.gt)?;
    let est = read_tum_trajectory(&args.est)?;
    let ate = absolute_trajectory_error(&gt, &est, args.max_diff, args.scale)?;
    let rpe = relative_pose_error(&gt, &est, args.max_diff, args.delta)?;
    println!("ate_rmse_m: {:.6}", ate.translation.rmse);
    println!("rpe_trans_rmse_m: {:.6}", rpe.translation.rmse);
    println!("rpe_rot_rmse_deg: {:.6}", rpe.rotation_deg.rmse);
    println!("pairs: {}", ate.pairs);
    println!("ate_mean_m: {:.6}", ate.translation.mean);
    println!("ate_median_m: {:.6}", ate.translation.median);
    println!("ate_max_m: {:.6}", ate.translation.max);
    println!("rpe_pairs: {}", rpe.pairs);
    if args.scale {
        println!("scale: {:.6}", ate.alignment.scale);
    }
    Ok(())
}
