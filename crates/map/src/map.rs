//! The semantic map: TSDF geometry and per-voxel material distributions, with the keyframes it was built from so
//! that pose-graph corrections can be followed.

use std::sync::Arc;

use matfusion_core::se3::rotation_angle;
use matfusion_core::{ClassProbabilities, DepthImage, Error, Image, PinholeCamera, Pose, Result};

use crate::config::MapConfig;
use crate::fuse::{fuse, CompactProbabilities, FusionStats};
use crate::grid::VoxelGrid;
use crate::integrate::{integrate, DepthView, IntegrationStats};
use crate::mesh::{extract_mesh, Mesh};
use crate::raycast::{raycast, RaycastImages};

/// A keyframe as the map keeps it: its images, the pose it is integrated with, and its class probabilities, from
/// which its semantic point cloud is rebuilt whenever it is (re-)integrated.
#[derive(Debug, Clone)]
pub struct MapKeyframe {
    /// Caller's identifier (the tracker's keyframe id).
    pub id: usize,
    /// Depth, undistorted.
    pub depth: Arc<DepthImage>,
    /// Colour, undistorted.
    pub colour: Arc<Image<u8>>,
    /// The camera (no distortion).
    pub camera: PinholeCamera,
    /// The pose the keyframe is integrated with now.
    pub world_from_camera: Pose,
    /// Its class probabilities in 16-bit fixed point, when it was labelled. Kept instead of the point cloud (23 f32
    /// per point: 28 MB per 640×480 keyframe); the cloud is rebuilt from these same values for integration and
    /// removal, so removal stays exact.
    pub probabilities: Option<CompactProbabilities>,
}

impl MapKeyframe {
    fn view(&self) -> DepthView<'_> {
        DepthView {
            depth: &self.depth,
            colour: &self.colour,
            camera: &self.camera,
            world_from_camera: &self.world_from_camera,
        }
    }
}

/// Counts for one call of [`SemanticMap::update_poses`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ReintegrationStats {
    /// Keyframes whose pose moved beyond the thresholds and were re-integrated.
    pub reintegrated: usize,
    /// Keyframes left as they were.
    pub unchanged: usize,
}

/// Voxel-hashed TSDF with per-voxel Bayesian material fusion.
///
/// Thread safety: methods taking `&mut self` parallelise internally (rayon); `&self` methods may run concurrently.
#[derive(Debug, Clone)]
pub struct SemanticMap {
    config: MapConfig,
    grid: VoxelGrid,
    keyframes: Vec<MapKeyframe>,
    classes: usize,
    frames_integrated: usize,
}

impl SemanticMap {
    /// An empty map for `classes` material classes.
    pub fn new(config: MapConfig, classes: usize) -> Result<Self> {
        config.validate()?;
        if classes == 0 || classes > 255 {
            return Err(Error::Invalid(format!("map: {classes} classes (1–255 supported)")));
        }
        Ok(SemanticMap { config, grid: VoxelGrid::default(), keyframes: Vec::new(), classes, frames_integrated: 0 })
    }

    /// Assembles a map from parts read from disk.
    pub(crate) fn from_parts(config: MapConfig, classes: usize, grid: VoxelGrid) -> Self {
        SemanticMap { config, grid, keyframes: Vec::new(), classes, frames_integrated: 0 }
    }

    /// The configuration.
    pub fn config(&self) -> &MapConfig {
        &self.config
    }

    /// Number of classes.
    pub fn classes(&self) -> usize {
        self.classes
    }

    /// The voxel grid.
    pub fn grid(&self) -> &VoxelGrid {
        &self.grid
    }

    /// The keyframes kept for re-integration.
    pub fn keyframes(&self) -> &[MapKeyframe] {
        &self.keyframes
    }

    /// Frames integrated so far (keyframes included).
    pub fn frames_integrated(&self) -> usize {
        self.frames_integrated
    }

    /// Integrates the depth and colour of a frame that is not kept: it cannot follow later pose corrections.
    /// `what` names the frame in errors.
    pub fn integrate_frame(&mut self, view: &DepthView, what: &str) -> Result<IntegrationStats> {
        view.validate(what)?;
        self.frames_integrated += 1;
        Ok(integrate(&mut self.grid, &self.config, view, 1.0))
    }

