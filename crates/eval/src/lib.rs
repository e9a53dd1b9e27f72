//! Evaluation for matfusion: trajectory error (ATE after rigid or similarity alignment, RPE) computed as `evo`
//! computes it, and semantic segmentation scores (pixel accuracy, mean accuracy, mean IU, frequency-weighted IU)
//! from a confusion matrix, as defined by Long et al. (FCN, 2015) and reported in the seed paper's tables.
#![deny(missing_docs)]

pub mod segmentation;
pub mod simulated;
pub mod trajectory;

/// Umeyama alignment lives in `matfusion-core` (SLAM uses it too); re-exported here for evaluation code.
pub use matfusion_core::alignment::{self, umeyama, Alignment};
pub use segmentation::{ConfusionMatrix, SegmentationScores};
pub use trajectory::{absolute_trajectory_error, associate, relative_pose_error, AteResult, RpeResult};
