//! Projective TSDF integration of one depth frame (Curless & Levoy 1996 with voxel hashing): allocate the blocks
//! the truncation band of every depth ray passes through, then update every voxel of those blocks by projecting it
//! into the image.

use nalgebra::{Point3, Vector3};
use rayon::prelude::*;

use matfusion_core::{DepthImage, Error, Image, PinholeCamera, Pose, Result};

use crate::config::MapConfig;
use crate::grid::{BlockCoord, VoxelGrid, BLOCK_SIDE, TSDF_ONE, WEIGHT_ONE};

/// One depth frame with what integration needs; the images must be undistorted (an ideal pinhole).
#[derive(Debug, Clone, Copy)]
pub struct DepthView<'a> {
    /// Depth along the optical axis as the sensor gives it (u16 with a scale, 0 = no measurement): half the
    /// memory traffic of metres in f32, which matters because integration gathers depth at random positions.
    pub depth: &'a DepthImage,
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
        if self.depth.width() != w || self.depth.height() != h {
            return Err(Error::Invalid(format!(
                "{what}: depth is {}x{}, camera {w}x{h}",
                self.depth.width(),
                self.depth.height()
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

/// The valid depth at pixel (`x`, `y`) within the configured range, metres.
#[inline]
fn depth_at(raw: &[u16], metres_per_unit: f32, width: usize, x: usize, y: usize, config: &MapConfig) -> Option<f32> {
    let d = raw[y * width + x] as f32 * metres_per_unit;
    (d > config.min_depth && d < config.max_depth).then_some(d)
}

/// Pixel stride for allocation: neighbouring samples stay within half a block at the far limit.
fn allocation_stride(config: &MapConfig, camera: &PinholeCamera) -> usize {
    if config.allocation_stride > 0 {
        return config.allocation_stride as usize;
    }
    let footprint = config.max_depth as f64 / camera.fx.min(camera.fy);
    let half_block = 0.5 * BLOCK_SIDE as f64 * config.voxel_size as f64;
    ((half_block / footprint).floor() as usize).clamp(1, 8)
}

/// Packs block coordinates (each within ±2²⁰) into one integer, so allocation can sort and deduplicate instead of
/// hashing every sample.
#[inline]
fn pack(b: BlockCoord) -> u64 {
    const OFFSET: i64 = 1 << 20;
    let c = b.map(|v| ((v as i64 + OFFSET) as u64) & 0x1F_FFFF);
    c[0] | c[1] << 21 | c[2] << 42
}

#[inline]
fn unpack(key: u64) -> BlockCoord {
    const OFFSET: i64 = 1 << 20;
    [0, 21, 42].map(|shift| (((key >> shift) & 0x1F_FFFF) as i64 - OFFSET) as i32)
}

/// Blocks crossed by the truncation band of the view's depth rays.
fn band_blocks(view: &DepthView, config: &MapConfig) -> Vec<BlockCoord> {
    let (w, h) = (view.camera.width as usize, view.camera.height as usize);
    let (depth, metres_per_unit) = (view.depth.raw.data(), 1.0 / view.depth.scale);
    let stride = allocation_stride(config, view.camera);
    let block_size = BLOCK_SIDE as f32 * config.voxel_size;
    let tau = config.truncation();
    // Samples along the band, at most half a block apart.
    let steps = ((2.0 * tau / (0.5 * block_size)).ceil() as usize).max(1);
    let cam = view.camera;
    let pose = view.world_from_camera.cast::<f32>();
    let rotation = pose.rotation.to_rotation_matrix();
    let origin = pose.translation.vector;
    let rows: Vec<usize> = (0..h).step_by(stride).collect();
    let mut keys: Vec<u64> = rows
        .par_iter()
        .flat_map_iter(|&y| {
            let mut keys = Vec::new();
            for x in (0..w).step_by(stride) {
                let Some(d) = depth_at(depth, metres_per_unit, w, x, y, config) else { continue };
                let ray = rotation
                    * Vector3::new(((x as f64 - cam.cx) / cam.fx) as f32, ((y as f64 - cam.cy) / cam.fy) as f32, 1.0);
                for s in 0..=steps {
                    let z = d - tau + 2.0 * tau * s as f32 / steps as f32;
                    if z <= 0.0 {
                        continue;
                    }
                    let p = origin + ray * z;
                    let key = pack([
                        (p.x / block_size).floor() as i32,
                        (p.y / block_size).floor() as i32,
                        (p.z / block_size).floor() as i32,
                    ]);
                    // Neighbouring samples mostly fall in the same block.
                    if keys.last() != Some(&key) {
                        keys.push(key);
                    }
                }
            }
            keys
        })
        .collect();
    keys.par_sort_unstable();
    keys.dedup();
    keys.into_iter().map(unpack).collect()
}

/// [`depth_weight`] in fixed-point units, computed per voxel (arithmetic vectorises; a table lookup would be
/// one more gather).
struct NoiseWeight {
    enabled: bool,
}

impl NoiseWeight {
    fn new(config: &MapConfig) -> Self {
        NoiseWeight { enabled: config.depth_weighting }
    }

    #[inline]
    fn weight(&self, d: f32) -> f32 {
        (depth_weight(d, self.enabled) * WEIGHT_ONE).round_ties_even()
    }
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
    let (depth, metres_per_unit) = (view.depth.raw.data(), 1.0 / view.depth.scale);
    let colour = view.colour.data();
    // Camera-frame step of one voxel along each world axis: voxel positions are updated incrementally.
    let step = [rotation * Vector3::x() * vs, rotation * Vector3::y() * vs, rotation * Vector3::z() * vs];

    let noise = NoiseWeight::new(config);
    let (w_f, h_f, w_i) = (w as f32, h as f32, w as i32);
    let inv_tau = 1.0 / tau;
    const ROW: usize = BLOCK_SIDE as usize;
    let (blocks, block_coords) = grid.arena_mut();
    // The touched blocks gathered first: they cluster in the arena, and splitting the whole arena by index would
    // give one thread most of the work.
    let mut work: Vec<(&mut Box<crate::grid::Block>, &BlockCoord)> =
        blocks.iter_mut().zip(block_coords).enumerate().filter(|(i, _)| mask[*i]).map(|(_, pair)| pair).collect();
    let updated: usize = work
        .par_iter_mut()
        .with_min_len(8)
        .map(|(block, b)| {
            let origin = Point3::new(
                (b[0] * BLOCK_SIDE) as f32 + 0.5,
                (b[1] * BLOCK_SIDE) as f32 + 0.5,
                (b[2] * BLOCK_SIDE) as f32 + 0.5,
            ) * vs;
            let origin_camera = camera_from_world * origin;
            let mut updated = 0;
            // A row of 8 voxels along x at a time: projection in fixed-size arrays (vectorised), then the
            // data-dependent update per voxel.
            let mut pixel = [0i32; BLOCK_SIDE as usize];
            let mut inside = [false; BLOCK_SIDE as usize];
            let mut z_of = [0.0f32; BLOCK_SIDE as usize];
            for lz in 0..BLOCK_SIDE {
                for ly in 0..BLOCK_SIDE {
                    let row = origin_camera.coords + step[1] * ly as f32 + step[2] * lz as f32;
                    for lx in 0..BLOCK_SIDE as usize {
                        let p = row + step[0] * lx as f32;
                        let inv_z = 1.0 / p.z;
                        let u = (fx * p.x * inv_z + cx + 0.5).floor();
                        let v = (fy * p.y * inv_z + cy + 0.5).floor();
                        inside[lx] = p.z > config.min_depth && u >= 0.0 && v >= 0.0 && u < w_f && v < h_f;
                        // Through i32: f32 → i32 conversion vectorises, f32 → usize does not.
                        pixel[lx] = if inside[lx] { v as i32 * w_i + u as i32 } else { 0 };
                        z_of[lx] = p.z;
                    }
                    let base = (ly * BLOCK_SIDE + lz * BLOCK_SIDE * BLOCK_SIDE) as usize;
                    // Gathers first (scalar), then the update of the whole row as fixed-size lane loops without
                    // branches, which the compiler vectorises; a voxel that is not observed gets weight 0 and its
                    // stored values are rewritten unchanged.
                    let mut d = [0.0f32; ROW];
                    let mut rgb = [[0.0f32; ROW]; 3];
                    for lx in 0..ROW {
                        // Nearest pixel: interpolating depth across a discontinuity would invent surfaces.
                        let at = pixel[lx] as usize;
                        d[lx] = depth[at] as f32 * metres_per_unit;
                        let c = &colour[at * 3..at * 3 + 3];
                        for k in 0..3 {
                            rgb[k][lx] = c[k] as f32;
                        }
                    }
                    let mut w_obs = [0.0f32; ROW];
                    let mut t = [0.0f32; ROW];
                    let mut any = false;
                    for lx in 0..ROW {
                        let sdf = d[lx] - z_of[lx];
                        let observed =
                            inside[lx] && d[lx] > config.min_depth && d[lx] < config.max_depth && sdf >= -tau;
                        t[lx] = (sdf * inv_tau).min(1.0);
                        w_obs[lx] = if observed { noise.weight(d[lx]) * sign } else { 0.0 };
                        any |= observed;
                        updated += observed as usize;
                    }
                    if !any {
                        continue;
                    }
                    let weight = &mut block.weight[base..base + ROW];
                    let tsdf = &mut block.tsdf[base..base + ROW];
                    let stored_colour = &mut block.colour[base..base + ROW];
                    for lx in 0..ROW {
                        let w_old = weight[lx] as f32;
                        let w_sum = w_old + w_obs[lx];
                        // Nothing left (never observed, or the last observation removed): back to unobserved.
                        let empty = w_sum < 0.5;
                        let inv = 1.0 / w_sum.max(0.5);
                        let t_old = tsdf[lx] as f32 * (1.0 / TSDF_ONE);
                        let t_new = if empty { 1.0 } else { (t_old * w_old + t[lx] * w_obs[lx]) * inv };
                        tsdf[lx] = (t_new.clamp(-1.0, 1.0) * TSDF_ONE).round_ties_even() as i16;
                        weight[lx] = if empty { 0.0 } else { w_sum.min(max_weight).round_ties_even() } as u16;
                        for k in 0..3 {
                            let mixed = (stored_colour[lx][k] as f32 * w_old + rgb[k][lx] * w_obs[lx]) * inv;
                            stored_colour[lx][k] =
                                if empty { 0.0 } else { mixed.round_ties_even().clamp(0.0, 255.0) } as u8;
                        }
                    }
                }
            }
            updated
        })
        .sum();
    IntegrationStats { blocks: touched.len(), allocated, voxels_updated: updated }
}
