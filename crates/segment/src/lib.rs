//! Material segmentation for matfusion on burn 0.22: FCN-32s/16s/8s on VGG-16 and a light FCN on
//! EfficientNet-Lite0 ([`nets`]), the CRF-RNN layer (mean-field CRF inference as network layers, trained end to
//! end) over the permutohedral lattice of `matfusion-crf`, weight import ([`import`]).
#![deny(missing_docs)]

pub mod crf_rnn;
pub mod crf_rnn_host;
pub mod data;
pub mod device;
pub mod import;
pub mod model;
pub mod nets;
pub mod train;

pub use crf_rnn::{crf_rnn, CrfRnn, CrfRnnBackend};
pub use crf_rnn_host::CrfRnnConfig;
pub use device::ComputeDevice;
pub use model::{ModelCard, SegmentationModel, SegmentationNet};
pub use nets::{Architecture, InputNormalisation, Network};

/// Errors of the segmentation crate.
#[derive(Debug, thiserror::Error)]
pub enum SegmentError {
    /// Tensor shapes that do not fit together.
    #[error("{0}")]
    Shape(String),
    /// The dense CRF refused its input.
    #[error(transparent)]
    Crf(#[from] matfusion_crf::CrfError),
    /// A weight file that does not fit the network.
    #[error("{0}")]
    Weights(String),
    /// Training or validation data that cannot be used.
    #[error("{0}")]
    Data(String),
    /// A compute device that this build or this machine cannot use.
    #[error("{0}")]
    Device(String),
    /// A checkpoint that could not be parsed.
    #[error(transparent)]
    Checkpoint(#[from] import::torch_legacy::CheckpointError),
}
