//! ICL-NUIM / Redwood folders (`color/`, `depth/` in millimetres, `trajectory.log`) and the `.log` trajectory format.

use std::path::{Path, PathBuf};

use matfusion_core::{Error, Pose, Result, RgbdFrame, StampedPose, Trajectory};
use nalgebra::{Matrix3, Matrix4, Rotation3, Translation3, UnitQuaternion};

use crate::camera_file::find_intrinsics;
use crate::dataset::{assemble_frame, Dataset, DatasetConfig, DatasetHeader};

/// ICL-NUIM and Redwood store depth in millimetres.
pub const ICL_DEPTH_SCALE: f32 = 1000.0;
/// Frame rate of ICL-NUIM renderings, used to give frames timestamps (the folders carry none).
pub const ICL_FRAME_RATE_HZ: f64 = 30.0;

/// One pose of a `.log` file: the frame it belongs to and `world_from_camera`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LogPose {
    /// Frame index (first number of the entry's header line).
    pub frame: usize,
    /// Camera-to-world.
    pub world_from_camera: Pose,
}

/// Reads a Redwood/ICL-NUIM `.log` trajectory: per entry, a header line `id id frame` then four rows of the 4×4
/// camera-to-world matrix.
pub fn read_log_trajectory(path: &Path) -> Result<Vec<LogPose>> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    let lines: Vec<(usize, &str)> =
        text.lines().enumerate().map(|(n, l)| (n + 1, l.trim())).filter(|(_, l)| !l.is_empty()).collect();
    if lines.is_empty() {
        return Err(Error::format(path, "no poses (empty file)"));
    }
    let mut poses = Vec::new();
    for entry in lines.chunks(5) {
        let (header_line, header) = entry[0];
        if entry.len() < 5 {
            return Err(Error::parse(path, header_line, "truncated entry: expected a header and 4 matrix rows"));
        }
        let frame = header
            .split_whitespace()
            .next()
            .and_then(|s| s.parse::<usize>().ok())
            .ok_or_else(|| Error::parse(path, header_line, "expected a header `id id frame`"))?;
        let mut m = Matrix4::zeros();
        for (r, &(n, row)) in entry[1..].iter().enumerate() {
            let values: Vec<f64> = row.split_whitespace().filter_map(|s| s.parse().ok()).collect();
            if values.len() != 4 || values.iter().any(|v| !v.is_finite()) {
                return Err(Error::parse(path, n, "expected 4 numbers of a matrix row"));
            }
            for (c, v) in values.into_iter().enumerate() {
                m[(r, c)] = v;
            }
        }
        poses.push(LogPose {
            frame,
            world_from_camera: pose_from_matrix(&m).map_err(|e| Error::parse(path, header_line, e))?,
        });
    }
    Ok(poses)
}

/// The rigid transform of a 4×4 matrix whose rotation block is orthonormal up to rounding (re-orthonormalised).
fn pose_from_matrix(m: &Matrix4<f64>) -> std::result::Result<Pose, String> {
    let r: Matrix3<f64> = m.fixed_view::<3, 3>(0, 0).into_owned();
    if (r.transpose() * r - Matrix3::identity()).norm() > 1e-3 || r.determinant() < 0.0 {
        return Err("matrix is not a rigid transform".into());
    }
    let rotation = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix(&r));
    Ok(Pose::from_parts(Translation3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]), rotation))
}

/// An ICL-NUIM/Redwood folder, opened.
#[derive(Debug, Clone)]
pub struct IclDataset {
    header: DatasetHeader,
    pairs: Vec<(PathBuf, PathBuf)>,
}

impl IclDataset {
    /// The folder that holds `color/` and `depth/`: `path` itself or its `RGBD/` subfolder.
    pub fn locate(path: &Path) -> Option<PathBuf> {
        [path.to_path_buf(), path.join("RGBD")]
            .into_iter()
            .find(|p| p.join("color").is_dir() && p.join("depth").is_dir())
    }

