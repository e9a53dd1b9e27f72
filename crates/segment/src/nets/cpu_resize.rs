//! Bilinear resizing of [B, C, H, W] maps for inference on the CPU backend: the network's input (an RGB image to
//! the model's size) and, for `segment` and `classify`, the class log-probabilities back to the image's size.
//!
//! burn's CPU `interpolate` works out every output value's source coordinates and weights again, in f64 with a
//! floor per axis: about 58 instructions per output value (cachegrind), 400 M for 23 classes at 640×480, a sixth
//! of a whole `matfusion segment` of one image with the light network and CRF-RNN. The coordinates depend only on
//! the row or the column, so here they are computed once per output row and column; each value is then the same
//! f32 expression as burn's, in the same order (no fused multiply-adds), so the results are the same bits (tested).

use burn::backend::flex::{FlexTensor, Layout};
use burn::backend::ops::ModuleOps;
use burn::backend::tensor::FloatTensor;
use burn::backend::{backend_extension, Backend, Dispatch, Flex};
use burn::tensor::module::interpolate;
use burn::tensor::ops::{InterpolateMode, InterpolateOptions};
use burn::tensor::{Bytes, DType, Tensor};
use rayon::prelude::*;

use super::layers::is_cpu_inference;

/// `x` [B, C, H, W] resized to `height × width` by bilinear interpolation, corners aligned (burn's default, with
/// which the shipped models were trained and evaluated).
pub fn bilinear_resize(x: Tensor<4>, height: usize, width: usize) -> Tensor<4> {
    let [_, _, h, w] = x.dims();
    if !is_cpu_inference(&x.device()) || x.dtype() != DType::F32 || h == 0 || w == 0 || height == 0 || width == 0 {
        return interpolate(x, options([height, width]));
    }
    Tensor::from_dispatch(<Dispatch as ResizeBackend>::bilinear_resize(x.into_dispatch(), [height, width]))
}

fn options(size: [usize; 2]) -> InterpolateOptions {
    InterpolateOptions::new(InterpolateMode::Bilinear).with_output_size(size)
}

/// Bilinear resizing as a backend operation (implemented for the CPU backend).
#[backend_extension(Flex)]
pub trait ResizeBackend: Backend {
    /// `x` [B, C, H, W] f32 (H, W > 0) to `[height, width]` (both > 0), corners aligned.
    fn bilinear_resize(x: FloatTensor<Self>, size: [usize; 2]) -> FloatTensor<Self>;
}

impl ResizeBackend for Flex {
    fn bilinear_resize(x: FloatTensor<Self>, size: [usize; 2]) -> FloatTensor<Self> {
        let x = x.to_contiguous();
        let dims: &[usize] = x.layout().shape();
        let (&[batch, channels, h, w], Some(values)) = (dims, x.as_slice::<f32>()) else {
            return Flex::interpolate(x, size, options(size));
        };
        if h == 0 || w == 0 || size.contains(&0) {
            return Flex::interpolate(x, size, options(size));
        }
        let out = resize_planes(values, batch * channels, [h, w], size, true);
        let shape = vec![batch, channels, size[0], size[1]];
        FlexTensor::new(Bytes::from_elems(out), Layout::contiguous(shape.into()), DType::F32)
    }
}

/// One output coordinate's two source samples and the weight of the second, as burn computes them.
#[derive(Debug, Clone, Copy)]
struct Tap {
    low: usize,
    high: usize,
    weight: f32,
}

/// The taps of `output` coordinates over `input` samples (burn-flex's `coord_ratio` and `map_coord`).
fn taps(input: usize, output: usize, align_corners: bool) -> Vec<Tap> {
    let ratio = if align_corners {
        (input as f64 - 1.0) / (output.max(1) - 1).max(1) as f64
    } else {
        input as f64 / output as f64
    };
    (0..output)
        .map(|o| {
            let at = if align_corners { o as f64 * ratio } else { (o as f64 + 0.5) * ratio - 0.5 };
            let low = (at.floor().max(0.0) as usize).min(input - 1);
            Tap { low, high: (low + 1).min(input - 1), weight: (at - low as f64).max(0.0) as f32 }
        })
        .collect()
}

/// `planes` contiguous `[h, w]` planes of `values` resized to `[oh, ow]`, plane after plane.
fn resize_planes(values: &[f32], planes: usize, [h, w]: [usize; 2], [oh, ow]: [usize; 2], align: bool) -> Vec<f32> {
    let (rows, columns) = (taps(h, oh, align), taps(w, ow, align));
    let mut out = vec![0f32; planes * oh * ow];
    out.par_chunks_mut(ow).with_min_len(8).enumerate().for_each(|(k, row)| {
        let (plane, y) = (k / oh, rows[k % oh]);
        let source = &values[plane * h * w..(plane + 1) * h * w];
        let (top, bottom) = (&source[y.low * w..(y.low + 1) * w], &source[y.high * w..(y.high + 1) * w]);
        let one = 1.0f32;
        for (value, x) in row.iter_mut().zip(&columns) {
            let (a, b, c, d) = (top[x.low], top[x.high], bottom[x.low], bottom[x.high]);
            // burn's expression term for term.
            *value = a * (one - x.weight) * (one - y.weight)
                + b * x.weight * (one - y.weight)
                + c * (one - x.weight) * y.weight
                + d * x.weight * y.weight;
        }
    });
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::{Device, TensorData};

    fn values(t: Tensor<4>) -> Vec<u32> {
        t.into_data().try_to_vec::<f32>().unwrap_or_default().into_iter().map(f32::to_bits).collect()
    }

    #[test]
    fn resizing_gives_burns_values_bit_for_bit() {
        let device = Device::default();
        // Down and up, integer and fractional factors, a batch, single rows and columns, 23 class maps.
        for (shape, size) in [
            ([1, 3, 480, 640], [240, 320]),
            ([1, 23, 240, 320], [480, 640]),
            ([2, 5, 37, 53], [64, 29]),
            ([1, 2, 1, 9], [4, 17]),
            ([1, 1, 7, 1], [3, 5]),
            ([1, 4, 30, 40], [30, 40]),
        ] {
            let n: usize = shape.iter().product();
            let data = matfusion_crf::testing::uniform_f32(31, n).iter().map(|v| 10.0 * v - 5.0).collect::<Vec<_>>();
            let x = Tensor::<4>::from_data(TensorData::new(data, shape), &device);
            let ours = bilinear_resize(x.clone(), size[0], size[1]);
            assert_eq!(ours.dims(), [shape[0], shape[1], size[0], size[1]]);
            let reference = interpolate(x, options(size));
            assert_eq!(values(ours), values(reference), "{shape:?} to {size:?}");
        }
    }

    #[test]
    fn half_pixel_taps_match_burns_coordinates() {
        // The half-pixel mapping (align_corners = false) is not used by the models, but the taps follow burn's
        // formula for both: check it through the plane function against burn with that option.
        let device = Device::default();
        let (shape, size) = ([1usize, 2, 11, 13], [25usize, 6usize]);
        let data = matfusion_crf::testing::uniform_f32(32, shape.iter().product());
        let x = Tensor::<4>::from_data(TensorData::new(data.clone(), shape), &device);
        let reference = interpolate(x, options(size).with_align_corners(false));
        let ours = resize_planes(&data, 2, [11, 13], size, false);
        assert_eq!(ours.iter().map(|v| v.to_bits()).collect::<Vec<_>>(), values(reference));
    }
}
