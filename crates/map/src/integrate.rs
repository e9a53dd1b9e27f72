//! Projective TSDF integration of one depth frame (Curless & Levoy 1996 with voxel hashing): allocate the blocks
//! the truncation band of every depth ray passes through, then update every voxel of those blocks by projecting it
//! into the image.

use std::collections::HashSet;

use nalgebra::{Point3, Vector3};
use rayon::prelude::*;

use matfusion_core::{Error, Image, PinholeCamera, Pose, Result};

use crate::config::MapConfig;
use crate::grid::{local_coords, BlockCoord, CoordHasher, VoxelGrid, BLOCK_SIDE, BLOCK_VOXELS, TSDF_ONE, WEIGHT_ONE};

/// One depth frame with what integration needs; the images must be undistorted (an ideal pinhole).
#[derive(Debug, Clone, Copy)]
pub struct DepthView<'a> {
    /// Depth along the optical axis, metres (0 or non-finite = no measurement).
    pub depth: &'a Image<f32>,
    /// 8-bit RGB colour registered to the depth.
    pub colour: &'a Image<u8>,
    /// The camera (distortion must be zero).
    pub camera: &'a PinholeCamera,
    /// Pose of the camera.
    pub world_from_camera: &'a Pose,
}

impl DepthView<'_> {
    /// Checks sizes and the camera model; `what` names the frame in the error.
    pub fn validate(&self, what: &str) -> Result<()> {
        let (w, h) = (self.camera.width, self.camera.height);
        if self.depth.width() != w || self.depth.height() != h || self.depth.channels() != 1 {
            return Err(Error::Invalid(format!(
                "{what}: depth is {}x{}x{}, camera {w}x{h}",
                self.depth.width(),
                self.depth.height(),
                self.depth.channels()
            )));
        }
        if self.colour.width() != w || self.colour.height() != h || self.colour.channels() != 3 {
            return Err(Error::Invalid(format!(
                "{what}: colour is {}x{}x{}, camera {w}x{h}x3",
                self.colour.width(),
                self.colour.height(),
                self.colour.channels()
            )));
        }
        if !self.camera.distortion.is_zero() {
            return Err(Error::Invalid(format!("{what}: the map integrates undistorted images only")));
        }
        if !self.world_from_camera.translation.vector.iter().all(|v| v.is_finite())
            || !self.world_from_camera.rotation.coords.iter().all(|v| v.is_finite())
        {
            return Err(Error::Invalid(format!("{what}: pose is not finite")));
        }
        Ok(())
    }
}

/// What one integration touched.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct IntegrationStats {
    /// Blocks in the truncation band of this frame.
    pub blocks: usize,
    /// Blocks newly allocated by this frame.
    pub allocated: usize,
    /// Voxels whose value changed.
    pub voxels_updated: usize,
}

/// Relative weight of a measurement at depth `z`: inverse variance of the Kinect noise model relative to 1 m.
#[inline]
pub fn depth_weight(z: f32, weighting: bool) -> f32 {
    if !weighting {
        return 1.0;
    }
    let sigma = |z: f32| 0.0012 + 0.0019 * (z - 0.4) * (z - 0.4);
    let w = sigma(1.0) / sigma(z);
    (w * w).clamp(1.0 / WEIGHT_ONE, 1.0)
}

/// The valid depth at pixel (`x`, `y`) within the configured range.
#[inline]
fn depth_at(depth: &[f32], width: usize, x: usize, y: usize, config: &MapConfig) -> Option<f32> {
    let d = depth[y * width + x];
    (d.is_finite() && d > config.min_depth && d < config.max_depth).then_some(d)
}

/// Pixel stride for allocation: neighbouring samples stay within half a block at the far limit.
fn allocation_stride(config: &MapConfig, camera: &PinholeCamera) -> usize {
    if config.allocation_stride > 0 {
        return config.allocation_stride as usize;
    }
    let footprint = config.max_depth as f64 / camera.fx.min(camera.fy);
    let half_block = 0.5 * BLOCK_SIDE as f64 * config.voxel_size as f64;
    ((half_block / footprint).floor() as usize).clamp(1, 4)
}

/// Blocks crossed by the truncation band of the view's depth rays.
fn band_blocks(view: &DepthView, config: &MapConfig) -> Vec<BlockCoord> {
    let (w, h) = (view.camera.width as usize, view.camera.height as usize);
    let depth = view.depth.data();
    let stride = allocation_stride(config, view.camera);
    let block_size = BLOCK_SIDE as f32 * config.voxel_size;
    let tau = config.truncation();
    // Samples along the band, at most half a block apart.
    let steps = ((2.0 * tau / (0.5 * block_size)).ceil() as usize).max(1);
    let cam = view.camera;
    let pose = view.world_from_camera.cast::<f32>();
    let rows: Vec<usize> = (0..h).step_by(stride).collect();
    let set = rows
        .par_iter()
        .fold(HashSet::<BlockCoord, std::hash::BuildHasherDefault<CoordHasher>>::default, |mut set, &y| {
            for x in (0..w).step_by(stride) {
                let Some(d) = depth_at(depth, w, x, y, config) else { continue };
                let ray =
                    Vector3::new(((x as f64 - cam.cx) / cam.fx) as f32, ((y as f64 - cam.cy) / cam.fy) as f32, 1.0);
                for s in 0..=steps {
                    let z = d - tau + 2.0 * tau * s as f32 / steps as f32;
                    if z <= 0.0 {
                        continue;
                    }
                    let p = pose * Point3::from(ray * z);
                    set.insert([
                        (p.x / block_size).floor() as i32,
                        (p.y / block_size).floor() as i32,
                        (p.z / block_size).floor() as i32,
                    ]);
                }
            }
            set
        })
        .reduce(HashSet::default, |mut a, b| {
            a.extend(b);
            a
        });
    set.into_iter().collect()
}

