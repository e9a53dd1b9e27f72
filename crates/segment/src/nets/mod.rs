//! The segmentation networks: FCN-32s/16s/8s on VGG-16 exactly as the reference Caffe models, a VGG-16 FCN-8s
//! with a slim fc6 (3×3 dilated, 1024 channels), and an FCN-8s-style network on EfficientNet-Lite0 for CPU real time.

pub mod cpu_conv;
pub mod cpu_depthwise;
pub mod cpu_pool;
pub mod cpu_resize;
pub mod cpu_upsample;
pub mod efficientnet;
pub mod head;
pub mod layers;
pub mod vgg;

use burn::module::Module;
use burn::nn::conv::Conv2d;
use burn::nn::conv::Conv2dConfig;
use burn::nn::{Dropout, DropoutConfig, PaddingConfig2d};
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};

use cpu_conv::conv_relu;
use efficientnet::EfficientNetLite0;
use head::{FcnHead, Geometry, SkipLevel};
use vgg::Vgg16;

/// Which network.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Architecture {
    /// Reference FCN-32s on VGG-16 (fc6 7×7×4096, fc7 1×1×4096).
    Fcn32s,
    /// Reference FCN-16s on VGG-16.
    Fcn16s,
    /// Reference FCN-8s on VGG-16 (the seed paper's network).
    Fcn8s,
    /// FCN-8s on VGG-16 with fc6 a 3×3 convolution of dilation 12 and 1024 channels, fc7 1×1×1024, size-preserving
    /// padding: a speed/accuracy middle option.
    Fcn8sSlim,
    /// FCN-8s-style skips (stride 8, 16, 32) on EfficientNet-Lite0: the CPU real-time network.
    Lite,
}

impl Architecture {
    /// Every architecture, in order of cost.
    pub const ALL: [Architecture; 5] =
        [Architecture::Lite, Architecture::Fcn8sSlim, Architecture::Fcn32s, Architecture::Fcn16s, Architecture::Fcn8s];

    /// The name used on the command line and in model cards.
    pub fn name(self) -> &'static str {
        match self {
            Architecture::Fcn32s => "fcn32s",
            Architecture::Fcn16s => "fcn16s",
            Architecture::Fcn8s => "fcn8s",
            Architecture::Fcn8sSlim => "fcn8s-slim",
            Architecture::Lite => "lite",
        }
    }

    /// Parses [`Architecture::name`].
    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|a| a.name() == name)
    }

    /// How the network expects its input.
    pub fn normalisation(self) -> InputNormalisation {
        match self {
            Architecture::Lite => InputNormalisation::EfficientNet,
            _ => InputNormalisation::CaffeBgr,
        }
    }
}

/// Input conventions of the ImageNet weights the backbones start from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum InputNormalisation {
    /// BGR channel order minus the ImageNet mean (103.939, 116.779, 123.68), 0–255 scale (Caffe VGG-16).
    CaffeBgr,
    /// RGB, (x − 127) / 128 (EfficientNet-Lite's TensorFlow weights).
    EfficientNet,
}

impl InputNormalisation {
    /// Network input [B, 3, H, W] from RGB values 0–255 [B, 3, H, W].
    pub fn apply(self, rgb: Tensor<4>) -> Tensor<4> {
        match self {
            InputNormalisation::EfficientNet => (rgb - 127.0) / 128.0,
            InputNormalisation::CaffeBgr => {
                let device = rgb.device();
                let bgr = rgb.flip([1]);
                let mean = Tensor::<1>::from_floats([103.939f32, 116.779, 123.68], &device).reshape([1, 3, 1, 1]);
                bgr - mean
            }
        }
    }
}

/// VGG-16 with fc6/fc7 as convolutions and an FCN head.
#[derive(Module, Debug)]
pub struct VggFcn {
    /// conv1_1 … conv5_3.
    pub backbone: Vgg16,
    /// fc6 as a convolution.
    pub fc6: Conv2d,
    /// fc7 as a 1×1 convolution.
    pub fc7: Conv2d,
    /// Dropout after fc6 and fc7 (p = 0.5).
    pub dropout: Dropout,
    /// Scoring and upsampling.
    pub head: FcnHead,
}

/// EfficientNet-Lite0 with an FCN-8s-style head.
#[derive(Module, Debug)]
pub struct LiteFcn {
    /// The backbone (batch normalisation folded).
    pub backbone: EfficientNetLite0,
    /// Dropout before scoring (p = 0.2, EfficientNet-Lite0's classifier dropout).
    pub dropout: Dropout,
    /// Scoring and upsampling.
    pub head: FcnHead,
}

