//! Caffe `.caffemodel` files: a binary protobuf `NetParameter` whose layers carry their weights as `BlobProto`s.
//! This is the format of the published MINC models (Bell et al. 2015: VGG-16, GoogLeNet, AlexNet) and of the
//! reference FCNs (Long et al. 2015). Only the fields that hold names and weights are declared (protobuf skips the
//! rest), for both the current `layer` (tag 100) and the legacy V1 `layers` (tag 2) lists.
//!
//! [`load_caffe_vgg_fcn`] puts VGG-16 weights into an FCN: conv1_1 … conv5_3 as they are, and fc6 / fc7 of a
//! classification net turned into convolutions as the seed paper (and FCN) do — fc6's 4096 × 25088 matrix read as
//! 4096 kernels of 512 × 7 × 7 (Caffe's InnerProduct flattens its input channel-major, as a kernel is laid out), fc7
//! as 4096 1 × 1 kernels. A class-scoring layer (`score_fr`, else `fc8`) whose class count matches is loaded too.

use std::collections::HashMap;
use std::path::Path;

use burn::module::Param;
use burn::nn::conv::Conv2d;
use burn::tensor::{Tensor, TensorData};
use prost::Message;

use super::torch_legacy::{CheckpointError, HostTensor};
use crate::nets::vgg::conv_names;
use crate::nets::VggFcn;
use crate::SegmentError;

/// `caffe.BlobShape`.
#[derive(Clone, PartialEq, Message)]
pub struct BlobShape {
    /// Dimensions, outermost first.
    #[prost(int64, repeated, packed = "true", tag = "1")]
    pub dim: Vec<i64>,
}

/// `caffe.BlobProto` (weights of one parameter).
#[derive(Clone, PartialEq, Message)]
pub struct BlobProto {
    /// Legacy 4-D shape: num.
    #[prost(int32, optional, tag = "1")]
    pub num: Option<i32>,
    /// Legacy 4-D shape: channels.
    #[prost(int32, optional, tag = "2")]
    pub channels: Option<i32>,
    /// Legacy 4-D shape: height.
    #[prost(int32, optional, tag = "3")]
    pub height: Option<i32>,
    /// Legacy 4-D shape: width.
    #[prost(int32, optional, tag = "4")]
    pub width: Option<i32>,
    /// Values, row-major.
    #[prost(float, repeated, packed = "true", tag = "5")]
    pub data: Vec<f32>,
    /// The shape (current format).
    #[prost(message, optional, tag = "7")]
    pub shape: Option<BlobShape>,
    /// Values in double precision (rare).
    #[prost(double, repeated, packed = "true", tag = "8")]
    pub double_data: Vec<f64>,
}

/// `caffe.LayerParameter` (current format).
#[derive(Clone, PartialEq, Message)]
pub struct LayerParameter {
    /// Layer name (`conv1_1`, `fc6`, …).
    #[prost(string, optional, tag = "1")]
    pub name: Option<String>,
    /// Layer type (`Convolution`, `InnerProduct`, …).
    #[prost(string, optional, tag = "2")]
    pub r#type: Option<String>,
    /// Weights, then bias.
    #[prost(message, repeated, tag = "7")]
    pub blobs: Vec<BlobProto>,
}

/// `caffe.V1LayerParameter` (legacy format; its type is an enum we do not need).
#[derive(Clone, PartialEq, Message)]
pub struct V1LayerParameter {
    /// Layer name.
    #[prost(string, optional, tag = "4")]
    pub name: Option<String>,
    /// Weights, then bias.
    #[prost(message, repeated, tag = "6")]
    pub blobs: Vec<BlobProto>,
}

/// `caffe.NetParameter`.
#[derive(Clone, PartialEq, Message)]
pub struct NetParameter {
    /// Net name.
    #[prost(string, optional, tag = "1")]
    pub name: Option<String>,
    /// Legacy layers.
    #[prost(message, repeated, tag = "2")]
    pub layers: Vec<V1LayerParameter>,
    /// Layers.
    #[prost(message, repeated, tag = "100")]
    pub layer: Vec<LayerParameter>,
}

impl BlobProto {
    /// A blob of `shape` (current format).
    pub fn new(shape: &[usize], data: Vec<f32>) -> Self {
        BlobProto {
            shape: Some(BlobShape { dim: shape.iter().map(|&d| d as i64).collect() }),
            data,
            ..Default::default()
        }
    }

    /// The blob as a host tensor, moving its values (a VGG-16 caffemodel is 538 MB of them).
    fn into_host(self) -> Result<HostTensor, String> {
        let shape: Vec<usize> = match &self.shape {
            Some(s) => s
                .dim
                .iter()
                .map(|&d| usize::try_from(d).map_err(|_| format!("negative dimension {d}")))
                .collect::<Result<_, _>>()?,
            None => [self.num, self.channels, self.height, self.width]
                .iter()
                .map(|d| usize::try_from(d.unwrap_or(1)).map_err(|_| "negative legacy dimension".to_string()))
                .collect::<Result<_, _>>()?,
        };
        let values: Vec<f32> =
            if self.data.is_empty() { self.double_data.iter().map(|&v| v as f32).collect() } else { self.data };
        let expected = shape.iter().product::<usize>();
        if values.len() != expected {
            return Err(format!("shape {shape:?} needs {expected} values, the blob has {}", values.len()));
        }
        if values.iter().any(|v| !v.is_finite()) {
            return Err("non-finite weight".into());
        }
        Ok(HostTensor { shape, values })
    }
}

