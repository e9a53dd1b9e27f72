//! Material fusion of a labelled keyframe: its pixels are back-projected into a semantic point cloud (the seed's
//! intermediate product), the points are grouped by the voxel they fall in, and each voxel receives one Bayesian
//! factor per keyframe from the mean probabilities of its points.
//!
//! Fusion does not materialise the cloud: each back-projected point becomes one 64-bit key (block, voxel,
//! probability row) on the fly, and the keys are grouped by block with a counting pass. [`SemanticCloud`] gives
//! the same points as a value, for export and inspection (a test checks that fusion equals its points grouped by
//! voxel).

use nalgebra::{Point2, Point3, Vector3};
use rayon::prelude::*;

use matfusion_core::{ClassProbabilities, Error, PinholeCamera, Result};

use crate::config::MapConfig;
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

/// Fixed-point unit of [`CompactProbabilities`].
const PROBABILITY_ONE: f32 = 65535.0;

/// Class probabilities in 16-bit fixed point (resolution 1/65535), pixel-major: a map keeps these per labelled
/// keyframe instead of its point cloud (23 f32 per point: 28 MB per 640×480 keyframe), and fusion sums a voxel's
/// rows in integers, so adding and removing a keyframe apply exactly the same factors.
#[derive(Debug, Clone, PartialEq)]
pub struct CompactProbabilities {
    width: u32,
    height: u32,
    classes: usize,
    rows: Vec<u16>,
}

impl CompactProbabilities {
    /// Quantises `p`.
    pub fn new(p: &ClassProbabilities) -> Self {
        let planar: Vec<u16> = p.data().par_iter().map(|&v| (v * PROBABILITY_ONE).round() as u16).collect();
        let rows = matfusion_crf::planar_to_interleaved(&planar, p.classes());
        CompactProbabilities { width: p.width(), height: p.height(), classes: p.classes(), rows }
    }

    /// Number of classes.
    pub fn classes(&self) -> usize {
        self.classes
    }

    /// The probabilities back as f32 (the same values every time).
    pub fn expand(&self) -> Result<ClassProbabilities> {
        let planar = matfusion_crf::interleaved_to_planar(&self.rows, self.classes);
        let data = planar.iter().map(|&q| q as f32 / PROBABILITY_ONE).collect();
        ClassProbabilities::new(self.width, self.height, self.classes, data)
    }

    /// The fixed-point row of probability pixel `row` (`y × width + x`).
    fn row(&self, row: usize) -> &[u16] {
        &self.rows[row * self.classes..(row + 1) * self.classes]
    }
}

/// Back-projection of every `stride`-th pixel of a view with depth inside `(min_depth, max_depth)`, with the
/// probability pixel covering it: per-column and per-row tables, so a point costs two multiplies (the map's views
/// are undistorted, so the ray of pixel (x, y) is ((x − cx) / fx, (y − cy) / fy)).
struct BackProjection<'a> {
    view: &'a DepthView<'a>,
    ray_x: Vec<f64>,
    ray_y: Vec<f64>,
    /// Probability column of each image column and probability row of each image row.
    probability_x: Vec<u32>,
    probability_y: Vec<u32>,
    probability_width: usize,
    min_depth: f32,
    max_depth: f32,
    stride: usize,
}

impl<'a> BackProjection<'a> {
    fn new(
        view: &'a DepthView<'a>,
        probability_size: (u32, u32),
        min_depth: f32,
        max_depth: f32,
        stride: u32,
    ) -> Result<Self> {
        let (pw, ph) = probability_size;
        if pw as usize * ph as usize > MAX_PROBABILITY_PIXELS || pw == 0 || ph == 0 {
            return Err(Error::Invalid(format!("probabilities of {pw}×{ph} pixels: 1 to 2^23 pixels are fused")));
        }
        let cam: &PinholeCamera = view.camera;
        if !cam.distortion.is_zero() {
            // The per-column and per-row ray tables hold for an ideal pinhole only.
            return Err(Error::Invalid("semantic cloud: the map back-projects undistorted images only".into()));
        }
        let (w, h) = (cam.width, cam.height);
        // The same mapping as `ClassProbabilities::pixel_for`.
        let cover = |i: u32, size: u32, of: u32| (((i as u64 * size as u64) / of.max(1) as u64) as u32).min(size - 1);
        Ok(BackProjection {
            view,
            ray_x: (0..w).map(|x| cam.normalised_ray(&Point2::new(x as f64, 0.0)).x).collect(),
            ray_y: (0..h).map(|y| cam.normalised_ray(&Point2::new(0.0, y as f64)).y).collect(),
            probability_x: (0..w).map(|x| cover(x, pw, w)).collect(),
            probability_y: (0..h).map(|y| cover(y, ph, h)).collect(),
            probability_width: pw as usize,
            min_depth,
            max_depth,
            stride: stride.max(1) as usize,
        })
    }

