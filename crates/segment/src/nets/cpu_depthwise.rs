//! Depthwise k×k convolution + bias + ReLU6 (the middle layer of EfficientNet's MBConv blocks) for inference on the
//! CPU backend, in the tensors' own NCHW layout.
//!
//! burn runs a depthwise convolution as a grouped convolution: one im2col and one matrix product of a single row
//! per channel, after converting the input to NHWC. At 320×240 the light network's 16 depthwise layers took about
//! 48 ms there, more than all its 1×1 convolutions together (about 30 ms), for a few percent of its arithmetic.
//! Here each channel plane is filtered on its own (see [`Depthwise::plane`]): every tap is one multiply-add run
//! over a block of output rows that stays in cache, and the ReLU6 runs as the block is written out. Everything else
//! (autodiff, other backends, dilation, non-square kernels, empty inputs) goes through burn's convolution.

use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{backend_extension, Backend, Dispatch, Flex};
use burn::nn::conv::Conv2d;
use burn::nn::PaddingConfig2d;
use burn::tensor::{DType, Tensor};
use rayon::prelude::*;

use super::cpu_conv::{run_on_host, HostOperation};
use super::layers::{is_cpu_inference, relu6, relu6_value};

/// `relu6(conv.forward(x))` for a depthwise convolution (`groups` = input channels = output channels).
pub fn depthwise_relu6(conv: &Conv2d, x: Tensor<4>) -> Tensor<4> {
    let [_, channels, height, width] = x.dims();
    let weight = conv.weight.val();
    let [out_channels, per_group, kh, kw] = weight.dims();
    let (true, Some(bias)) = (is_cpu_inference(&x.device()), &conv.bias) else {
        return relu6(conv.forward(x));
    };
    let stride = conv.stride[0];
    if stride == 0 || conv.stride != [stride, stride] {
        return relu6(conv.forward(x));
    }
    let padding = match conv.padding {
        PaddingConfig2d::Same => {
            let (top, bottom) = same_padding(kh, stride, height);
            let (left, right) = same_padding(kw, stride, width);
            [top, bottom, left, right]
        }
        PaddingConfig2d::Explicit(top, left, bottom, right) => [top, bottom, left, right],
        PaddingConfig2d::Valid => [0; 4],
    };
    let fits = conv.groups == channels
        && out_channels == channels
        && per_group == 1
        && kh == kw
        && height > 0
        && width > 0
        && conv.dilation == [1, 1]
        && [x.dtype(), weight.dtype(), bias.val().dtype()].iter().all(|d| *d == DType::F32);
    if !fits {
        return relu6(conv.forward(x));
    }
    Tensor::from_dispatch(<Dispatch as DepthwiseBackend>::depthwise_relu6(
        x.into_dispatch(),
        weight.into_dispatch(),
        bias.val().into_dispatch(),
        DepthwiseGeometry { kernel: kh, stride, padding },
    ))
}

/// TensorFlow's "SAME" padding of one axis, as burn computes it for `PaddingConfig2d::Same`: the output has
/// ⌈size / stride⌉ values, and the padding that needs is split with the odd one at the end.
fn same_padding(kernel: usize, stride: usize, size: usize) -> (usize, usize) {
    let out = size.div_ceil(stride);
    let total = if out > 0 { ((out - 1) * stride + kernel).saturating_sub(size) } else { 0 };
    (total / 2, total - total / 2)
}

/// Kernel size, stride and zero padding `[top, bottom, left, right]` of a depthwise convolution.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DepthwiseGeometry {
    /// k of the k×k kernel.
    pub kernel: usize,
    /// The same along both axes.
    pub stride: usize,
    /// Zero rows above and below, zero columns left and right.
    pub padding: [usize; 4],
}

/// The depthwise convolution as a backend operation (implemented for the CPU backend).
#[backend_extension(Flex)]
pub trait DepthwiseBackend: Backend {
    /// `x` [B, C, H, W], `weight` [C, 1, k, k], `bias` [C], all f32 → min(max(conv + bias, 0), 6).
    fn depthwise_relu6(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
        geometry: DepthwiseGeometry,
    ) -> FloatTensor<Self>;
}