    /// Opens `root` (the folder with `color/` and `depth/`). Pairs come from `rgbd.match` (`depth colour` per
    /// line) when present, else colour and depth files with the same stem.
    pub fn open(root: &Path, _config: &DatasetConfig) -> Result<Self> {
        let match_file = root.join("rgbd.match");
        let pairs = if match_file.exists() { read_match_file(root, &match_file)? } else { pair_by_stem(root)? };
        let log = root.join("trajectory.log");
        let ground_truth = if log.exists() {
            let poses = read_log_trajectory(&log)?;
            Some(Trajectory::new(
                poses
                    .into_iter()
                    .map(|p| StampedPose {
                        timestamp: p.frame as f64 / ICL_FRAME_RATE_HZ,
                        world_from_camera: p.world_from_camera,
                    })
                    .collect(),
            ))
        } else {
            None
        };
        let (file, intrinsics_source) = find_intrinsics(root)?;
        Ok(IclDataset {
            header: DatasetHeader {
                root: root.to_path_buf(),
                camera: file.camera,
                intrinsics_source,
                depth_scale: file.depth_scale.unwrap_or(ICL_DEPTH_SCALE),
                ground_truth,
            },
            pairs,
        })
    }
}

fn read_match_file(root: &Path, path: &Path) -> Result<Vec<(PathBuf, PathBuf)>> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    let mut pairs = Vec::new();
    for (n, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let fields: Vec<&str> = line.split_whitespace().collect();
        let [depth, colour] = fields[..] else {
            return Err(Error::parse(path, n + 1, "expected `depth_file colour_file`"));
        };
        for f in [depth, colour] {
            if !root.join(f).is_file() {
                return Err(Error::parse(path, n + 1, format!("{f} does not exist")));
            }
        }
        pairs.push((root.join(colour), root.join(depth)));
    }
    if pairs.is_empty() {
        return Err(Error::format(path, "no frames listed"));
    }
    Ok(pairs)
}

fn pair_by_stem(root: &Path) -> Result<Vec<(PathBuf, PathBuf)>> {
    let list = |dir: PathBuf| -> Result<Vec<PathBuf>> {
        let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
            .map_err(|e| Error::io(&dir, e))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.is_file())
            .collect();
        files.sort();
        Ok(files)
    };
    let depth = list(root.join("depth"))?;
    let colour = list(root.join("color"))?;
    let pairs: Vec<(PathBuf, PathBuf)> = colour
        .iter()
        .filter_map(|c| depth.iter().find(|d| d.file_stem() == c.file_stem()).map(|d| (c.clone(), d.clone())))
        .collect();
    if pairs.is_empty() {
        return Err(Error::format(root, "no colour/depth files with matching names in color/ and depth/"));
    }
    Ok(pairs)
}

impl Dataset for IclDataset {
    fn header(&self) -> &DatasetHeader {
        &self.header
    }

    fn len(&self) -> usize {
        self.pairs.len()
    }

    fn timestamp(&self, index: usize) -> f64 {
        index as f64 / ICL_FRAME_RATE_HZ
    }

    fn frame(&self, index: usize) -> Result<RgbdFrame> {
        let (colour, depth) = self.pairs.get(index).ok_or_else(|| self.header.out_of_range(index, self.len()))?;
        let t = self.timestamp(index);
        let gt = self
            .header
            .ground_truth
            .as_ref()
            .and_then(|g| g.nearest_index(t, 1e-6).map(|i| g.poses()[i].world_from_camera));
        assemble_frame(index, t, colour, depth, &self.header.camera, self.header.depth_scale, gt)
    }

    fn listed_images(&self) -> (usize, usize) {
        (self.pairs.len(), self.pairs.len())
    }

    fn image_paths(&self, index: usize) -> (PathBuf, PathBuf) {
        self.pairs[index].clone()
    }
}
