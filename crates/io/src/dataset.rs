//! The common interface of all RGB-D sequence readers, and opening a folder by its layout.

use std::path::{Path, PathBuf};

use matfusion_core::{Error, PinholeCamera, Result, RgbdFrame, Trajectory};
use serde::{Deserialize, Serialize};

use crate::camera_file::IntrinsicsSource;
use crate::{IclDataset, RecordingConfig, RecordingFormat, TumDataset};

/// Tunables of the dataset readers.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct DatasetConfig {
    /// Largest colour–depth timestamp difference that still pairs them, seconds (TUM's tools: 0.02).
    pub max_association_diff_s: f64,
    /// Largest gap between two ground-truth samples across which a pose is interpolated, seconds. Motion capture
    /// runs at 100 Hz; longer gaps are drop-outs, and frames inside them get no ground truth.
    pub max_ground_truth_gap_s: f64,
    /// Topics and frames of a recording (MCAP, ROS 1 bag).
    pub recording: RecordingConfig,
}

impl Default for DatasetConfig {
    fn default() -> Self {
        DatasetConfig {
            max_association_diff_s: 0.02,
            max_ground_truth_gap_s: 0.1,
            recording: RecordingConfig::default(),
        }
    }
}

/// What every opened dataset knows about itself.
#[derive(Debug, Clone)]
pub struct DatasetHeader {
    /// The folder (or recording file) it was opened from.
    pub root: PathBuf,
    /// The camera of all frames (as stored, before undistortion).
    pub camera: PinholeCamera,
    /// Where the intrinsics came from.
    pub intrinsics_source: IntrinsicsSource,
    /// Raw depth units per metre.
    pub depth_scale: f32,
    /// The ground-truth trajectory, when the dataset has one.
    pub ground_truth: Option<Trajectory>,
}

impl DatasetHeader {
    /// The error for a frame index beyond `len`.
    pub(crate) fn out_of_range(&self, index: usize, len: usize) -> Error {
        Error::Invalid(format!("{}: frame {index} out of range ({len} frames)", self.root.display()))
    }
}

/// An RGB-D sequence whose frames are read on demand (a sequence is never loaded whole into memory).
pub trait Dataset: Send + Sync {
    /// Root, camera, depth scale and ground truth.
    fn header(&self) -> &DatasetHeader;
    /// Number of colour–depth pairs.
    fn len(&self) -> usize;
    /// Timestamp of pair `index`, seconds.
    fn timestamp(&self, index: usize) -> f64;
    /// Reads pair `index`, with its ground-truth pose when there is one.
    fn frame(&self, index: usize) -> Result<RgbdFrame>;
    /// Counts of listed colour and depth images before association.
    fn listed_images(&self) -> (usize, usize);
    /// The source images of pair `index` (colour, depth); for a recording, the recording file.
    fn image_paths(&self, index: usize) -> (PathBuf, PathBuf);
    /// Whether frames carry ground-truth material labels.
    fn has_labels(&self) -> bool {
        false
    }
    /// Whether there are no pairs.
    fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// The folder it was opened from.
    fn root(&self) -> &Path {
        &self.header().root
    }
    /// The camera of all frames (as stored, before undistortion).
    fn camera(&self) -> &PinholeCamera {
        &self.header().camera
    }
    /// Where the intrinsics came from.
    fn intrinsics_source(&self) -> &IntrinsicsSource {
        &self.header().intrinsics_source
    }
    /// Raw depth units per metre.
    fn depth_scale(&self) -> f32 {
        self.header().depth_scale
    }
    /// The ground-truth trajectory, when the dataset has one.
    fn ground_truth(&self) -> Option<&Trajectory> {
        self.header().ground_truth.as_ref()
    }
}

/// Iterates over all frames in order, reading each when asked for.
pub fn frames(dataset: &dyn Dataset) -> impl Iterator<Item = Result<RgbdFrame>> + '_ {
    (0..dataset.len()).map(move |i| dataset.frame(i))
}

/// Opens the RGB-D sequence in `path`: a TUM folder (`rgb.txt`, `depth.txt`), an ICL-NUIM/Redwood folder
/// (`color/` + `depth/`, or such a folder under `RGBD/`), or a recording (`.mcap`, ROS 1 `.bag`).
pub fn open_dataset(path: &Path, config: &DatasetConfig) -> Result<Box<dyn Dataset>> {
    if path.is_file() && RecordingFormat::from_path(path).is_some() {
        return Ok(Box::new(crate::open_recording(path, config)?));
    }
    if !path.is_dir() {
        return Err(Error::format(path, "no such dataset folder or recording (.mcap, .bag)"));
    }
    if path.join("rgb.txt").exists() || path.join("depth.txt").exists() {
        return Ok(Box::new(TumDataset::open(path, config)?));
    }
    if let Some(root) = IclDataset::locate(path) {
        return Ok(Box::new(IclDataset::open(&root, config)?));
    }
    Err(Error::format(path, "not a dataset folder: expected rgb.txt + depth.txt (TUM) or color/ + depth/ (ICL-NUIM)"))
}

/// Builds a frame from decoded images, naming the depth file when its size differs from the colour image's.
pub(crate) fn assemble_frame(
    index: usize,
    timestamp: f64,
    colour_path: &Path,
    depth_path: &Path,
    camera: &PinholeCamera,
    depth_scale: f32,
    ground_truth: Option<matfusion_core::Pose>,
) -> Result<RgbdFrame> {
    let colour = crate::images::read_colour(colour_path)?;
    let raw = crate::images::read_depth_png(depth_path)?;
    if (raw.width(), raw.height()) != (colour.width(), colour.height()) {
        return Err(Error::format(
            depth_path,
            format!(
                "depth is {}x{} but its colour image {} is {}x{}",
                raw.width(),
                raw.height(),
                colour_path.display(),
                colour.width(),
                colour.height()
            ),
        ));
    }
    if (camera.width, camera.height) != (colour.width(), colour.height()) {
        return Err(Error::format(
            colour_path,
            format!(
                "image is {}x{} but the camera is {}x{}",
                colour.width(),
                colour.height(),
                camera.width,
                camera.height
            ),
        ));
    }
    let depth = matfusion_core::DepthImage::new(raw, depth_scale)?;
    let mut frame = RgbdFrame::new(index, timestamp, colour, depth, *camera)?;
    frame.ground_truth = ground_truth;
    Ok(frame)
}
