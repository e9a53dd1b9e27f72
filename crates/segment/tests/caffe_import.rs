//! Caffe `.caffemodel` import: a VGG-16 classification net written with random weights (current and legacy V1
//! layers, legacy 4-D blob shapes) fills an FCN, its fc6 / fc7 become convolutions that compute what the fully
//! connected layers computed, and broken files give one error naming the file or the layer.

use std::collections::HashMap;

use burn::tensor::{Device, Tensor, TensorData};
use matfusion_segment::import::caffe::{
    load_caffe_vgg_fcn, read_caffemodel, write_caffemodel, BlobProto, LayerParameter, NetParameter, V1LayerParameter,
};
use matfusion_segment::nets::vgg::{conv_names, BLOCKS};
use matfusion_segment::{Architecture, Network};

/// `n` values uniform in [−scale/2, scale/2).
fn random(seed: u64, n: usize, scale: f32) -> Vec<f32> {
    matfusion_crf::testing::uniform_f32(seed, n).into_iter().map(|v| (v - 0.5) * scale).collect()
}

fn layer(name: &str, kind: &str, weight: BlobProto, bias: BlobProto) -> LayerParameter {
    LayerParameter { name: Some(name.into()), r#type: Some(kind.into()), blobs: vec![weight, bias] }
}

/// VGG-16 (conv1_1 … fc8 with 23 outputs) as MINC publishes it, fc6 in the legacy V1 list with a 4-D legacy shape.
fn vgg16_caffemodel() -> NetParameter {
    let mut net = NetParameter { name: Some("VGG_ILSVRC_16_layers".into()), ..Default::default() };
    let mut in_ch = 3;
    let mut names = conv_names().into_iter();
    for &(n, out) in &BLOCKS {
        for _ in 0..n {
            let name = names.next().unwrap();
            let seed = net.layer.len() as u64 + 1;
            let weight = BlobProto::new(&[out, in_ch, 3, 3], random(seed, out * in_ch * 9, 0.1));
            net.layer.push(layer(&name, "Convolution", weight, BlobProto::new(&[out], random(seed + 100, out, 0.1))));
            in_ch = out;
        }
    }
    let fc6 = BlobProto {
        num: Some(1),
        channels: Some(1),
        height: Some(4096),
        width: Some(512 * 49),
        data: random(20, 4096 * 512 * 49, 0.02),
        ..Default::default()
    };
    let fc6_bias = BlobProto { width: Some(4096), data: random(21, 4096, 0.1), ..Default::default() };
    net.layers.push(V1LayerParameter { name: Some("fc6".into()), blobs: vec![fc6, fc6_bias] });
    let fc7 = BlobProto::new(&[4096, 4096], random(22, 4096 * 4096, 0.02));
    net.layer.push(layer("fc7", "InnerProduct", fc7, BlobProto::new(&[4096], random(23, 4096, 0.1))));
    let fc8 = BlobProto::new(&[23, 4096], random(24, 23 * 4096, 0.02));
    net.layer.push(layer("fc8", "InnerProduct", fc8, BlobProto::new(&[23], random(25, 23, 0.1))));
    net
}

fn values(t: Tensor<4>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().unwrap()
}

#[test]
fn a_vgg16_caffemodel_fills_an_fcn_and_fc6_computes_what_the_fully_connected_layer_did() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("minc-vgg16.caffemodel");
    let written = vgg16_caffemodel();
    write_caffemodel(&path, &written).unwrap();
    let layers = read_caffemodel(&path).unwrap();
    assert_eq!(layers.len(), 16);
    assert_eq!(layers["fc6"][0].shape, vec![1, 1, 4096, 512 * 49]);

    let device = Device::flex();
    let Network::Vgg(mut fcn) = Network::new(Architecture::Fcn32s, 23, &device) else { unreachable!() };
    let import = load_caffe_vgg_fcn(&mut fcn, &layers).unwrap();
    assert_eq!(import.loaded.len(), 16);
    assert_eq!(import.classifier.as_deref(), Some("fc8"));
    let conv1 = fcn.backbone.convs[0].weight.val().into_data().try_to_vec::<f32>().unwrap();
    assert_eq!(conv1, written.layer[0].blobs[0].data);
    let conv5_3_bias = fcn.backbone.convs[12].bias.as_ref().unwrap().val().into_data().try_to_vec::<f32>().unwrap();
    assert_eq!(conv5_3_bias, written.layer[12].blobs[1].data);

    // fc6 as a 7×7 convolution over a 512×7×7 input = the inner product over the channel-major flattened input.
    let input = random(30, 512 * 49, 2.0);
    let x = Tensor::<4>::from_data(TensorData::new(input.clone(), [1, 512, 7, 7]), &device);
    let conv_out = values(fcn.fc6.forward(x));
    assert_eq!(conv_out.len(), 4096);
    let (w, b) = (&written.layers[0].blobs[0].data, &written.layers[0].blobs[1].data);
    for o in (0..4096).step_by(97) {
        let dot: f64 = (0..512 * 49).map(|k| w[o * 512 * 49 + k] as f64 * input[k] as f64).sum::<f64>() + b[o] as f64;
        assert!((conv_out[o] as f64 - dot).abs() < 1e-3 * (1.0 + dot.abs()), "output {o}: {} vs {dot}", conv_out[o]);
    }
    // fc8 became the stride-32 class scores: a 1×1 convolution with fc8's matrix.
    let h = random(31, 4096, 1.0);
    let scores =
        values(fcn.head.score_fr.forward(Tensor::<4>::from_data(TensorData::new(h.clone(), [1, 4096, 1, 1]), &device)));
    let fc8 = written.layer.last().unwrap();
    let (w8, b8) = (&fc8.blobs[0].data, &fc8.blobs[1].data);
    for c in 0..23 {
        let dot: f64 = (0..4096).map(|k| w8[c * 4096 + k] as f64 * h[k] as f64).sum::<f64>() + b8[c] as f64;
        assert!((scores[c] as f64 - dot).abs() < 1e-4 * (1.0 + dot.abs()), "class {c}");
    }
}

