//! Material fusion of a labelled keyframe: its pixels are back-projected into a semantic point cloud (the seed's
//! intermediate product), the points are grouped by the voxel they fall in, and each voxel receives one Bayesian
//! factor per keyframe from the mean probabilities of its points.

use nalgebra::{Point3, Vector3};
use rayon::prelude::*;

use matfusion_core::{ClassProbabilities, Error, Result};

use crate::config::FusionConfig;
use crate::grid::{split_voxel, BlockCoord, VoxelGrid, BLOCK_VOXELS};
use crate::integrate::DepthView;
use crate::semantics::{contribution_into, BlockSemantics};

/// A keyframe's semantic point cloud in its camera frame: one point per sampled depth pixel with valid depth,
/// each with its colour and the class probabilities of the probability pixel covering it. The probabilities are
/// held once per probability pixel (`rows`) and referenced by each point (`row_of_point`): a network's output is
/// coarser than the depth image, so copying them per point would multiply 23 floats by the pixels sharing them
/// (4 at 320×240 on 640×480: a 28 MB cloud per keyframe instead of 7 MB).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SemanticCloud {
    /// Points, camera frame, metres.
    pub points_camera: Vec<[f32; 3]>,
    /// Colour of each point.
    pub colours: Vec<[u8; 3]>,
    /// Row of `rows` holding each point's class probabilities.
    pub row_of_point: Vec<u32>,
    /// Class probabilities of the probability image's pixels, pixel-major, `classes` per row.
    pub rows: Vec<f32>,
    /// Number of classes.
    pub classes: usize,
}

/// Bits of a fusion key for the probability row; the voxel in its block takes the next [`VOXEL_BITS`], the block
/// index the upper 32.
const ROW_BITS: u32 = 23;
const VOXEL_BITS: u32 = 9;
const _: () = assert!(BLOCK_VOXELS <= 1 << VOXEL_BITS && ROW_BITS + VOXEL_BITS == 32);
/// Probability images of more pixels than this cannot be keyed.
const MAX_PROBABILITY_PIXELS: usize = 1 << ROW_BITS;

impl SemanticCloud {
    /// Back-projects depth pixels of `view` (within `min_depth..max_depth`) with the class probabilities of the
    /// probability pixel covering each. Depth pixels are taken every `stride` pixels, chosen by the caller so that
    /// neighbouring points stay within a voxel of each other: sampling only one point per probability pixel would
    /// leave voxels without a distribution wherever a network's pixel is larger than a voxel (224² output on a
    /// 640×480 frame covers 1.1 cm at 2 m). Probability images of more than 2²³ pixels are an error.
    pub fn from_view(
        view: &DepthView,
        probabilities: &ClassProbabilities,
        min_depth: f32,
        max_depth: f32,
        stride: u32,
    ) -> Result<Self> {
        let (w, h) = (view.camera.width, view.camera.height);
        let classes = probabilities.classes();
        let (pw, ph) = (probabilities.width() as usize, probabilities.height() as usize);
        if pw * ph > MAX_PROBABILITY_PIXELS {
            return Err(Error::Invalid(format!("probabilities of {pw}×{ph} pixels: at most 2^23 pixels are fused")));
        }
        let cam = view.camera;
        let stride = stride.max(1) as usize;
        // Image rows in parallel, concatenated in order.
        let parts: Vec<SemanticCloud> = (0..h as usize)
            .into_par_iter()
            .step_by(stride)
            .map(|y| {
                let mut part = SemanticCloud { classes, ..Default::default() };
                for x in (0..w as usize).step_by(stride) {
                    let d = view.depth.raw.data()[y * w as usize + x] as f32 / view.depth.scale;
                    if !(d > min_depth && d < max_depth) {
                        continue;
                    }
                    let p = cam.unproject(&nalgebra::Point2::new(x as f64, y as f64), d as f64);
                    part.points_camera.push([p.x as f32, p.y as f32, p.z as f32]);
                    let c = view.colour.pixel(x as u32, y as u32);
                    part.colours.push([c[0], c[1], c[2]]);
                    let (px, py) = probabilities.pixel_for(x as u32, y as u32, w, h);
                    part.row_of_point.push((py as usize * pw + px as usize) as u32);
                }
                part
            })
            .collect();
        // Pixel-major probabilities: a point's distribution is one contiguous row instead of one value from each
        // of the class planes.
        let mut cloud = SemanticCloud {
            classes,
            rows: matfusion_crf::planar_to_interleaved(probabilities.data(), classes),
            ..Default::default()
        };
        for part in parts {
            cloud.points_camera.extend(part.points_camera);
            cloud.colours.extend(part.colours);
            cloud.row_of_point.extend(part.row_of_point);
        }
        Ok(cloud)
    }

