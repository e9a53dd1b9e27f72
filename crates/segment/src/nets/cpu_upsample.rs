//! FCN-8s's final learnable upsampling (a transposed convolution with stride 8 and kernel 16) for inference on the
//! CPU backend, one output row at a time.
//!
//! burn's CPU transposed convolution multiplies the input by the weights into a column buffer of every output tap
//! and then scatters that buffer into the output one value at a time, with stride-8 writes. For the light
//! network's 8× upsampling of 23 class maps to 320×240 that took 15–19 ms, a fifth to a quarter of the network
//! (timed inside `NET_BENCH=speed`); this takes 8–9 ms. With stride 8 and kernel width 16 each eight output columns
//! take exactly two input columns per input row, so eight-lane output vectors are accumulated in registers over
//! the input rows and channels that reach them. Other shapes (FCN-16s's and FCN-32s's 16× and 32×, the 2× steps),
//! autodiff and other backends go through burn's `ConvTranspose2d`.

use burn::backend::flex::FlexTensor;
use burn::backend::ops::{ConvTransposeOptions, ModuleOps};
use burn::backend::tensor::FloatTensor;
use burn::backend::{backend_extension, Backend, Dispatch, Flex};
use burn::nn::conv::ConvTranspose2d;
use burn::tensor::{DType, Tensor};
use rayon::prelude::*;
use wide::f32x8;

use super::cpu_conv::{run_on_host, HostOperation};
use super::layers::is_cpu_inference;

/// `up.forward(x)`, through [`UpsampleBackend`] for FCN-8s's final upsampling (column stride 8, kernel width 16;
/// any rows), with one group, no dilation and no output padding.
pub fn upsample(up: &ConvTranspose2d, x: Tensor<4>) -> Tensor<4> {
    let weight = up.weight.val();
    let [_, in_channels, height, width] = x.dims();
    let [weight_in, _, kh, kw] = weight.dims();
    let geometry = UpsampleGeometry { stride: up.stride, padding: up.padding };
    let fits = is_cpu_inference(&x.device())
        && up.groups == 1
        && up.dilation == [1, 1]
        && up.padding_out == [0, 0]
        && weight_in == in_channels
        && up.stride[1] == 8
        && kw == 16
        && geometry.output_hw(height, width, [kh, kw]).is_some()
        && x.dtype() == DType::F32
        && weight.dtype() == DType::F32
        && up.bias.as_ref().is_none_or(|b| b.val().dtype() == DType::F32);
    if !fits {
        return up.forward(x);
    }
    let bias = match &up.bias {
        Some(b) => b.val(),
        None => Tensor::zeros([weight.dims()[1]], &x.device()),
    };
    Tensor::from_dispatch(<Dispatch as UpsampleBackend>::conv_transpose_rows(
        x.into_dispatch(),
        weight.into_dispatch(),
        bias.into_dispatch(),
        geometry,
    ))
}

/// Stride and padding of a transposed convolution (`[rows, columns]`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct UpsampleGeometry {
    /// Output pixels per input pixel.
    pub stride: [usize; 2],
    /// Output pixels cropped from each side of the full result.
    pub padding: [usize; 2],
}

impl UpsampleGeometry {
    /// `(input − 1) · stride + kernel − 2 · padding` rows and columns, `None` when nothing is left.
    fn output_hw(&self, height: usize, width: usize, kernel: [usize; 2]) -> Option<[usize; 2]> {
        let side = |input: usize, axis: usize| {
            let full = (input.checked_sub(1)?) * self.stride[axis] + kernel[axis];
            full.checked_sub(2 * self.padding[axis]).filter(|n| *n > 0)
        };
        Some([side(height, 0)?, side(width, 1)?])
    }
}

/// The transposed convolution as a backend operation (implemented for the CPU backend).
#[backend_extension(Flex)]
pub trait UpsampleBackend: Backend {
    /// `x` [B, Cin, H, W], `weight` [Cin, Cout, kh, kw], `bias` [Cout], all f32; one group, no dilation, no
    /// output padding; column stride 8 and kw 16.
    fn conv_transpose_rows(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
        geometry: UpsampleGeometry,
    ) -> FloatTensor<Self>;
}