impl DepthwiseBackend for Flex {
    fn depthwise_relu6(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
        geometry: DepthwiseGeometry,
    ) -> FloatTensor<Self> {
        let (x, weight, bias) = (x.to_contiguous(), weight.to_contiguous(), bias.to_contiguous());
        let shape: &[usize] = x.layout().shape();
        let problem = match *shape {
            [batch, channels, height, width] => Depthwise { batch, channels, height, width, geometry },
            _ => return burn_depthwise(x, weight, bias, geometry),
        };
        run_on_host(&problem, &x, &weight, &bias).unwrap_or_else(|| burn_depthwise(x, weight, bias, geometry))
    }
}

/// burn's grouped convolution and clamp for what the fast path does not take.
fn burn_depthwise(x: FlexTensor, weight: FlexTensor, bias: FlexTensor, g: DepthwiseGeometry) -> FlexTensor {
    use burn::backend::ops::{ConvOptions, FloatTensorOps, ModuleOps};
    let [top, bottom, left, right] = g.padding;
    let groups = x.layout().shape().get(1).copied().unwrap_or(1);
    let options = ConvOptions::new_with_padding([g.stride; 2], [(top, bottom), (left, right)], [1, 1], groups);
    Flex::float_clamp(Flex::conv2d(x, weight, Some(bias), options), 0.0.into(), 6.0.into())
}

/// One depthwise convolution's sizes.
#[derive(Debug, Clone, Copy)]
struct Depthwise {
    batch: usize,
    channels: usize,
    height: usize,
    width: usize,
    geometry: DepthwiseGeometry,
}

impl Depthwise {
    fn output_hw(&self) -> Option<[usize; 2]> {
        let DepthwiseGeometry { kernel, stride, padding: [top, bottom, left, right] } = self.geometry;
        let along = |size: usize, pad: usize| (size + pad).checked_sub(kernel).map(|n| n / stride + 1);
        Some([along(self.height, top + bottom)?, along(self.width, left + right)?])
    }

    /// One output plane. The zero-padded input is split into its s² phases (padded row mod s, column mod s; one
    /// phase, the padded plane itself, at stride 1), in which the tap (ky, kx) of output (oy, ox) is value
    /// (oy + ky/s, ox + kx/s) of phase (ky mod s, kx mod s). With the output laid out at the phases' row length,
    /// each tap is then one contiguous multiply-add over a block of output rows (the whole plane for the deep
    /// layers, whose planes are 10 or 20 pixels wide), instead of k² short runs per output row, which spent their
    /// time in loop overhead there. `scratch` holds the phases and that output.
    fn plane(&self, input: &[f32], weights: &[f32], bias: f32, out: &mut [f32], scratch: &mut Vec<f32>) {
        let DepthwiseGeometry { kernel: k, stride: s, padding: [top, bottom, left, right] } = self.geometry;
        let [oh, ow] = self.output_hw().unwrap_or([0, 0]);
        let (qh, qw) = ((self.height + top + bottom).div_ceil(s), (self.width + left + right).div_ceil(s));
        let phase_len = qh * qw;
        // The phases' padding must be zero; their interior and the sums are written before every read. A thread's
        // scratch holds one size within a call, so it is zeroed once, when made, not for every plane.
        if scratch.len() != s * s * phase_len + oh * qw {
            scratch.clear();
            scratch.resize(s * s * phase_len + oh * qw, 0.0);
        }
        let (phases, acc) = scratch.split_at_mut(s * s * phase_len);
        for (y, source) in input.chunks_exact(self.width).enumerate() {
            let py = y + top;
            for column_phase in 0..s {
                // The input columns x with (x + left) mod s = column_phase, at (x + left) / s of the phase's row.
                let x0 = (column_phase + s - left % s) % s;
                let row = ((py % s) * s + column_phase) * phase_len + (py / s) * qw + (x0 + left) / s;
                for (dst, &v) in phases[row..].iter_mut().zip(source.iter().skip(x0).step_by(s)) {
                    *dst = v;
                }
            }
        }
        // Output (oy, ox) at oy·qw + ox; the columns ow..qw of each row are computed and dropped. Blocks of rows
        // of about 8 KiB keep the sums in the first-level cache while the k² taps pass over them.
        let block_rows = (2048 / qw).clamp(1, oh);
        for oy0 in (0..oh).step_by(block_rows) {
            let rows = block_rows.min(oh - oy0);
            let len = (rows - 1) * qw + ow;
            let sums = &mut acc[oy0 * qw..][..len];
            sums.fill(bias);
            for (tap, &w) in weights.iter().enumerate() {
                let (ky, kx) = (tap / k, tap % k);
                let start = ((ky % s) * s + kx % s) * phase_len + (oy0 + ky / s) * qw + kx / s;
                for (a, &v) in sums.iter_mut().zip(&phases[start..start + len]) {
                    *a = w.mul_add(v, *a);
                }
            }
        }
        for (row, values) in out.chunks_exact_mut(ow).zip(acc.chunks(qw)) {
            row.iter_mut().zip(values).for_each(|(o, &v)| *o = relu6_value(v));
        }
    }
}

