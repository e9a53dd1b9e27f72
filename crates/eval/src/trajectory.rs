//! Trajectory error metrics, matching `evo` 1.38 (`evo_ape tum GT EST --align`, `evo_rpe tum GT EST --delta D
//! --delta_unit f`) in association, alignment and statistics.

use matfusion_core::se3::rotation_angle;
use matfusion_core::{Error, Pose, Result, Trajectory};
use nalgebra::Point3;

use matfusion_core::alignment::{umeyama, Alignment};

/// Associates two trajectories as evo does: each pose of the shorter one is paired with the nearest-in-time pose of
/// the longer one when `|Δt| ≤ max_diff` (ties go to the earlier pose; a pose of the longer one may be used twice).
/// Returns `(reference index, estimate index)` pairs in time order.
pub fn associate(reference: &Trajectory, estimate: &Trajectory, max_diff: f64) -> Vec<(usize, usize)> {
    let estimate_longer = estimate.len() > reference.len();
    let (short, long) = if estimate_longer { (reference, estimate) } else { (estimate, reference) };
    short
        .poses()
        .iter()
        .enumerate()
        .filter_map(|(i, p)| long.nearest_index(p.timestamp, max_diff).map(|j| (i, j)))
        .map(|(i, j)| if estimate_longer { (i, j) } else { (j, i) })
        .collect()
}

/// Summary statistics of a list of errors.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ErrorStats {
    /// Root mean square.
    pub rmse: f64,
    /// Mean.
    pub mean: f64,
    /// Median (mean of the two middle values for an even count, as NumPy).
    pub median: f64,
    /// Largest.
    pub max: f64,
}

impl ErrorStats {
    fn of(errors: &[f64]) -> ErrorStats {
        let n = errors.len().max(1) as f64;
        let mut sorted = errors.to_vec();
        sorted.sort_by(f64::total_cmp);
        let median = match sorted.len() {
            0 => 0.0,
            k if k % 2 == 1 => sorted[k / 2],
            k => 0.5 * (sorted[k / 2 - 1] + sorted[k / 2]),
        };
        ErrorStats {
            rmse: (errors.iter().map(|e| e * e).sum::<f64>() / n).sqrt(),
            mean: errors.iter().sum::<f64>() / n,
            median,
            max: sorted.last().copied().unwrap_or(0.0),
        }
    }
}

/// Absolute trajectory error after alignment.
#[derive(Debug, Clone, PartialEq)]
pub struct AteResult {
    /// Statistics of the translation error per associated pose, metres.
    pub translation: ErrorStats,
    /// The alignment applied to the estimate.
    pub alignment: Alignment,
    /// Number of associated poses.
    pub pairs: usize,
}

/// ATE: associate, align the estimate's positions to the reference's (rigid, or with scale for monocular
/// estimates), then the distance between corresponding positions.
pub fn absolute_trajectory_error(
    reference: &Trajectory,
    estimate: &Trajectory,
    max_diff: f64,
    with_scale: bool,
) -> Result<AteResult> {
    let pairs = associate(reference, estimate, max_diff);
    let positions = |t: &Trajectory, pick: fn(&(usize, usize)) -> usize| -> Vec<Point3<f64>> {
        pairs.iter().map(|p| Point3::from(t.poses()[pick(p)].world_from_camera.translation.vector)).collect()
    };
    let reference_points = positions(reference, |p| p.0);
    let estimate_points = positions(estimate, |p| p.1);
    let alignment = umeyama(&estimate_points, &reference_points, with_scale).ok_or_else(|| {
        Error::Invalid(format!(
            "cannot align trajectories: {} associated poses within {max_diff} s (need 3 not on a line)",
            pairs.len()
        ))
    })?;
    let errors: Vec<f64> =
        estimate_points.iter().zip(&reference_points).map(|(e, r)| (alignment.apply(e) - r).norm()).collect();
    Ok(AteResult { translation: ErrorStats::of(&errors), alignment, pairs: pairs.len() })
}

/// Relative pose error over a fixed frame delta.
#[derive(Debug, Clone, PartialEq)]
pub struct RpeResult {
    /// Translation error per pose pair, metres.
    pub translation: ErrorStats,
    /// Rotation error per pose pair, degrees.
    pub rotation_deg: ErrorStats,
    /// Number of pose pairs.
    pub pairs: usize,
}

/// RPE: over associated poses `i, i+Δ, i+2Δ, …` (evo's default, non-overlapping steps), the error
/// `E = (G_i⁻¹ G_j)⁻¹ (P_i⁻¹ P_j)` of the estimate's relative motion against the reference's; reports `|t(E)|`
/// and the rotation angle of `E`.
pub fn relative_pose_error(
    reference: &Trajectory,
    estimate: &Trajectory,
    max_diff: f64,
    delta: usize,
) -> Result<RpeResult> {
    if delta == 0 {
        return Err(Error::Invalid("RPE delta must be at least 1 frame".into()));
    }
    let pairs = associate(reference, estimate, max_diff);
    let pose = |t: &Trajectory, i: usize| -> Pose { t.poses()[i].world_from_camera };
    let steps: Vec<usize> = (0..pairs.len()).step_by(delta).collect();
    let (mut translation, mut rotation) = (Vec::new(), Vec::new());
    for w in steps.windows(2) {
        let ((ri, ei), (rj, ej)) = (pairs[w[0]], pairs[w[1]]);
        let reference_motion = pose(reference, ri).inverse() * pose(reference, rj);
        let estimate_motion = pose(estimate, ei).inverse() * pose(estimate, ej);
        let error = reference_motion.inverse() * estimate_motion;
        translation.push(error.translation.vector.norm());
        rotation.push(rotation_angle(&error).to_degrees());
    }
    if translation.is_empty() {
        return Err(Error::Invalid(format!(
            "no pose pairs {delta} frames apart among {} associated poses",
            pairs.len()
        )));
    }
    Ok(RpeResult {
        translation: ErrorStats::of(&translation),
        rotation_deg: ErrorStats::of(&rotation),
        pairs: translation.len(),
    })
}
