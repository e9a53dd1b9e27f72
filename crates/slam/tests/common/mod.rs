//! Helpers shared by the integration tests.
#![allow(dead_code)]

use std::path::PathBuf;

/// `../shared/data/<name>` relative to the workspace root. Under CI (`CI=true`) missing data fails the test loudly;
/// elsewhere the test is skipped with a message.
pub fn shared_data(name: &str) -> Option<PathBuf> {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data").join(name);
    if dir.is_dir() {
        return Some(dir);
    }
    if std::env::var("CI").is_ok_and(|v| v == "true") {
        panic!("shared data {} is missing under CI", dir.display());
    }
    eprintln!("skipping: {} not found", dir.display());
    None
}

use matfusion_core::{Pose, StampedPose, Trajectory};
use matfusion_eval::absolute_trajectory_error;

/// ATE RMSE (rigid alignment, 0.02 s association) of `(index, timestamp, pose)` estimates against ground truth.
pub fn ate_m(ground_truth: &Trajectory, estimate: &[(usize, f64, Pose)]) -> f64 {
    let poses = estimate
        .iter()
        .map(|&(_, timestamp, world_from_camera)| StampedPose { timestamp, world_from_camera })
        .collect();
    absolute_trajectory_error(ground_truth, &Trajectory::new(poses), 0.02, false)
        .expect("trajectories align")
        .translation
        .rmse
}