/// Integrates (`sign` = 1) or removes (`sign` = −1, the exact inverse while no weight is capped) one view.
/// Removal allocates nothing.
pub fn integrate(grid: &mut VoxelGrid, config: &MapConfig, view: &DepthView, sign: f32) -> IntegrationStats {
    let coords = band_blocks(view, config);
    let before = grid.len();
    let mut touched: Vec<u32> = if sign > 0.0 {
        coords.iter().map(|&b| grid.get_or_insert(b)).collect()
    } else {
        coords.iter().filter_map(|b| grid.find(b)).collect()
    };
    touched.sort_unstable();
    let allocated = grid.len() - before;
    let mut mask = vec![false; grid.len()];
    touched.iter().for_each(|&i| mask[i as usize] = true);

    let (w, h) = (view.camera.width as usize, view.camera.height as usize);
    let cam = view.camera;
    let (fx, fy, cx, cy) = (cam.fx as f32, cam.fy as f32, cam.cx as f32, cam.cy as f32);
    let camera_from_world = view.world_from_camera.inverse().cast::<f32>();
    let rotation = camera_from_world.rotation.to_rotation_matrix();
    let vs = config.voxel_size;
    let tau = config.truncation();
    let max_weight = config.max_weight * WEIGHT_ONE;
    let depth = view.depth.data();
    let colour = view.colour.data();
    // Camera-frame step of one voxel along each world axis: voxel positions are updated incrementally.
    let step = [rotation * Vector3::x() * vs, rotation * Vector3::y() * vs, rotation * Vector3::z() * vs];

    let (blocks, block_coords) = grid.arena_mut();
    let updated: usize = blocks
        .par_iter_mut()
        .zip(block_coords.par_iter())
        .enumerate()
        .filter(|(i, _)| mask[*i])
        .map(|(_, (block, b))| {
            let origin = Point3::new(
                (b[0] * BLOCK_SIDE) as f32 + 0.5,
                (b[1] * BLOCK_SIDE) as f32 + 0.5,
                (b[2] * BLOCK_SIDE) as f32 + 0.5,
            ) * vs;
            let origin_camera = camera_from_world * origin;
            let mut updated = 0;
            for i in 0..BLOCK_VOXELS {
                let l = local_coords(i);
                let p = origin_camera.coords + step[0] * l[0] as f32 + step[1] * l[1] as f32 + step[2] * l[2] as f32;
                if p.z <= config.min_depth {
                    continue;
                }
                let u = fx * p.x / p.z + cx;
                let v = fy * p.y / p.z + cy;
                // Nearest pixel: interpolating depth across a discontinuity would invent surfaces.
                let (px, py) = ((u + 0.5).floor(), (v + 0.5).floor());
                if px < 0.0 || py < 0.0 || px >= w as f32 || py >= h as f32 {
                    continue;
                }
                let (px, py) = (px as usize, py as usize);
                let Some(d) = depth_at(depth, w, px, py, config) else { continue };
                let sdf = d - p.z;
                if sdf < -tau {
                    continue;
                }
                let t = (sdf / tau).min(1.0);
                let w_obs = (depth_weight(d, config.depth_weighting) * WEIGHT_ONE).round() * sign;
                let w_old = block.weight[i] as f32;
                let w_new = (w_old + w_obs).min(max_weight);
                if w_new < 0.5 {
                    if block.weight[i] != 0 {
                        updated += 1;
                    }
                    block.weight[i] = 0;
                    block.tsdf[i] = TSDF_ONE as i16;
                    continue;
                }
                let t_old = block.tsdf[i] as f32 / TSDF_ONE;
                let t_new = (t_old * w_old + t * w_obs) / (w_old + w_obs);
                block.tsdf[i] = (t_new.clamp(-1.0, 1.0) * TSDF_ONE).round() as i16;
                block.weight[i] = w_new.round() as u16;
                let c = &colour[(py * w + px) * 3..(py * w + px) * 3 + 3];
                for (k, &ck) in c.iter().enumerate() {
                    let mixed = (block.colour[i][k] as f32 * w_old + ck as f32 * w_obs) / (w_old + w_obs);
                    block.colour[i][k] = mixed.round().clamp(0.0, 255.0) as u8;
                }
                updated += 1;
            }
            updated
        })
        .sum();
    IntegrationStats { blocks: touched.len(), allocated, voxels_updated: updated }
}
