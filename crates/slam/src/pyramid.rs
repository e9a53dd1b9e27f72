//! Image pyramids of an RGB-D frame for dense alignment: per level the back-projected points, their normals
//! (from the depth image's neighbours) and the intensity with its gradient.

use matfusion_core::{DepthImage, PinholeCamera, RgbImage, RgbdFrame};
use nalgebra::Vector3;
use rayon::prelude::*;

/// Intrinsics of one pyramid level (single precision: the dense loops run in f32).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LevelCamera {
    /// Focal length in x, pixels.
    pub fx: f32,
    /// Focal length in y, pixels.
    pub fy: f32,
    /// Principal point x, pixels.
    pub cx: f32,
    /// Principal point y, pixels.
    pub cy: f32,
}

impl LevelCamera {
    /// Intrinsics of the image downsampled `2^level` times by 2×2 block averaging (pixel centres move with it).
    pub fn of(camera: &PinholeCamera, level: usize) -> Self {
        let s = 0.5f64.powi(level as i32);
        LevelCamera {
            fx: (camera.fx * s) as f32,
            fy: (camera.fy * s) as f32,
            cx: ((camera.cx + 0.5) * s - 0.5) as f32,
            cy: ((camera.cy + 0.5) * s - 0.5) as f32,
        }
    }
}

/// One level: all buffers are `width × height`, row-major. Invalid depth is a point with `z = 0`; a pixel without a
/// reliable normal has a zero normal.
#[derive(Debug, Clone)]
pub struct Level {
    /// Width, pixels.
    pub width: usize,
    /// Height, pixels.
    pub height: usize,
    /// Intrinsics at this level.
    pub camera: LevelCamera,
    /// Back-projected points in the camera frame, metres.
    pub points: Vec<Vector3<f32>>,
    /// Unit normals pointing towards the camera.
    pub normals: Vec<Vector3<f32>>,
    /// Intensity in `[0, 1]`.
    pub intensity: Vec<f32>,
    /// Intensity gradient (central differences), per pixel.
    pub gradient: Vec<[f32; 2]>,
}

impl Level {
    /// Number of pixels with a valid point.
    pub fn valid_points(&self) -> usize {
        self.points.iter().filter(|p| p.z > 0.0).count()
    }
}

/// Settings of pyramid construction.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PyramidConfig {
    /// Number of levels.
    pub levels: usize,
    /// The finest level kept (0 = full resolution; 1 = half, which is what dense tracking at frame rate can afford).
    pub finest_level: usize,
    /// A coarser level is made only while it stays at least this wide, pixels, so small frames get fewer levels
    /// instead of tinier ones. (With 16, 320×240 frames were aligned down to 20×15 pixels, where ICP locked onto
    /// minima 13–27 cm off on synthetic loops: 139 mm ATE against 1.3 mm with 40.)
    pub min_level_width: usize,
    /// Depth outside `[min_depth_m, max_depth_m]` is treated as missing.
    pub min_depth_m: f32,
    /// See `min_depth_m`.
    pub max_depth_m: f32,
    /// Neighbours whose depth differs by more than this fraction of their depth are across an edge: no normal there,
    /// and they are not averaged together when downsampling.
    pub edge_depth_ratio: f32,
}

impl Default for PyramidConfig {
    fn default() -> Self {
        PyramidConfig {
            levels: 4,
            finest_level: 1,
            min_level_width: 40,
            min_depth_m: 0.3,
            max_depth_m: 5.0,
            edge_depth_ratio: 0.04,
        }
    }
}

/// The levels of a frame, finest first (`levels[0]` is `finest_level`).
#[derive(Debug, Clone)]
pub struct FramePyramid {
    /// Levels from fine to coarse.
    pub levels: Vec<Level>,
    /// The level number of `levels[0]`.
    pub finest_level: usize,
}

/// Depth (metres, 0 = missing) and intensity of one resolution, before points and normals are derived.
struct Raster {
    width: usize,
    height: usize,
    depth: Vec<f32>,
    intensity: Vec<f32>,
}

