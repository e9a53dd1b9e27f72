//! Weight import: PyTorch checkpoints (the legacy pickle format of the EfficientNet-Lite0 ImageNet weights) into
//! the networks of [`crate::nets`].

pub mod efficientnet;
pub mod torch_legacy;
