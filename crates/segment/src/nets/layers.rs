//! Layer helpers shared by the networks: convolution constructors, bilinear initialisation of learnable
//! upsampling (FCN's "deconvolution" layers), cropping, ReLU6.

use burn::backend::flex::{FlexTensor, Layout};
use burn::backend::ops::FloatTensorOps;
use burn::backend::tensor::FloatTensor;
use burn::backend::{backend_extension, Backend, Dispatch, DispatchDevice, Flex};
use burn::module::Param;
use burn::nn::conv::{Conv2d, Conv2dConfig, ConvTranspose2d, ConvTranspose2dConfig};
use burn::nn::{Initializer, PaddingConfig2d};
use burn::tensor::{Bytes, DType, Device, Tensor, TensorData};
use rayon::prelude::*;

/// A k×k convolution with bias, stride 1, padding `pad` on every side.
pub fn conv(in_ch: usize, out_ch: usize, k: usize, pad: usize, device: &Device) -> Conv2d {
    Conv2dConfig::new([in_ch, out_ch], [k, k]).with_padding(PaddingConfig2d::Explicit(pad, pad, pad, pad)).init(device)
}

/// A k×k convolution with TensorFlow "SAME" padding (asymmetric for stride 2, as EfficientNet's weights expect).
pub fn conv_same(in_ch: usize, out_ch: usize, k: usize, stride: usize, groups: usize, device: &Device) -> Conv2d {
    Conv2dConfig::new([in_ch, out_ch], [k, k])
        .with_stride([stride, stride])
        .with_groups(groups)
        .with_padding(PaddingConfig2d::Same)
        .init(device)
}

/// A 1×1 scoring convolution initialised to zero, as FCN initialises its class-scoring layers (so a newly added
/// skip starts as a no-op and the staged training 32s → 16s → 8s begins where the previous stage ended).
pub fn zero_score(in_ch: usize, classes: usize, device: &Device) -> Conv2d {
    Conv2dConfig::new([in_ch, classes], [1, 1]).with_initializer(Initializer::Zeros).init(device)
}

/// A learnable upsampling by `factor`: transposed convolution with kernel 2·factor, no bias, initialised to
/// bilinear interpolation per class (FCN's initialisation). `pad` is 0 for the reference FCN geometry and
/// factor/2 for the aligned geometry (output exactly factor × input).
pub fn bilinear_upsample(classes: usize, factor: usize, pad: usize, device: &Device) -> ConvTranspose2d {
    let k = 2 * factor;
    let mut up = ConvTranspose2dConfig::new([classes, classes], [k, k])
        .with_stride([factor, factor])
        .with_padding([pad, pad])
        .with_bias(false)
        .init(device);
    up.weight = Param::from_tensor(Tensor::from_data(
        TensorData::new(bilinear_weights(classes, k), [classes, classes, k, k]),
        device,
    ));
    up
}

/// FCN's `upsample_filt`: a k×k bilinear kernel on the diagonal (class c → class c), zero elsewhere.
pub fn bilinear_weights(classes: usize, k: usize) -> Vec<f32> {
    let factor = k.div_ceil(2) as f32;
    let centre = if k % 2 == 1 { factor - 1.0 } else { factor - 0.5 };
    let filt = |i: usize| 1.0 - (i as f32 - centre).abs() / factor;
    let mut w = vec![0.0f32; classes * classes * k * k];
    for c in 0..classes {
        for y in 0..k {
            for x in 0..k {
                w[((c * classes + c) * k + y) * k + x] = filt(y) * filt(x);
            }
        }
    }
    w
}

/// The `[h, w]` window of `t` starting at (`top`, `left`), as Caffe's Crop layer.
///
/// Panics when the window exceeds `t`; the networks' geometry guarantees it fits (tested for many sizes).
pub fn crop(t: Tensor<4>, top: usize, left: usize, h: usize, w: usize) -> Tensor<4> {
    t.narrow(2, top, h).narrow(3, left, w)
}

/// Whether `device` is the CPU backend without autodiff: where our own inference operations (ReLU6, the stride-1
/// convolution, VGG's pooling) replace burn's; training and other backends keep burn's.
pub fn is_cpu_inference(device: &Device) -> bool {
    !device.is_autodiff() && matches!(device.as_dispatch(), DispatchDevice::Flex(_))
}

/// `min(max(v, 0), 6)` as two selects (NaN fails both comparisons and stays, as with burn's clamp): vectorises,
/// unlike `f32::clamp`.
#[inline(always)]
pub(crate) fn relu6_value(v: f32) -> f32 {
    let low = if v < 0.0 { 0.0 } else { v };
    if low > 6.0 {
        6.0
    } else {
        low
    }
}

/// min(max(x, 0), 6): EfficientNet-Lite's activation. On the CPU backend without autodiff (inference) it is
/// [`Relu6Backend::relu6`]; elsewhere burn's `clamp`, whose autodiff records the backward pass.
pub fn relu6(x: Tensor<4>) -> Tensor<4> {
    if !is_cpu_inference(&x.device()) {
        return x.clamp(0.0, 6.0);
    }
    Tensor::from_dispatch(<Dispatch as Relu6Backend>::relu6(x.into_dispatch()))
}