    /// Number of points.
    pub fn len(&self) -> usize {
        self.points_camera.len()
    }

    /// Whether there are no points.
    pub fn is_empty(&self) -> bool {
        self.points_camera.is_empty()
    }

    /// Class probabilities of point `k`.
    pub fn probabilities(&self, k: usize) -> &[f32] {
        let row = self.row_of_point[k] as usize;
        &self.rows[row * self.classes..(row + 1) * self.classes]
    }
}

/// Statistics of one fusion.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct FusionStats {
    /// Points of the cloud.
    pub points: usize,
    /// Voxels that received a factor.
    pub voxels: usize,
    /// Points whose voxel lies in no allocated block (no depth was integrated there).
    pub outside: usize,
}

/// Adds (`sign` = 1) or removes (`sign` = −1) a keyframe's cloud, seen from `view.world_from_camera`.
pub fn fuse(
    grid: &mut VoxelGrid,
    config: &FusionConfig,
    voxel_size: f32,
    cloud: &SemanticCloud,
    view: &DepthView,
    sign: f32,
) -> Result<FusionStats> {
    let l = cloud.classes;
    let rows = cloud.rows.len() / l.max(1);
    if l == 0
        || cloud.rows.len() != rows * l
        || cloud.row_of_point.len() != cloud.len()
        || rows > MAX_PROBABILITY_PIXELS
    {
        return Err(Error::Invalid(format!(
            "semantic cloud: {} points with {} row references and {} probabilities for {l} classes",
            cloud.len(),
            cloud.row_of_point.len(),
            cloud.rows.len(),
        )));
    }
    if let Some(&bad) = cloud.row_of_point.iter().find(|&&r| r as usize >= rows) {
        return Err(Error::Invalid(format!("semantic cloud: row {bad} of {rows}")));
    }
    let pose = view.world_from_camera.cast::<f32>();
    // One sortable key per point: block index, voxel in the block, probability row (see `ROW_BITS`).
    // Sorted, the points of a voxel are adjacent (one factor per voxel and keyframe) and the voxels of a block too
    // (blocks are updated in parallel). Consecutive points mostly share a block: one hash lookup per block change.
    let grid_ref = &*grid;
    let chunk = 4096;
    let keyed_parts: Vec<Vec<u64>> = cloud
        .points_camera
        .par_chunks(chunk)
        .zip(cloud.row_of_point.par_chunks(chunk))
        .map(|(points, point_rows)| {
            let mut keys = Vec::with_capacity(points.len());
            let mut cached: Option<(BlockCoord, Option<u32>)> = None;
            for (p, &row) in points.iter().zip(point_rows) {
                let q = pose * Point3::from(Vector3::from(*p));
                let v = [
                    (q.x / voxel_size).floor() as i32,
                    (q.y / voxel_size).floor() as i32,
                    (q.z / voxel_size).floor() as i32,
                ];
                let (b, i) = split_voxel(v);
                let index = match cached {
                    Some((cb, index)) if cb == b => index,
                    _ => {
                        let index = grid_ref.find(&b);
                        cached = Some((b, index));
                        index
                    }
                };
                if let Some(index) = index {
                    keys.push((index as u64) << 32 | (i as u64) << ROW_BITS | row as u64);
                }
            }
            keys
        })
        .collect();
    let mut keyed: Vec<u64> = keyed_parts.concat();
    let outside = cloud.len() - keyed.len();
    keyed.par_sort_unstable();
    let block_of = |key: u64| (key >> 32) as u32;
    let voxel_of = |key: u64| ((key >> ROW_BITS) & ((1 << VOXEL_BITS) - 1)) as usize;
    // Ranges of `keyed` per block, for parallel updates of disjoint blocks.
    let mut ranges: Vec<(u32, usize, usize)> = Vec::new();
    for (n, &key) in keyed.iter().enumerate() {
        match ranges.last_mut() {
            Some(r) if r.0 == block_of(key) => r.2 = n + 1,
            _ => ranges.push((block_of(key), n, n + 1)),
        }
    }
    let mut range_of = vec![usize::MAX; grid.len()];
    ranges.iter().enumerate().for_each(|(r, &(b, _, _))| range_of[b as usize] = r);
    let (blocks, _) = grid.arena_mut();
    let storage = config.storage;
    let voxels: usize = blocks
        .par_iter_mut()
        .enumerate()
        .filter(|(b, _)| range_of[*b] != usize::MAX)
        .map(|(b, block)| {
            let (_, start, end) = ranges[range_of[b]];
            let semantics = block.semantics.get_or_insert_with(|| Box::new(BlockSemantics::new(l, storage)));
            let mut mean = vec![0.0f32; l];
            let mut factor = vec![0.0f32; l];
            let mut voxels = 0;
            let mut s = start;
            while s < end {
                let voxel = voxel_of(keyed[s]);
                let mut e = s;
                mean.iter_mut().for_each(|m| *m = 0.0);
                while e < end && voxel_of(keyed[e]) == voxel {
                    let row = (keyed[e] & ((1 << ROW_BITS) - 1)) as usize;
                    mean.iter_mut().zip(&cloud.rows[row * l..(row + 1) * l]).for_each(|(m, &p)| *m += p);
                    e += 1;
                }
                let n = (e - s) as f32;
                mean.iter_mut().for_each(|m| *m /= n);
                contribution_into(&mean, config, &mut factor);
                semantics.apply(voxel, &factor, sign);
                voxels += 1;
                s = e;
            }
            voxels
        })
        .sum();
    Ok(FusionStats { points: cloud.len(), voxels, outside })
}

