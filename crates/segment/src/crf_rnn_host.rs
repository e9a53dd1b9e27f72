//! The CRF-RNN layer's computation on host memory: T mean-field iterations per image of a batch, and the backward
//! pass to the logits, the kernel weights and the compatibility matrix. The burn operation in [`crate::crf_rnn`]
//! moves tensors here and back.

use matfusion_crf::{
    interleaved_to_planar, planar_to_interleaved, ClassMatrix, DenseCrf, DenseCrfConfig, MeanFieldTrace, PairwiseTerm,
    Real,
};
use serde::{Deserialize, Serialize};

use crate::SegmentError;

/// Settings of a CRF-RNN layer: the kernels' feature scales and normalisation, and the iteration count.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct CrfRnnConfig {
    /// Kernel standard deviations, normalisation and self-message handling (the weights in it are only the
    /// initial values of the learned ones).
    pub crf: DenseCrfConfig,
    /// Mean-field iterations T (the seed: 5 in training, 5 or 10 at test time).
    pub iterations: usize,
}

impl Default for CrfRnnConfig {
    fn default() -> Self {
        // CRF-RNN normalises by the filtered ones and, as the seed's Algorithm 1, sends no message to self.
        let crf = DenseCrfConfig {
            normalization: matfusion_crf::Normalization::DivideByOnes,
            exclude_self: true,
            ..DenseCrfConfig::default()
        };
        CrfRnnConfig { crf, iterations: 5 }
    }
}

/// Shapes of one call: batch, classes, height, width.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BatchShape {
    /// Images in the batch.
    pub batch: usize,
    /// Classes L.
    pub classes: usize,
    /// Height in pixels.
    pub height: usize,
    /// Width in pixels.
    pub width: usize,
}

impl BatchShape {
    fn pixels(&self) -> usize {
        self.height * self.width
    }
}

/// The saved state of a forward pass.
#[derive(Debug)]
pub struct HostForward<T> {
    shape: BatchShape,
    crfs: Vec<DenseCrf>,
    traces: Vec<MeanFieldTrace<T>>,
}

/// Gradients of a backward pass, in the layouts of the inputs.
#[derive(Debug, Clone, PartialEq)]
pub struct HostGradients<T> {
    /// ∂L/∂logits, [B, L, H, W].
    pub logits: Vec<T>,
    /// ∂L/∂W, [K, L, L].
    pub weights: Vec<T>,
    /// ∂L/∂μ, [L, L].
    pub compatibility: Vec<T>,
}

/// Image values (0–255 floats, [B, 3, H, W]) of batch item `b` as interleaved RGB bytes.
fn rgb_bytes<T: Real>(image: &[T], shape: &BatchShape, b: usize) -> Vec<u8> {
    let n = shape.pixels();
    let planes = &image[b * 3 * n..(b + 1) * 3 * n];
    (0..n).flat_map(|i| (0..3).map(move |c| planes[c * n + i].to_f64().round().clamp(0.0, 255.0) as u8)).collect()
}

/// Runs the layer forward: `Q = CRF(softmax(logits))` after `config.iterations` steps, [B, L, H, W], and the state
/// for [`backward_host`]. `weights` is [K = 2, L, L] (smoothness, appearance), `compatibility` [L, L].
pub fn forward_host<T: Real>(
    logits: &[T],
    weights: &[T],
    compatibility: &[T],
    image: &[T],
    shape: BatchShape,
    config: &CrfRnnConfig,
) -> Result<(Vec<T>, HostForward<T>), SegmentError> {
    let l = shape.classes;
    let mut out = Vec::with_capacity(logits.len());
    let (mut crfs, mut traces) = (Vec::with_capacity(shape.batch), Vec::with_capacity(shape.batch));
    for b in 0..shape.batch {
        let (crf, unary) = batch_crf(logits, weights, compatibility, image, shape, config, b)?;
        let trace = crf.forward(&unary, config.iterations)?;
        out.extend(interleaved_to_planar(trace.last(), l));
        crfs.push(crf);
        traces.push(trace);
    }
    Ok((out, HostForward { shape, crfs, traces }))
}

