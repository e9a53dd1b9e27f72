//! TUM RGB-D benchmark folders: `rgb.txt`, `depth.txt`, optional `groundtruth.txt`, images beside them.

use std::path::{Path, PathBuf};

use matfusion_core::{Error, Result, RgbdFrame};

use crate::associate::associate;
use crate::camera_file::find_intrinsics;
use crate::dataset::{assemble_frame, Dataset, DatasetConfig, DatasetHeader};
use crate::read_tum_trajectory;

/// TUM stores depth in units of 1/5000 m.
pub const TUM_DEPTH_SCALE: f32 = 5000.0;

/// One entry of `rgb.txt` or `depth.txt`.
#[derive(Debug, Clone, PartialEq)]
pub struct ListEntry {
    /// Seconds.
    pub timestamp: f64,
    /// Path relative to the dataset folder.
    pub file: PathBuf,
    /// 1-based line in the list, for error messages.
    pub line: usize,
}

/// Reads a TUM image list (`timestamp filename` per line, `#` comments, blank lines), sorted by timestamp.
pub fn read_image_list(path: &Path) -> Result<Vec<ListEntry>> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    let mut entries = Vec::new();
    for (n, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let mut fields = line.split_whitespace();
        let (Some(stamp), Some(file), None) = (fields.next(), fields.next(), fields.next()) else {
            return Err(Error::parse(path, n + 1, "expected `timestamp filename`"));
        };
        let timestamp = stamp
            .parse::<f64>()
            .ok()
            .filter(|t| t.is_finite())
            .ok_or_else(|| Error::parse(path, n + 1, format!("timestamp `{stamp}` is not a number")))?;
        entries.push(ListEntry { timestamp, file: PathBuf::from(file), line: n + 1 });
    }
    if entries.is_empty() {
        return Err(Error::format(path, "no images listed (empty or only comments)"));
    }
    entries.sort_by(|a, b| a.timestamp.total_cmp(&b.timestamp));
    Ok(entries)
}

/// A TUM RGB-D folder, opened: lists parsed and associated, files checked to exist, intrinsics resolved.
#[derive(Debug, Clone)]
pub struct TumDataset {
    header: DatasetHeader,
    listed: (usize, usize),
    pairs: Vec<(ListEntry, ListEntry)>,
    /// Label image of each pair, from `labels.txt` (matfusion synth and MINC-style datasets).
    labels: Option<Vec<Option<ListEntry>>>,
    max_ground_truth_gap_s: f64,
}

impl TumDataset {
    /// Opens `root`. Fails, naming the list file and line, when a list is malformed or a listed image is missing.
    pub fn open(root: &Path, config: &DatasetConfig) -> Result<Self> {
        let rgb_list = root.join("rgb.txt");
        let depth_list = root.join("depth.txt");
        let rgb = read_image_list(&rgb_list)?;
        let depth = read_image_list(&depth_list)?;
        let rgb_stamps: Vec<f64> = rgb.iter().map(|e| e.timestamp).collect();
        let depth_stamps: Vec<f64> = depth.iter().map(|e| e.timestamp).collect();
        let matches = associate(&rgb_stamps, &depth_stamps, config.max_association_diff_s);
        if matches.is_empty() {
            return Err(Error::format(
                root,
                format!(
                    "no colour-depth pairs: none of the {} entries of rgb.txt is within {} s of one of the {} of \
                     depth.txt",
                    rgb.len(),
                    config.max_association_diff_s,
                    depth.len()
                ),
            ));
        }
        let mut pairs = Vec::with_capacity(matches.len());
        for (i, j) in matches {
            for (entry, list) in [(&rgb[i], &rgb_list), (&depth[j], &depth_list)] {
                if !root.join(&entry.file).is_file() {
                    return Err(Error::parse(list, entry.line, format!("{} does not exist", entry.file.display())));
                }
            }
            pairs.push((rgb[i].clone(), depth[j].clone()));
        }
        let labels_list = root.join("labels.txt");
        let labels = if labels_list.exists() {
            let entries = read_image_list(&labels_list)?;
            let stamps: Vec<f64> = entries.iter().map(|e| e.timestamp).collect();
            let pair_stamps: Vec<f64> = pairs.iter().map(|p: &(ListEntry, ListEntry)| p.0.timestamp).collect();
            let mut per_pair = vec![None; pairs.len()];
            for (i, j) in associate(&pair_stamps, &stamps, config.max_association_diff_s) {
                if !root.join(&entries[j].file).is_file() {
                    return Err(Error::parse(
                        &labels_list,
                        entries[j].line,
                        format!("{} does not exist", entries[j].file.display()),
                    ));
                }
                per_pair[i] = Some(entries[j].clone());
            }
            Some(per_pair)
        } else {
            None
        };
        let gt_path = root.join("groundtruth.txt");
        let ground_truth = if gt_path.exists() { Some(read_tum_trajectory(&gt_path)?) } else { None };
        let (file, intrinsics_source) = find_intrinsics(root)?;
        Ok(TumDataset {
            header: DatasetHeader {
                root: root.to_path_buf(),
                camera: file.camera,
                intrinsics_source,
                depth_scale: file.depth_scale.unwrap_or(TUM_DEPTH_SCALE),
                ground_truth,
            },
            listed: (rgb.len(), depth.len()),
            pairs,
            labels,
            max_ground_truth_gap_s: config.max_ground_truth_gap_s,
        })
    }

    /// The associated (colour, depth) list entries.
    pub fn pairs(&self) -> &[(ListEntry, ListEntry)] {
        &self.pairs
    }
}

impl Dataset for TumDataset {
    fn header(&self) -> &DatasetHeader {
        &self.header
    }

    fn len(&self) -> usize {
        self.pairs.len()
    }

    fn timestamp(&self, index: usize) -> f64 {
        self.pairs[index].0.timestamp
    }

    fn frame(&self, index: usize) -> Result<RgbdFrame> {
        let (rgb, depth) = self.pairs.get(index).ok_or_else(|| self.header.out_of_range(index, self.len()))?;
        let gt = self.header.ground_truth.as_ref().and_then(|t| t.pose_at(rgb.timestamp, self.max_ground_truth_gap_s));
        let mut frame = assemble_frame(
            index,
            rgb.timestamp,
            &self.header.root.join(&rgb.file),
            &self.header.root.join(&depth.file),
            &self.header.camera,
            self.header.depth_scale,
            gt,
        )?;
        if let Some(entry) = self.labels.as_ref().and_then(|l| l[index].as_ref()) {
            let path = self.header.root.join(&entry.file);
            let labels = crate::labels::read_label_png(&path)?;
            if (labels.width(), labels.height()) != (frame.colour.width(), frame.colour.height()) {
                return Err(Error::format(
                    &path,
                    format!(
                        "frame {index}: labels are {}x{} but the colour image is {}x{}",
                        labels.width(),
                        labels.height(),
                        frame.colour.width(),
                        frame.colour.height()
                    ),
                ));
            }
            frame.labels = Some(labels);
        }
        Ok(frame)
    }

    fn has_labels(&self) -> bool {
        self.labels.is_some()
    }

    fn listed_images(&self) -> (usize, usize) {
        self.listed
    }

    fn image_paths(&self, index: usize) -> (PathBuf, PathBuf) {
        let (rgb, depth) = &self.pairs[index];
        (self.header.root.join(&rgb.file), self.header.root.join(&depth.file))
    }
}