/// A segmentation network: RGB-derived input in, class scores (logits) at the input's resolution out.
#[derive(Module, Debug)]
pub enum Network {
    /// One of the VGG-16 FCNs.
    Vgg(VggFcn),
    /// The EfficientNet-Lite0 FCN.
    Lite(LiteFcn),
}

impl Network {
    /// A randomly initialised network for `classes` labels (scores zero, upsampling bilinear, as FCN).
    pub fn new(architecture: Architecture, classes: usize, device: &Device) -> Self {
        let vgg = |level: SkipLevel| {
            let backbone = Vgg16::new(100, device);
            let fc6 = Conv2dConfig::new([512, 4096], [7, 7]).init(device);
            let fc7 = Conv2dConfig::new([4096, 4096], [1, 1]).init(device);
            let head = FcnHead::new([256, 512, 4096], classes, level, Geometry::Reference, device);
            Network::Vgg(VggFcn { backbone, fc6, fc7, dropout: DropoutConfig::new(0.5).init(), head })
        };
        match architecture {
            Architecture::Fcn32s => vgg(SkipLevel::Fcn32s),
            Architecture::Fcn16s => vgg(SkipLevel::Fcn16s),
            Architecture::Fcn8s => vgg(SkipLevel::Fcn8s),
            Architecture::Fcn8sSlim => {
                let backbone = Vgg16::new(1, device);
                let fc6 = Conv2dConfig::new([512, 1024], [3, 3])
                    .with_dilation([12, 12])
                    .with_padding(PaddingConfig2d::Explicit(12, 12, 12, 12))
                    .init(device);
                let fc7 = Conv2dConfig::new([1024, 1024], [1, 1]).init(device);
                let head = FcnHead::new([256, 512, 1024], classes, SkipLevel::Fcn8s, Geometry::Aligned, device);
                Network::Vgg(VggFcn { backbone, fc6, fc7, dropout: DropoutConfig::new(0.5).init(), head })
            }
            Architecture::Lite => Network::Lite(LiteFcn {
                backbone: EfficientNetLite0::new(device),
                dropout: DropoutConfig::new(0.2).init(),
                head: FcnHead::new(efficientnet::SKIP_CHANNELS, classes, SkipLevel::Fcn8s, Geometry::Aligned, device),
            }),
        }
    }

    /// Class scores [B, L, H, W] for normalised input [B, 3, H, W].
    pub fn forward(&self, input: Tensor<4>) -> Tensor<4> {
        let [_, _, h, w] = input.dims();
        match self {
            Network::Vgg(net) => {
                let [pool3, pool4, pool5] = net.backbone.forward(input);
                let fc6 = net.dropout.forward(conv_relu(&net.fc6, pool5));
                let fc7 = net.dropout.forward(conv_relu(&net.fc7, fc6));
                net.head.forward([pool3, pool4, fc7], [h, w])
            }
            Network::Lite(net) => {
                let [f8, f16, f32] = net.backbone.forward(input);
                net.head.forward([f8, f16, net.dropout.forward(f32)], [h, w])
            }
        }
    }

    /// The network with its head at skip `level` (FCN's "net surgery" between the training stages 32s → 16s → 8s):
    /// what the previous head learned is kept (class scores, the first 2× upsampling), new skips start at zero and
    /// the new final upsampling at bilinear. Only the reference VGG FCNs change; the others are returned as they are.
    pub fn with_level(self, level: SkipLevel, device: &Device) -> Self {
        match self {
            Network::Vgg(mut net) if net.head.geometry == Geometry::Reference && net.head.level != level => {
                let classes = net.head.score_fr.weight.dims()[0];
                let mut head = FcnHead::new([256, 512, 4096], classes, level, Geometry::Reference, device);
                head.score_fr = net.head.score_fr;
                if let (Some(old), Some(_)) = (net.head.score_pool4, &head.score_pool4) {
                    head.score_pool4 = Some(old);
                }
                if let (Some(old), Some(_)) = (net.head.upscore2, &head.upscore2) {
                    head.upscore2 = Some(old);
                }
                net.head = head;
                Network::Vgg(net)
            }
            other => other,
        }
    }

    /// The FCN head (to read its skip level and geometry).
    pub fn head(&self) -> &FcnHead {
        match self {
            Network::Vgg(net) => &net.head,
            Network::Lite(net) => &net.head,
        }
    }
}
