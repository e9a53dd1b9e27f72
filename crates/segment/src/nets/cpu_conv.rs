//! Stride-1 convolution + bias (+ ReLU) for inference on the CPU backend, in the tensors' own NCHW layout.
//!
//! burn's CPU convolution turns every input into NHWC on one thread, re-lays out the weights on every call (fc6's
//! 411 MB each time), writes each tile's product to a fresh buffer and scatters it into NCHW channel by channel,
//! then adds the bias in another pass; in VGG-16 that was about a third of the time next to the matrix products.
//! Here a tile of output rows is one product `W [Cout, Cin·kh·kw] × col [Cin·kh·kw, tile]` written straight into
//! its columns of the output planes, which already hold the bias, and the ReLU runs on the tile while it is in
//! cache. The weights are used as they are stored ([Cout, Cin, kh, kw] is row-major [Cout, Cin·kh·kw]), a 1×1
//! convolution without padding reads the input planes directly, and the im2col rows are contiguous copies of input
//! rows. Everything else (stride ≠ 1, groups, autodiff, other backends) goes through burn's convolution.

use burn::backend::flex::{FlexTensor, Layout};
use burn::backend::ops::{ActivationOps, ConvOptions, ModuleOps};
use burn::backend::tensor::FloatTensor;
use burn::backend::{backend_extension, Backend, Dispatch, Flex};
use burn::nn::conv::Conv2d;
use burn::nn::PaddingConfig2d;
use burn::tensor::activation::relu;
use burn::tensor::{Bytes, DType, Tensor};
use faer::{Accum, MatMut, MatRef, Par};
use rayon::prelude::*;

use super::layers::is_cpu_inference;

/// Zero padding and dilation of a stride-1 convolution, and whether a ReLU follows it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ConvGeometry {
    /// Zero rows above and below, zero columns left and right: `[top, bottom, left, right]`.
    pub padding: [usize; 4],
    /// Spacing of the kernel taps `[rows, columns]`.
    pub dilation: [usize; 2],
    /// Apply max(x, 0) to the result.
    pub relu: bool,
}

/// `relu(conv.forward(x))`.
pub fn conv_relu(conv: &Conv2d, x: Tensor<4>) -> Tensor<4> {
    forward(conv, x, true)
}

/// `conv.forward(x)` (for layers without an activation, such as FCN's class scores).
pub fn conv_linear(conv: &Conv2d, x: Tensor<4>) -> Tensor<4> {
    forward(conv, x, false)
}

fn forward(conv: &Conv2d, x: Tensor<4>, with_relu: bool) -> Tensor<4> {
    let fallback = |x: Tensor<4>| {
        let y = conv.forward(x);
        if with_relu {
            relu(y)
        } else {
            y
        }
    };
    let device = x.device();
    let on_cpu_inference = is_cpu_inference(&device);
    let padding = match conv.padding {
        PaddingConfig2d::Explicit(top, left, bottom, right) => Some([top, bottom, left, right]),
        PaddingConfig2d::Valid => Some([0; 4]),
        // "Same" with a 1×1 kernel and stride 1 pads nothing; other kernels are left to burn's rule.
        PaddingConfig2d::Same if conv.kernel_size == [1, 1] => Some([0; 4]),
        PaddingConfig2d::Same => None,
    };
    let weight = conv.weight.val();
    let [_, in_channels, height, width] = x.dims();
    let [_, weight_in, kh, kw] = weight.dims();
    let (Some(padding), Some(bias), true) = (padding, &conv.bias, on_cpu_inference) else {
        return fallback(x);
    };
    let geometry = ConvGeometry { padding, dilation: conv.dilation, relu: with_relu };
    let fits = conv.stride == [1, 1]
        && conv.groups == 1
        && weight_in == in_channels
        && output_size(height, kh, geometry.dilation[0], padding[0] + padding[1]).is_some()
        && output_size(width, kw, geometry.dilation[1], padding[2] + padding[3]).is_some()
        && [x.dtype(), weight.dtype(), bias.val().dtype()].iter().all(|d| *d == DType::F32);
    if !fits {
        return fallback(x);
    }
    Tensor::from_dispatch(<Dispatch as ConvBackend>::conv2d_stride1(
        x.into_dispatch(),
        weight.into_dispatch(),
        bias.val().into_dispatch(),
        geometry,
    ))
}