/// Depth of a 2×2 block: the mean of its valid values on the nearest surface (values farther than the edge ratio
/// behind the nearest are another surface and are dropped); 0 when none is valid. Written without early exits so
/// that the row loops around it compile to straight-line code.
#[inline]
fn block_depth(block: [f32; 4], edge_depth_ratio: f32) -> f32 {
    let nearest = block.iter().fold(f32::INFINITY, |m, &z| if z > 0.0 { m.min(z) } else { m });
    let limit = nearest * (1.0 + edge_depth_ratio);
    let (mut sum, mut count) = (0.0f32, 0u32);
    for z in block {
        let kept = z > 0.0 && z <= limit;
        sum += if kept { z } else { 0.0 };
        count += kept as u32;
    }
    if count == 0 {
        0.0
    } else {
        sum / count as f32
    }
}

/// Intensity in `[0, 1]` of every pixel of an RGB image (Rec. 601 luma).
pub fn intensity_of(colour: &RgbImage) -> Vec<f32> {
    let width = colour.width() as usize;
    let mut intensity = vec![0f32; width * colour.height() as usize];
    intensity.par_chunks_mut(width.max(1)).zip(colour.data().par_chunks(3 * width.max(1))).for_each(|(out, rgb)| {
        for (v, p) in out.iter_mut().zip(rgb.chunks_exact(3)) {
            *v = (0.299 * p[0] as f32 + 0.587 * p[1] as f32 + 0.114 * p[2] as f32) / 255.0;
        }
    });
    intensity
}

impl Raster {
    fn of_depth(depth: &DepthImage, intensity: &[f32], config: &PyramidConfig) -> Self {
        let width = depth.width() as usize;
        let depth: Vec<f32> = depth.raw.data().par_iter().map(|&raw| metres(raw, depth.scale, config)).collect();
        Raster { width, height: depth.len() / width.max(1), depth, intensity: intensity.to_vec() }
    }

    /// [`Self::of_frame`] followed by [`Self::downsampled`] in one pass (the full-resolution raster is not needed
    /// when the finest level is coarser, and building it cost as much as the rest of the pyramid).
    fn of_depth_halved(depth: &DepthImage, intensity: &[f32], config: &PyramidConfig) -> Self {
        let full = depth.width() as usize;
        let (width, height) = (full / 2, depth.height() as usize / 2);
        let (raw, scale) = (depth.raw.data(), depth.scale);
        let mut depth = vec![0.0; width * height];
        let mut halved = vec![0.0; width * height];
        depth.par_chunks_mut(width).zip(halved.par_chunks_mut(width)).enumerate().for_each(|(y, (drow, irow))| {
            let (top, bottom) = (&raw[2 * y * full..][..full], &raw[(2 * y + 1) * full..][..full]);
            let (itop, ibottom) = (&intensity[2 * y * full..][..full], &intensity[(2 * y + 1) * full..][..full]);
            let depth_pairs = top.chunks_exact(2).zip(bottom.chunks_exact(2));
            let intensity_pairs = itop.chunks_exact(2).zip(ibottom.chunks_exact(2));
            for ((z, i), ((t, b), (it, ib))) in drow.iter_mut().zip(irow).zip(depth_pairs.zip(intensity_pairs)) {
                let m = |r: u16| metres(r, scale, config);
                *z = block_depth([m(t[0]), m(t[1]), m(b[0]), m(b[1])], config.edge_depth_ratio);
                *i = (it[0] + it[1] + ib[0] + ib[1]) * 0.25;
            }
        });
        Raster { width, height, depth, intensity: halved }
    }

    /// Halves the resolution: intensity by 2×2 mean, depth by [`block_depth`].
    fn downsampled(&self, edge_depth_ratio: f32) -> Self {
        let (width, height) = (self.width / 2, self.height / 2);
        let mut depth = vec![0.0; width * height];
        let mut intensity = vec![0.0; width * height];
        depth.par_chunks_mut(width).zip(intensity.par_chunks_mut(width)).enumerate().for_each(|(y, (drow, irow))| {
            for x in 0..width {
                let top = (2 * y) * self.width + 2 * x;
                let block = [top, top + 1, top + self.width, top + self.width + 1];
                irow[x] = block.iter().map(|&i| self.intensity[i]).sum::<f32>() * 0.25;
                drow[x] = block_depth(block.map(|i| self.depth[i]), edge_depth_ratio);
            }
        });
        Raster { width, height, depth, intensity }
    }