/// [`forward_host`] without the state for a backward pass (inference): only the last two marginals are kept, not
/// all `iterations + 1` of them (42 MB at 320×240 and T = 5).
pub fn marginals_host<T: Real>(
    logits: &[T],
    weights: &[T],
    compatibility: &[T],
    image: &[T],
    shape: BatchShape,
    config: &CrfRnnConfig,
) -> Result<Vec<T>, SegmentError> {
    let mut out = Vec::with_capacity(logits.len());
    for b in 0..shape.batch {
        let (crf, unary) = batch_crf(logits, weights, compatibility, image, shape, config, b)?;
        out.extend(interleaved_to_planar(&crf.marginals(&unary, config.iterations)?, shape.classes));
    }
    Ok(out)
}

/// The CRF of batch item `b` (its image's kernels, the layer's matrices) and its pixel-major energies `−logits`,
/// after checking the sizes.
fn batch_crf<T: Real>(
    logits: &[T],
    weights: &[T],
    compatibility: &[T],
    image: &[T],
    shape: BatchShape,
    config: &CrfRnnConfig,
    b: usize,
) -> Result<(DenseCrf, Vec<T>), SegmentError> {
    let (l, n) = (shape.classes, shape.pixels());
    let check = |what: &str, got: usize, want: usize| {
        if got == want {
            Ok(())
        } else {
            Err(SegmentError::Shape(format!("CRF-RNN {what} has {got} values, expected {want}")))
        }
    };
    check("logits", logits.len(), shape.batch * l * n)?;
    check("kernel weights", weights.len(), 2 * l * l)?;
    check("compatibility", compatibility.len(), l * l)?;
    check("image", image.len(), shape.batch * 3 * n)?;
    let to_f64 = |v: &[T]| v.iter().map(|x| x.to_f64()).collect::<Vec<f64>>();
    let weight = |k: usize| ClassMatrix::new(l, to_f64(&weights[k * l * l..(k + 1) * l * l]));
    let [smooth, appearance] = config.crf.kernels(&rgb_bytes(image, &shape, b), shape.width, shape.height, None)?;
    let terms = vec![
        PairwiseTerm { kernel: smooth, weight: weight(0)? },
        PairwiseTerm { kernel: appearance, weight: weight(1)? },
    ];
    let crf = DenseCrf::new(l, terms, ClassMatrix::new(l, to_f64(compatibility))?)?;
    let unary = planar_to_interleaved(&logits[b * l * n..(b + 1) * l * n], l).into_iter().map(|v| -v).collect();
    Ok((crf, unary))
}

/// The backward pass for `grad_q` (∂L/∂Q, [B, L, H, W]).
pub fn backward_host<T: Real>(forward: &HostForward<T>, grad_q: &[T]) -> HostGradients<T> {
    let shape = forward.shape;
    let (l, n) = (shape.classes, shape.pixels());
    let mut logits = Vec::with_capacity(grad_q.len());
    let mut weights = vec![0.0f64; 2 * l * l];
    let mut compatibility = vec![0.0f64; l * l];
    for (b, (crf, trace)) in forward.crfs.iter().zip(&forward.traces).enumerate() {
        let g = planar_to_interleaved(&grad_q[b * l * n..(b + 1) * l * n], l);
        let grads = crf.backward(trace, &g);
        // U = −logits.
        logits.extend(interleaved_to_planar(&grads.unary, l).into_iter().map(|v| -v));
        for (k, gw) in grads.weights.iter().enumerate() {
            for (a, &v) in weights[k * l * l..(k + 1) * l * l].iter_mut().zip(gw) {
                *a += v;
            }
        }
        for (a, &v) in compatibility.iter_mut().zip(&grads.compatibility) {
            *a += v;
        }
    }
    let back = |v: Vec<f64>| v.into_iter().map(T::from_f64).collect();
    HostGradients { logits, weights: back(weights), compatibility: back(compatibility) }
}
