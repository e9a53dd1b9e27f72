//! Dense CRF for matfusion: the permutohedral lattice (Adams, Baek & Davis 2010), mean-field inference of a fully
//! connected CRF (Krähenbühl & Koltun 2011) as the seed's Algorithm 1 and CRF-RNN (Zheng et al. 2015) run it, and
//! the backward pass through all iterations that the CRF-RNN layer needs. No deep-learning framework here.
//!
//! Public entry points take class values planar (`[class][pixel]`, matfusion's layout for probabilities);
//! internally values are pixel-major so the lattice vectorises over classes.
//!
//! Reproducibility: a result is the same bit for bit from run to run with the same number of rayon threads. The
//! splat adds each thread's share of the pixels into that thread's own buffer and sums the buffers afterwards
//! (no atomics), so another thread count adds in another order and can change the last bits of an f32 result
//! (and a label only where two classes tie to those bits). The eight-lane code (the exponential's polynomial, the
//! splat, blur and slice) uses `wide`'s `mul_add`: one fused instruction on the x86-64-v3 target of
//! `.cargo/config.toml`, a multiply and an add without FMA, so a build for a CPU without FMA differs in the same last
//! bits (the scalar code's `f32::mul_add` is fused on every target).
#![deny(missing_docs)]

pub mod kernel;
pub mod lattice;
pub mod meanfield;
pub mod real;
mod simd;
pub mod testing;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

pub use kernel::{Kernel, KernelWorkspace, Normalization};
pub use lattice::Lattice;
pub use meanfield::{ClassMatrix, CrfGradients, DenseCrf, MarginalStorage, MeanFieldTrace, PairwiseTerm};
pub use real::Real;

/// Errors of the dense CRF: inputs that do not fit together or are not finite.
#[derive(Debug, thiserror::Error)]
pub enum CrfError {
    /// An input is malformed (sizes, NaN, zero labels).
    #[error("{0}")]
    Invalid(String),
}

/// The depth-aware variant: positions are 3D points (metres) from a depth image instead of pixel coordinates.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DepthPositions {
    /// Depth in metres per pixel (0 = missing).
    pub depth_m: Vec<f32>,
    /// Focal length x, pixels.
    pub fx: f32,
    /// Focal length y, pixels.
    pub fy: f32,
    /// Principal point x.
    pub cx: f32,
    /// Principal point y.
    pub cy: f32,
}

/// Parameters of the two-kernel CRF of the seed's eq. 3, in pydensecrf's names and defaults.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct DenseCrfConfig {
    /// Mean-field iterations.
    pub iterations: usize,
    /// Smoothness kernel θγ, pixels.
    pub sxy_gauss: f32,
    /// Smoothness kernel weight w2.
    pub compat_gauss: f32,
    /// Appearance kernel θα, pixels.
    pub sxy_bilateral: f32,
    /// Appearance kernel θβ, colour units.
    pub srgb: f32,
    /// Appearance kernel weight w1.
    pub compat_bilateral: f32,
    /// Depth-aware variant: θα in metres (replaces `sxy_bilateral`).
    pub xyz_bilateral: f32,
    /// Depth-aware variant: θγ in metres (replaces `sxy_gauss`).
    pub xyz_gauss: f32,
    /// Kernel normalisation.
    pub normalization: Normalization,
    /// Leave each pixel's message to itself out (Algorithm 1's j ≠ i); pydensecrf keeps it.
    pub exclude_self: bool,
    /// How inference stores the marginals between its steps.
    pub marginal_storage: MarginalStorage,
}

impl Default for DenseCrfConfig {
    fn default() -> Self {
        DenseCrfConfig {
            iterations: 5,
            sxy_gauss: 3.0,
            compat_gauss: 3.0,
            sxy_bilateral: 80.0,
            srgb: 13.0,
            compat_bilateral: 10.0,
            xyz_bilateral: 0.3,
            xyz_gauss: 0.01,
            normalization: Normalization::Symmetric,
            exclude_self: false,
            marginal_storage: MarginalStorage::default(),
        }
    }
}

