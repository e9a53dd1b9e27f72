//! Dense frame-to-keyframe alignment: point-to-plane ICP with projective data association, coarse to fine over the
//! depth pyramid, optionally joined by a photometric term (DVO-style: intensity differences through the warp), solved
//! by Gauss–Newton with Huber weights.

use matfusion_core::se3::se3_exp;
use matfusion_core::Pose;
use nalgebra::{Matrix6, Vector3, Vector6};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::pyramid::{FramePyramid, Level};

/// Settings of dense alignment.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct IcpConfig {
    /// Gauss–Newton iterations per pyramid level, finest first; levels beyond the list are skipped.
    pub iterations: Vec<usize>,
    /// Largest point-to-point distance of a correspondence at the finest level, metres (doubles per coarser level).
    pub max_correspondence_m: f32,
    /// Largest angle between the two normals of a correspondence, degrees.
    pub max_normal_angle_deg: f32,
    /// Metres of point-to-plane residual that one unit of intensity difference counts as; 0 turns the photometric
    /// term off (pure ICP).
    pub photometric_weight: f32,
    /// Residuals beyond this (metres, after weighting) are down-weighted (Huber).
    pub huber_m: f32,
    /// Fewest correspondences, as a fraction of the current frame's valid points, for an alignment to count.
    pub min_overlap: f32,
    /// A level's iterations stop once the update is below this (metres and radians). 1e-4 (0.1 mm, 0.006°)
    /// ends the coarse levels' last iterations, which the next finer level refines anyway: on fr1/rpy about 17 %
    /// fewer linearisations than at 1e-6 with the same ATE to the micrometre, and the synthetic loops within
    /// ±0.3 mm.
    pub convergence: f64,
    /// Every `finest_stride`-th row and column of the finest level is used (1 = all; the coarser levels always use
    /// every pixel).
    pub finest_stride: usize,
    /// Depth beyond which residuals count less, metres: a structured-light sensor's axial noise grows with z²
    /// (Khoshelham & Elberink 2012), so both terms of a point at depth z > this are weighted by (this / z)⁴,
    /// 1/σ(z)² relative to σ here. Without it the far, noisy points of a view weigh as much as the near ones and
    /// edges look more certain than they are. 0 weighs all residuals alike.
    pub noise_depth_m: f32,
}

impl Default for IcpConfig {
    fn default() -> Self {
        IcpConfig {
            iterations: vec![4, 6, 8, 10],
            max_correspondence_m: 0.05,
            max_normal_angle_deg: 30.0,
            photometric_weight: 0.1,
            huber_m: 0.002,
            min_overlap: 0.3,
            convergence: 1e-4,
            finest_stride: 2,
            noise_depth_m: 1.0,
        }
    }
}

/// Result of an alignment.
#[derive(Debug, Clone)]
pub struct IcpResult {
    /// The estimated transform from the current frame into the reference frame.
    pub reference_from_current: Pose,
    /// Correspondences at the finest level, as a fraction of the current frame's valid points.
    pub overlap: f32,
    /// Fraction of the current frame's valid points (finest level) that land on valid, unoccluded depth of the
    /// reference: how much of the view the reference sees, whatever the normals. (`overlap` also needs both normals
    /// and their agreement, which blurred, noisy depth denies to many points of a view the reference sees whole:
    /// consecutive frames of fr1/rpy's fast turns measure 0.38–0.51 by it and 0.77–0.91 by visibility.)
    pub visible: f32,
    /// Root-mean-square point-to-plane residual of the correspondences at the finest level, metres.
    pub rmse_m: f32,
    /// Number of correspondences at the finest level.
    pub correspondences: usize,
    /// Gauss–Newton matrix `Jᵀ W J` of the geometric term at the finest level (its conditioning shows degeneracy).
    pub hessian: Matrix6<f64>,
    /// Whether it passed the overlap check with a finite, positive-definite system.
    pub success: bool,
}