impl UpsampleBackend for Flex {
    fn conv_transpose_rows(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
        geometry: UpsampleGeometry,
    ) -> FloatTensor<Self> {
        let (x, weight, bias) = (x.to_contiguous(), weight.to_contiguous(), bias.to_contiguous());
        let x_shape: &[usize] = x.layout().shape();
        let w_shape: &[usize] = weight.layout().shape();
        let problem = match (x_shape, w_shape) {
            (&[batch, in_channels, height, width], &[_, out_channels, kh, kw]) => {
                Upsample { batch, in_channels, height, width, out_channels, kernel: [kh, kw], geometry }
            }
            _ => return burn_transposed(x, weight, bias, geometry),
        };
        // Not `None` through `upsample`, which checks the shapes and types first.
        run_on_host(&problem, &x, &weight, &bias).unwrap_or_else(|| burn_transposed(x, weight, bias, geometry))
    }
}

fn burn_transposed(x: FlexTensor, weight: FlexTensor, bias: FlexTensor, g: UpsampleGeometry) -> FlexTensor {
    Flex::conv_transpose2d(x, weight, Some(bias), ConvTransposeOptions::new(g.stride, g.padding, [0, 0], [1, 1], 1))
}

/// One transposed convolution's sizes.
#[derive(Debug, Clone, Copy)]
struct Upsample {
    batch: usize,
    in_channels: usize,
    height: usize,
    width: usize,
    out_channels: usize,
    kernel: [usize; 2],
    geometry: UpsampleGeometry,
}

impl HostOperation for Upsample {
    fn output_shape(&self) -> Option<Vec<usize>> {
        let [oh, ow] = self.geometry.output_hw(self.height, self.width, self.kernel)?;
        Some(vec![self.batch, self.out_channels, oh, ow])
    }

    fn fits(&self, x: &[f32], weight: &[f32], bias: &[f32]) -> bool {
        let [kh, kw] = self.kernel;
        x.len() == self.batch * self.in_channels * self.height * self.width
            && weight.len() == self.in_channels * self.out_channels * kh * kw
            && bias.len() == self.out_channels
            && kh > 0
            && self.geometry.stride[0] > 0
            && self.geometry.stride[1] == 8
            && kw == 16
    }