impl DenseCrfConfig {
    /// The Potts CRF of this configuration for an RGB image (`rgb`: width × height × 3), with the depth-aware
    /// positions when `depth` is given: kernel weights `compat_gauss I` and `compat_bilateral I`, μ = 1 − I.
    pub fn build(
        &self,
        rgb: &[u8],
        width: usize,
        height: usize,
        classes: usize,
        depth: Option<&DepthPositions>,
    ) -> Result<DenseCrf, CrfError> {
        if classes == 0 {
            return Err(CrfError::Invalid("zero labels".into()));
        }
        let [smooth, appearance] = self.kernels(rgb, width, height, depth)?;
        let terms = vec![
            PairwiseTerm { kernel: smooth, weight: ClassMatrix::scaled_identity(classes, self.compat_gauss as f64) },
            PairwiseTerm {
                kernel: appearance,
                weight: ClassMatrix::scaled_identity(classes, self.compat_bilateral as f64),
            },
        ];
        Ok(DenseCrf::new(classes, terms, ClassMatrix::potts(classes, 1.0))?
            .with_marginal_storage(self.marginal_storage))
    }

    /// Checks that every kernel standard deviation is positive and every weight finite.
    pub fn validate(&self) -> Result<(), CrfError> {
        let sigmas = [
            ("sxy_gauss", self.sxy_gauss),
            ("sxy_bilateral", self.sxy_bilateral),
            ("srgb", self.srgb),
            ("xyz_gauss", self.xyz_gauss),
            ("xyz_bilateral", self.xyz_bilateral),
        ];
        if let Some((name, s)) = sigmas.iter().find(|(_, s)| !(s.is_finite() && *s > 0.0)) {
            return Err(CrfError::Invalid(format!("kernel standard deviation {name} = {s} must be positive")));
        }
        if !(self.compat_gauss.is_finite() && self.compat_bilateral.is_finite()) {
            return Err(CrfError::Invalid("kernel weights must be finite".into()));
        }
        Ok(())
    }

    /// The smoothness and appearance kernels of the seed's eq. 3 for an image (positions in pixels, or 3D points
    /// when `depth` is given), without weights: CRF-RNN learns those.
    pub fn kernels(
        &self,
        rgb: &[u8],
        width: usize,
        height: usize,
        depth: Option<&DepthPositions>,
    ) -> Result<[Kernel; 2], CrfError> {
        let n = width * height;
        if n == 0 || rgb.len() != n * 3 {
            return Err(CrfError::Invalid(format!("image has {} values, expected {width}×{height}×3", rgb.len())));
        }
        self.validate()?;
        let (norm, exclude) = (self.normalization, self.exclude_self);
        // The two kernels are built side by side: each build has sequential phases (numbering the lattice points,
        // inverting the neighbour table) in which the other's parallel work fills the idle threads.
        let (smooth, appearance) = match depth {
            None => rayon::join(
                || Kernel::positions(width, height, self.sxy_gauss, norm, exclude),
                || {
                    let features = kernel::bilateral_features(rgb, width, height, self.sxy_bilateral, self.srgb);
                    Kernel::new(&features, 5, norm, exclude)
                },
            ),
            Some(d) => {
                if d.depth_m.len() != n {
                    return Err(CrfError::Invalid(format!("depth has {} pixels, image {n}", d.depth_m.len())));
                }
                let points = kernel::camera_points(&d.depth_m, width, height, d.fx, d.fy, d.cx, d.cy);
                rayon::join(
                    || Kernel::new(&kernel::point_features(&points, self.xyz_gauss), 3, norm, exclude),
                    || {
                        let features = kernel::depth_bilateral_features(rgb, &points, self.xyz_bilateral, self.srgb);
                        Kernel::new(&features, 6, norm, exclude)
                    },
                )
            }
        };
        Ok([smooth?, appearance?])
    }
}

