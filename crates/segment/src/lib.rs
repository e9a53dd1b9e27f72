//! Material segmentation for matfusion on burn 0.22: the CRF-RNN layer (mean-field CRF inference as network
//! layers, trained end to end) over the permutohedral lattice of `matfusion-crf`. The FCN networks, weight import
//! and training come with their issue.
#![deny(missing_docs)]

pub mod crf_rnn;
pub mod crf_rnn_host;

pub use crf_rnn::{crf_rnn, CrfRnn, CrfRnnBackend};
pub use crf_rnn_host::CrfRnnConfig;

/// Errors of the segmentation crate.
#[derive(Debug, thiserror::Error)]
pub enum SegmentError {
    /// Tensor shapes that do not fit together.
    #[error("{0}")]
    Shape(String),
    /// The dense CRF refused its input.
    #[error(transparent)]
    Crf(#[from] matfusion_crf::CrfError),
}