/// Output length of a stride-1 convolution along one axis, `None` when the kernel does not fit.
fn output_size(input: usize, kernel: usize, dilation: usize, padding: usize) -> Option<usize> {
    (input + padding).checked_sub(dilation * (kernel - 1)).filter(|n| *n > 0)
}

/// The convolution as a backend operation (implemented for the CPU backend).
#[backend_extension(Flex)]
pub trait ConvBackend: Backend {
    /// `x` [B, Cin, H, W], `weight` [Cout, Cin, kh, kw], `bias` [Cout], all f32; stride 1, one group.
    fn conv2d_stride1(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
        geometry: ConvGeometry,
    ) -> FloatTensor<Self>;
}

impl ConvBackend for Flex {
    fn conv2d_stride1(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
        geometry: ConvGeometry,
    ) -> FloatTensor<Self> {
        let (x, weight, bias) = (x.to_contiguous(), weight.to_contiguous(), bias.to_contiguous());
        let x_shape: &[usize] = x.layout().shape();
        let w_shape: &[usize] = weight.layout().shape();
        let problem = match (x_shape, w_shape) {
            (&[batch, in_channels, height, width], &[out_channels, _, kh, kw]) => {
                Conv { batch, in_channels, height, width, out_channels, kernel: [kh, kw], geometry }
            }
            _ => return burn_convolution(x, weight, bias, geometry),
        };
        // Not `None` through `conv_relu`/`conv_linear`, which check the shapes and types first.
        run_on_host(&problem, &x, &weight, &bias).unwrap_or_else(|| burn_convolution(x, weight, bias, geometry))
    }
}

/// An operation on the f32 values of an input, its weights and its bias, computed on the host.
pub(super) trait HostOperation {
    /// The output's shape, `None` when the sizes give no output.
    fn output_shape(&self) -> Option<Vec<usize>>;
    /// Whether the three tensors have the sizes the operation was described with.
    fn fits(&self, x: &[f32], weight: &[f32], bias: &[f32]) -> bool;
    /// The output values (contiguous, in `output_shape`), after `fits`.
    fn run(&self, x: &[f32], weight: &[f32], bias: &[f32]) -> Vec<f32>;
}

/// `operation` on contiguous f32 tensors, `None` (for burn's own operation) when they are not that or do not fit.
pub(super) fn run_on_host(
    operation: &impl HostOperation,
    x: &FlexTensor,
    weight: &FlexTensor,
    bias: &FlexTensor,
) -> Option<FlexTensor> {
    let (xs, ws, bs) = (x.as_slice::<f32>()?, weight.as_slice::<f32>()?, bias.as_slice::<f32>()?);
    let shape = operation.output_shape()?;
    operation.fits(xs, ws, bs).then(|| {
        let out = operation.run(xs, ws, bs);
        FlexTensor::new(Bytes::from_elems(out), Layout::contiguous(shape.into()), DType::F32)
    })
}

/// burn's own convolution (and ReLU) for what the fast path does not take.
fn burn_convolution(x: FlexTensor, weight: FlexTensor, bias: FlexTensor, g: ConvGeometry) -> FlexTensor {
    let [top, bottom, left, right] = g.padding;
    let options = ConvOptions::new_with_padding([1, 1], [(top, bottom), (left, right)], g.dilation, 1);
    let y = Flex::conv2d(x, weight, Some(bias), options);
    if g.relu {
        Flex::relu(y)
    } else {
        y
    }
}

/// One convolution's sizes.
#[derive(Debug, Clone, Copy)]
struct Conv {
    batch: usize,
    in_channels: usize,
    height: usize,
    width: usize,
    out_channels: usize,
    kernel: [usize; 2],
    geometry: ConvGeometry,
}

