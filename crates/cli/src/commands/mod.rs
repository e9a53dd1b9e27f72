//! One module per subcommand; each parses its arguments, calls the libraries and prints `key: value` lines.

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

use indicatif::{ProgressBar, ProgressStyle};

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
