//! Image pyramids of an RGB-D frame for dense alignment: per level the back-projected points, their normals
//! (from the depth image's neighbours) and the intensity with its gradient.

use matfusion_core::{PinholeCamera, RgbdFrame};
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
        PyramidConfig { levels: 4, finest_level: 1, min_depth_m: 0.3, max_depth_m: 5.0, edge_depth_ratio: 0.04 }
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

impl Raster {
    fn of_frame(frame: &RgbdFrame, config: &PyramidConfig) -> Self {
        let (width, height) = (frame.depth.width() as usize, frame.depth.height() as usize);
        let scale = 1.0 / frame.depth.scale;
        let (min, max) = (config.min_depth_m, config.max_depth_m);
        let depth = frame
            .depth
            .raw
            .data()
            .par_iter()
            .map(|&d| {
                let z = d as f32 * scale;
                if z >= min && z <= max {
                    z
                } else {
                    0.0
                }
            })
            .collect();
        let intensity = frame
            .colour
            .data()
            .par_chunks_exact(3)
            .map(|p| (0.299 * p[0] as f32 + 0.587 * p[1] as f32 + 0.114 * p[2] as f32) / 255.0)
            .collect();
        Raster { width, height, depth, intensity }
    }

    /// Halves the resolution: intensity by 2×2 mean, depth by the mean of the valid values on the nearest surface
    /// of the block (values farther than the edge ratio behind the nearest are another surface and are dropped).
    fn downsampled(&self, edge_depth_ratio: f32) -> Self {
        let (width, height) = (self.width / 2, self.height / 2);
        let mut depth = vec![0.0; width * height];
        let mut intensity = vec![0.0; width * height];
        depth.par_chunks_mut(width).zip(intensity.par_chunks_mut(width)).enumerate().for_each(|(y, (drow, irow))| {
            for x in 0..width {
                let idx = [(2 * y) * self.width + 2 * x, (2 * y) * self.width + 2 * x + 1];
                let block = [idx[0], idx[1], idx[0] + self.width, idx[1] + self.width];
                irow[x] = block.iter().map(|&i| self.intensity[i]).sum::<f32>() * 0.25;
                let nearest = block.iter().map(|&i| self.depth[i]).filter(|&z| z > 0.0).fold(f32::INFINITY, f32::min);
                if nearest.is_finite() {
                    let limit = nearest * (1.0 + edge_depth_ratio);
                    let (sum, count) = block
                        .iter()
                        .map(|&i| self.depth[i])
                        .filter(|&z| z > 0.0 && z <= limit)
                        .fold((0.0, 0), |(s, c), z| (s + z, c + 1));
                    drow[x] = sum / count as f32;
                }
            }
        });
        Raster { width, height, depth, intensity }
    }

    fn into_level(self, camera: LevelCamera, edge_depth_ratio: f32) -> Level {
        let (w, h) = (self.width, self.height);
        let points: Vec<Vector3<f32>> = (0..w * h)
            .into_par_iter()
            .map(|i| {
                let z = self.depth[i];
                let (x, y) = ((i % w) as f32, (i / w) as f32);
                if z > 0.0 {
                    Vector3::new((x - camera.cx) * z / camera.fx, (y - camera.cy) * z / camera.fy, z)
                } else {
                    Vector3::zeros()
                }
            })
            .collect();
        let continuous = |a: &Vector3<f32>, b: &Vector3<f32>| {
            a.z > 0.0 && b.z > 0.0 && (a.z - b.z).abs() <= edge_depth_ratio * a.z.min(b.z) * 2.0
        };
        let normals: Vec<Vector3<f32>> = (0..w * h)
            .into_par_iter()
            .map(|i| {
                let (x, y) = (i % w, i / w);
                if x == 0 || y == 0 || x + 1 == w || y + 1 == h || points[i].z <= 0.0 {
                    return Vector3::zeros();
                }
                let (l, r, u, d) = (&points[i - 1], &points[i + 1], &points[i - w], &points[i + w]);
                if !(continuous(l, r) && continuous(u, d) && continuous(l, &points[i]) && continuous(u, &points[i])) {
                    return Vector3::zeros();
                }
                let n = (r - l).cross(&(d - u));
                let norm = n.norm();
                if norm <= 0.0 {
                    return Vector3::zeros();
                }
                // Orient towards the camera (the point's ray points away from it).
                let n = n / norm;
                if n.dot(&points[i]) > 0.0 {
                    -n
                } else {
                    n
                }
            })
            .collect();
        let gradient = (0..w * h)
            .into_par_iter()
            .map(|i| {
                let (x, y) = (i % w, i / w);
                if x == 0 || y == 0 || x + 1 == w || y + 1 == h {
                    return [0.0, 0.0];
                }
                let gx = 0.5 * (self.intensity[i + 1] - self.intensity[i - 1]);
                let gy = 0.5 * (self.intensity[i + w] - self.intensity[i - w]);
                [gx, gy]
            })
            .collect();
        Level { width: w, height: h, camera, points, normals, intensity: self.intensity, gradient }
    }
}

impl FramePyramid {
    /// Builds the pyramid of a frame (colour and depth must have the camera's size; the caller checks).
    pub fn new(frame: &RgbdFrame, config: &PyramidConfig) -> Self {
        let mut raster = Raster::of_frame(frame, config);
        for _ in 0..config.finest_level {
            raster = raster.downsampled(config.edge_depth_ratio);
        }
        let mut levels = Vec::with_capacity(config.levels);
        let last = config.finest_level + config.levels.max(1) - 1;
        for level in config.finest_level..=last {
            let more = level < last && raster.width >= 16 && raster.height >= 16;
            let next = more.then(|| raster.downsampled(config.edge_depth_ratio));
            levels.push(raster.into_level(LevelCamera::of(&frame.camera, level), config.edge_depth_ratio));
            match next {
                Some(n) => raster = n,
                None => break,
            }
        }
        FramePyramid { levels, finest_level: config.finest_level }
    }
}