#[cfg(test)]
mod tests {
    use super::*;
    use matfusion_core::{DepthImage, Image, PinholeCamera, Pose};

    #[test]
    fn a_semantic_cloud_has_each_valid_pixels_point_colour_and_probabilities() {
        let (w, h, classes) = (40u32, 30u32, 5usize);
        let depth: Vec<u16> = (0..w * h).map(|i| if i % 7 == 0 { 0 } else { 2000 + (i % 13) as u16 * 50 }).collect();
        let depth = DepthImage::new(Image::from_vec(w, h, 1, depth).unwrap(), 1000.0).unwrap();
        let colour = Image::from_vec(w, h, 3, (0..w * h * 3).map(|i| (i % 251) as u8).collect()).unwrap();
        let camera = PinholeCamera::new(w, h, 30.0, 31.0, 19.5, 14.5);
        let pose = Pose::identity();
        let view = DepthView { depth: &depth, colour: &colour, camera: &camera, world_from_camera: &pose };
        // A probability image of another size (as a network's output): 13 × 9, planar.
        let (pw, ph) = (13u32, 9u32);
        let data = (0..classes * (pw * ph) as usize).map(|i| (i % 97) as f32 / 97.0).collect();
        let probabilities = ClassProbabilities::new(pw, ph, classes, data).unwrap();
        for stride in [1u32, 3] {
            let cloud = SemanticCloud::from_view(&view, &probabilities, 0.1, 10.0, stride).unwrap();
            let mut k = 0;
            for y in (0..h).step_by(stride as usize) {
                for x in (0..w).step_by(stride as usize) {
                    let d = depth.raw.data()[(y * w + x) as usize] as f32 / 1000.0;
                    if d == 0.0 {
                        continue;
                    }
                    let p = camera.unproject(&nalgebra::Point2::new(x as f64, y as f64), d as f64);
                    assert_eq!(cloud.points_camera[k], [p.x as f32, p.y as f32, p.z as f32]);
                    let c = colour.pixel(x, y);
                    assert_eq!(cloud.colours[k], [c[0], c[1], c[2]]);
                    let (px, py) = probabilities.pixel_for(x, y, w, h);
                    for class in 0..classes {
                        assert_eq!(cloud.probabilities(k)[class], probabilities.at(px, py, class));
                    }
                    k += 1;
                }
            }
            assert_eq!(cloud.len(), k, "stride {stride}");
        }
    }
}