impl HostOperation for Depthwise {
    fn output_shape(&self) -> Option<Vec<usize>> {
        let [oh, ow] = self.output_hw()?;
        Some(vec![self.batch, self.channels, oh, ow])
    }

    fn fits(&self, x: &[f32], weight: &[f32], bias: &[f32]) -> bool {
        let k = self.geometry.kernel;
        // A plane without pixels would have no rows to split (burn's convolution takes it).
        self.height > 0
            && self.width > 0
            && x.len() == self.batch * self.channels * self.height * self.width
            && weight.len() == self.channels * k * k
            && bias.len() == self.channels
    }

    fn run(&self, x: &[f32], weight: &[f32], bias: &[f32]) -> Vec<f32> {
        let [oh, ow] = self.output_hw().unwrap_or([0, 0]);
        let (k2, plane_in) = (self.geometry.kernel.pow(2), self.height * self.width);
        let mut out = vec![0f32; self.batch * self.channels * oh * ow];
        if out.is_empty() {
            return out;
        }
        out.par_chunks_mut(oh * ow).zip(x.par_chunks(plane_in)).enumerate().for_each_init(
            Vec::new,
            |padded, (i, (plane, input))| {
                let c = i % self.channels;
                self.plane(input, &weight[c * k2..][..k2], bias[c], plane, padded);
            },
        );
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::nn::conv::Conv2dConfig;
    use burn::tensor::{Device, Distribution};

    /// Our operation against burn's grouped convolution and clamp, for kernels, strides, paddings and odd sizes the
    /// light network has and some it has not.
    #[test]
    fn depthwise_matches_burns_grouped_convolution() {
        let device = Device::flex();
        for (channels, height, width, k, stride, padding) in [
            (3, 9, 13, 3, 1, PaddingConfig2d::Same),
            (4, 10, 7, 3, 2, PaddingConfig2d::Same),
            (5, 11, 12, 5, 2, PaddingConfig2d::Same),
            (2, 16, 16, 5, 1, PaddingConfig2d::Same),
            (3, 8, 9, 3, 2, PaddingConfig2d::Explicit(1, 0, 2, 1)),
            (2, 7, 6, 3, 1, PaddingConfig2d::Valid),
            (6, 3, 4, 5, 1, PaddingConfig2d::Same),
        ] {
            let conv = Conv2dConfig::new([channels, channels], [k, k])
                .with_stride([stride, stride])
                .with_groups(channels)
                .with_padding(padding.clone())
                .init(&device);
            // Large enough values that the ReLU6 clamps at both ends.
            let x = Tensor::<4>::random([2, channels, height, width], Distribution::Uniform(-20.0, 20.0), &device);
            let (expected, ours) = (conv.forward(x.clone()).clamp(0.0, 6.0), depthwise_relu6(&conv, x));
            assert_eq!(ours.dims(), expected.dims(), "shape, {channels}×{height}×{width} k{k} s{stride} {padding:?}");
            let (ours, expected) =
                (ours.into_data().try_to_vec::<f32>().unwrap(), expected.into_data().try_to_vec::<f32>().unwrap());
            let worst = ours.iter().zip(&expected).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
            assert!(worst < 1e-4, "{channels}×{height}×{width} k{k} s{stride} {padding:?}: max |Δ| {worst}");
            let clamped = expected.iter().filter(|&&v| v == 0.0 || v == 6.0).count();
            assert!(clamped > 0 && clamped < expected.len(), "the inputs exercise both the clamp and the sum");
        }
    }
}