#[test]
fn broken_caffemodels_name_the_file_or_the_layer() {
    let dir = tempfile::tempdir().unwrap();
    let small = NetParameter {
        layer: vec![layer(
            "conv1_1",
            "Convolution",
            BlobProto::new(&[64, 3, 3, 3], random(1, 64 * 27, 0.1)),
            BlobProto::new(&[64], vec![0.0; 64]),
        )],
        ..Default::default()
    };
    let good = dir.path().join("small.caffemodel");
    write_caffemodel(&good, &small).unwrap();
    let bytes = std::fs::read(&good).unwrap();
    let cases: Vec<(&str, Vec<u8>)> = vec![
        ("truncated.caffemodel", bytes[..bytes.len() / 2].to_vec()),
        ("garbage.caffemodel", vec![0xff; 1000]),
        ("empty.caffemodel", Vec::new()),
    ];
    for (name, data) in cases {
        let path = dir.path().join(name);
        std::fs::write(&path, data).unwrap();
        let err = read_caffemodel(&path).unwrap_err().to_string();
        assert!(err.contains(name) && !err.contains('\n'), "{err}");
    }
    let mut wrong_count = small.clone();
    wrong_count.layer[0].blobs[0].data.pop();
    let path = dir.path().join("wrong_count.caffemodel");
    write_caffemodel(&path, &wrong_count).unwrap();
    let err = read_caffemodel(&path).unwrap_err().to_string();
    assert!(err.contains("wrong_count.caffemodel") && err.contains("conv1_1") && err.contains("1727"), "{err}");

    // A net without VGG-16's layers, or with a layer of the wrong shape, is refused by name.
    let device = Device::flex();
    let Network::Vgg(mut fcn) = Network::new(Architecture::Fcn32s, 23, &device) else { unreachable!() };
    let err = load_caffe_vgg_fcn(&mut fcn, &read_caffemodel(&good).unwrap()).unwrap_err().to_string();
    assert!(err.contains("conv1_2 missing"), "{err}");
    let mut layers: HashMap<_, _> = read_caffemodel(&good).unwrap();
    // Same number of values, another layout: 32 outputs of 54 inputs.
    layers.get_mut("conv1_1").unwrap()[0].shape = vec![32, 54];
    let err = load_caffe_vgg_fcn(&mut fcn, &layers).unwrap_err().to_string();
    assert!(err.contains("conv1_1") && err.contains("do not fit"), "{err}");
}
