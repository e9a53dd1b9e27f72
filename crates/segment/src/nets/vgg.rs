//! VGG-16's convolutional part (Simonyan & Zisserman 2015, configuration D): 13 3×3 convolutions in five blocks,
//! each block ended by 2×2 max pooling with stride 2 rounded up (Caffe's pooling, which the reference FCN uses).

use burn::module::Module;
use burn::nn::conv::Conv2d;
use burn::nn::pool::{MaxPool2d, MaxPool2dConfig};
use burn::tensor::{Device, Tensor};

use super::cpu_conv::conv_relu;
use super::cpu_pool::max_pool;
use super::layers::conv;

/// Convolutions per block and their channels: conv1_1 … conv5_3.
pub const BLOCKS: [(usize, usize); 5] = [(2, 64), (2, 128), (3, 256), (3, 512), (3, 512)];

/// The layer names of VGG-16's convolutions in order (conv1_1 … conv5_3).
pub fn conv_names() -> Vec<String> {
    BLOCKS.iter().enumerate().flat_map(|(b, &(n, _))| (1..=n).map(move |i| format!("conv{}_{}", b + 1, i))).collect()
}

/// conv1_1 … conv5_3 with ReLU and the five pools.
#[derive(Module, Debug)]
pub struct Vgg16 {
    /// The 13 convolutions in order.
    pub convs: Vec<Conv2d>,
    /// 2×2 stride-2 max pooling, ceil mode.
    pub pool: MaxPool2d,
}

impl Vgg16 {
    /// Randomly initialised; `first_pad` is the padding of conv1_1 (100 in the reference FCN, so that any input of
    /// at least one pixel survives fc6's 7×7 valid convolution; 1 otherwise).
    pub fn new(first_pad: usize, device: &Device) -> Self {
        let mut convs = Vec::new();
        let mut in_ch = 3;
        for &(n, out_ch) in &BLOCKS {
            for _ in 0..n {
                let pad = if convs.is_empty() { first_pad } else { 1 };
                convs.push(conv(in_ch, out_ch, 3, pad, device));
                in_ch = out_ch;
            }
        }
        Vgg16 { convs, pool: MaxPool2dConfig::new([2, 2]).with_strides([2, 2]).with_ceil_mode(true).init() }
    }

    /// pool3 (stride 8, 256 channels), pool4 (stride 16, 512), pool5 (stride 32, 512).
    pub fn forward(&self, x: Tensor<4>) -> [Tensor<4>; 3] {
        // Convolutions 0–1, 2–3, 4–6, 7–9, 10–12 form the five blocks of BLOCKS.
        let pool1 = self.block(x, 0..2);
        let pool2 = self.block(pool1, 2..4);
        let pool3 = self.block(pool2, 4..7);
        let pool4 = self.block(pool3.clone(), 7..10);
        let pool5 = self.block(pool4.clone(), 10..13);
        [pool3, pool4, pool5]
    }

    /// The convolutions `layers` with ReLU, then the pool.
    fn block(&self, x: Tensor<4>, layers: std::ops::Range<usize>) -> Tensor<4> {
        let h = self.convs[layers].iter().fold(x, |h, conv| conv_relu(conv, h));
        max_pool(&self.pool, h)
    }
}
