//! Weight import: PyTorch checkpoints (the legacy pickle format of the EfficientNet-Lite0 ImageNet weights) and
//! Caffe `.caffemodel` files (the format of the published MINC and FCN models) into the networks of [`crate::nets`].

pub mod caffe;
pub mod efficientnet;
pub mod torch_legacy;
pub mod vgg_safetensors;
