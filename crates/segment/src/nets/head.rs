//! The FCN decoder (Long, Shelhamer & Darrell 2015): class scores at stride 32, learnable 2× upsampling fused with
//! scores from the stride-16 and stride-8 features (FCN-16s, FCN-8s), and a final learnable upsampling cropped to
//! the input.

use burn::module::Module;
use burn::nn::conv::{Conv2d, ConvTranspose2d};
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};

use super::cpu_conv::conv_linear;
use super::cpu_upsample::upsample;
use super::layers::{bilinear_upsample, crop, zero_score};

/// Output stride of the finest skip: FCN-32s, FCN-16s or FCN-8s.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SkipLevel {
    /// Scores at stride 32 upsampled 32×.
    Fcn32s,
    /// Fused with stride 16, upsampled 16×.
    Fcn16s,
    /// Fused with stride 16 and 8, upsampled 8×.
    Fcn8s,
}

impl SkipLevel {
    /// Final upsampling factor.
    pub fn final_stride(self) -> usize {
        match self {
            SkipLevel::Fcn32s => 32,
            SkipLevel::Fcn16s => 16,
            SkipLevel::Fcn8s => 8,
        }
    }
}

/// How feature maps line up with the input.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Geometry {
    /// The reference Caffe FCN: conv1_1 padded by 100, unpadded deconvolutions, crops at fixed offsets (5 and 9
    /// for the pool4/pool3 scores; 19, 27 or 31 for the final output of FCN-32s/16s/8s).
    Reference,
    /// Size-preserving convolutions: a stride-s map has ⌈H/s⌉ rows, upsampling by s with padding s/2 centres each
    /// output pixel, and every crop starts at 0.
    Aligned,
}

/// FCN scoring and upsampling on top of features at strides 8, 16, 32.
#[derive(Module, Debug)]
pub struct FcnHead {
    /// 1×1 scores of the stride-32 features.
    pub score_fr: Conv2d,
    /// 1×1 scores of the stride-16 features (FCN-16s, FCN-8s).
    pub score_pool4: Option<Conv2d>,
    /// 1×1 scores of the stride-8 features (FCN-8s).
    pub score_pool3: Option<Conv2d>,
    /// 2× upsampling of the stride-32 scores (FCN-16s, FCN-8s).
    pub upscore2: Option<ConvTranspose2d>,
    /// 2× upsampling of the fused stride-16 scores (FCN-8s).
    pub upscore_pool4: Option<ConvTranspose2d>,
    /// The final upsampling to the input's resolution.
    pub upscore_final: ConvTranspose2d,
    /// Which skips are used.
    #[module(skip)]
    pub level: SkipLevel,
    /// Crop rule.
    #[module(skip)]
    pub geometry: Geometry,
}

impl FcnHead {
    /// A head for features with `channels` = [stride 8, stride 16, stride 32] channels. The scoring layers start at
    /// zero and the upsampling at bilinear interpolation (FCN's initialisation).
    pub fn new(channels: [usize; 3], classes: usize, level: SkipLevel, geometry: Geometry, device: &Device) -> Self {
        let pad = |factor: usize| if geometry == Geometry::Reference { 0 } else { factor / 2 };
        let fuse16 = level != SkipLevel::Fcn32s;
        let fuse8 = level == SkipLevel::Fcn8s;
        let f = level.final_stride();
        FcnHead {
            score_fr: zero_score(channels[2], classes, device),
            score_pool4: fuse16.then(|| zero_score(channels[1], classes, device)),
            score_pool3: fuse8.then(|| zero_score(channels[0], classes, device)),
            upscore2: fuse16.then(|| bilinear_upsample(classes, 2, pad(2), device)),
            upscore_pool4: fuse8.then(|| bilinear_upsample(classes, 2, pad(2), device)),
            upscore_final: bilinear_upsample(classes, f, pad(f), device),
            level,
            geometry,
        }
    }

    /// Fuses `scores` (upsampled) with the 1×1 scores of `skip`: in the reference geometry the skip scores are cropped
    /// at `offset` to the upsampled size, in the aligned one the upsampled scores are cropped to the skip's size.
    fn fuse(&self, scores: Tensor<4>, skip_scores: Tensor<4>, offset: usize) -> Tensor<4> {
        let [_, _, uh, uw] = scores.dims();
        let [_, _, sh, sw] = skip_scores.dims();
        match self.geometry {
            Geometry::Reference => scores + crop(skip_scores, offset, offset, uh, uw),
            Geometry::Aligned => crop(scores, 0, 0, sh, sw) + skip_scores,
        }
    }

    /// Class scores [B, L, H, W] for input of `size` = [H, W], from features [stride 8, 16, 32].
    pub fn forward(&self, features: [Tensor<4>; 3], size: [usize; 2]) -> Tensor<4> {
        let [f8, f16, f32] = features;
        let mut scores = conv_linear(&self.score_fr, f32);
        if let (Some(up), Some(score)) = (&self.upscore2, &self.score_pool4) {
            scores = self.fuse(up.forward(scores), conv_linear(score, f16), 5);
        }
        if let (Some(up), Some(score)) = (&self.upscore_pool4, &self.score_pool3) {
            scores = self.fuse(up.forward(scores), conv_linear(score, f8), 9);
        }
        let offset = match (self.geometry, self.level) {
            (Geometry::Aligned, _) => 0,
            (Geometry::Reference, SkipLevel::Fcn32s) => 19,
            (Geometry::Reference, SkipLevel::Fcn16s) => 27,
            (Geometry::Reference, SkipLevel::Fcn8s) => 31,
        };
        crop(upsample(&self.upscore_final, scores), offset, offset, size[0], size[1])
    }
}