    fn into_level(self, camera: LevelCamera, edge_depth_ratio: f32) -> Level {
        let (w, h) = (self.width, self.height);
        let mut points = vec![Vector3::zeros(); w * h];
        points.par_chunks_mut(w).zip(self.depth.par_chunks(w)).enumerate().for_each(|(y, (prow, drow))| {
            let ry = (y as f32 - camera.cy) / camera.fy;
            for (x, (p, &z)) in prow.iter_mut().zip(drow).enumerate() {
                if z > 0.0 {
                    *p = Vector3::new((x as f32 - camera.cx) * z / camera.fx, ry * z, z);
                }
            }
        });
        // Normals and gradients need the neighbours: the border rows and columns keep zeros. Each interior row is
        // computed from slices of the rows above and below, without branches (the checks are combined as masks).
        let mut normals = vec![Vector3::zeros(); w * h];
        let mut gradient = vec![[0.0; 2]; w * h];
        if w >= 3 && h >= 3 {
            let intensity = &self.intensity;
            let points = &points;
            normals.par_chunks_mut(w).zip(gradient.par_chunks_mut(w)).enumerate().skip(1).take(h - 2).for_each(
                |(y, (nrow, grow))| {
                    let (up, mid, down) = rows(points, w, y);
                    let interior = mid.windows(3).zip(&up[1..]).zip(&down[1..]);
                    for (n, ((m, u), d)) in nrow[1..w - 1].iter_mut().zip(interior) {
                        *n = normal(m[0], m[1], m[2], *u, *d, edge_depth_ratio);
                    }
                    let (up, mid, down) = rows(intensity, w, y);
                    let interior = mid.windows(3).zip(&up[1..]).zip(&down[1..]);
                    for (g, ((m, u), d)) in grow[1..w - 1].iter_mut().zip(interior) {
                        *g = [0.5 * (m[2] - m[0]), 0.5 * (d - u)];
                    }
                },
            );
        }
        Level { width: w, height: h, camera, points, normals, intensity: self.intensity, gradient }
    }
}

/// Rows `y - 1`, `y` and `y + 1` of a `w`-wide image.
#[inline]
fn rows<T>(image: &[T], w: usize, y: usize) -> (&[T], &[T], &[T]) {
    (&image[(y - 1) * w..y * w], &image[y * w..(y + 1) * w], &image[(y + 1) * w..(y + 2) * w])
}

/// Whether two neighbouring points lie on one surface: both valid, depths within twice the edge ratio.
#[inline]
fn continuous(a: &Vector3<f32>, b: &Vector3<f32>, edge_depth_ratio: f32) -> bool {
    (a.z > 0.0) & (b.z > 0.0) & ((a.z - b.z).abs() <= edge_depth_ratio * a.z.min(b.z) * 2.0)
}

/// The unit normal at `p` from its left, right, upper and lower neighbours, oriented towards the camera; zero when
/// `p` is invalid, a neighbour pair crosses a depth edge, or the neighbours are degenerate.
#[inline]
fn normal(
    l: Vector3<f32>,
    p: Vector3<f32>,
    r: Vector3<f32>,
    u: Vector3<f32>,
    d: Vector3<f32>,
    edge_depth_ratio: f32,
) -> Vector3<f32> {
    let e = edge_depth_ratio;
    let n = (r - l).cross(&(d - u));
    let norm = n.norm();
    let valid = (p.z > 0.0)
        & continuous(&l, &r, e)
        & continuous(&u, &d, e)
        & continuous(&l, &p, e)
        & continuous(&u, &p, e)
        & (norm > 0.0);
    // The point's ray points away from the camera.
    let n = n / norm;
    let n = if n.dot(&p) > 0.0 { -n } else { n };
    if valid {
        n
    } else {
        Vector3::zeros()
    }
}

/// Raw depth in metres, 0 outside the configured range.
#[inline]
fn metres(raw: u16, scale: f32, config: &PyramidConfig) -> f32 {
    let z = raw as f32 / scale;
    if z >= config.min_depth_m && z <= config.max_depth_m {
        z
    } else {
        0.0
    }
}

