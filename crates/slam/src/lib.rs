//! RGB-D SLAM for matfusion, after the seed paper's RGBDSLAMv2 (Endres et al.): ORB features + RANSAC for an initial
//! pose, dense point-to-plane ICP (optionally with a photometric term) against the current keyframe, keyframes,
//! loop closure by pose proximity and by appearance, and a sparse pose graph optimised by Levenberg–Marquardt.
//!
//! Poses follow the workspace convention: `world_from_camera`, metres, radians. The world is the first keyframe.
#![deny(missing_docs)]

pub mod error;
pub mod features;
pub mod icp;
pub mod keyframe;
pub mod matching;
pub mod place;
pub mod pose_graph;
pub mod pyramid;
pub mod ransac;
pub mod run;
pub mod system;

pub use error::SlamError;
pub use features::{FeatureExtractor, Features, OrbExtractor};
pub use pose_graph::{Edge, PoseGraph, PoseGraphConfig};
pub use run::{run_sequence, RunReport};
pub use system::{FrameOutcome, Slam, SlamConfig, SlamStats, TrackingState};
