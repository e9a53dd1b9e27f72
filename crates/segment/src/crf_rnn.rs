//! The CRF-RNN layer (Zheng et al. 2015, the seed's end-to-end CRF) as a burn backend-extension operation with its
//! own backward pass, and a module holding its learned parameters.
//!
//! The forward pass copies the logits, the image and the parameters to host memory and runs
//! [`crate::crf_rnn_host::forward_host`] (permutohedral-lattice mean field from `matfusion-crf`); on the autodiff
//! backend it keeps the mean-field trace, and the backward pass runs the exact gradient of all T iterations
//! ([`crate::crf_rnn_host::backward_host`]). Measured against gather/scatter formulations this avoids building
//! lattice-sized index tensors and runs the lattice with the crate's threaded, vectorised code.

use std::sync::Arc;

use burn::backend::autodiff::checkpoint::{base::Checkpointer, strategy::CheckpointStrategy};
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::autodiff::NodeId;
use burn::backend::tensor::FloatTensor;
use burn::backend::{backend_extension, Autodiff, Backend, Dispatch, Flex, TensorMetadata};
use burn::module::{Module, Param};
use burn::tensor::{DType, Device, Shape, Tensor, TensorData};

use crate::crf_rnn_host::{
    backward_host, forward_host, marginals_host, BatchShape, CrfRnnConfig, HostForward, HostGradients,
};
use crate::SegmentError;

/// The CRF-RNN operation: `Q = CRF-RNN(logits; W, μ | image)`. On a GPU (burn's cubecl backend, `cuda` feature)
/// it runs on host copies as on the CPU: the lattice is CPU code.
#[backend_extension(Flex, Cube: cfg(feature = "cuda"), Autodiff)]
pub trait CrfRnnBackend: Backend {
    /// `logits` [B, L, H, W] (the network's scores; Q⁰ = softmax(logits)), `weights` [2, L, L] (smoothness and
    /// appearance kernel weights), `compatibility` [L, L], `image` [B, 3, H, W] with values 0–255 (not
    /// differentiated). Returns the marginals Q [B, L, H, W] after `config.iterations` mean-field steps.
    fn crf_rnn(
        logits: FloatTensor<Self>,
        weights: FloatTensor<Self>,
        compatibility: FloatTensor<Self>,
        image: FloatTensor<Self>,
        config: CrfRnnConfig,
    ) -> FloatTensor<Self>;
}

/// A tensor's values on the host, with what it takes to make a tensor of the same kind again.
struct Host<B: Backend> {
    values: HostValues,
    shape: Shape,
    dtype: DType,
    device: B::Device,
}

enum HostValues {
    F32(Vec<f32>),
    F64(Vec<f64>),
}

fn to_host<B: Backend>(tensor: FloatTensor<B>) -> Host<B> {
    let device = tensor.device();
    // Invariant: the op is registered for Flex and cubecl (and Autodiff over them) only, which read back
    // synchronously on native targets and store floats; these expectations hold for every tensor it can be given.
    let data = burn::tensor::try_read_sync(B::float_into_data(tensor))
        .expect("backend supports synchronous reads")
        .expect("tensor data can be read");
    let (dtype, shape) = (data.dtype(), data.shape().clone());
    let values = match dtype {
        DType::F64 => HostValues::F64(data.try_into_vec::<f64>().expect("f64 data")),
        _ => HostValues::F32(data.try_into_vec_as::<f32>().expect("float data")),
    };
    Host { values, shape, dtype, device }
}

fn from_host<B: Backend, T: burn::tensor::Element>(
    values: Vec<T>,
    shape: Shape,
    dtype: DType,
    device: &B::Device,
) -> FloatTensor<B> {
    B::float_from_data(TensorData::new(values, shape).convert_dtype(dtype), device)
}

fn batch_shape(logits: &Shape) -> BatchShape {
    let d = logits.as_slice();
    assert_eq!(d.len(), 4, "CRF-RNN logits must be [B, L, H, W]"); // caller invariant, checked in `CrfRnn::forward`
    BatchShape { batch: d[0], classes: d[1], height: d[2], width: d[3] }
}