/// Normal equations accumulated over pixels.
#[derive(Clone, Copy)]
struct Normal {
    /// `Jᵀ W J` of the photometric residuals (upper triangle); the system's matrix is this plus `geometric_h`, kept
    /// apart because the geometric part alone is the edge information (each residual is accumulated once).
    photometric_h: [f64; 21],
    b: [f64; 6],
    geometric_h: [f64; 21],
    squared_residual: f64,
    correspondences: usize,
    /// Points that land on valid, unoccluded reference depth.
    visible: usize,
}

impl Normal {
    const ZERO: Normal = Normal {
        photometric_h: [0.0; 21],
        b: [0.0; 6],
        geometric_h: [0.0; 21],
        squared_residual: 0.0,
        correspondences: 0,
        visible: 0,
    };

    /// Adds one image row's sums.
    fn add_row(&mut self, row: &RowSums) {
        let mut k = 0;
        for r in 0..6 {
            for c in r..6 {
                self.geometric_h[k] += row.geometric[r][c] as f64;
                self.photometric_h[k] += row.photometric[r][c] as f64;
                k += 1;
            }
            self.b[r] += (row.geometric[r][6] + row.photometric[r][6]) as f64;
        }
        self.squared_residual += row.squared_residual as f64;
        self.correspondences += row.correspondences;
        self.visible += row.visible;
    }

    fn merge(mut self, o: Normal) -> Normal {
        for (a, b) in self.photometric_h.iter_mut().zip(o.photometric_h) {
            *a += b;
        }
        for (a, b) in self.geometric_h.iter_mut().zip(o.geometric_h) {
            *a += b;
        }
        for (a, b) in self.b.iter_mut().zip(o.b) {
            *a += b;
        }
        self.squared_residual += o.squared_residual;
        self.correspondences += o.correspondences;
        self.visible += o.visible;
        self
    }

    fn matrix(h: &[f64; 21]) -> Matrix6<f64> {
        let mut m = Matrix6::zeros();
        let mut k = 0;
        for r in 0..6 {
            for c in r..6 {
                m[(r, c)] = h[k];
                m[(c, r)] = h[k];
                k += 1;
            }
        }
        m
    }
}

/// The sums of one image row in f32, added to the f64 [`Normal`] once per row: a row holds at most a few hundred
/// residuals, which f32 sums to about 1e-5 relative precision, and the 6 × 8 layout (Jacobian row and residual side
/// by side) makes each residual six 8-lane fused multiply-adds instead of 27 scalar f64 updates.
#[derive(Clone, Copy)]
struct RowSums {
    /// `Σ w jᵣ [j₀ … j₅, e, 0]` for each Jacobian entry r: columns 0–5 are `Jᵀ W J`, column 6 is `Jᵀ W e`.
    geometric: [[f32; 8]; 6],
    photometric: [[f32; 8]; 6],
    squared_residual: f32,
    correspondences: usize,
    visible: usize,
}

impl RowSums {
    const ZERO: RowSums = RowSums {
        geometric: [[0.0; 8]; 6],
        photometric: [[0.0; 8]; 6],
        squared_residual: 0.0,
        correspondences: 0,
        visible: 0,
    };

    /// Adds one residual `e` with Jacobian row `j` and weight `w`.
    #[inline]
    fn push(sums: &mut [[f32; 8]; 6], j: &[f32; 6], e: f32, w: f32) {
        let x = [j[0], j[1], j[2], j[3], j[4], j[5], e, 0.0];
        for (row, &jr) in sums.iter_mut().zip(j) {
            let s = w * jr;
            for (a, &xc) in row.iter_mut().zip(&x) {
                *a = xc.mul_add(s, *a);
            }
        }
    }
}

/// Huber weight `min(1, k / |e|)`, written without a branch: the residuals fall on both sides of `k` at random, and
/// the mispredicted branch cost more than the division done for every residual. (`f32::min` returns 1 for the NaN
/// of 0 / 0, as the branch did for `|e| ≤ k`.)
#[inline]
fn huber(e: f32, k: f32) -> f32 {
    (k / e.abs()).min(1.0)
}