    /// The output [B, Cout, OH, OW], row by row in parallel; `fits` and `output_shape` were checked by the caller.
    ///
    /// With stride 8 and kernel width 16, output vector t of the full row (columns 8t … 8t + 7) takes exactly two
    /// input columns: t with the kernel's first eight taps and t − 1 with its last eight. Eight output vectors are
    /// accumulated in registers over every input row and channel that reaches them, so the multiply-adds form
    /// eight independent chains (adding into a row buffer in memory instead chained each input column to the
    /// previous one through a store and a load).
    fn run(&self, x: &[f32], weight: &[f32], bias: &[f32]) -> Vec<f32> {
        let [oh, ow] = self.geometry.output_hw(self.height, self.width, self.kernel).unwrap_or([0, 0]);
        let [kh, kw] = self.kernel;
        let [sh, _] = self.geometry.stride;
        let [ph, pw] = self.geometry.padding;
        let (h, w, cin, cout) = (self.height, self.width, self.in_channels, self.out_channels);
        // Input rows with a zero before (column −1) and nine after, so that every block of eight output vectors
        // reads a whole window of nine columns.
        let stride = w + 10;
        let mut padded = vec![0f32; self.batch * cin * h * stride];
        for (p, row) in padded.chunks_exact_mut(stride).zip(x.chunks_exact(w)) {
            p[1..=w].copy_from_slice(row);
        }
        // Only the vectors that overlap the cropped columns pw … pw + ow − 1.
        let (first_vector, end_vector) = (pw / 8, (pw + ow).div_ceil(8));
        let mut out = vec![0f32; self.batch * cout * oh * ow];
        out.par_chunks_mut(ow).enumerate().for_each_init(
            || vec![0f32; 8 * (end_vector - first_vector).next_multiple_of(8)],
            |full, (row_index, out_row)| {
                let (plane, oy) = (row_index / oh, row_index % oh);
                let (b, oc) = (plane / cout, plane % cout);
                // Input rows iy with kernel row ky = oy + ph − iy · sh inside the kernel.
                let full_y = oy + ph;
                let rows = (full_y + 1).saturating_sub(kh).div_ceil(sh)..=(full_y / sh).min(h - 1);
                for (t0, out_block) in (first_vector..end_vector).step_by(8).zip(full.chunks_exact_mut(64)) {
                    let mut acc = [f32x8::ZERO; 8];
                    for iy in rows.clone() {
                        let ky = full_y - iy * sh;
                        for ic in 0..cin {
                            let row = &padded[((b * cin + ic) * h + iy) * stride + t0..];
                            // Padded column t0 + j holds input column t0 + j − 1.
                            let Some(window) = row.first_chunk::<9>() else { continue };
                            let kernel = &weight[((ic * cout + oc) * kh + ky) * kw..];
                            let Some(&[first, last]) = kernel.first_chunk::<16>().map(|k| k.as_chunks::<8>().0) else {
                                continue;
                            };
                            let (first, last) = (f32x8::new(first), f32x8::new(last));
                            for (j, a) in acc.iter_mut().enumerate() {
                                *a = first.mul_add(f32x8::splat(window[j + 1]), *a);
                                *a = last.mul_add(f32x8::splat(window[j]), *a);
                            }
                        }
                    }
                    for (chunk, a) in out_block.chunks_exact_mut(8).zip(&acc) {
                        chunk.copy_from_slice(&a.to_array());
                    }
                }
                let start = pw - 8 * first_vector;
                for (o, &v) in out_row.iter_mut().zip(&full[start..start + ow]) {
                    *o = v + bias[oc];
                }
            },
        );
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::module::Param;
    use burn::nn::conv::ConvTranspose2dConfig;
    use burn::tensor::{Device, Distribution};

    /// A transposed convolution with random weights (and bias), unlike FCN's diagonal bilinear start.
    fn random_up(
        channels: [usize; 2],
        kernel: [usize; 2],
        stride: [usize; 2],
        padding: [usize; 2],
        bias: bool,
    ) -> ConvTranspose2d {
        let device = Device::flex();
        let mut up = ConvTranspose2dConfig::new(channels, kernel)
            .with_stride(stride)
            .with_padding(padding)
            .with_bias(bias)
            .init(&device);
        up.weight = Param::from_tensor(Tensor::random(
            [channels[0], channels[1], kernel[0], kernel[1]],
            Distribution::Uniform(-1.0, 1.0),
            &device,
        ));
        up
    }

    #[test]
    fn equals_burns_transposed_convolution() {
        let device = Device::flex();
        // FCN-8s/16s/32s final layers (aligned and reference padding), odd sizes, a batch, a bias, row strides
        // that differ from the column stride.
        let cases = [
            ([1usize, 23, 30, 40], [16usize, 16], [8usize, 8], [4usize, 4], false),
            ([2, 5, 7, 9], [16, 16], [8, 8], [0, 0], true),
            ([1, 4, 6, 5], [3, 16], [2, 8], [1, 9], true),
            ([1, 3, 9, 11], [5, 16], [3, 8], [2, 3], false),
        ];
        for (shape, kernel, stride, padding, bias) in cases {
            let up = random_up([shape[1], 6], kernel, stride, padding, bias);
            let x = Tensor::<4>::random(shape, Distribution::Uniform(-1.0, 1.0), &device);
            let reference = up.forward(x.clone());
            let ours = upsample(&up, x);
            assert_eq!(ours.dims(), reference.dims(), "{shape:?}");
            let (a, b) =
                (ours.into_data().try_to_vec::<f32>().unwrap(), reference.into_data().try_to_vec::<f32>().unwrap());
            let worst = a.iter().zip(&b).map(|(x, y)| (x - y).abs() / (1.0 + y.abs())).fold(0f32, f32::max);
            assert!(worst < 1e-5, "{shape:?} kernel {kernel:?} stride {stride:?}: relative difference {worst}");
        }
    }

    #[test]
    fn other_shapes_are_left_to_burn() {
        // Column stride 2 (FCN's 2× upsamplings): not a multiple of eight, burn's convolution gives the result.
        // (The same for FCN-16s's 16× upsampling.)
        let device = Device::flex();
        let up = random_up([3, 3], [4, 4], [2, 2], [1, 1], false);
        let x = Tensor::<4>::random([1, 3, 5, 6], Distribution::Uniform(-1.0, 1.0), &device);
        let (ours, reference) = (upsample(&up, x.clone()), up.forward(x));
        assert_eq!(ours.into_data().try_to_vec::<f32>().unwrap(), reference.into_data().try_to_vec::<f32>().unwrap());
        let up = random_up([2, 2], [32, 32], [16, 16], [8, 8], false);
        let x = Tensor::<4>::random([1, 2, 4, 3], Distribution::Uniform(-1.0, 1.0), &device);
        let (ours, reference) = (upsample(&up, x.clone()), up.forward(x));
        assert_eq!(ours.into_data().try_to_vec::<f32>().unwrap(), reference.into_data().try_to_vec::<f32>().unwrap());
    }
}