/// What the backward pass keeps: the host trace in the dtype of the forward pass.
#[derive(Debug)]
enum Saved {
    F32(HostForward<f32>),
    F64(HostForward<f64>),
}

/// The layer's inputs on the host, in either element type.
struct HostInputs<B: Backend> {
    logits: Host<B>,
    weights: Host<B>,
    compatibility: Host<B>,
    image: Host<B>,
    shape: BatchShape,
}

impl<B: Backend> HostInputs<B> {
    fn new(
        logits: FloatTensor<B>,
        weights: FloatTensor<B>,
        compatibility: FloatTensor<B>,
        image: FloatTensor<B>,
    ) -> Self {
        let logits = to_host::<B>(logits);
        let shape = batch_shape(&logits.shape);
        HostInputs {
            logits,
            weights: to_host::<B>(weights),
            compatibility: to_host::<B>(compatibility),
            image: to_host::<B>(image),
            shape,
        }
    }

    /// The parameters and the image in the logits' element type.
    fn f64(&self) -> [Vec<f64>; 3] {
        let convert = |h: &Host<B>| match &h.values {
            HostValues::F64(v) => v.clone(),
            HostValues::F32(v) => v.iter().map(|&x| x as f64).collect(),
        };
        [convert(&self.weights), convert(&self.compatibility), convert(&self.image)]
    }

    /// The parameters and the image as f32, the logits' element type otherwise.
    fn f32(&self) -> [Vec<f32>; 3] {
        let convert = |h: &Host<B>| match &h.values {
            HostValues::F32(v) => v.clone(),
            HostValues::F64(v) => v.iter().map(|&x| x as f32).collect(),
        };
        [convert(&self.weights), convert(&self.compatibility), convert(&self.image)]
    }

    fn output<T: burn::tensor::Element>(&self, q: Vec<T>) -> FloatTensor<B> {
        from_host::<B, T>(q, self.logits.shape.clone(), self.logits.dtype, &self.logits.device)
    }
}

/// `crf_rnn` checked shapes, parameters and finiteness, so the host layer cannot refuse its input (invariant).
fn failed(e: SegmentError) -> ! {
    panic!("CRF-RNN forward on validated input: {e}")
}

/// The layer forward on the host, with the state for the backward pass.
fn run<B: Backend>(inputs: HostInputs<B>, config: &CrfRnnConfig) -> (FloatTensor<B>, Saved) {
    match &inputs.logits.values {
        HostValues::F64(l) => {
            let [w, c, i] = inputs.f64();
            let (q, saved) = forward_host(l, &w, &c, &i, inputs.shape, config).unwrap_or_else(|e| failed(e));
            (inputs.output(q), Saved::F64(saved))
        }
        HostValues::F32(l) => {
            let [w, c, i] = inputs.f32();
            let (q, saved) = forward_host(l, &w, &c, &i, inputs.shape, config).unwrap_or_else(|e| failed(e));
            (inputs.output(q), Saved::F32(saved))
        }
    }
}

/// The layer forward on the host for inference: no state, two marginals in memory instead of T + 1.
fn run_inference<B: Backend>(inputs: HostInputs<B>, config: &CrfRnnConfig) -> FloatTensor<B> {
    match &inputs.logits.values {
        HostValues::F64(l) => {
            let [w, c, i] = inputs.f64();
            inputs.output(marginals_host(l, &w, &c, &i, inputs.shape, config).unwrap_or_else(|e| failed(e)))
        }
        HostValues::F32(l) => {
            let [w, c, i] = inputs.f32();
            inputs.output(marginals_host(l, &w, &c, &i, inputs.shape, config).unwrap_or_else(|e| failed(e)))
        }
    }
}

/// The operation on a backend whose tensors can be read to and written from the host: inference on host copies.
macro_rules! crf_rnn_on_host {
    ($backend:ty) => {
        impl CrfRnnBackend for $backend {
            fn crf_rnn(
                logits: FloatTensor<Self>,
                weights: FloatTensor<Self>,
                compatibility: FloatTensor<Self>,
                image: FloatTensor<Self>,
                config: CrfRnnConfig,
            ) -> FloatTensor<Self> {
                run_inference::<Self>(HostInputs::new(logits, weights, compatibility, image), &config)
            }
        }
    };
}

