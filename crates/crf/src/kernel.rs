//! Pairwise kernels of a dense CRF: a lattice with a normalisation, and the feature spaces of the seed's eq. 3.

use std::sync::{Arc, Mutex, MutexGuard};

use serde::{Deserialize, Serialize};

use crate::lattice::{Lattice, PaddedWorkspace, Scaling, Slicer};
use crate::real::Real;
use crate::CrfError;

/// How a kernel's filter output is normalised.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Normalization {
    /// `n ⊙ K(n ⊙ Q)` with `n = (K 1)^(-1/2)`: Krähenbühl's `NORMALIZE_SYMMETRIC`, pydensecrf's default.
    #[default]
    Symmetric,
    /// `K(Q) / K(1)`: divide by the filtered ones, as CRF-RNN does.
    DivideByOnes,
    /// The raw filter.
    None,
}

/// A Gaussian kernel over per-pixel features, ready to pass messages.
#[derive(Debug, Clone)]
pub struct Kernel {
    // Shared, so that a cached kernel is handed out without copying (see [`Kernel::positions`]).
    lattice: Arc<Lattice>,
    normalization: Normalization,
    exclude_self: bool,
    /// Per-pixel normaliser (see [`Normalization`]).
    norm: Arc<[f32]>,
    /// The filter's weight of each pixel on itself (empty unless `exclude_self`).
    self_weight: Arc<[f32]>,
}

impl Kernel {
    /// A kernel over `features` (n × `dim`, in units of the kernel's standard deviations). With `exclude_self` a
    /// pixel sends no message to itself (the seed's Algorithm 1 sums over j ≠ i): the lattice's own weight of each
    /// pixel on itself ([`Lattice::self_weights`], the filter's diagonal) is taken out, `K' = K − diag(K_ii)`, before
    /// normalising. (The exact Gaussian's self weight is 1, but the lattice's gain is not — about 0.87 for d = 2
    /// and 0.54 for d = 5 — so subtracting 1 would remove too much or too little.)
    pub fn new(
        features: &[f32],
        dim: usize,
        normalization: Normalization,
        exclude_self: bool,
    ) -> Result<Self, CrfError> {
        let lattice = Lattice::new(features, dim)?;
        let n = lattice.len();
        let mut ones = lattice.filter_ones();
        let self_weight = if exclude_self { lattice.self_weights() } else { Vec::new() };
        // A pixel alone in feature space keeps, once its own weight is out, only the rounding of the lattice sums
        // (about 1e-6 of them): normalising by that amplified rounding noise by up to 1e20 and gave such pixels
        // arbitrary labels that differed between two orderings of the same sums. Below a thousandth of its total
        // weight a pixel has no neighbours: it receives no messages (normaliser 0), and with symmetric normalisation,
        // which scales the input too, sends none either (divide-by-ones still splats its value with those tiny
        // weights).
        for (v, w) in ones.iter_mut().zip(&self_weight) {
            let rest = *v - w;
            *v = if rest > ISOLATED * *v { rest } else { 0.0 };
        }
        let inverse = |v: f32, f: fn(f32) -> f32| if v > 0.0 { 1.0 / f(v) } else { 0.0 };
        let norm = match normalization {
            Normalization::Symmetric => ones.iter().map(|&v| inverse(v, f32::sqrt)).collect(),
            Normalization::DivideByOnes => ones.iter().map(|&v| inverse(v, |v| v)).collect(),
            Normalization::None => vec![1.0; n],
        };
        Ok(Kernel {
            lattice: Arc::new(lattice),
            normalization,
            exclude_self,
            norm: norm.into(),
            self_weight: self_weight.into(),
        })
    }

    /// The kernel over pixel positions, [`position_features`] (the smoothness kernel), for a `width × height`
    /// image. It depends on nothing but these arguments, and a camera stream keeps its size: the kernels built
    /// last are kept (two settings), and a later call with the same arguments gets the same kernel without
    /// building its lattice, normaliser and self weights again.
    pub fn positions(
        width: usize,
        height: usize,
        sigma_xy: f32,
        normalization: Normalization,
        exclude_self: bool,
    ) -> Result<Self, CrfError> {
        let key = PositionKey { width, height, sigma_bits: sigma_xy.to_bits(), normalization, exclude_self };
        if let Some((_, kernel)) = position_kernels().iter().find(|(k, _)| *k == key) {
            return Ok(kernel.clone());
        }
        // Built outside the lock: another image size does not wait for this one.
        let kernel = Kernel::new(&position_features(width, height, sigma_xy), 2, normalization, exclude_self)?;
        let mut cache = position_kernels();
        cache.retain(|(k, _)| *k != key);
        if cache.len() >= CACHED_POSITION_KERNELS {
            cache.remove(0);
        }
        cache.push((key, kernel.clone()));
        Ok(kernel)
    }

    /// Forgets the kernels [`Kernel::positions`] keeps (for measuring the cost of a first frame).
    pub fn clear_position_cache() {
        position_kernels().clear();
    }