/// `[v, q × v]`: the Jacobian row of `v · q` under a left perturbation `q ← exp(δ) q`, `δ = [ρ; ω]`.
#[inline]
fn row(v: &Vector3<f32>, q: &Vector3<f32>) -> [f32; 6] {
    let c = q.cross(v);
    [v.x, v.y, v.z, c.x, c.y, c.z]
}

/// Bilinear sample of intensity and its gradient, `None` outside the interior.
#[inline]
fn sample(level: &Level, u: f32, v: f32) -> Option<(f32, [f32; 2])> {
    let (x0, y0) = (u.floor(), v.floor());
    if x0 < 1.0 || y0 < 1.0 || x0 + 2.0 >= level.width as f32 || y0 + 2.0 >= level.height as f32 {
        return None;
    }
    let (ax, ay) = (u - x0, v - y0);
    let i = y0 as usize * level.width + x0 as usize;
    let wts = [(1.0 - ax) * (1.0 - ay), ax * (1.0 - ay), (1.0 - ax) * ay, ax * ay];
    let idx = [i, i + 1, i + level.width, i + level.width + 1];
    let mut value = 0.0;
    let mut grad = [0.0; 2];
    for (w, &k) in wts.iter().zip(&idx) {
        value += w * level.intensity[k];
        grad[0] += w * level.gradient[k][0];
        grad[1] += w * level.gradient[k][1];
    }
    Some((value, grad))
}

struct LevelParams {
    stride: usize,
    max_distance: f32,
    min_normal_cos: f32,
    photometric_weight: f32,
    huber: f32,
    noise_depth: f32,
}

/// One linearisation of both terms at `reference_from_current` over all current pixels of a level.
fn linearise(reference: &Level, current: &Level, pose: &Pose, p: &LevelParams) -> Normal {
    let rotation = pose.rotation.to_rotation_matrix().matrix().cast::<f32>();
    let translation = pose.translation.vector.cast::<f32>();
    let cam = reference.camera;
    (0..current.height.div_ceil(p.stride))
        .into_par_iter()
        .fold(
            || Normal::ZERO,
            |mut acc, row_index| {
                let y = row_index * p.stride;
                let mut sums = RowSums::ZERO;
                for x in (0..current.width).step_by(p.stride) {
                    let i = y * current.width + x;
                    let pc = current.points[i];
                    if pc.z <= 0.0 {
                        continue;
                    }
                    let q = rotation * pc + translation;
                    if q.z <= 0.0 {
                        continue;
                    }
                    let u = cam.fx * q.x / q.z + cam.cx;
                    let v = cam.fy * q.y / q.z + cam.cy;
                    // Nearest pixel by truncation after the half-pixel shift (f32::round is a libm call here).
                    if !(u >= -0.5 && v >= -0.5) {
                        continue;
                    }
                    let (ur, vr) = ((u + 0.5) as usize, (v + 0.5) as usize);
                    if ur >= reference.width || vr >= reference.height {
                        continue;
                    }
                    let k = vr * reference.width + ur;
                    let r = reference.points[k];
                    let occluded = r.z > 0.0 && (q.z - r.z).abs() > p.max_distance;
                    // σ(z) relative to σ(noise_depth) (see IcpConfig::noise_depth_m); the geometric Huber threshold scales with
                    // it (the intensity noise does not grow with depth).
                    let sigma = if q.z > p.noise_depth && p.noise_depth > 0.0 {
                        let ratio = q.z / p.noise_depth;
                        ratio * ratio
                    } else {
                        1.0
                    };
                    let noise_weight = 1.0 / (sigma * sigma);
                    sums.visible += (r.z > 0.0 && !occluded) as usize;
                    let n = reference.normals[k];
                    let nc = current.normals[i];
                    if r.z > 0.0
                        && n.z != 0.0
                        && nc.z != 0.0
                        && !occluded
                        && (rotation * nc).dot(&n) >= p.min_normal_cos
                    {
                        let diff = q - r;
                        if diff.norm_squared() <= p.max_distance * p.max_distance {
                            let e = n.dot(&diff);
                            let j = row(&n, &q);
                            let w = huber(e, p.huber * sigma) * noise_weight;
                            RowSums::push(&mut sums.geometric, &j, e, w);
                            sums.squared_residual += e * e;
                            sums.correspondences += 1;
                        }
                    }
                    if p.photometric_weight > 0.0 && !occluded {
                        if let Some((value, [gx, gy])) = sample(reference, u, v) {
                            let lambda = p.photometric_weight;
                            let e = lambda * (value - current.intensity[i]);
                            let inv_z = 1.0 / q.z;
                            let (dx, dy) = (gx * cam.fx * inv_z, gy * cam.fy * inv_z);
                            let d = Vector3::new(dx, dy, -(dx * q.x + dy * q.y) * inv_z) * lambda;
                            let w = huber(e, p.huber) * noise_weight;
                            RowSums::push(&mut sums.photometric, &row(&d, &q), e, w);
                        }
                    }
                }
                acc.add_row(&sums);
                acc
            },
        )
        .reduce(|| Normal::ZERO, Normal::merge)
}

