//! Layer helpers shared by the networks: convolution constructors, bilinear initialisation of learnable
//! upsampling (FCN's "deconvolution" layers), cropping, ReLU6.

use burn::module::Param;
use burn::nn::conv::{Conv2d, Conv2dConfig, ConvTranspose2d, ConvTranspose2dConfig};
use burn::nn::{Initializer, PaddingConfig2d};
use burn::tensor::{Device, Tensor, TensorData};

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

/// min(max(x, 0), 6): EfficientNet-Lite's activation.
pub fn relu6(x: Tensor<4>) -> Tensor<4> {
    x.clamp(0.0, 6.0)
}
