//! Camera intrinsics of a dataset folder: a `camera.toml` written by the user, an Open3D intrinsic JSON, or a
//! known preset chosen by the folder's name.

use std::path::Path;

use matfusion_core::{Distortion, Error, PinholeCamera, Result};
use serde::{Deserialize, Serialize};

/// The content of a dataset's `camera.toml`.
///
/// ```toml
/// width = 640
/// height = 480
/// fx = 517.3
/// fy = 516.5
/// cx = 318.6
/// cy = 255.3
/// depth_scale = 5000.0          # optional: raw depth units per metre
/// [distortion]                  # optional, OpenCV order
/// k1 = 0.2624
/// k2 = -0.9531
/// p1 = -0.0054
/// p2 = 0.0026
/// k3 = 1.1633
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraFile {
    /// The camera.
    #[serde(flatten)]
    pub camera: PinholeCamera,
    /// Raw depth units per metre, when it differs from the dataset format's default.
    #[serde(default)]
    pub depth_scale: Option<f32>,
}

/// The name of the file that overrides all presets.
pub const CAMERA_FILE: &str = "camera.toml";

/// Known cameras.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Preset {
    /// TUM RGB-D freiburg1 (Kinect v1), with TUM's published distortion.
    TumFreiburg1,
    /// TUM RGB-D freiburg2, with TUM's published distortion.
    TumFreiburg2,
    /// TUM RGB-D freiburg3 (images already undistorted by TUM).
    TumFreiburg3,
    /// ICL-NUIM synthetic scenes (Handa et al. 2014).
    IclNuim,
}

impl Preset {
    /// The camera of this preset, 640×480.
    pub fn camera(self) -> PinholeCamera {
        match self {
            Preset::TumFreiburg1 => PinholeCamera::new(640, 480, 517.3, 516.5, 318.6, 255.3)
                .with_distortion(Distortion { k1: 0.2624, k2: -0.9531, p1: -0.0054, p2: 0.0026, k3: 1.1633 }),
            Preset::TumFreiburg2 => PinholeCamera::new(640, 480, 520.9, 521.0, 325.1, 249.7)
                .with_distortion(Distortion { k1: 0.2312, k2: -0.7849, p1: -0.0033, p2: -0.0001, k3: 0.9172 }),
            Preset::TumFreiburg3 => PinholeCamera::new(640, 480, 535.4, 539.2, 320.1, 247.6),
            // ICL-NUIM publishes fy = -480 for its renderer's flipped y axis; in its TUM/PNG releases images are
            // stored top-down, so the usable focal length is +480.
            Preset::IclNuim => PinholeCamera::new(640, 480, 481.2, 480.0, 319.5, 239.5),
        }
    }

    /// The preset a dataset folder's name points to (`rgbd_dataset_freiburg1_rpy`, `tum_fr3_office`, `icl_…`).
    pub fn from_folder_name(name: &str) -> Option<Preset> {
        let lower = name.to_ascii_lowercase();
        let tokens: Vec<&str> = lower.split(|c: char| !c.is_ascii_alphanumeric()).collect();
        let has = |t: &str| tokens.contains(&t) || lower.contains(&format!("freiburg{}", &t[2..]));
        if has("fr1") {
            Some(Preset::TumFreiburg1)
        } else if has("fr2") {
            Some(Preset::TumFreiburg2)
        } else if has("fr3") {
            Some(Preset::TumFreiburg3)
        } else if tokens.iter().any(|t| t.starts_with("icl")) {
            Some(Preset::IclNuim)
        } else {
            None
        }
    }
}

/// Reads a `camera.toml`.
pub fn read_camera_file(path: &Path) -> Result<CameraFile> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    let file: CameraFile =
        toml::from_str(&text).map_err(|e| Error::parse_at(path, &text, e.span().map(|s| s.start), e.message()))?;
    file.camera.validate().map_err(|e| Error::format(path, e.to_string()))?;
    Ok(file)
}

/// Reads an Open3D `PinholeCameraIntrinsic` JSON (`width`, `height`, column-major `intrinsic_matrix`).
pub fn read_open3d_intrinsics(path: &Path) -> Result<PinholeCamera> {
    #[derive(Deserialize)]
    struct Open3dIntrinsics {
        width: u32,
        height: u32,
        intrinsic_matrix: [f64; 9],
    }
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    let o: Open3dIntrinsics = serde_json::from_str(&text).map_err(|e| Error::format(path, e.to_string()))?;
    let k = o.intrinsic_matrix;
    let camera = PinholeCamera::new(o.width, o.height, k[0], k[4], k[6], k[7]);
    camera.validate().map_err(|e| Error::format(path, e.to_string()))?;
    Ok(camera)
}