/// The damped Gauss–Newton update of one linearisation: a small ridge keeps directions the view does not constrain
/// (a single plane leaves three) where they are instead of failing. `None` with too few correspondences.
fn gauss_newton_step(normal: &Normal) -> Option<Vector6<f64>> {
    if normal.correspondences < 6 {
        return None;
    }
    let mut h = Normal::matrix(&normal.geometric_h) + Normal::matrix(&normal.photometric_h);
    let ridge = 1e-6 * h.trace().max(f64::MIN_POSITIVE) / 6.0;
    for i in 0..6 {
        h[(i, i)] += ridge;
    }
    let delta = -h.cholesky()?.solve(&Vector6::from_column_slice(&normal.b));
    delta.iter().all(|v| v.is_finite()).then_some(delta)
}

/// Aligns `current` to `reference`, starting from `initial` (`reference_from_current`).
pub fn align(reference: &FramePyramid, current: &FramePyramid, initial: &Pose, config: &IcpConfig) -> IcpResult {
    let levels = reference.levels.len().min(current.levels.len()).min(config.iterations.len());
    let mut pose = *initial;
    let min_normal_cos = config.max_normal_angle_deg.to_radians().cos();
    let mut finest = Normal::ZERO;
    // A coarse level that cannot be solved (too few points, a degenerate view) hands its pose on to the next finer
    // level unchanged; only the finest level decides success.
    let mut solvable = false;
    for level in (0..levels).rev() {
        let params = LevelParams {
            stride: if level == 0 { config.finest_stride.max(1) } else { 1 },
            max_distance: config.max_correspondence_m * (1 << level) as f32,
            min_normal_cos,
            photometric_weight: config.photometric_weight,
            huber: config.huber_m * (1 << level) as f32,
            noise_depth: config.noise_depth_m,
        };
        let (r, c) = (&reference.levels[level], &current.levels[level]);
        solvable = true;
        for _ in 0..config.iterations[level] {
            let normal = linearise(r, c, &pose, &params);
            if level == 0 {
                // The statistics of the last linearisation stand for the result (one update away from it).
                finest = normal;
            }
            match gauss_newton_step(&normal) {
                Some(delta) => {
                    pose = se3_exp(&delta) * pose;
                    if delta.norm() < config.convergence {
                        break;
                    }
                }
                None => {
                    solvable = false;
                    break;
                }
            }
        }
    }
    let stride = config.finest_stride.max(1);
    let valid = (current.levels.first().map_or(0, Level::valid_points) / (stride * stride)).max(1);
    let overlap = finest.correspondences as f32 / valid as f32;
    let visible = finest.visible as f32 / valid as f32;
    let rmse_m = (finest.squared_residual / finest.correspondences.max(1) as f64).sqrt() as f32;
    let hessian = Normal::matrix(&finest.geometric_h);
    let success = solvable && overlap >= config.min_overlap && hessian.cholesky().is_some();
    IcpResult {
        reference_from_current: pose,
        overlap,
        visible,
        rmse_m,
        correspondences: finest.correspondences,
        hessian,
        success,
    }
}
