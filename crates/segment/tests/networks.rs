//! The networks' structure: FCN-8s parameter count against the published figure (derived from VGG-16's layer list),
//! output shapes equal to the input for 500×500 and odd sizes (the reference crop offsets fit), EfficientNet-Lite0
//! strides, bilinear initialisation of the learnable upsampling.

use burn::module::Module;
use burn::tensor::{Device, Distribution, Tensor};
use matfusion_segment::nets::layers::bilinear_upsample;
use matfusion_segment::{Architecture, Network};

/// Parameters of a k×k convolution with bias.
fn conv_params(in_ch: usize, out_ch: usize, k: usize) -> usize {
    in_ch * out_ch * k * k + out_ch
}

/// The reference FCN-8s's layers (Long et al.'s `voc-fcn8s` prototxt), with their parameter counts.
fn fcn8s_layers(classes: usize) -> Vec<(String, usize)> {
    let mut layers = Vec::new();
    let mut in_ch = 3;
    for (b, (n, out_ch)) in [(2, 64), (2, 128), (3, 256), (3, 512), (3, 512)].into_iter().enumerate() {
        for i in 1..=n {
            layers.push((format!("conv{}_{i} 3x3 {in_ch}->{out_ch}", b + 1), conv_params(in_ch, out_ch, 3)));
            in_ch = out_ch;
        }
    }
    layers.push(("fc6 7x7 512->4096".into(), conv_params(512, 4096, 7)));
    layers.push(("fc7 1x1 4096->4096".into(), conv_params(4096, 4096, 1)));
    layers.push((format!("score_fr 1x1 4096->{classes}"), conv_params(4096, classes, 1)));
    layers.push((format!("upscore2 4x4/2 {classes}->{classes} (no bias)"), classes * classes * 16));
    layers.push((format!("score_pool4 1x1 512->{classes}"), conv_params(512, classes, 1)));
    layers.push((format!("upscore_pool4 4x4/2 {classes}->{classes} (no bias)"), classes * classes * 16));
    layers.push((format!("score_pool3 1x1 256->{classes}"), conv_params(256, classes, 1)));
    layers.push((format!("upscore8 16x16/8 {classes}->{classes} (no bias)"), classes * classes * 256));
    layers
}

#[test]
fn fcn8s_has_the_published_parameter_count() {
    let device = Device::flex();
    for classes in [21, 23] {
        let layers = fcn8s_layers(classes);
        let expected: usize = layers.iter().map(|(_, p)| p).sum();
        if classes == 21 {
            for (name, params) in &layers {
                println!("{name:<40} {params:>12}");
            }
            // The reference PASCAL model is quoted as "about 134 M" parameters.
            assert!((134.0e6..135.0e6).contains(&(expected as f64)), "{expected}");
        }
        println!("FCN-8s, {classes} classes: {expected} parameters");
        let net = Network::new(Architecture::Fcn8s, classes, &device);
        assert_eq!(net.num_params(), expected, "{classes} classes");
    }
}

fn output_size(architecture: Architecture, h: usize, w: usize, device: &Device) -> [usize; 4] {
    let net = Network::new(architecture, 23, device);
    let input = Tensor::<4>::random([1, 3, h, w], Distribution::Uniform(-1.0, 1.0), device);
    net.forward(input).dims()
}

#[test]
fn every_network_returns_scores_at_the_input_size() {
    let device = Device::flex();
    for architecture in Architecture::ALL {
        for (h, w) in [(1, 1), (33, 47), (67, 90), (101, 75)] {
            assert_eq!(output_size(architecture, h, w, &device), [1, 23, h, w], "{architecture:?} at {h}x{w}");
        }
    }
    for architecture in [Architecture::Fcn8s, Architecture::Lite] {
        assert_eq!(output_size(architecture, 500, 500, &device), [1, 23, 500, 500], "{architecture:?} at 500²");
    }
}

#[test]
fn efficientnet_lite0_features_have_strides_8_16_32() {
    let device = Device::flex();
    let net = matfusion_segment::nets::efficientnet::EfficientNetLite0::new(&device);
    let [f8, f16, f32] = net.forward(Tensor::<4>::zeros([2, 3, 224, 200], &device));
    assert_eq!(f8.dims(), [2, 40, 28, 25]);
    assert_eq!(f16.dims(), [2, 112, 14, 13]);
    assert_eq!(f32.dims(), [2, 1280, 7, 7]);
    let input = Tensor::<4>::random([1, 3, 64, 64], Distribution::Uniform(-1.0, 1.0), &device);
    let outputs = net.forward_all(input.clone());
    assert_eq!(outputs.len(), 1 + 16 + 1);
    // The three features are the outputs of blocks 4 and 10 and of the head.
    for (feature, index) in net.forward(input).into_iter().zip([5, 11, 17]) {
        let diff: f32 = (feature - outputs[index].clone()).abs().max().into_scalar();
        assert!(diff < 1e-5, "stage output {index}: {diff}");
    }
}

#[test]
fn learnable_upsampling_starts_as_bilinear_interpolation() {
    let device = Device::flex();
    // A linear ramp is reproduced exactly by bilinear interpolation away from the borders.
    let up = bilinear_upsample(2, 4, 2, &device);
    let ramp: Vec<f32> = (0..2 * 6 * 6).map(|i| ((i % 6) as f32) * 3.0 + ((i / 6) % 6) as f32).collect();
    let x = Tensor::<4>::from_data(burn::tensor::TensorData::new(ramp, [1, 2, 6, 6]), &device);
    let y = up.forward(x);
    assert_eq!(y.dims(), [1, 2, 24, 24]);
    let v: Vec<f32> = y.into_data().try_to_vec::<f32>().unwrap();
    let at = |c: usize, r: usize, col: usize| v[(c * 24 + r) * 24 + col];
    // Output pixel o sits at input coordinate (o + 0.5) / 4 − 0.5.
    for (r, col) in [(6, 6), (9, 13), (14, 17)] {
        let (fy, fx) = ((r as f32 + 0.5) / 4.0 - 0.5, (col as f32 + 0.5) / 4.0 - 0.5);
        let expected = 3.0 * fx + fy;
        assert!((at(0, r, col) - expected).abs() < 1e-4, "({r}, {col}): {} vs {expected}", at(0, r, col));
    }
}