/// About this many im2col values per tile (4 MiB): large enough for the matrix product to run at full speed,
/// small enough that several tiles share the threads.
const TILE_VALUES: usize = 1 << 20;
/// At most this many output pixels per tile: shallow inputs (a 1×1 convolution of few channels) would otherwise
/// make one tile of the whole image, split only by output channels into thin products.
const TILE_PIXELS: usize = 4096;

impl Conv {
    fn output_hw(&self) -> Option<[usize; 2]> {
        let [top, bottom, left, right] = self.geometry.padding;
        let [dh, dw] = self.geometry.dilation;
        Some([
            output_size(self.height, self.kernel[0], dh, top + bottom)?,
            output_size(self.width, self.kernel[1], dw, left + right)?,
        ])
    }

    /// Length of one im2col column: input channels × kernel taps.
    fn depth(&self) -> usize {
        self.in_channels * self.kernel[0] * self.kernel[1]
    }

    /// A 1×1 kernel without padding: the input planes are the im2col matrix.
    fn reads_input_directly(&self) -> bool {
        self.kernel == [1, 1] && self.geometry.padding == [0; 4]
    }

    /// One work item: bias, product, ReLU for output channels `item.channel0..` at output rows of `item.pixel0..`.
    fn tile(&self, image: &[f32], lhs: MatRef<'_, f32>, bias: &[f32], item: WorkItem<'_>, col: &mut Vec<f32>) {
        let WorkItem { pixel0, channel0, mut dst } = item;
        let (channels, pixels) = (dst.nrows(), dst.ncols());
        for (i, mut row) in dst.as_mut().row_iter_mut().enumerate() {
            row.fill(bias[channel0 + i]);
        }
        let lhs = lhs.subrows(channel0, channels);
        if self.reads_input_directly() {
            let planes = self.height * self.width;
            let rhs = MatRef::from_row_major_slice_with_stride(&image[pixel0..], self.in_channels, pixels, planes);
            faer::linalg::matmul::matmul(dst.as_mut(), Accum::Add, lhs, rhs, 1.0, Par::Seq);
        } else {
            self.im2col(image, pixel0, pixels, col);
            let rhs = MatRef::from_row_major_slice(col, self.depth(), pixels);
            faer::linalg::matmul::matmul(dst.as_mut(), Accum::Add, lhs, rhs, 1.0, Par::Seq);
        }
        if self.geometry.relu {
            for row in dst.row_iter_mut() {
                if let Some(row) = row.try_as_row_major_mut() {
                    // A select, not `max`: NaN stays NaN, as with burn's relu.
                    row.as_slice_mut().iter_mut().for_each(|v| *v = if *v < 0.0 { 0.0 } else { *v });
                }
            }
        }
    }

    /// `col` [Cin·kh·kw, pixels] for the output pixels `pixel0..pixel0 + pixels` (whole output rows): row
    /// (c, ky, kx) holds input channel c shifted by the tap, zero where the tap falls in the padding.
    fn im2col(&self, image: &[f32], pixel0: usize, pixels: usize, col: &mut Vec<f32>) {
        let [_, ow] = self.output_hw().unwrap_or([0, 0]);
        let [top, _, left, _] = self.geometry.padding;
        let [dh, dw] = self.geometry.dilation;
        let [kh, kw] = self.kernel;
        let (h, w) = (self.height, self.width);
        let first_row = pixel0 / ow;
        // Every value is written below, so stale contents from the previous tile need no clearing.
        col.resize(self.depth() * pixels, 0.0);
        let taps = col.chunks_exact_mut(pixels);
        let plane_taps = image.chunks_exact(h * w).flat_map(|plane| (0..kh * kw).map(move |t| (plane, t)));
        for (row, (plane, tap)) in taps.zip(plane_taps) {
            let (ky, kx) = (tap / kw, tap % kw);
            // Output column ox reads input column ox + shift; valid for ox in lo..hi.
            let shift = (kx * dw) as isize - left as isize;
            let lo = (-shift).clamp(0, ow as isize) as usize;
            let hi = (w as isize - shift).clamp(lo as isize, ow as isize) as usize;
            for (r, out) in row.chunks_exact_mut(ow).enumerate() {
                let iy = (first_row + r + ky * dh) as isize - top as isize;
                if iy < 0 || iy >= h as isize || lo == hi {
                    out.fill(0.0);
                    continue;
                }
                let start = iy as usize * w;
                let source = &plane[(start as isize + lo as isize + shift) as usize..][..hi - lo];
                out[..lo].fill(0.0);
                out[lo..hi].copy_from_slice(source);
                out[hi..].fill(0.0);
            }
        }
    }
}