impl FramePyramid {
    /// Builds the pyramid of a frame (colour and depth must have the camera's size; the caller checks).
    pub fn new(frame: &RgbdFrame, config: &PyramidConfig) -> Self {
        Self::from_intensity(&frame.depth, &intensity_of(&frame.colour), &frame.camera, config)
    }

    /// Builds the pyramid of a depth image and its intensity ([`intensity_of`] the colour; `depth`'s size, which
    /// must be the camera's; the caller checks).
    pub fn from_intensity(
        depth: &DepthImage,
        intensity: &[f32],
        camera: &PinholeCamera,
        config: &PyramidConfig,
    ) -> Self {
        let mut raster = match config.finest_level {
            0 => Raster::of_depth(depth, intensity, config),
            _ => Raster::of_depth_halved(depth, intensity, config),
        };
        for _ in 1..config.finest_level {
            raster = raster.downsampled(config.edge_depth_ratio);
        }
        let mut levels = Vec::with_capacity(config.levels);
        let last = config.finest_level + config.levels.max(1) - 1;
        for level in config.finest_level..=last {
            // The next level (half the size, rounded down) keeps at least 8 rows and columns for normals and gradients.
            let more = level < last && raster.width / 2 >= config.min_level_width.max(8) && raster.height / 2 >= 8;
            let next = more.then(|| raster.downsampled(config.edge_depth_ratio));
            levels.push(raster.into_level(LevelCamera::of(camera, level), config.edge_depth_ratio));
            match next {
                Some(n) => raster = n,
                None => break,
            }
        }
        FramePyramid { levels, finest_level: config.finest_level }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use matfusion_core::{DepthImage, Image, PinholeCamera};

    /// A frame with depth edges, a hole, missing and out-of-range pixels, and varied colour.
    fn frame(width: u32, height: u32) -> RgbdFrame {
        let depth: Vec<u16> = (0..width * height)
            .map(|i| match (i % 11, (i / width) % 7) {
                _ if i % width < 4 && i / width < 4 => 0,
                (0, _) => 0,
                (1, _) => 9000,
                (_, 3) => 1200 + (i % 5) as u16,
                _ => 2500 + (i % 13) as u16 * 20,
            })
            .collect();
        let colour: Vec<u8> = (0..width * height * 3).map(|i| (i * 37 % 251) as u8).collect();
        RgbdFrame {
            index: 0,
            timestamp: 0.0,
            colour: Image::from_vec(width, height, 3, colour).unwrap(),
            depth: DepthImage::new(Image::from_vec(width, height, 1, depth).unwrap(), 1000.0).unwrap(),
            camera: PinholeCamera::new(width, height, 50.0, 50.0, width as f64 / 2.0, height as f64 / 2.0),
            ground_truth: None,
            labels: None,
        }
    }

    #[test]
    fn the_one_pass_half_resolution_raster_equals_full_resolution_then_halved() {
        let (frame, config) = (frame(48, 36), PyramidConfig::default());
        let intensity = intensity_of(&frame.colour);
        let two_pass = Raster::of_depth(&frame.depth, &intensity, &config).downsampled(config.edge_depth_ratio);
        let one_pass = Raster::of_depth_halved(&frame.depth, &intensity, &config);
        assert_eq!((one_pass.width, one_pass.height), (24, 18));
        assert_eq!(one_pass.depth, two_pass.depth);
        assert_eq!(one_pass.intensity, two_pass.intensity);
        assert!(one_pass.depth.contains(&0.0) && one_pass.depth.iter().any(|&z| z > 0.0));
    }

    #[test]
    fn small_frames_get_fewer_levels_instead_of_tinier_ones() {
        let widths = |w: u32, h: u32| -> Vec<usize> {
            FramePyramid::new(&frame(w, h), &PyramidConfig::default()).levels.iter().map(|l| l.width).collect()
        };
        assert_eq!(widths(640, 480), [320, 160, 80, 40]);
        assert_eq!(widths(320, 240), [160, 80, 40]);
        let unbounded = PyramidConfig { min_level_width: 0, ..PyramidConfig::default() };
        let levels = FramePyramid::new(&frame(320, 240), &unbounded).levels;
        assert_eq!(
            levels.iter().map(|l| (l.width, l.height)).collect::<Vec<_>>(),
            [(160, 120), (80, 60), (40, 30), (20, 15)]
        );
    }
}