crf_rnn_on_host!(Flex);
#[cfg(feature = "cuda")]
crf_rnn_on_host!(burn::backend::Cube);

/// The state kept for the backward pass: the trace and the parameter shapes.
#[derive(Debug, Clone)]
struct CrfRnnState {
    saved: Arc<Saved>,
    logits_shape: Shape,
    weights_shape: Shape,
    compatibility_shape: Shape,
    dtype: DType,
}

#[derive(Debug)]
struct CrfRnnBackward;

impl<B: Backend> Backward<B, 3> for CrfRnnBackward {
    type State = CrfRnnState;

    fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let [logits_node, weights_node, compatibility_node] = ops.parents.map(|p| p.map(|node| node.id));
        let grad = to_host::<B>(grads.consume::<B>(&ops.node));
        let device = grad.device.clone();
        let state = ops.state;
        let register = |grads: &mut Gradients, node: Option<NodeId>, values: HostValues, shape: Shape| {
            if let Some(id) = node {
                let tensor = match values {
                    HostValues::F32(v) => from_host::<B, f32>(v, shape, state.dtype, &device),
                    HostValues::F64(v) => from_host::<B, f64>(v, shape, state.dtype, &device),
                };
                grads.register::<B>(id, tensor);
            }
        };
        let (l, w, c) = match (&*state.saved, grad.values) {
            (Saved::F64(saved), HostValues::F64(g)) => split(backward_host(saved, &g), HostValues::F64),
            (Saved::F64(saved), HostValues::F32(g)) => {
                split(backward_host(saved, &g.iter().map(|&x| x as f64).collect::<Vec<_>>()), HostValues::F64)
            }
            (Saved::F32(saved), HostValues::F32(g)) => split(backward_host(saved, &g), HostValues::F32),
            (Saved::F32(saved), HostValues::F64(g)) => {
                split(backward_host(saved, &g.iter().map(|&x| x as f32).collect::<Vec<_>>()), HostValues::F32)
            }
        };
        register(grads, logits_node, l, state.logits_shape.clone());
        register(grads, weights_node, w, state.weights_shape.clone());
        register(grads, compatibility_node, c, state.compatibility_shape.clone());
    }
}

fn split<T>(g: HostGradients<T>, wrap: fn(Vec<T>) -> HostValues) -> (HostValues, HostValues, HostValues) {
    (wrap(g.logits), wrap(g.weights), wrap(g.compatibility))
}

impl<B: CrfRnnBackend, C: CheckpointStrategy> CrfRnnBackend for Autodiff<B, C> {
    fn crf_rnn(
        logits: FloatTensor<Self>,
        weights: FloatTensor<Self>,
        compatibility: FloatTensor<Self>,
        image: FloatTensor<Self>,
        config: CrfRnnConfig,
    ) -> FloatTensor<Self> {
        let (logits, logits_guard) = logits.into_parts();
        let (weights, weights_guard) = weights.into_parts();
        let (compatibility, compatibility_guard) = compatibility.into_parts();
        let image = image.into_primitive();
        match CrfRnnBackward.prepare::<C>([logits_guard, weights_guard, compatibility_guard]).compute_bound().stateful()
        {
            OpsKind::Tracked(prep) => {
                let state_shapes = (logits.shape(), weights.shape(), compatibility.shape(), logits.dtype());
                let (out, saved) = run::<B>(HostInputs::new(logits, weights, compatibility, image), &config);
                let state = CrfRnnState {
                    saved: Arc::new(saved),
                    logits_shape: state_shapes.0,
                    weights_shape: state_shapes.1,
                    compatibility_shape: state_shapes.2,
                    dtype: state_shapes.3,
                };
                prep.finish(state, out)
            }
            OpsKind::UnTracked(prep) => prep.finish(B::crf_rnn(logits, weights, compatibility, image, config)),
        }
    }
}

