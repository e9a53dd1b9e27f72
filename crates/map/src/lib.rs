//! The semantic 3D map of matfusion: a voxel-hashed TSDF (blocks of 8³ voxels, Nießner et al. 2013) with colour,
//! and per voxel a distribution over material classes updated by the recursive Bayesian rule of the seed paper
//! (Zhao, Sun & Stolkin 2017, eq. 4) from keyframe semantic point clouds; keyframes are kept so the map follows
//! pose-graph corrections; ray casting, marching-cubes meshing, exports and a map-level dense CRF.
//!
//! The map knows nothing about networks: it fuses [`matfusion_core::ClassProbabilities`] from any source.
#![deny(missing_docs)]

pub mod config;
pub mod crf3d;
pub mod evaluation;
pub mod export;
pub mod fuse;
mod glyphs;
pub mod grid;
pub mod integrate;
pub mod map;
pub mod mesh;
pub mod raycast;
pub mod sampler;
pub mod semantics;
pub mod store;

pub use config::{FusionConfig, FusionRule, MapConfig, ReintegrationConfig, SemanticStorage};
pub use crf3d::{regularise, MapCrfConfig};
pub use evaluation::{MapEvaluation, MapScores, ScoredFrame};
pub use export::{
    material_areas, surface_points, write_areas_csv, write_keyframes, write_labelled_mesh, write_legend_png,
    write_map_folder, KeyframeRecord, MapFolderSummary, MeshColouring,
};
pub use fuse::{CompactProbabilities, FusionStats, SemanticCloud};
pub use integrate::{DepthView, IntegrationStats};
pub use map::{MapKeyframe, ReintegrationStats, SemanticMap};
pub use mesh::Mesh;
pub use raycast::RaycastImages;
pub use store::{read_map, write_map};