/// Pixels per block of the layout transposes: a block of all classes stays in L1/L2 cache.
const TRANSPOSE_BLOCK: usize = 512;

/// Planar `[class][pixel]` to pixel-major `[pixel][class]`, in cache-sized pixel blocks, in parallel (the naive
/// strided loop took as long as a mean-field iteration at 640×480).
pub fn planar_to_interleaved<T: Copy + Default + Send + Sync>(planar: &[T], classes: usize) -> Vec<T> {
    let l = classes.max(1);
    let n = planar.len() / l;
    let mut out = vec![T::default(); planar.len()];
    out.par_chunks_mut(TRANSPOSE_BLOCK * l).enumerate().for_each(|(b, block)| {
        let first = b * TRANSPOSE_BLOCK;
        let count = block.len() / l;
        for c in 0..l {
            let plane = &planar[c * n + first..c * n + first + count];
            for (k, &v) in plane.iter().enumerate() {
                block[k * l + c] = v;
            }
        }
    });
    out
}

/// Pixel-major `[pixel][class]` to planar `[class][pixel]`, in cache-sized pixel blocks, in parallel.
pub fn interleaved_to_planar<T: Copy + Default + Send + Sync>(interleaved: &[T], classes: usize) -> Vec<T> {
    let l = classes.max(1);
    let mut out = vec![T::default(); interleaved.len()];
    plane_pieces(&mut out, l, TRANSPOSE_BLOCK).into_par_iter().enumerate().for_each(|(b, mut planes)| {
        let first = b * TRANSPOSE_BLOCK;
        for (c, piece) in planes.iter_mut().enumerate() {
            for (k, v) in piece.iter_mut().enumerate() {
                *v = interleaved[(first + k) * l + c];
            }
        }
    });
    out
}

/// Every plane of planar values (L × n) split into the same blocks of `pixels` (the last may be shorter): block b's
/// pieces of all planes, so that each thread can take one block of every plane. Values past the last whole plane
/// (a length that is not a multiple of `classes`) are left out.
pub fn plane_pieces<T>(values: &mut [T], classes: usize, pixels: usize) -> Vec<Vec<&mut [T]>> {
    let classes = classes.max(1);
    let n = values.len() / classes;
    if n == 0 {
        return Vec::new();
    }
    let pixels = pixels.max(1);
    let mut blocks: Vec<Vec<&mut [T]>> = (0..n.div_ceil(pixels)).map(|_| Vec::with_capacity(classes)).collect();
    for plane in values[..n * classes].chunks_mut(n) {
        for (b, piece) in plane.chunks_mut(pixels).enumerate() {
            blocks[b].push(piece);
        }
    }
    blocks
}

/// Softmax over the classes of planar scores `[class][pixel]` (L × n), in place: eight pixels per vector, the
/// classes' planes read side by side, in parallel over pixel blocks. (A framework's softmax over the channel
/// axis of an NCHW tensor reduces along a strided axis; burn's CPU one took 60–80 ms for 23 × 320 × 240.)
pub fn softmax_planar(values: &mut [f32], classes: usize) {
    if classes == 0 {
        return;
    }
    plane_pieces(values, classes, TRANSPOSE_BLOCK)
        .into_par_iter()
        .for_each(|mut planes| simd::softmax_planes(&mut planes));
}

/// Softmax over the classes of `planes` (one equally long slice per class, pixel k at index k of each), in place
/// on the calling thread: [`softmax_planar`]'s kernel for a caller that splits the image itself.
pub fn softmax_across_planes(planes: &mut [&mut [f32]]) {
    simd::softmax_planes(planes);
}

/// Mean-field inference on planar energies `unary` (L × n, −log p): returns Q planar (L × n) and the argmax labels.
pub fn infer(crf: &DenseCrf, unary_planar: &[f32], iterations: usize) -> Result<(Vec<f32>, Vec<i32>), CrfError> {
    crf.infer_planar(unary_planar, iterations)
}