/// `Q = CRF-RNN(logits; weights, compatibility | image)` on tensors (see [`CrfRnnBackend::crf_rnn`]). Shapes,
/// kernel parameters and finiteness are checked here, so the operation itself only meets valid input.
pub fn crf_rnn(
    logits: Tensor<4>,
    weights: Tensor<3>,
    compatibility: Tensor<2>,
    image: Tensor<4>,
    config: CrfRnnConfig,
) -> Result<Tensor<4>, SegmentError> {
    let [b, l, h, w] = logits.dims();
    let [ib, ic, ih, iw] = image.dims();
    let [k, wl, wl2] = weights.dims();
    let [cl, cl2] = compatibility.dims();
    if (ib, ic, ih, iw) != (b, 3, h, w) || (k, wl, wl2) != (2, l, l) || (cl, cl2) != (l, l) || l == 0 {
        return Err(SegmentError::Shape(format!(
            "CRF-RNN: logits [{b}, {l}, {h}, {w}], image [{ib}, {ic}, {ih}, {iw}], weights [{k}, {wl}, {wl2}], \
             compatibility [{cl}, {cl2}]: expected image [B, 3, H, W], weights [2, L, L], compatibility [L, L], L > 0"
        )));
    }
    config.crf.validate()?;
    // x · 0 is 0 for every finite x and NaN for ±∞ and NaN, so the sum is 0 exactly when all are finite: one
    // elementwise pass and a sum, where `is_finite().all()` made and reduced a boolean tensor (2–3 ms for the
    // logits at 320×240).
    let finite = |t: Tensor<1>| t.mul_scalar(0.0).sum().into_scalar::<f32>() == 0.0;
    if !finite(logits.clone().flatten(0, 3))
        || !finite(weights.clone().flatten(0, 2))
        || !finite(compatibility.clone().flatten(0, 1))
    {
        return Err(SegmentError::Shape("CRF-RNN: logits or parameters are not finite".into()));
    }
    Ok(Tensor::from_dispatch(<Dispatch as CrfRnnBackend>::crf_rnn(
        logits.into_dispatch(),
        weights.into_dispatch(),
        compatibility.into_dispatch(),
        image.into_dispatch(),
        config,
    )))
}

/// The CRF-RNN layer with learned kernel weights W [2, L, L] (initialised `w_k I` from the config) and
/// compatibility μ [L, L] (initialised Potts, `1 − I`).
#[derive(Module, Debug)]
pub struct CrfRnn {
    /// Kernel weights (smoothness, appearance).
    pub weights: Param<Tensor<3>>,
    /// Label compatibility.
    pub compatibility: Param<Tensor<2>>,
    /// Kernel scales, normalisation, iterations.
    #[module(skip)]
    pub config: CrfRnnConfig,
}

impl CrfRnn {
    /// A layer for `classes` labels on `device`.
    pub fn new(classes: usize, config: CrfRnnConfig, device: &Device) -> Self {
        let l = classes;
        let mut weights = vec![0.0f32; 2 * l * l];
        for i in 0..l {
            weights[i * l + i] = config.crf.compat_gauss;
            weights[l * l + i * l + i] = config.crf.compat_bilateral;
        }
        let compatibility: Vec<f32> = (0..l * l).map(|k| if k / l == k % l { 0.0 } else { 1.0 }).collect();
        CrfRnn {
            weights: Param::from_tensor(Tensor::from_data(TensorData::new(weights, [2, l, l]), device)),
            compatibility: Param::from_tensor(Tensor::from_data(TensorData::new(compatibility, [l, l]), device)),
            config,
        }
    }

    /// Marginals Q [B, L, H, W] for `logits` [B, L, H, W] and `image` [B, 3, H, W] (0–255).
    pub fn forward(&self, logits: Tensor<4>, image: Tensor<4>) -> Result<Tensor<4>, SegmentError> {
        crf_rnn(logits, self.weights.val(), self.compatibility.val(), image, self.config.clone())
    }
}
