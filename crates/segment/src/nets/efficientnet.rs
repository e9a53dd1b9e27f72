//! EfficientNet-Lite0 (Tan & Le 2019; the "Lite" variant: no squeeze-excitation, ReLU6, fixed stem and head) as a
//! dense feature extractor. Batch normalisation is folded into the convolutions at import (inference-exact; the
//! fine-tuning batches that fit a CPU are too small for batch statistics), so every convolution has a bias.

use burn::module::Module;
use burn::nn::conv::Conv2d;
use burn::tensor::{Device, Tensor};

use super::cpu_depthwise::depthwise_relu6;
use super::layers::{conv_same, relu6};

/// One stage of the network: (repeats, kernel, first stride, expansion, output channels), Table 1 of the paper.
pub const STAGES: [(usize, usize, usize, usize, usize); 7] = [
    (1, 3, 1, 1, 16),
    (2, 3, 2, 6, 24),
    (2, 5, 2, 6, 40),
    (3, 3, 2, 6, 80),
    (3, 5, 1, 6, 112),
    (4, 5, 2, 6, 192),
    (1, 3, 1, 6, 320),
];
/// Channels of the stem convolution.
pub const STEM_CHANNELS: usize = 32;
/// Channels of the 1×1 head convolution.
pub const HEAD_CHANNELS: usize = 1280;
/// Index of the last block at stride 8 (40 channels) and at stride 16 (112 channels).
pub const STRIDE8_BLOCK: usize = 4;
/// See [`STRIDE8_BLOCK`].
pub const STRIDE16_BLOCK: usize = 10;
/// Channels at the three skip points (stride 8, 16, 32).
pub const SKIP_CHANNELS: [usize; 3] = [40, 112, HEAD_CHANNELS];

/// Mobile inverted bottleneck: 1×1 expansion (absent when the expansion is 1), k×k depthwise, 1×1 linear projection,
/// residual when shape is kept.
#[derive(Module, Debug)]
pub struct MbConv {
    /// 1×1 expansion.
    pub expand: Option<Conv2d>,
    /// k×k depthwise convolution.
    pub depthwise: Conv2d,
    /// 1×1 projection (no activation).
    pub project: Conv2d,
    /// Whether the input is added to the output.
    pub residual: bool,
}

impl MbConv {
    fn new(in_ch: usize, out_ch: usize, kernel: usize, stride: usize, expansion: usize, device: &Device) -> Self {
        let mid = in_ch * expansion;
        MbConv {
            expand: (expansion != 1).then(|| conv_same(in_ch, mid, 1, 1, 1, device)),
            depthwise: conv_same(mid, mid, kernel, stride, mid, device),
            project: conv_same(mid, out_ch, 1, 1, 1, device),
            residual: stride == 1 && in_ch == out_ch,
        }
    }

    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let h = match &self.expand {
            Some(expand) => relu6(expand.forward(x.clone())),
            None => x.clone(),
        };
        let h = self.project.forward(depthwise_relu6(&self.depthwise, h));
        if self.residual {
            h + x
        } else {
            h
        }
    }
}

/// EfficientNet-Lite0 without its classifier. Input: RGB normalised as (x − 127) / 128 (the ImageNet weights'
/// convention); outputs at strides 8, 16 and 32.
#[derive(Module, Debug)]
pub struct EfficientNetLite0 {
    /// 3×3 stride-2 stem, 32 channels.
    pub stem: Conv2d,
    /// The 16 MBConv blocks in order.
    pub blocks: Vec<MbConv>,
    /// 1×1 head, 1280 channels.
    pub head: Conv2d,
}

impl EfficientNetLite0 {
    /// Randomly initialised network.
    pub fn new(device: &Device) -> Self {
        let mut blocks = Vec::new();
        let mut in_ch = STEM_CHANNELS;
        for &(repeats, kernel, stride, expansion, out_ch) in &STAGES {
            for r in 0..repeats {
                blocks.push(MbConv::new(in_ch, out_ch, kernel, if r == 0 { stride } else { 1 }, expansion, device));
                in_ch = out_ch;
            }
        }
        EfficientNetLite0 {
            stem: conv_same(3, STEM_CHANNELS, 3, 2, 1, device),
            blocks,
            head: conv_same(in_ch, HEAD_CHANNELS, 1, 1, 1, device),
        }
    }

    /// The stem's output and every block's output in order, then the head's (for checks against a reference).
    pub fn forward_all(&self, x: Tensor<4>) -> Vec<Tensor<4>> {
        let mut outputs = vec![relu6(self.stem.forward(x))];
        for block in &self.blocks {
            let next = block.forward(outputs[outputs.len() - 1].clone());
            outputs.push(next);
        }
        let last = outputs[outputs.len() - 1].clone();
        outputs.push(relu6(self.head.forward(last)));
        outputs
    }

    /// Features at strides 8, 16 and 32 (40, 112 and 1280 channels).
    pub fn forward(&self, x: Tensor<4>) -> [Tensor<4>; 3] {
        let run = |h: Tensor<4>, blocks: &[MbConv]| blocks.iter().fold(h, |h, block| block.forward(h));
        let (to8, rest) = self.blocks.split_at((STRIDE8_BLOCK + 1).min(self.blocks.len()));
        let (to16, to32) = rest.split_at((STRIDE16_BLOCK - STRIDE8_BLOCK).min(rest.len()));
        let f8 = run(relu6(self.stem.forward(x)), to8);
        let f16 = run(f8.clone(), to16);
        let f32 = relu6(self.head.forward(run(f16.clone(), to32)));
        [f8, f16, f32]
    }
}
