//! Ray casting the map into a camera: depth, colour, material label and confidence images (for evaluation,
//! display and frame-to-model comparisons).

use nalgebra::Vector3;
use rayon::prelude::*;

use matfusion_core::{Image, PinholeCamera, Pose, UNKNOWN_LABEL};

use crate::grid::{VoxelGrid, BLOCK_SIDE};
use crate::sampler::Sampler;

/// Images rendered from the map.
#[derive(Debug, Clone, PartialEq)]
pub struct RaycastImages {
    /// Depth along the optical axis, metres; 0 where the ray hits no surface.
    pub depth: Image<f32>,
    /// Map colour at the hit.
    pub colour: Image<u8>,
    /// Material label at the hit, [`UNKNOWN_LABEL`] without a surface or a distribution.
    pub labels: Image<u8>,
    /// Probability of the label (0 where unknown).
    pub confidence: Image<f32>,
}

/// What one ray found.
#[derive(Debug, Clone, Copy)]
struct RayHit {
    depth: f32,
    colour: [u8; 3],
    label: u8,
    confidence: f32,
}

/// Casts one ray per pixel of `camera` (distortion ignored) from `world_from_camera`, between `min_depth` and
/// `max_depth` metres, and returns the first zero crossing from positive to negative signed distance.
pub fn raycast(
    grid: &VoxelGrid,
    voxel_size: f32,
    truncation: f32,
    camera: &PinholeCamera,
    world_from_camera: &Pose,
    min_depth: f32,
    max_depth: f32,
) -> RaycastImages {
    let (w, h) = (camera.width as usize, camera.height as usize);
    let pose = world_from_camera.cast::<f32>();
    let origin = pose.translation.vector;
    let hits: Vec<Option<RayHit>> = (0..h)
        .into_par_iter()
        .flat_map_iter(|y| {
            let sampler = Sampler::new(grid);
            (0..w)
                .map(|x| {
                    let ray_camera = Vector3::new(
                        ((x as f64 - camera.cx) / camera.fx) as f32,
                        ((y as f64 - camera.cy) / camera.fy) as f32,
                        1.0,
                    );
                    let direction = pose.rotation * ray_camera;
                    cast_ray(&sampler, origin, direction, voxel_size, truncation, min_depth, max_depth)
                })
                .collect::<Vec<_>>()
        })
        .collect();
    let mut depth = Image::filled(camera.width, camera.height, 1, 0.0f32);
    let mut colour = Image::filled(camera.width, camera.height, 3, 0u8);
    let mut labels = Image::filled(camera.width, camera.height, 1, UNKNOWN_LABEL);
    let mut confidence = Image::filled(camera.width, camera.height, 1, 0.0f32);
    for (i, hit) in hits.iter().enumerate() {
        let Some(hit) = hit else { continue };
        depth.data_mut()[i] = hit.depth;
        colour.data_mut()[i * 3..i * 3 + 3].copy_from_slice(&hit.colour);
        labels.data_mut()[i] = hit.label;
        confidence.data_mut()[i] = hit.confidence;
    }
    RaycastImages { depth, colour, labels, confidence }
}

/// Marches along `origin + z · direction` (z = depth along the optical axis): half-block steps through
/// unallocated space, voxel steps through unobserved voxels, and steps of 80 % of the stored distance (never less
/// than a voxel) through observed ones.
fn cast_ray(
    sampler: &Sampler,
    origin: Vector3<f32>,
    direction: Vector3<f32>,
    voxel_size: f32,
    truncation: f32,
    min_depth: f32,
    max_depth: f32,
) -> Option<RayHit> {
    let metres_per_z = direction.norm();
    let to_grid = |z: f32| -> [f32; 3] {
        let p = origin + direction * z;
        [p.x / voxel_size - 0.5, p.y / voxel_size - 0.5, p.z / voxel_size - 0.5]
    };
    let mut z = min_depth;
    let mut previous: Option<(f32, f32)> = None;
    while z < max_depth {
        let g = to_grid(z);
        let v = g.map(|c| c.round() as i32);
        let step_metres = if !sampler.allocated(v) {
            previous = None;
            0.5 * BLOCK_SIDE as f32 * voxel_size
        } else if let Some(sdf) = sampler.sdf(v) {
            if sdf < 0.0 {
                if let Some((z_prev, sdf_prev)) = previous {
                    return Some(refine(sampler, &to_grid, z_prev, sdf_prev, z, sdf));
                }
            } else {
                previous = Some((z, sdf));
            }
            (0.8 * sdf * truncation).max(voxel_size)
        } else {
            previous = None;
            voxel_size
        };
        z += step_metres / metres_per_z;
    }
    None
}

/// The zero crossing between a positive sample at `z0` and a negative one at `z1`, by linear interpolation of
/// trilinearly interpolated distances (the nearest-voxel values where the trilinear one is missing).
fn refine(sampler: &Sampler, to_grid: &impl Fn(f32) -> [f32; 3], z0: f32, s0: f32, z1: f32, s1: f32) -> RayHit {
    let s0 = sampler.sdf_trilinear(to_grid(z0)).unwrap_or(s0);
    let s1 = sampler.sdf_trilinear(to_grid(z1)).unwrap_or(s1);
    let t = if s0 > s1 { (s0 / (s0 - s1)).clamp(0.0, 1.0) } else { 0.5 };
    let depth = z0 + t * (z1 - z0);
    let g = to_grid(depth);
    let (label, confidence) = sampler.label_near(g).unwrap_or((UNKNOWN_LABEL, 0.0));
    let colour = sampler.colour_near(g).unwrap_or([0; 3]);
    RayHit { depth, colour, label, confidence }
}
