//! RANSAC over minimal 3-point rigid hypotheses (Umeyama/Horn closed form), refined on the inliers.

use matfusion_core::alignment::umeyama;
use matfusion_core::Pose;
use nalgebra::Point3;
use serde::{Deserialize, Serialize};

/// Settings of the robust rigid fit.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RansacConfig {
    /// A pair is an inlier when the fitted transform maps its source within this distance of its target, metres.
    /// Kinect depth noise grows with z², so the threshold is scaled by `(z / 1 m)²` of the target, clamped below.
    pub inlier_threshold_m: f64,
    /// Most hypotheses drawn (fewer when the inlier ratio seen so far makes `confidence` reachable sooner).
    pub max_iterations: usize,
    /// Probability of drawing at least one all-inlier sample, for the adaptive stop.
    pub confidence: f64,
    /// Fewest inliers for a fit to count as found.
    pub min_inliers: usize,
    /// Seed of the sampler (results are deterministic for a seed).
    pub seed: u64,
}

impl Default for RansacConfig {
    fn default() -> Self {
        RansacConfig { inlier_threshold_m: 0.02, max_iterations: 500, confidence: 0.999, min_inliers: 12, seed: 17 }
    }
}

/// A robust rigid fit.
#[derive(Debug, Clone)]
pub struct RansacFit {
    /// Maps source points onto target points.
    pub target_from_source: Pose,
    /// Indices of the inlier pairs.
    pub inliers: Vec<usize>,
    /// Root-mean-square distance of the inliers after refinement, metres.
    pub rmse_m: f64,
    /// Hypotheses drawn.
    pub iterations: usize,
}

/// A small xorshift generator: RANSAC needs reproducible, not cryptographic, samples.
struct Sampler(u64);

impl Sampler {
    fn below(&mut self, n: usize) -> usize {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        ((self.0 >> 11) % n as u64) as usize
    }
}

fn threshold_at(config: &RansacConfig, target: &Point3<f64>) -> f64 {
    config.inlier_threshold_m * (target.z * target.z).max(1.0)
}

fn inliers_of(pose: &Pose, source: &[Point3<f64>], target: &[Point3<f64>], config: &RansacConfig) -> Vec<usize> {
    (0..source.len())
        .filter(|&i| (pose * source[i] - target[i]).norm_squared() <= threshold_at(config, &target[i]).powi(2))
        .collect()
}

fn refit(indices: &[usize], source: &[Point3<f64>], target: &[Point3<f64>]) -> Option<Pose> {
    let s: Vec<_> = indices.iter().map(|&i| source[i]).collect();
    let t: Vec<_> = indices.iter().map(|&i| target[i]).collect();
    umeyama(&s, &t, false).map(|a| a.target_from_source)
}

/// Distances within a sample must agree (a rigid motion keeps them): rejects most outlier samples before a fit.
fn sample_is_consistent(sample: &[usize; 3], source: &[Point3<f64>], target: &[Point3<f64>], tol: f64) -> bool {
    let pairs = [(0, 1), (1, 2), (0, 2)];
    pairs.iter().all(|&(a, b)| {
        let ds = (source[sample[a]] - source[sample[b]]).norm();
        let dt = (target[sample[a]] - target[sample[b]]).norm();
        (ds - dt).abs() <= tol && ds > 0.02
    })
}

/// The rigid transform with most inliers among pairs `source[i] ↔ target[i]`, refined by least squares on them.
/// `None` when fewer than `min_inliers` agree on one transform.
pub fn ransac_rigid(source: &[Point3<f64>], target: &[Point3<f64>], config: &RansacConfig) -> Option<RansacFit> {
    let n = source.len().min(target.len());
    if n < 3 || n < config.min_inliers {
        return None;
    }
    let mut sampler = Sampler(config.seed.wrapping_mul(0x9E3779B97F4A7C15) | 1);
    let mut best: Vec<usize> = Vec::new();
    let mut needed = config.max_iterations;
    let mut iterations = 0;
    while iterations < needed.min(config.max_iterations) {
        iterations += 1;
        let sample = [sampler.below(n), sampler.below(n), sampler.below(n)];
        if sample[0] == sample[1] || sample[1] == sample[2] || sample[0] == sample[2] {
            continue;
        }
        if !sample_is_consistent(&sample, source, target, 2.0 * threshold_at(config, &target[sample[0]])) {
            continue;
        }
        let Some(pose) = refit(&sample, source, target) else { continue };
        let inliers = inliers_of(&pose, source, target, config);
        if inliers.len() > best.len() {
            best = inliers;
            let ratio = best.len() as f64 / n as f64;
            let p_good_sample = ratio.powi(3).clamp(1e-12, 1.0 - 1e-12);
            needed = ((1.0 - config.confidence).ln() / (1.0 - p_good_sample).ln()).ceil() as usize;
        }
    }
    if best.len() < config.min_inliers.max(3) {
        return None;
    }
    // Refit on the inliers and re-collect them until the set stops growing (two rounds are typical).
    let mut pose = refit(&best, source, target)?;
    for _ in 0..3 {
        let again = inliers_of(&pose, source, target, config);
        if again.len() <= best.len() {
            break;
        }
        best = again;
        pose = refit(&best, source, target)?;
    }
    let rmse_m =
        (best.iter().map(|&i| (pose * source[i] - target[i]).norm_squared()).sum::<f64>() / best.len() as f64).sqrt();
    Some(RansacFit { target_from_source: pose, inliers: best, rmse_m, iterations })
}