    /// Number of pixels.
    pub fn len(&self) -> usize {
        self.lattice.len()
    }

    /// Whether there are no pixels.
    pub fn is_empty(&self) -> bool {
        self.lattice.is_empty()
    }

    /// The underlying lattice.
    pub fn lattice(&self) -> &Lattice {
        &self.lattice
    }

    /// Messages `K̃ Q` for `q` (n × `channels`, interleaved); `transpose` applies `K̃ᵀ` (for the backward pass).
    pub fn apply<T: Real>(&self, q: &[T], channels: usize, transpose: bool) -> Vec<T> {
        let mut out = vec![T::ZERO; q.len()];
        self.apply_into(q, channels, transpose, &mut out, &mut KernelWorkspace::default());
        out
    }

    /// [`Kernel::apply`] into `out`, reusing `workspace`.
    pub fn apply_into<T: Real>(
        &self,
        q: &[T],
        channels: usize,
        transpose: bool,
        out: &mut [T],
        workspace: &mut KernelWorkspace<T>,
    ) {
        self.lattice.filter_into(q, channels, transpose, &self.scaling(transpose), out, &mut workspace.lattice);
    }

    /// The splat and blur of the forward messages of `q` (n × `channels`), kept in `workspace` for
    /// [`Kernel::message`]: messages pixel by pixel, for consumers that use each at once.
    pub fn prepare<T: Real>(&self, q: &[T], channels: usize, workspace: &mut KernelWorkspace<T>) {
        self.lattice.splat_blur(q, channels, false, self.scaling(false).input, &mut workspace.lattice);
    }

    /// Pixel i's forward message `(K̃ q)_i` into `out`, after [`Kernel::prepare`] with the same `q` (`C`: the
    /// class count when fixed at compile time, else 0; see [`Lattice::slice_point`]).
    #[inline(always)]
    pub fn message<T: Real, const C: usize>(&self, workspace: &KernelWorkspace<T>, q: &[T], i: usize, out: &mut [T]) {
        let filtered = workspace.lattice.filtered(out.len());
        self.lattice.slice_point::<T, C>(&filtered, i, out, q, &self.scaling(false));
    }

    /// [`Kernel::prepare`] for f32 with rows padded to `V` whole vectors (`tail`: the last vector's class lanes).
    pub(crate) fn prepare_padded<const V: usize>(
        &self,
        q: crate::simd::Rows<'_>,
        tail: wide::f32x8,
        workspace: &mut PaddedWorkspace,
    ) {
        self.lattice.splat_blur_padded::<V>(q, tail, self.scaling(false).input, workspace);
    }

    /// The messages after [`Kernel::prepare_padded`], times `weight`.
    pub(crate) fn slicer<'a, const V: usize>(&'a self, workspace: &'a PaddedWorkspace, weight: f32) -> Slicer<'a, V> {
        Slicer::new(&self.lattice, workspace, self.scaling(false), weight)
    }

    /// The per-pixel factors of the normalisation around the raw filter (`transpose`: for `K̃ᵀ`).
    fn scaling(&self, transpose: bool) -> Scaling<'_> {
        let scaled_in = match self.normalization {
            Normalization::Symmetric => true,
            Normalization::DivideByOnes => transpose,
            Normalization::None => false,
        };
        let scaled_out = match self.normalization {
            Normalization::Symmetric => true,
            Normalization::DivideByOnes => !transpose,
            Normalization::None => false,
        };
        // diag(K_ii) is symmetric: the same subtraction serves the transpose.
        Scaling {
            input: scaled_in.then_some(&self.norm[..]),
            output: scaled_out.then_some(&self.norm[..]),
            subtract_self: self.exclude_self.then_some(&self.self_weight[..]),
        }
    }
}

/// How many position kernels [`Kernel::positions`] keeps.
const CACHED_POSITION_KERNELS: usize = 2;

/// The arguments of [`Kernel::positions`] (σ by its bits: the kernel is reused only for exactly the same σ).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct PositionKey {
    width: usize,
    height: usize,
    sigma_bits: u32,
    normalization: Normalization,
    exclude_self: bool,
}

/// The kept position kernels, oldest first. A panic while the lock was held leaves a usable list (every change to
/// it is a single push, retain or remove), so a poisoned lock is taken over.
fn position_kernels() -> MutexGuard<'static, Vec<(PositionKey, Kernel)>> {
    static KERNELS: Mutex<Vec<(PositionKey, Kernel)>> = Mutex::new(Vec::new());
    KERNELS.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// Share of a pixel's total kernel weight below which, without its own weight, it counts as having no neighbours.
const ISOLATED: f32 = 1e-3;

/// Reusable buffers for [`Kernel::apply_into`].
#[derive(Debug, Default)]
pub struct KernelWorkspace<T> {
    lattice: crate::lattice::Workspace<T>,
}