/// Every layer's blobs by layer name, from a `.caffemodel`.
pub fn read_caffemodel(path: &Path) -> Result<HashMap<String, Vec<HostTensor>>, CheckpointError> {
    let fail = |message: String| CheckpointError { path: path.display().to_string(), message };
    let bytes = std::fs::read(path).map_err(|e| fail(format!("cannot read: {e}")))?;
    let net = NetParameter::decode(bytes.as_slice()).map_err(|e| fail(format!("not a Caffe NetParameter: {e}")))?;
    let named =
        net.layer.into_iter().map(|l| (l.name, l.blobs)).chain(net.layers.into_iter().map(|l| (l.name, l.blobs)));
    let mut layers = HashMap::new();
    for (name, blobs) in named {
        if blobs.is_empty() {
            continue;
        }
        let name = name.unwrap_or_default();
        let tensors = blobs
            .into_iter()
            .map(BlobProto::into_host)
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| fail(format!("layer {name}: {e}")))?;
        layers.insert(name, tensors);
    }
    if layers.is_empty() {
        return Err(fail("no layer with weights (a .prototxt, or an empty net?)".into()));
    }
    Ok(layers)
}

/// Writes `net` as a `.caffemodel` (tests and tools that need one; Caffe reads it).
pub fn write_caffemodel(path: &Path, net: &NetParameter) -> std::io::Result<()> {
    std::fs::write(path, net.encode_to_vec())
}

/// Sets `conv` from a Caffe layer's [weight, bias] blobs, reshaping the weight to the kernel's shape when it holds
/// the same values in the same order (fully connected → convolution). Errors name the layer.
fn set_conv(conv: &mut Conv2d, name: &str, blobs: &[HostTensor]) -> Result<(), SegmentError> {
    let expected = conv.weight.dims().to_vec();
    let [weight, bias] = blobs else {
        return Err(SegmentError::Weights(format!("layer {name} has {} blobs, expected weight and bias", blobs.len())));
    };
    // Fully connected weights are [out, in] (or legacy [1, 1, out, in]); the kernel is [out, in_ch, kh, kw].
    let significant: Vec<usize> = weight.shape.iter().copied().skip_while(|&d| d == 1).collect();
    let fits = weight.shape == expected
        || (significant.len() == 2
            && significant[0] == expected[0]
            && significant[1] == expected[1..].iter().product::<usize>());
    if !fits {
        return Err(SegmentError::Weights(format!(
            "layer {name}: weights of shape {:?} do not fit the network's {expected:?}",
            weight.shape
        )));
    }
    if bias.values.len() != expected[0] {
        return Err(SegmentError::Weights(format!(
            "layer {name}: {} biases for {} outputs",
            bias.values.len(),
            expected[0]
        )));
    }
    let device = conv.weight.device();
    conv.weight = Param::from_tensor(Tensor::from_data(TensorData::new(weight.values.clone(), expected), &device));
    conv.bias =
        Some(Param::from_tensor(Tensor::from_data(TensorData::new(bias.values.clone(), [bias.values.len()]), &device)));
    Ok(())
}

/// What [`load_caffe_vgg_fcn`] loaded.
#[derive(Debug, Clone, PartialEq)]
pub struct CaffeImport {
    /// Layers whose weights were set, in network order.
    pub loaded: Vec<String>,
    /// The scoring layer, when one with the net's class count was found.
    pub classifier: Option<String>,
}

/// Loads VGG-16 weights from Caffe `layers` into an FCN on VGG-16: conv1_1 … conv5_3, fc6 and fc7 (required), and
/// `score_fr` or `fc8` into the stride-32 scores when its output count equals the net's classes.
pub fn load_caffe_vgg_fcn(
    net: &mut VggFcn,
    layers: &HashMap<String, Vec<HostTensor>>,
) -> Result<CaffeImport, SegmentError> {
    let get = |name: &str| {
        layers.get(name).ok_or_else(|| SegmentError::Weights(format!("layer {name} missing from the caffemodel")))
    };
    let mut loaded = Vec::new();
    for (conv, name) in net.backbone.convs.iter_mut().zip(conv_names()) {
        set_conv(conv, &name, get(&name)?)?;
        loaded.push(name);
    }
    for (conv, name) in [(&mut net.fc6, "fc6"), (&mut net.fc7, "fc7")] {
        set_conv(conv, name, get(name)?)?;
        loaded.push(name.to_string());
    }
    let classes = net.head.score_fr.weight.dims()[0];
    let classifier = ["score_fr", "fc8"].into_iter().find(|name| {
        layers
            .get(*name)
            .and_then(|b| b.first())
            .is_some_and(|w| w.shape.iter().copied().find(|&d| d != 1) == Some(classes))
    });
    if let Some(name) = classifier {
        set_conv(&mut net.head.score_fr, name, &layers[name])?;
        loaded.push(name.to_string());
    }
    Ok(CaffeImport { loaded, classifier: classifier.map(str::to_string) })
}
