//! Readers and writers for matfusion: TUM RGB-D folders, ICL-NUIM / Redwood folders and `.log` trajectories,
//! ROS 2 MCAP and ROS 1 bag recordings (read and written), TUM trajectory files, PLY point clouds and meshes with material labels, label PNGs.
//!
//! Every error names the file (and line, for text files). Every writer is atomic: it writes a temporary file beside
//! the target and renames it, so a failure never leaves a half-written output.
#![deny(missing_docs)]

pub mod associate;
pub mod atomic;
pub mod bag;
pub mod camera_file;
pub mod dataset;
pub mod icl;
pub mod images;
pub mod labels;
pub mod npy;
pub mod ply;
pub mod tum;
pub mod tum_trajectory;

pub use bag::{open_recording, write_recording, RecordingConfig, RecordingDataset, RecordingFormat};
pub use dataset::{open_dataset, Dataset, DatasetConfig};
pub use icl::IclDataset;
pub use tum::TumDataset;
pub use tum_trajectory::{read_tum_trajectory, write_tum_trajectory};