    /// Integrates a keyframe's depth and colour and, when given, fuses its class probabilities; the keyframe is
    /// kept so that [`Self::update_poses`] can move it. Errors (sizes, classes) leave the map unchanged.
    pub fn integrate_keyframe(
        &mut self,
        id: usize,
        depth: Arc<DepthImage>,
        colour: Arc<Image<u8>>,
        camera: PinholeCamera,
        world_from_camera: Pose,
        probabilities: Option<&ClassProbabilities>,
    ) -> Result<(IntegrationStats, FusionStats)> {
        let what = format!("keyframe {id}");
        let compact = probabilities.map(CompactProbabilities::new);
        let keyframe = MapKeyframe { id, depth, colour, camera, world_from_camera, probabilities: compact };
        keyframe.view().validate(&what)?;
        if let Some(p) = probabilities {
            if p.classes() != self.classes {
                return Err(Error::Invalid(format!("{what}: {} classes, the map has {}", p.classes(), self.classes)));
            }
        }
        if self.keyframes.iter().any(|k| k.id == id) {
            return Err(Error::Invalid(format!("{what}: already in the map")));
        }
        let stats = self.apply_keyframe(&keyframe, 1.0)?;
        self.keyframes.push(keyframe);
        self.frames_integrated += 1;
        Ok(stats)
    }

    fn apply_keyframe(&mut self, keyframe: &MapKeyframe, sign: f32) -> Result<(IntegrationStats, FusionStats)> {
        apply_keyframe(&mut self.grid, &self.config, keyframe, sign)
    }

    /// Moves keyframes to corrected poses (`corrected(id)` returns the new pose, or `None` to keep it): each
    /// keyframe whose pose changed beyond the thresholds is removed with its old pose and integrated again with
    /// the new one, so the work is bounded by how much of the map moved.
    pub fn update_poses(&mut self, corrected: impl Fn(usize) -> Option<Pose>) -> Result<ReintegrationStats> {
        let mut stats = ReintegrationStats::default();
        let thresholds = &self.config.reintegration;
        for keyframe in self.keyframes.iter_mut() {
            let Some(new_pose) = corrected(keyframe.id) else {
                stats.unchanged += 1;
                continue;
            };
            let delta = keyframe.world_from_camera.inverse() * new_pose;
            let moved = delta.translation.vector.norm() > thresholds.translation_m
                || rotation_angle(&delta).to_degrees() > thresholds.rotation_deg;
            if !moved {
                stats.unchanged += 1;
                continue;
            }
            apply_keyframe(&mut self.grid, &self.config, keyframe, -1.0)?;
            keyframe.world_from_camera = new_pose;
            apply_keyframe(&mut self.grid, &self.config, keyframe, 1.0)?;
            stats.reintegrated += 1;
        }
        Ok(stats)
    }

    /// Renders the map from `world_from_camera`.
    pub fn raycast(&self, camera: &PinholeCamera, world_from_camera: &Pose) -> RaycastImages {
        raycast(
            &self.grid,
            self.config.voxel_size,
            self.config.truncation(),
            camera,
            world_from_camera,
            self.config.min_depth,
            self.config.max_depth,
        )
    }

    /// The surface as a triangle mesh (marching cubes).
    pub fn mesh(&self) -> Mesh {
        extract_mesh(&self.grid, self.config.voxel_size)
    }

    /// Bytes held by the voxel grid (geometry, semantics, hash index); keyframe images not included.
    pub fn grid_bytes(&self) -> usize {
        self.grid.heap_bytes()
    }

    /// Mutable grid, for map-level regularisers.
    pub(crate) fn grid_mut(&mut self) -> &mut VoxelGrid {
        &mut self.grid
    }
}

/// Adds (`sign` = 1) or removes (`sign` = −1) a keyframe's geometry and semantics.
fn apply_keyframe(
    grid: &mut VoxelGrid,
    config: &MapConfig,
    keyframe: &MapKeyframe,
    sign: f32,
) -> Result<(IntegrationStats, FusionStats)> {
    let view = keyframe.view();
    let geometry = integrate(grid, config, &view, sign);
    let fusion = match &keyframe.probabilities {
        Some(compact) => fuse(grid, config, &view, compact, sign)?,
        None => FusionStats::default(),
    };
    Ok((geometry, fusion))
}
