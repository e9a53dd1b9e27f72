//! Core types of matfusion: camera models, rigid transforms, RGB-D frames, images and the material taxonomy.
//!
//! This crate depends on no other matfusion crate. Conventions (see `DESIGN.md`): transforms are named `a_from_b`
//! (`world_from_camera` maps camera coordinates into the world), units are metres, radians and seconds, images are
//! row-major with channels last.
#![deny(missing_docs)]

pub mod alignment;
pub mod camera;
pub mod error;
pub mod frame;
pub mod image;
pub mod material;
pub mod memory;
pub mod probabilities;
pub mod se3;
pub mod trajectory;

pub use camera::{Distortion, PinholeCamera};
pub use error::{Error, Result};
pub use frame::{DepthImage, RgbdFrame};
pub use image::{Image, RgbImage};
pub use material::{Material, NUM_MATERIALS, UNKNOWN_LABEL};
pub use probabilities::ClassProbabilities;
pub use se3::Pose;
pub use trajectory::{StampedPose, Trajectory};