/// ReLU6 as a backend operation, so that the CPU backend runs it in place, vectorised and on every thread: the
/// Flex backend's `clamp` is a single-threaded scalar loop, and was a sixth of the light network's time.
#[backend_extension(Flex)]
pub trait Relu6Backend: Backend {
    /// min(max(x, 0), 6); NaN stays NaN, as with `clamp`.
    fn relu6(x: FloatTensor<Self>) -> FloatTensor<Self>;
}

impl Relu6Backend for Flex {
    fn relu6(mut x: FloatTensor<Self>) -> FloatTensor<Self> {
        let in_place = x.dtype() == DType::F32 && x.is_unique() && x.is_contiguous() && x.layout().start_offset() == 0;
        if !in_place {
            return Flex::float_clamp(x, 0.0.into(), 6.0.into());
        }
        let n = x.layout().num_elements();
        x.storage_mut::<f32>()[..n].par_chunks_mut(1 << 14).for_each(|chunk| {
            chunk.iter_mut().for_each(|v| *v = relu6_value(*v));
        });
        x
    }
}

/// Softmax over the channels of [B, C, H, W] scores (class probabilities from logits). On the CPU backend without
/// autodiff it is [`ChannelSoftmaxBackend::channel_softmax`]; elsewhere burn's `softmax(x, 1)`.
pub fn channel_softmax(x: Tensor<4>) -> Tensor<4> {
    if !is_cpu_inference(&x.device()) || x.dtype() != DType::F32 {
        return burn::tensor::activation::softmax(x, 1);
    }
    Tensor::from_dispatch(<Dispatch as ChannelSoftmaxBackend>::channel_softmax(x.into_dispatch()))
}

/// The channel softmax as a backend operation: each item's channel planes side by side, eight pixels per vector
/// (`matfusion_crf::softmax_planar`). burn's CPU softmax over the channel axis took 60–80 ms for 23 classes at
/// 320×240, more than the light network itself.
#[backend_extension(Flex)]
pub trait ChannelSoftmaxBackend: Backend {
    /// `x` [B, C, H, W] f32 → softmax over C at every pixel.
    fn channel_softmax(x: FloatTensor<Self>) -> FloatTensor<Self>;
}

impl ChannelSoftmaxBackend for Flex {
    fn channel_softmax(x: FloatTensor<Self>) -> FloatTensor<Self> {
        let mut x = if x.is_unique() && x.is_contiguous() && x.layout().start_offset() == 0 {
            x
        } else {
            // Shared or strided: a contiguous copy of its own.
            let shape = x.layout().shape().clone();
            let values = x.to_contiguous().as_slice::<f32>().map(<[f32]>::to_vec).unwrap_or_default();
            FlexTensor::new(Bytes::from_elems(values), Layout::contiguous(shape), DType::F32)
        };
        let dims: &[usize] = x.layout().shape();
        let (items, classes) = match dims {
            &[b, c, _, _] => (b, c),
            _ => (1, 1),
        };
        let n = x.layout().num_elements();
        if items * classes > 0 && n > 0 {
            for item in x.storage_mut::<f32>()[..n].chunks_mut(n / items) {
                matfusion_crf::softmax_planar(item, classes);
            }
        }
        x
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn values(t: Tensor<4>) -> Vec<f32> {
        t.into_data().try_to_vec::<f32>().unwrap_or_default()
    }

    fn same(a: &[f32], b: &[f32]) -> bool {
        a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x == y || (x.is_nan() && y.is_nan()))
    }

    #[test]
    fn channel_softmax_equals_burns_softmax_for_fresh_shared_and_strided_tensors() {
        let device = Device::flex();
        let x = Tensor::<4>::random([2, 23, 5, 9], burn::tensor::Distribution::Uniform(-20.0, 20.0), &device);
        let close = |a: &[f32], b: &[f32]| a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-6);
        let expected = values(burn::tensor::activation::softmax(x.clone(), 1));
        assert!(close(&values(channel_softmax(x.clone() * 1.0)), &expected), "fresh");
        let before = values(x.clone());
        assert!(close(&values(channel_softmax(x.clone())), &expected), "shared");
        assert_eq!(values(x.clone()), before, "the shared input is left as it was");
        let transposed = values(burn::tensor::activation::softmax(x.clone().swap_dims(2, 3), 1));
        assert!(close(&values(channel_softmax(x.swap_dims(2, 3))), &transposed), "strided");
    }

    #[test]
    fn relu6_on_the_cpu_backend_equals_clamp_in_place_shared_and_strided() {
        let device = Device::flex();
        let mut data: Vec<f32> = (0..2 * 3 * 5 * 7).map(|i| (i as f32 - 50.0) * 0.17).collect();
        data[3] = f32::NAN;
        data[4] = 6.0;
        data[5] = 0.0;
        let x = Tensor::<4>::from_data(TensorData::new(data.clone(), [2, 3, 5, 7]), &device);
        let expected = values(x.clone().clamp(0.0, 6.0));
        assert!(expected.contains(&0.0) && expected.contains(&6.0));
        // A fresh tensor (changed in place), one still shared with `x`, and a transposed view.
        assert!(same(&values(relu6(x.clone() * 1.0)), &expected));
        assert!(same(&values(relu6(x.clone())), &expected));
        assert!(same(&values(x.clone()), &data), "the shared input is left as it was");
        let transposed = values(x.clone().clamp(0.0, 6.0).swap_dims(2, 3));
        assert!(same(&values(relu6(x.swap_dims(2, 3))), &transposed));
    }
}
