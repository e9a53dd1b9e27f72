//! One module per subcommand; each parses its arguments, calls the libraries and prints `key: value` lines.

pub mod convert;
pub mod crf;
pub mod demo;
pub mod eval_map;
pub mod eval_seg;
pub mod eval_traj;
pub mod import_weights;
pub mod info;
pub mod map;
pub mod run;
pub mod segment;
pub mod slam;
pub mod synth;
pub mod train;

use std::path::PathBuf;

use indicatif::{ProgressBar, ProgressStyle};
use matfusion_io::{open_dataset, Dataset, DatasetConfig, RecordingConfig};

/// A dataset on the command line and, for recordings, which topics and frames make it.
#[derive(clap::Args, Clone)]
pub struct DatasetArgs {
    /// Dataset: a TUM RGB-D or ICL-NUIM folder (or `matfusion synth` output), a ROS 2 bag (`.mcap`) or a ROS 1 `.bag`.
    pub dataset: PathBuf,
    /// Recordings: colour image topic (default: the one image topic with a colour encoding).
    #[arg(long)]
    pub colour_topic: Option<String>,
    /// Recordings: depth image topic, registered to colour (default: the one 16UC1/32FC1 topic).
    #[arg(long)]
    pub depth_topic: Option<String>,
    /// Recordings: CameraInfo topic (default: beside the colour topic, or with the colour images' frame).
    #[arg(long)]
    pub camera_info_topic: Option<String>,
    /// Recordings: ground-truth world frame in /tf (default: world).
    #[arg(long)]
    pub world_frame: Option<String>,
    /// Recordings: camera frame in /tf (default: the colour images' frame_id).
    #[arg(long)]
    pub camera_frame: Option<String>,
}

impl DatasetArgs {
    /// A folder dataset with default settings.
    pub fn folder(dataset: PathBuf) -> Self {
        DatasetArgs {
            dataset,
            colour_topic: None,
            depth_topic: None,
            camera_info_topic: None,
            world_frame: None,
            camera_frame: None,
        }
    }

    /// The reader settings these arguments ask for.
    pub fn config(&self) -> DatasetConfig {
        DatasetConfig {
            recording: RecordingConfig {
                colour_topic: self.colour_topic.clone(),
                depth_topic: self.depth_topic.clone(),
                camera_info_topic: self.camera_info_topic.clone(),
                world_frame: self.world_frame.clone(),
                camera_frame: self.camera_frame.clone(),
            },
            ..Default::default()
        }
    }

    /// Opens the dataset.
    pub fn open(&self) -> matfusion_core::Result<Box<dyn Dataset>> {
        open_dataset(&self.dataset, &self.config())
    }
}

/// A progress bar on stderr for `total` steps of `what` (hidden when stderr is not a terminal).
pub fn progress_bar(total: usize, what: &str) -> ProgressBar {
    let bar = ProgressBar::new(total as u64);
    bar.set_style(
        ProgressStyle::with_template(&format!(
            "{{spinner}} {what} {{bar:40}} {{pos}}/{{len}} {{per_sec}} eta {{eta}} {{msg}}"
        ))
        .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar
}

/// Says on stderr which frames were skipped as unreadable, the first few (`more` says where the rest are), where a
/// user looks for what went wrong.
pub fn warn_skipped_frames(unreadable: &[(usize, String)], more: &str) {
    const LISTED: usize = 5;
    for (frame, reason) in unreadable.iter().take(LISTED) {
        eprintln!("warning: frame {frame} skipped: {reason}");
    }
    if unreadable.len() > LISTED {
        eprintln!("warning: {} more frames skipped ({more})", unreadable.len() - LISTED);
    }
}

/// Where keyframe class probabilities come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum LabelSource {
    /// None: geometry and colour only.
    None,
    /// The simulated segmenter on the dataset's ground-truth labels (view-dependent errors; synthetic data).
    Simulated,
    /// A trained network (`--model`, default: the built-in model).
    Network,
}

/// A command-line value that must be a finite number above zero (sizes, scales, tolerances).
pub fn positive_number<T>(text: &str) -> Result<T, String>
where
    T: std::str::FromStr + Copy + Into<f64>,
{
    let value: T = text.parse().map_err(|_| format!("`{text}` is not a number"))?;
    let v: f64 = value.into();
    if v.is_finite() && v > 0.0 {
        Ok(value)
    } else {
        Err(format!("{text}: must be a finite number above zero"))
    }
}

/// A command-line value that must be a finite number, zero or more.
pub fn non_negative_number(text: &str) -> Result<f64, String> {
    let value: f64 = text.parse().map_err(|_| format!("`{text}` is not a number"))?;
    if value.is_finite() && value >= 0.0 {
        Ok(value)
    } else {
        Err(format!("{text}: must be a finite number, zero or more"))
    }
}