/// Features `(x / θ, y / θ)` of every pixel: the smoothness kernel's position space.
pub fn position_features(width: usize, height: usize, sigma_xy: f32) -> Vec<f32> {
    let mut f = Vec::with_capacity(width * height * 2);
    for y in 0..height {
        for x in 0..width {
            f.extend([x as f32 / sigma_xy, y as f32 / sigma_xy]);
        }
    }
    f
}

/// Features `(x / θα, y / θα, r / θβ, g / θβ, b / θβ)`: the appearance kernel's space (pydensecrf's order).
pub fn bilateral_features(rgb: &[u8], width: usize, height: usize, sigma_xy: f32, sigma_rgb: f32) -> Vec<f32> {
    let mut f = Vec::with_capacity(width * height * 5);
    for y in 0..height {
        for x in 0..width {
            let p = &rgb[(y * width + x) * 3..(y * width + x) * 3 + 3];
            f.extend([x as f32 / sigma_xy, y as f32 / sigma_xy]);
            f.extend(p.iter().map(|&c| c as f32 / sigma_rgb));
        }
    }
    f
}

/// 3D positions in metres of every pixel from a depth image (0 = missing), for the depth-aware kernels. Pixels
/// without depth are placed at the frame's median depth on their ray, so they stay connected to their image
/// neighbours instead of collapsing onto the camera centre.
pub fn camera_points(
    depth_m: &[f32],
    width: usize,
    height: usize,
    fx: f32,
    fy: f32,
    cx: f32,
    cy: f32,
) -> Vec<[f32; 3]> {
    let mut valid: Vec<f32> = depth_m.iter().copied().filter(|&z| z > 0.0 && z.is_finite()).collect();
    let median = if valid.is_empty() {
        1.0
    } else {
        let mid = valid.len() / 2;
        *valid.select_nth_unstable_by(mid, f32::total_cmp).1
    };
    let mut points = Vec::with_capacity(width * height);
    for y in 0..height {
        for x in 0..width {
            let z = depth_m[y * width + x];
            let z = if z > 0.0 && z.is_finite() { z } else { median };
            points.push([(x as f32 - cx) / fx * z, (y as f32 - cy) / fy * z, z]);
        }
    }
    points
}

/// Features `(X / θ, Y / θ, Z / θ, r / θβ, g / θβ, b / θβ)`: the depth-aware appearance kernel (the seed's p_i as
/// "x, y, z"), d = 6.
pub fn depth_bilateral_features(rgb: &[u8], points: &[[f32; 3]], sigma_xyz: f32, sigma_rgb: f32) -> Vec<f32> {
    points
        .iter()
        .zip(rgb.chunks(3))
        .flat_map(|(p, c)| {
            [
                p[0] / sigma_xyz,
                p[1] / sigma_xyz,
                p[2] / sigma_xyz,
                c[0] as f32 / sigma_rgb,
                c[1] as f32 / sigma_rgb,
                c[2] as f32 / sigma_rgb,
            ]
        })
        .collect()
}

/// Features `(X / θ, Y / θ, Z / θ)`: the depth-aware smoothness kernel, d = 3.
pub fn point_features(points: &[[f32; 3]], sigma_xyz: f32) -> Vec<f32> {
    points.iter().flat_map(|p| p.map(|v| v / sigma_xyz)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn position_kernels_are_reused_for_the_same_size_and_settings_only() {
        // The only test of this binary that uses the cache, so nothing else changes it in between.
        let by_ones = Normalization::DivideByOnes;
        let first = Kernel::positions(40, 30, 3.0, by_ones, true).unwrap();
        let again = Kernel::positions(40, 30, 3.0, by_ones, true).unwrap();
        assert!(Arc::ptr_eq(&first.lattice, &again.lattice) && Arc::ptr_eq(&first.self_weight, &again.self_weight));
        // The cached kernel filters exactly as a fresh one.
        let fresh = Kernel::new(&position_features(40, 30, 3.0), 2, by_ones, true).unwrap();
        let q = crate::testing::uniform_f32(5, 40 * 30 * 3);
        let (a, b) = (again.apply(&q, 3, false), fresh.apply(&q, 3, false));
        assert!(a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()));
        // Any other argument is another kernel.
        for other in [
            Kernel::positions(30, 40, 3.0, by_ones, true),
            Kernel::positions(40, 30, 3.5, by_ones, true),
            Kernel::positions(40, 30, 3.0, Normalization::Symmetric, true),
            Kernel::positions(40, 30, 3.0, by_ones, false),
        ] {
            assert!(!Arc::ptr_eq(&other.unwrap().lattice, &first.lattice));
        }
        // Those four pushed the first one out (two are kept); it is built anew.
        let rebuilt = Kernel::positions(40, 30, 3.0, by_ones, true).unwrap();
        assert!(!Arc::ptr_eq(&rebuilt.lattice, &first.lattice));
        Kernel::clear_position_cache();
        assert!(position_kernels().is_empty());
        // Bad settings are refused, not cached.
        assert!(Kernel::positions(40, 30, 0.0, by_ones, true).is_err());
        assert!(position_kernels().is_empty());
    }
}