impl HostOperation for Conv {
    fn output_shape(&self) -> Option<Vec<usize>> {
        let [oh, ow] = self.output_hw()?;
        Some(vec![self.batch, self.out_channels, oh, ow])
    }

    fn fits(&self, x: &[f32], weight: &[f32], bias: &[f32]) -> bool {
        x.len() == self.batch * self.in_channels * self.height * self.width
            && weight.len() == self.out_channels * self.depth()
            && bias.len() == self.out_channels
            && self.kernel[0] > 0
            && self.kernel[1] > 0
    }

    /// The output [B, Cout, OH, OW]; `fits` and `output_hw` were checked by the caller.
    fn run(&self, x: &[f32], weight: &[f32], bias: &[f32]) -> Vec<f32> {
        let [oh, ow] = self.output_hw().unwrap_or([0, 0]);
        let pixels = oh * ow;
        let depth = self.depth();
        let mut out = vec![0f32; self.batch * self.out_channels * pixels];
        if pixels == 0 {
            return out;
        }
        let rows_per_tile = ((TILE_VALUES / depth).min(TILE_PIXELS) / ow).clamp(1, oh);
        let tiles = oh.div_ceil(rows_per_tile);
        // Few tiles (the small deep layers, fc6): split the output channels too, so that every thread has work.
        let workers = 2 * rayon::current_num_threads();
        let bands = workers.div_ceil(tiles).min(self.out_channels.div_ceil(16)).max(1);
        let band_rows = self.out_channels.div_ceil(bands).next_multiple_of(16).min(self.out_channels);
        let lhs = MatRef::from_row_major_slice(weight, self.out_channels, depth);
        let image_len = self.in_channels * self.height * self.width;
        for (image, out_image) in x.chunks_exact(image_len).zip(out.chunks_exact_mut(self.out_channels * pixels)) {
            let dst = MatMut::from_row_major_slice_mut(out_image, self.out_channels, pixels);
            work_items(dst, rows_per_tile * ow, band_rows).into_par_iter().for_each_init(Vec::new, |col, item| {
                self.tile(image, lhs, bias, item, col);
            });
        }
        out
    }
}

/// A block of the output matrix [Cout, OH·OW] of one image: its first pixel and first channel.
struct WorkItem<'a> {
    pixel0: usize,
    channel0: usize,
    dst: MatMut<'a, f32>,
}

