//! Evaluation for matfusion: trajectory error (ATE after rigid or similarity alignment, RPE) computed as `evo`
//! computes it, and semantic segmentation scores (pixel accuracy, mean accuracy, mean IU, frequency-weighted IU)
//! from a confusion matrix, as defined by Long et al. (FCN, 2015) and reported in the seed paper's tables.
#![deny(missing_docs)]

pub mod alignment;
pub mod segmentation;
pub mod trajectory;

pub use alignment::{umeyama, Alignment};
pub use segmentation::{ConfusionMatrix, SegmentationScores};
pub use trajectory::{absolute_trajectory_error, associate, relative_pose_error, AteResult, RpeResult};