    /// The sampled image rows.
    fn rows(&self) -> impl IndexedParallelIterator<Item = usize> + '_ {
        (0..self.ray_y.len()).into_par_iter().step_by(self.stride)
    }

    /// The points of image row `y`: (column, camera-frame point in metres, probability pixel).
    fn row(&self, y: usize) -> impl Iterator<Item = (usize, [f32; 3], u32)> + '_ {
        let w = self.ray_x.len();
        let depth = &self.view.depth.raw.data()[y * w..(y + 1) * w];
        let scale = self.view.depth.scale;
        let probability_row = self.probability_y[y] as usize * self.probability_width;
        (0..w).step_by(self.stride).filter_map(move |x| {
            let d = depth[x] as f32 / scale;
            if !(d > self.min_depth && d < self.max_depth) {
                return None;
            }
            let d64 = d as f64;
            let point = [(self.ray_x[x] * d64) as f32, (self.ray_y[y] * d64) as f32, d];
            Some((x, point, (probability_row + self.probability_x[x] as usize) as u32))
        })
    }
}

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
        let classes = probabilities.classes();
        let size = (probabilities.width(), probabilities.height());
        let projection = BackProjection::new(view, size, min_depth, max_depth, stride)?;
        // Image rows in parallel, concatenated in order.
        let parts: Vec<SemanticCloud> = projection
            .rows()
            .map(|y| {
                let mut part = SemanticCloud { classes, ..Default::default() };
                for (x, point, row) in projection.row(y) {
                    part.points_camera.push(point);
                    let c = view.colour.pixel(x as u32, y as u32);
                    part.colours.push([c[0], c[1], c[2]]);
                    part.row_of_point.push(row);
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

/// The depth-pixel stride of fusion: points at most a voxel apart at the far limit.
pub(crate) fn fusion_stride(config: &MapConfig, camera: &PinholeCamera) -> u32 {
    let f = camera.fx.min(camera.fy);
    ((config.voxel_size as f64 * f / config.max_depth as f64).floor() as u32).max(1)
}

/// Image rows per parallel task of the key pass.
const KEY_ROWS: usize = 8;

/// Adds (`sign` = 1) or removes (`sign` = −1) the semantic cloud of `view` with `probabilities`: every voxel
/// its points fall in (in allocated blocks) receives the factor of their mean distribution.
pub(crate) fn fuse(
    grid: &mut VoxelGrid,
    config: &MapConfig,
    view: &DepthView,
    probabilities: &CompactProbabilities,
    sign: f32,
) -> Result<FusionStats> {
    let l = probabilities.classes;
    let size = (probabilities.width, probabilities.height);
    if l == 0 || probabilities.rows.len() != size.0 as usize * size.1 as usize * l {
        return Err(Error::Invalid(format!(
            "probabilities: {} values for {}×{} pixels of {l} classes",
            probabilities.rows.len(),
            size.0,
            size.1
        )));
    }
    let stride = fusion_stride(config, view.camera);
    let projection = BackProjection::new(view, size, config.min_depth, config.max_depth, stride)?;
    let pose = view.world_from_camera.cast::<f32>();
    let voxel_size = config.voxel_size;
    // One key per point: block index (upper 32 bits), voxel in the block, probability row (see `ROW_BITS`).
    // Consecutive points mostly share a block: one hash lookup per block change.
    let grid_ref = &*grid;
    let sampled: Vec<usize> = projection.rows().collect();
    let parts: Vec<(Vec<u64>, usize)> = sampled
        .par_chunks(KEY_ROWS)
        .map(|rows| {
            let (mut keys, mut points) = (Vec::new(), 0);
            let mut cached: Option<(BlockCoord, Option<u32>)> = None;
            for &y in rows {
                for (_, p, row) in projection.row(y) {
                    points += 1;
                    let q = pose * Point3::from(Vector3::from(p));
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
            }
            (keys, points)
        })
        .collect();
    let points: usize = parts.iter().map(|p| p.1).sum();
    let mut by_block = group_by_block(&parts, grid.len());
    let keyed = by_block.keys.len();
    // Each touched block with its keys (voxel and row), updated in parallel.
    let (blocks, _) = grid.arena_mut();
    let mut work: Vec<(&mut Box<crate::grid::Block>, &mut [u32])> = Vec::new();
    let mut rest: &mut [u32] = &mut by_block.keys;
    for (b, block) in blocks.iter_mut().enumerate() {
        let count = (by_block.offsets[b + 1] - by_block.offsets[b]) as usize;
        if count > 0 {
            let (mine, later) = std::mem::take(&mut rest).split_at_mut(count);
            work.push((block, mine));
            rest = later;
        }
    }
    let rule = &config.fusion;
    let storage = rule.storage;
    let voxels: usize = work
        .par_iter_mut()
        .map(|(block, keys)| {
            let semantics = block.semantics.get_or_insert_with(|| Box::new(BlockSemantics::new(l, storage)));
            let (mut sum, mut mean, mut factor) = (vec![0u64; l], vec![0.0f32; l], vec![0.0f32; l]);
            let mut voxels = 0;
            for (voxel, rows) in group_by_voxel(keys) {
                sum.iter_mut().for_each(|s| *s = 0);
                for &row in rows {
                    sum.iter_mut().zip(probabilities.row(row as usize)).for_each(|(s, &p)| *s += p as u64);
                }
                let scale = 1.0 / (PROBABILITY_ONE * rows.len() as f32);
                mean.iter_mut().zip(&sum).for_each(|(m, &s)| *m = s as f32 * scale);
                contribution_into(&mean, rule, &mut factor);
                semantics.apply(voxel, &factor, sign);
                voxels += 1;
            }
            voxels
        })
        .sum();
    Ok(FusionStats { points, voxels, outside: points - keyed })
}

/// A block's keys (voxel and row halves) grouped by voxel with a counting pass over the block's 512 voxels: the
/// rows of each observed voxel, in order of voxel. The order of rows within a voxel does not matter, since their
/// fixed-point sums are exact.
fn group_by_voxel(keys: &mut [u32]) -> impl Iterator<Item = (usize, &[u32])> {
    let mut start = [0u32; BLOCK_VOXELS + 1];
    for &key in keys.iter() {
        start[(key >> ROW_BITS) as usize + 1] += 1;
    }
    for v in 0..BLOCK_VOXELS {
        start[v + 1] += start[v];
    }
    let mut next = start;
    let mut rows = vec![0u32; keys.len()];
    for &key in keys.iter() {
        let slot = &mut next[(key >> ROW_BITS) as usize];
        rows[*slot as usize] = key & ((1 << ROW_BITS) - 1);
        *slot += 1;
    }
    keys.copy_from_slice(&rows);
    let keys = &*keys;
    (0..BLOCK_VOXELS)
        .filter(move |&v| start[v + 1] > start[v])
        .map(move |v| (v, &keys[start[v] as usize..start[v + 1] as usize]))
}

/// Keys grouped by block: block b's (voxel, row) halves at `keys[offsets[b]..offsets[b + 1]]`.
struct ByBlock {
    offsets: Vec<u32>,
    keys: Vec<u32>,
}

/// A counting sort of the keys by their block index (upper 32 bits) over `blocks` blocks: two passes over the
/// keys, where a full sort of them took as long as computing them.
fn group_by_block(parts: &[(Vec<u64>, usize)], blocks: usize) -> ByBlock {
    let mut offsets = vec![0u32; blocks + 1];
    for &key in parts.iter().flat_map(|p| &p.0) {
        offsets[(key >> 32) as usize + 1] += 1;
    }
    for b in 0..blocks {
        offsets[b + 1] += offsets[b];
    }
    let mut next = offsets.clone();
    let mut keys = vec![0u32; offsets[blocks] as usize];
    for &key in parts.iter().flat_map(|p| &p.0) {
        let slot = &mut next[(key >> 32) as usize];
        keys[*slot as usize] = key as u32;
        *slot += 1;
    }
    ByBlock { offsets, keys }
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

    #[test]
    fn fusion_gives_each_voxel_the_factor_of_its_cloud_points_mean() {
        use std::collections::HashMap;
        let (w, h, classes) = (64u32, 48u32, 4usize);
        // A slanted, rippled surface 0.6–0.9 m away with holes, seen from a turned and shifted camera.
        let depth: Vec<u16> = (0..w * h)
            .map(|i| {
                let (x, y) = (i % w, i / w);
                if (x * 7 + y * 3) % 11 == 0 {
                    0
                } else {
                    3000 + (x * 20 + y * 13 + (x * y) % 37) as u16
                }
            })
            .collect();
        let depth = DepthImage::new(Image::from_vec(w, h, 1, depth).unwrap(), 5000.0).unwrap();
        let colour = Image::from_vec(w, h, 3, vec![128u8; (w * h * 3) as usize]).unwrap();
        let camera = PinholeCamera::new(w, h, 50.0, 52.0, 31.5, 23.5);
        let pose = Pose::from_parts(
            nalgebra::Translation3::new(0.13, -0.07, 0.41),
            nalgebra::UnitQuaternion::from_euler_angles(0.1, -0.25, 0.6),
        );
        let view = DepthView { depth: &depth, colour: &colour, camera: &camera, world_from_camera: &pose };
        let (pw, ph) = (21u32, 17u32);
        let logits: Vec<f32> = (0..classes * (pw * ph) as usize).map(|i| ((i * 7919) % 101) as f32 / 25.0).collect();
        let p = ClassProbabilities::from_logits(pw, ph, classes, &logits).unwrap();
        let compact = CompactProbabilities::new(&p);
        let config = MapConfig { voxel_size: 0.01, ..MapConfig::default() };
        let mut grid = VoxelGrid::default();
        crate::integrate::integrate(&mut grid, &config, &view, 1.0);
        let stats = fuse(&mut grid, &config, &view, &compact, 1.0).unwrap();

        // The reference: the cloud of the same (quantised) probabilities, points grouped by voxel.
        let cloud = SemanticCloud::from_view(
            &view,
            &compact.expand().unwrap(),
            config.min_depth,
            config.max_depth,
            fusion_stride(&config, &camera),
        )
        .unwrap();
        let pose32 = pose.cast::<f32>();
        let mut groups: HashMap<[i32; 3], Vec<usize>> = HashMap::new();
        for (k, p) in cloud.points_camera.iter().enumerate() {
            let q = pose32 * Point3::from(Vector3::from(*p));
            let v = [q.x, q.y, q.z].map(|c| (c / config.voxel_size).floor() as i32);
            groups.entry(v).or_default().push(k);
        }
        assert_eq!(stats.points, cloud.len());
        let (mut fused, mut outside) = (0, 0);
        for (v, points) in &groups {
            let (b, i) = split_voxel(*v);
            let Some(block) = grid.block(&b) else {
                outside += points.len();
                continue;
            };
            let mut mean = vec![0.0f64; classes];
            for &k in points {
                mean.iter_mut().zip(cloud.probabilities(k)).for_each(|(m, &p)| *m += p as f64);
            }
            let mean: Vec<f32> = mean.iter().map(|m| (m / points.len() as f64) as f32).collect();
            let mut expected = crate::semantics::contribution(&mean, &config.fusion);
            crate::semantics::normalise_logs(&mut expected);
            let got = block.semantics.as_ref().and_then(|s| s.log_probabilities(i)).expect("voxel fused");
            for (a, b) in got.iter().zip(&expected) {
                assert!((a - b).abs() < 1e-5, "voxel {v:?}: {got:?} vs {expected:?}");
            }
            fused += 1;
        }
        assert!(fused > 200, "{fused} voxels");
        assert_eq!(stats.voxels, fused);
        assert_eq!(stats.outside, outside);
    }
}
