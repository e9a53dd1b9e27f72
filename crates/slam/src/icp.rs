//! Dense frame-to-keyframe alignment: point-to-plane ICP with projective data association, coarse to fine over the
//! depth pyramid, optionally joined by a photometric term (DVO-style: intensity differences through the warp), solved
//! by Gauss–Newton with Huber weights.

use matfusion_core::se3::se3_exp;
use matfusion_core::Pose;
use nalgebra::{Matrix3, Matrix6, Vector3, Vector6};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use wide::{bytemuck, f32x8, i32x8};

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

    /// Adds one image row's sums, each lane's in f64.
    fn add_row(&mut self, row: &RowSums) {
        let total = |v: f32x8| v.to_array().iter().map(|&x| x as f64).sum::<f64>();
        for k in 0..21 {
            self.geometric_h[k] += total(row.geometric[k]);
            self.photometric_h[k] += total(row.photometric[k]);
        }
        for r in 0..6 {
            self.b[r] += total(row.geometric[21 + r]) + total(row.photometric[21 + r]);
        }
        self.squared_residual += total(row.squared_residual);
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

/// The sums of one image row in f32, one pixel of each group of eight per lane, added to the f64 [`Normal`] once
/// per row: a lane holds at most a few dozen residuals, which f32 sums to about 1e-6 relative precision.
#[derive(Clone, Copy)]
struct RowSums {
    /// `Σ w jᵣ j_c` for the 21 entries of the upper triangle, then `Σ w jᵣ e` for r = 0…5.
    geometric: [f32x8; 27],
    photometric: [f32x8; 27],
    squared_residual: f32x8,
    correspondences: usize,
    visible: usize,
}

impl RowSums {
    const ZERO: RowSums = RowSums {
        geometric: [f32x8::ZERO; 27],
        photometric: [f32x8::ZERO; 27],
        squared_residual: f32x8::ZERO,
        correspondences: 0,
        visible: 0,
    };

    /// Adds eight residuals `e` with Jacobian rows `j` and weights `w` (zero in lanes that hold no residual).
    #[inline(always)]
    fn push(sums: &mut [f32x8; 27], j: &[f32x8; 6], e: f32x8, w: f32x8) {
        let wj: [f32x8; 6] = std::array::from_fn(|r| w * j[r]);
        let mut k = 0;
        for r in 0..6 {
            for &jc in &j[r..] {
                sums[k] = wj[r].mul_add(jc, sums[k]);
                k += 1;
            }
            sums[21 + r] = wj[r].mul_add(e, sums[21 + r]);
        }
    }
}

/// Huber weight `min(1, k / |e|)`, written without a branch (`min` returns 1 for the NaN of 0 / 0).
#[inline(always)]
fn huber(e: f32x8, k: f32x8) -> f32x8 {
    (k / e.abs()).min(f32x8::ONE)
}

/// Eight 3-vectors, one per lane.
#[derive(Clone, Copy)]
struct Vec3x8 {
    x: f32x8,
    y: f32x8,
    z: f32x8,
}

impl Vec3x8 {
    /// `points[k]` for each lane's index.
    #[inline(always)]
    fn gather(points: &[Vector3<f32>], index: &[usize; 8]) -> Self {
        // Plain loops into arrays: `array::map` and `from_fn` left a call and a drain guard per gather here.
        let (mut x, mut y, mut z) = ([0f32; 8], [0f32; 8], [0f32; 8]);
        for l in 0..8 {
            let p = points[index[l]];
            (x[l], y[l], z[l]) = (p.x, p.y, p.z);
        }
        Vec3x8 { x: f32x8::new(x), y: f32x8::new(y), z: f32x8::new(z) }
    }

    #[inline(always)]
    fn dot(&self, o: &Vec3x8) -> f32x8 {
        self.x * o.x + self.y * o.y + self.z * o.z
    }

    #[inline(always)]
    fn sub(&self, o: &Vec3x8) -> Vec3x8 {
        Vec3x8 { x: self.x - o.x, y: self.y - o.y, z: self.z - o.z }
    }

    /// `m v + t`.
    #[inline(always)]
    fn transform(m: &Matrix3<f32>, v: &Vec3x8, t: [f32; 3]) -> Vec3x8 {
        let row = |r: usize| {
            let s = |c: usize| f32x8::splat(m[(r, c)]);
            s(0) * v.x + s(1) * v.y + s(2) * v.z + f32x8::splat(t[r])
        };
        Vec3x8 { x: row(0), y: row(1), z: row(2) }
    }

    /// `[v, q × v]`: the Jacobian row of `v · q` under a left perturbation `q ← exp(δ) q`, `δ = [ρ; ω]`.
    #[inline(always)]
    fn jacobian(v: &Vec3x8, q: &Vec3x8) -> [f32x8; 6] {
        [v.x, v.y, v.z, q.y * v.z - q.z * v.y, q.z * v.x - q.x * v.z, q.x * v.y - q.y * v.x]
    }
}

/// `values[k]` for each lane's index.
#[inline(always)]
fn gather(values: &[f32], index: &[usize; 8]) -> f32x8 {
    let mut lanes = [0f32; 8];
    for (lane, &k) in lanes.iter_mut().zip(index) {
        *lane = values[k];
    }
    f32x8::new(lanes)
}

/// Lane-wise index `y · width + x` of integral, in-range coordinates, 0 where `mask` is off (a safe index whose
/// value is masked out afterwards). Masks are lanes of all ones or all zeros, so `mask & i` is i or 0.
///
/// In i32 lanes: f32 → i32 is one vector conversion, where f32 → usize was a saturating scalar conversion per lane
/// (a sixth of an alignment's time). The indices fit: a level has fewer than 2³¹ pixels
/// ([`matfusion_core::camera::MAX_IMAGE_SIDE`]²); lanes outside the image (NaN, ±∞ included) are masked off before
/// their conversion's value is used.
#[inline(always)]
fn lane_index(x: f32x8, y: f32x8, width: usize, mask: f32x8) -> [usize; 8] {
    let at = y.fast_trunc_int() * i32x8::splat(width as i32) + x.fast_trunc_int();
    let at = at & bytemuck::cast::<f32x8, i32x8>(mask);
    at.to_array().map(|i| i as u32 as usize)
}

struct LevelParams {
    stride: usize,
    max_distance: f32,
    min_normal_cos: f32,
    photometric_weight: f32,
    huber: f32,
    noise_depth: f32,
}

/// One linearisation of both terms at `reference_from_current` over all current pixels of a level: each row's
/// pixels eight at a time, one per lane, the tests as lane masks instead of branches (depth edges and holes made
/// the branches of a pixel-by-pixel loop unpredictable) and only the lookups into the images lane by lane.
fn linearise(reference: &Level, current: &Level, pose: &Pose, p: &LevelParams) -> Normal {
    let rotation = pose.rotation.to_rotation_matrix().matrix().cast::<f32>();
    let t = pose.translation.vector.cast::<f32>();
    let translation = [t.x, t.y, t.z];
    let columns = current.width.div_ceil(p.stride);
    (0..current.height.div_ceil(p.stride))
        .into_par_iter()
        .fold(
            || Normal::ZERO,
            |mut acc, row_index| {
                let y = row_index * p.stride;
                let mut sums = RowSums::ZERO;
                for first in (0..columns).step_by(8) {
                    let lanes = (columns - first).min(8);
                    let index: [usize; 8] =
                        std::array::from_fn(|l| y * current.width + (first + l.min(lanes - 1)) * p.stride);
                    linearise_lanes(reference, current, &rotation, translation, p, index, lanes, &mut sums);
                }
                acc.add_row(&sums);
                acc
            },
        )
        .reduce(|| Normal::ZERO, Normal::merge)
}

/// The residuals of the current pixels `index` (the first `lanes` of them) into `sums`.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn linearise_lanes(
    reference: &Level,
    current: &Level,
    rotation: &Matrix3<f32>,
    translation: [f32; 3],
    p: &LevelParams,
    index: [usize; 8],
    lanes: usize,
    sums: &mut RowSums,
) {
    let cam = reference.camera;
    let splat = f32x8::splat;
    let zero = f32x8::ZERO;
    let in_row = f32x8::new(std::array::from_fn(|l| l as f32)).simd_lt(splat(lanes as f32));
    let pc = Vec3x8::gather(&current.points, &index);
    let q = Vec3x8::transform(rotation, &pc, translation);
    let u = splat(cam.fx) * q.x / q.z + splat(cam.cx);
    let v = splat(cam.fy) * q.y / q.z + splat(cam.cy);
    // Nearest reference pixel: (u + ½, v + ½) truncated, inside the image (NaN and ±∞ fail every comparison).
    let (us, vs) = (u + splat(0.5), v + splat(0.5));
    let projected = in_row
        & pc.z.simd_gt(zero)
        & q.z.simd_gt(zero)
        & us.simd_ge(zero)
        & vs.simd_ge(zero)
        & us.simd_lt(splat(reference.width as f32))
        & vs.simd_lt(splat(reference.height as f32));
    if projected.to_bitmask() == 0 {
        return;
    }
    let k = lane_index(us.trunc(), vs.trunc(), reference.width, projected);
    let r = Vec3x8::gather(&reference.points, &k);
    let has_depth = r.z.simd_gt(zero);
    let occluded = has_depth & (q.z - r.z).abs().simd_gt(splat(p.max_distance));
    let unoccluded = projected & !occluded;
    // σ(z) relative to σ(noise_depth) (see IcpConfig::noise_depth_m); the geometric Huber threshold scales with it
    // (the intensity noise does not grow with depth).
    let sigma = if p.noise_depth > 0.0 {
        let ratio = q.z / splat(p.noise_depth);
        q.z.simd_gt(splat(p.noise_depth)).bitselect(ratio * ratio, f32x8::ONE)
    } else {
        f32x8::ONE
    };
    let noise_weight = f32x8::ONE / (sigma * sigma);
    sums.visible += (unoccluded & has_depth).to_bitmask().count_ones() as usize;

    let n = Vec3x8::gather(&reference.normals, &k);
    let nc = Vec3x8::gather(&current.normals, &index);
    let diff = q.sub(&r);
    let geometric = unoccluded
        & has_depth
        & n.z.simd_ne(zero)
        & nc.z.simd_ne(zero)
        & Vec3x8::transform(rotation, &nc, [0.0; 3]).dot(&n).simd_ge(splat(p.min_normal_cos))
        & diff.dot(&diff).simd_le(splat(p.max_distance * p.max_distance));
    let found = geometric.to_bitmask();
    if found != 0 {
        let e = geometric & n.dot(&diff);
        let w = geometric & (huber(e, splat(p.huber) * sigma) * noise_weight);
        RowSums::push(&mut sums.geometric, &Vec3x8::jacobian(&n, &q), e, w);
        sums.squared_residual = e.mul_add(e, sums.squared_residual);
        sums.correspondences += found.count_ones() as usize;
    }

    if p.photometric_weight > 0.0 {
        // Bilinear samples of intensity and gradient need the 2 × 2 neighbourhood inside the image's interior.
        let (x0, y0) = (u.floor(), v.floor());
        let photometric = unoccluded
            & x0.simd_ge(f32x8::ONE)
            & y0.simd_ge(f32x8::ONE)
            & (x0 + splat(2.0)).simd_lt(splat(reference.width as f32))
            & (y0 + splat(2.0)).simd_lt(splat(reference.height as f32));
        if photometric.to_bitmask() == 0 {
            return;
        }
        let base = lane_index(x0, y0, reference.width, photometric);
        let (ax, ay) = (u - x0, v - y0);
        let (one, width) = (f32x8::ONE, reference.width);
        let taps = [(0, (one - ax) * (one - ay)), (1, ax * (one - ay)), (width, (one - ax) * ay), (width + 1, ax * ay)];
        let (mut value, mut gx, mut gy) = (zero, zero, zero);
        for (offset, weight) in taps {
            let (mut i, mut g0, mut g1) = ([0f32; 8], [0f32; 8], [0f32; 8]);
            for l in 0..8 {
                let at = base[l] + offset;
                i[l] = reference.intensity[at];
                [g0[l], g1[l]] = reference.gradient[at];
            }
            value = weight.mul_add(f32x8::new(i), value);
            gx = weight.mul_add(f32x8::new(g0), gx);
            gy = weight.mul_add(f32x8::new(g1), gy);
        }
        let lambda = splat(p.photometric_weight);
        let e = photometric & (lambda * (value - gather(&current.intensity, &index)));
        let inv_z = f32x8::ONE / q.z;
        let (dx, dy) = (gx * splat(cam.fx) * inv_z, gy * splat(cam.fy) * inv_z);
        let d = Vec3x8 { x: dx * lambda, y: dy * lambda, z: -(dx * q.x + dy * q.y) * inv_z * lambda };
        let w = photometric & (huber(e, splat(p.huber)) * noise_weight);
        // Lanes without a sample may hold non-finite Jacobians (q.z = 0); theirs are zeroed with the weight.
        let j = Vec3x8::jacobian(&d, &q).map(|j| photometric & j);
        RowSums::push(&mut sums.photometric, &j, e, w);
    }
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pyramid::PyramidConfig;
    use matfusion_core::se3::se3_exp;
    use matfusion_synth::{Preset, Sequence, SynthConfig, TextureLibrary, TextureSearch};

    /// Adds `w j jᵀ` and `w j e` in f64.
    fn push(h: &mut [f64; 21], b: &mut [f64; 6], j: [f32; 6], e: f32, w: f32) {
        let mut k = 0;
        for r in 0..6 {
            for c in r..6 {
                h[k] += (w * j[r] * j[c]) as f64;
                k += 1;
            }
            b[r] += (w * j[r] * e) as f64;
        }
    }

    fn jacobian(v: Vector3<f32>, q: Vector3<f32>) -> [f32; 6] {
        let c = q.cross(&v);
        [v.x, v.y, v.z, c.x, c.y, c.z]
    }

    /// [`linearise`] written pixel by pixel, as the tests and branches of the definition read.
    fn linearise_reference(reference: &Level, current: &Level, pose: &Pose, p: &LevelParams) -> Normal {
        let rotation = pose.rotation.to_rotation_matrix().matrix().cast::<f32>();
        let translation = pose.translation.vector.cast::<f32>();
        let cam = reference.camera;
        let mut n = Normal::ZERO;
        for y in (0..current.height).step_by(p.stride) {
            for x in (0..current.width).step_by(p.stride) {
                let i = y * current.width + x;
                let pc = current.points[i];
                let q = rotation * pc + translation;
                if pc.z <= 0.0 || q.z <= 0.0 {
                    continue;
                }
                let (u, v) = (cam.fx * q.x / q.z + cam.cx, cam.fy * q.y / q.z + cam.cy);
                if !(u + 0.5 >= 0.0 && v + 0.5 >= 0.0) {
                    continue;
                }
                let (ur, vr) = ((u + 0.5) as usize, (v + 0.5) as usize);
                if ur >= reference.width || vr >= reference.height {
                    continue;
                }
                let k = vr * reference.width + ur;
                let r = reference.points[k];
                let occluded = r.z > 0.0 && (q.z - r.z).abs() > p.max_distance;
                let sigma =
                    if p.noise_depth > 0.0 && q.z > p.noise_depth { (q.z / p.noise_depth).powi(2) } else { 1.0 };
                let noise_weight = 1.0 / (sigma * sigma);
                n.visible += (r.z > 0.0 && !occluded) as usize;
                let (nr, nc) = (reference.normals[k], current.normals[i]);
                let diff = q - r;
                if r.z > 0.0
                    && nr.z != 0.0
                    && nc.z != 0.0
                    && !occluded
                    && (rotation * nc).dot(&nr) >= p.min_normal_cos
                    && diff.norm_squared() <= p.max_distance * p.max_distance
                {
                    let e = nr.dot(&diff);
                    let w = (p.huber * sigma / e.abs()).min(1.0) * noise_weight;
                    push(&mut n.geometric_h, &mut n.b, jacobian(nr, q), e, w);
                    n.squared_residual += (e * e) as f64;
                    n.correspondences += 1;
                }
                let (x0, y0) = (u.floor(), v.floor());
                let interior =
                    x0 >= 1.0 && y0 >= 1.0 && x0 + 2.0 < reference.width as f32 && y0 + 2.0 < reference.height as f32;
                if p.photometric_weight > 0.0 && !occluded && interior {
                    let (ax, ay) = (u - x0, v - y0);
                    let at = y0 as usize * reference.width + x0 as usize;
                    let taps = [
                        (at, (1.0 - ax) * (1.0 - ay)),
                        (at + 1, ax * (1.0 - ay)),
                        (at + reference.width, (1.0 - ax) * ay),
                        (at + reference.width + 1, ax * ay),
                    ];
                    let (mut value, mut g) = (0.0, [0.0f32; 2]);
                    for (t, wt) in taps {
                        value += wt * reference.intensity[t];
                        g[0] += wt * reference.gradient[t][0];
                        g[1] += wt * reference.gradient[t][1];
                    }
                    let lambda = p.photometric_weight;
                    let e = lambda * (value - current.intensity[i]);
                    let (dx, dy) = (g[0] * cam.fx / q.z, g[1] * cam.fy / q.z);
                    let d = Vector3::new(dx, dy, -(dx * q.x + dy * q.y) / q.z) * lambda;
                    let w = (p.huber / e.abs()).min(1.0) * noise_weight;
                    let mut b = [0.0; 6];
                    push(&mut n.photometric_h, &mut b, jacobian(d, q), e, w);
                    n.b.iter_mut().zip(b).for_each(|(a, v)| *a += v);
                }
            }
        }
        n
    }

    fn close(what: &str, a: &[f64], b: &[f64]) {
        let scale = b.iter().fold(0f64, |m, v| m.max(v.abs())).max(1e-12);
        for (k, (x, y)) in a.iter().zip(b).enumerate() {
            assert!((x - y).abs() <= 1e-3 * scale, "{what}[{k}]: {x} vs {y} (largest entry {scale})");
        }
    }

    #[test]
    fn lane_indices_are_row_major_where_the_mask_is_on_and_zero_elsewhere() {
        let x = f32x8::new([0.0, 5.0, 639.0, f32::NAN, f32::INFINITY, -3.0, 7.0, 1e12]);
        let y = f32x8::new([0.0, 2.0, 479.0, 1.0, 1.0, 1.0, f32::NEG_INFINITY, 4.0]);
        let on = f32x8::new([1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0]).simd_gt(f32x8::ZERO);
        assert_eq!(lane_index(x, y, 640, on), [0, 2 * 640 + 5, 479 * 640 + 639, 0, 0, 0, 0, 0]);
    }

    #[test]
    fn eight_lane_linearisation_matches_a_pixel_by_pixel_reference() {
        // A noisy synthetic pair (holes, depth edges, occlusions) at a width whose levels and strides leave
        // partial groups of eight at the ends of rows.
        let library = TextureLibrary::load(&TextureSearch::default());
        let config =
            SynthConfig { preset: Preset::Office, seed: 23, frames: 30, width: 300, height: 228, ..Default::default() };
        let sequence = Sequence::new(&config, &library).unwrap();
        let pyramid = PyramidConfig { finest_level: 0, ..Default::default() };
        let (a, b) = (sequence.rgbd_frame(0).unwrap(), sequence.rgbd_frame(6).unwrap());
        let (pa, pb) = (FramePyramid::new(&a, &pyramid), FramePyramid::new(&b, &pyramid));
        let truth = a.ground_truth.unwrap().inverse() * b.ground_truth.unwrap();
        let nudge = se3_exp(&Vector6::new(0.004, -0.003, 0.006, 0.004, 0.002, -0.003));
        for pose in [Pose::identity(), truth, nudge * truth] {
            for (level, (r, c)) in pa.levels.iter().zip(&pb.levels).enumerate() {
                for (stride, photometric_weight, noise_depth) in
                    [(1, 0.1, 1.0), (2, 0.1, 1.0), (1, 0.0, 0.0), (3, 0.1, 0.5)]
                {
                    let p = LevelParams {
                        stride,
                        max_distance: 0.05 * (1 << level) as f32,
                        min_normal_cos: 30f32.to_radians().cos(),
                        photometric_weight,
                        huber: 0.002 * (1 << level) as f32,
                        noise_depth,
                    };
                    let (lanes, pixels) = (linearise(r, c, &pose, &p), linearise_reference(r, c, &pose, &p));
                    let what =
                        format!("level {level} ({}×{}), stride {stride}, λ {photometric_weight}", c.width, c.height);
                    assert!(pixels.correspondences > 50, "{what}: {} correspondences", pixels.correspondences);
                    // A comparison exactly at a threshold may fall either way after a rounding difference.
                    assert!(lanes.correspondences.abs_diff(pixels.correspondences) <= 2, "{what}: correspondences");
                    assert!(lanes.visible.abs_diff(pixels.visible) <= 2, "{what}: visible");
                    close(&format!("{what}: geometric H"), &lanes.geometric_h, &pixels.geometric_h);
                    close(&format!("{what}: photometric H"), &lanes.photometric_h, &pixels.photometric_h);
                    close(&format!("{what}: b"), &lanes.b, &pixels.b);
                    close(&format!("{what}: squared residual"), &[lanes.squared_residual], &[pixels.squared_residual]);
                }
            }
        }
    }
}