/// Where a dataset's intrinsics came from, for `matfusion info`.
#[derive(Debug, Clone, PartialEq)]
pub enum IntrinsicsSource {
    /// A `camera.toml` (path).
    CameraFile(std::path::PathBuf),
    /// An Open3D JSON (path).
    Open3dJson(std::path::PathBuf),
    /// A preset matched by folder name.
    Preset(Preset),
    /// A recording's `sensor_msgs/CameraInfo` (topic).
    CameraInfo(String),
}

impl std::fmt::Display for IntrinsicsSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            IntrinsicsSource::CameraFile(p) => write!(f, "{}", p.display()),
            IntrinsicsSource::Open3dJson(p) => write!(f, "{} (Open3D JSON)", p.display()),
            IntrinsicsSource::Preset(p) => write!(f, "preset {p:?}"),
            IntrinsicsSource::CameraInfo(topic) => write!(f, "CameraInfo on {topic}"),
        }
    }
}

/// The intrinsics of the dataset in `dir`: `camera.toml` there, else an Open3D `camera*.json` in `dir` or its parent,
/// else the preset named by the folder (or, for ICL-style `RGBD` subfolders, its parent's name).
pub fn find_intrinsics(dir: &Path) -> Result<(CameraFile, IntrinsicsSource)> {
    let toml_path = dir.join(CAMERA_FILE);
    if toml_path.exists() {
        let file = read_camera_file(&toml_path)?;
        return Ok((file, IntrinsicsSource::CameraFile(toml_path)));
    }
    for folder in [Some(dir), dir.parent()].into_iter().flatten() {
        if let Some(json) = open3d_json_in(folder) {
            let camera = read_open3d_intrinsics(&json)?;
            return Ok((CameraFile { camera, depth_scale: None }, IntrinsicsSource::Open3dJson(json)));
        }
    }
    let names = [Some(dir), dir.parent()]
        .into_iter()
        .flatten()
        .filter_map(|p| std::fs::canonicalize(p).ok())
        .filter_map(|p| p.file_name().map(|n| n.to_string_lossy().into_owned()));
    for name in names {
        if let Some(preset) = Preset::from_folder_name(&name) {
            return Ok((CameraFile { camera: preset.camera(), depth_scale: None }, IntrinsicsSource::Preset(preset)));
        }
    }
    Err(Error::format(
        dir,
        format!("no camera intrinsics: add a {CAMERA_FILE} (width, height, fx, fy, cx, cy) or name the folder after a known camera (fr1, fr2, fr3, icl)"),
    ))
}

fn open3d_json_in(dir: &Path) -> Option<std::path::PathBuf> {
    let mut found: Vec<_> = std::fs::read_dir(dir)
        .ok()?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            let name = p.file_name().map(|n| n.to_string_lossy().to_ascii_lowercase()).unwrap_or_default();
            name.starts_with("camera") && name.ends_with(".json")
        })
        .collect();
    found.sort();
    found.into_iter().next()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_by_folder_name() {
        assert_eq!(Preset::from_folder_name("rgbd_dataset_freiburg1_rpy"), Some(Preset::TumFreiburg1));
        assert_eq!(Preset::from_folder_name("tum_fr1_rpy_head"), Some(Preset::TumFreiburg1));
        assert_eq!(Preset::from_folder_name("rgbd_dataset_freiburg3_long_office"), Some(Preset::TumFreiburg3));
        assert_eq!(Preset::from_folder_name("fr2-desk"), Some(Preset::TumFreiburg2));
        assert_eq!(Preset::from_folder_name("icl_nuim_livingroom1"), Some(Preset::IclNuim));
        assert_eq!(Preset::from_folder_name("frame12"), None);
    }

    #[test]
    fn camera_toml_round_trip_and_errors() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join(CAMERA_FILE);
        let file = CameraFile { camera: Preset::TumFreiburg1.camera(), depth_scale: Some(1000.0) };
        std::fs::write(&path, toml::to_string(&file).unwrap()).unwrap();
        assert_eq!(read_camera_file(&path).unwrap(), file);
        std::fs::write(&path, "width = 640\nheight = 480\nfx = -1\nfy = 1\ncx = 1\ncy = 1\n").unwrap();
        let err = read_camera_file(&path).unwrap_err().to_string();
        assert!(err.contains("camera.toml"), "{err}");
        std::fs::write(&path, "width = 640\n").unwrap();
        let err = read_camera_file(&path).unwrap_err().to_string();
        assert!(err.contains("camera.toml") && !err.contains('\n'), "{err}");
    }
}
