//! VGG's 2×2 stride-2 max pooling (Caffe's rounding up: a last window that hangs over the edge takes the values it
//! covers) for inference on the CPU backend: every output plane in parallel, one pass over the input. burn's CPU max
//! pooling also finds the index of every maximum and was about 4 % of FCN-8s's time. Elsewhere (autodiff, other
//! backends, other pool shapes) it is burn's `MaxPool2d`.

use burn::backend::flex::{FlexTensor, Layout};
use burn::backend::ops::ModuleOps;
use burn::backend::tensor::FloatTensor;
use burn::backend::{backend_extension, Backend, Dispatch, Flex};
use burn::nn::pool::MaxPool2d;
use burn::nn::PaddingConfig2d;
use burn::tensor::{Bytes, DType, Tensor};
use rayon::prelude::*;

use super::layers::is_cpu_inference;

/// `pool.forward(x)`, through [`MaxPool2x2Backend`] when `pool` is 2×2, stride 2, unpadded, rounding up.
pub fn max_pool(pool: &MaxPool2d, x: Tensor<4>) -> Tensor<4> {
    let device = x.device();
    let [_, _, h, w] = x.dims();
    let vgg_pool = pool.kernel_size == [2, 2]
        && pool.stride == [2, 2]
        && pool.dilation == [1, 1]
        && pool.ceil_mode
        && matches!(pool.padding, PaddingConfig2d::Valid | PaddingConfig2d::Explicit(0, 0, 0, 0));
    let on_cpu_inference = is_cpu_inference(&device);
    if !(vgg_pool && on_cpu_inference && x.dtype() == DType::F32 && h >= 2 && w >= 2) {
        return pool.forward(x);
    }
    Tensor::from_dispatch(<Dispatch as MaxPool2x2Backend>::max_pool_2x2_ceil(x.into_dispatch()))
}

/// The pooling as a backend operation (implemented for the CPU backend).
#[backend_extension(Flex)]
pub trait MaxPool2x2Backend: Backend {
    /// `x` [B, C, H, W] f32, H and W ≥ 2 → [B, C, ⌈H/2⌉, ⌈W/2⌉].
    fn max_pool_2x2_ceil(x: FloatTensor<Self>) -> FloatTensor<Self>;
}

impl MaxPool2x2Backend for Flex {
    fn max_pool_2x2_ceil(x: FloatTensor<Self>) -> FloatTensor<Self> {
        let x = x.to_contiguous();
        let shape: &[usize] = x.layout().shape();
        match (shape, x.as_slice::<f32>()) {
            (&[b, c, h, w], Some(values)) if values.len() == b * c * h * w && h > 0 && w > 0 => {
                let (oh, ow) = (h.div_ceil(2), w.div_ceil(2));
                let mut out = vec![0f32; b * c * oh * ow];
                out.par_chunks_mut(oh * ow)
                    .zip(values.par_chunks(h * w))
                    .for_each(|(pooled, plane)| pool_plane(plane, w, pooled, ow));
                FlexTensor::new(Bytes::from_elems(out), Layout::contiguous(vec![b, c, oh, ow].into()), DType::F32)
            }
            // Not reached through `max_pool`, which checks the shape and type first.
            _ => Flex::max_pool2d(x, [2, 2], [2, 2], [0, 0], [1, 1], true),
        }
    }
}

/// One plane: output (y, x) is the largest of input rows 2y, 2y + 1 and columns 2x, 2x + 1 that exist.
fn pool_plane(plane: &[f32], w: usize, pooled: &mut [f32], ow: usize) {
    let max = |a: f32, b: f32| if b > a { b } else { a };
    let mut rows = plane.chunks(w);
    for out in pooled.chunks_exact_mut(ow) {
        let top = rows.next().unwrap_or_default();
        // An odd last row pools with itself (the window covers one row there).
        let bottom = rows.next().unwrap_or(top);
        for (x, o) in out.iter_mut().enumerate() {
            let (left, right) = (2 * x, (2 * x + 1).min(w - 1));
            *o = max(max(top[left], top[right]), max(bottom[left], bottom[right]));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::nn::pool::MaxPool2dConfig;
    use burn::tensor::{Device, Distribution};

    #[test]
    fn equals_burns_max_pooling_for_even_and_odd_sizes() {
        let device = Device::flex();
        let pool = MaxPool2dConfig::new([2, 2]).with_strides([2, 2]).with_ceil_mode(true).init();
        for [b, c, h, w] in [[1usize, 3, 8, 6], [2, 5, 7, 9], [1, 2, 2, 3], [1, 1, 13, 2]] {
            let x = Tensor::<4>::random([b, c, h, w], Distribution::Uniform(-1.0, 1.0), &device);
            let ours = max_pool(&pool, x.clone());
            assert_eq!(ours.dims(), [b, c, h.div_ceil(2), w.div_ceil(2)]);
            let reference = pool.forward(x).into_data().try_to_vec::<f32>().unwrap_or_default();
            assert_eq!(ours.into_data().try_to_vec::<f32>().unwrap_or_default(), reference, "{b}×{c}×{h}×{w}");
        }
    }
}