/// Splits `dst` into column tiles of `tile_pixels` and each tile into bands of `band_rows` channels.
fn work_items(dst: MatMut<'_, f32>, tile_pixels: usize, band_rows: usize) -> Vec<WorkItem<'_>> {
    let mut items = Vec::new();
    let mut rest = dst;
    let mut pixel0 = 0;
    while rest.ncols() > 0 {
        let take = tile_pixels.min(rest.ncols());
        let (mut tile, next) = rest.split_at_col_mut(take);
        rest = next;
        let mut channel0 = 0;
        while tile.nrows() > 0 {
            let take = band_rows.min(tile.nrows());
            let (band, below) = tile.split_at_row_mut(take);
            tile = below;
            items.push(WorkItem { pixel0, channel0, dst: band });
            channel0 += band_rows;
        }
        pixel0 += tile_pixels;
    }
    items
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::nn::conv::Conv2dConfig;
    use burn::tensor::{Device, Distribution};

    fn values(t: Tensor<4>) -> Vec<f32> {
        t.into_data().try_to_vec::<f32>().unwrap_or_default()
    }

    /// Our path against burn's convolution + relu for one configuration.
    fn check(cin: usize, cout: usize, k: usize, padding: PaddingConfig2d, dilation: usize, size: [usize; 3]) {
        let device = Device::flex();
        let conv = Conv2dConfig::new([cin, cout], [k, k])
            .with_padding(padding.clone())
            .with_dilation([dilation, dilation])
            .init(&device);
        let [batch, h, w] = size;
        let x = Tensor::<4>::random([batch, cin, h, w], Distribution::Uniform(-1.0, 1.0), &device);
        for with_relu in [false, true] {
            let ours = values(if with_relu { conv_relu(&conv, x.clone()) } else { conv_linear(&conv, x.clone()) });
            let reference = conv.forward(x.clone());
            let reference = values(if with_relu { relu(reference) } else { reference });
            assert_eq!(ours.len(), reference.len(), "{padding:?} k{k} d{dilation} {size:?}");
            let worst = ours.iter().zip(&reference).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
            assert!(worst < 1e-4, "{cin}→{cout} k{k} {padding:?} d{dilation} {size:?} relu {with_relu}: {worst}");
            if with_relu {
                assert!(ours.contains(&0.0) && ours.iter().any(|v| *v > 0.0));
            }
        }
    }

    #[test]
    fn equals_burns_convolution_for_vgg_and_fcn_geometries() {
        // VGG's 3×3 pad 1; conv1_1's pad 100 (most taps in the padding); fc6's 7×7 valid; fc7 and the scores'
        // 1×1; the slim fc6's dilation 12; asymmetric padding; odd channel counts and sizes, two images; output
        // channel counts that split into bands (fc6-like: few pixels, many channels).
        check(3, 8, 3, PaddingConfig2d::Explicit(1, 1, 1, 1), 1, [2, 13, 17]);
        check(3, 5, 3, PaddingConfig2d::Explicit(100, 100, 100, 100), 1, [1, 6, 9]);
        check(16, 70, 7, PaddingConfig2d::Valid, 1, [1, 9, 8]);
        check(37, 23, 1, PaddingConfig2d::Valid, 1, [2, 5, 11]);
        check(9, 12, 3, PaddingConfig2d::Explicit(12, 12, 12, 12), 12, [1, 7, 30]);
        check(5, 6, 3, PaddingConfig2d::Explicit(2, 0, 1, 3), 1, [1, 10, 4]);
        check(4, 130, 3, PaddingConfig2d::Explicit(1, 1, 1, 1), 1, [1, 3, 3]);
        check(6, 7, 1, PaddingConfig2d::Same, 1, [1, 4, 5]);
    }

    #[test]
    fn many_tiles_of_output_rows_equal_one() {
        // Deep enough that a tile holds a few output rows only, so tiles, bands and row tails are all crossed.
        check(256, 20, 3, PaddingConfig2d::Explicit(1, 1, 1, 1), 1, [1, 70, 33]);
    }

    #[test]
    fn what_the_fast_path_does_not_take_goes_to_burn() {
        let device = Device::flex();
        let strided = Conv2dConfig::new([3, 4], [3, 3]).with_stride([2, 2]).init(&device);
        let x = Tensor::<4>::random([1, 3, 9, 9], Distribution::Uniform(-1.0, 1.0), &device);
        assert_eq!(values(conv_linear(&strided, x.clone())), values(strided.forward(x.clone())));
        let no_bias = Conv2dConfig::new([3, 4], [3, 3]).with_bias(false).init(&device);
        assert_eq!(values(conv_relu(&no_bias, x.clone())), values(relu(no_bias.forward(x))));
    }
}
