//! Errors of the SLAM crate. Tracking failure is not an error: it is a [`crate::TrackingState`].

use thiserror::Error;

/// What can go wrong in SLAM (bad input or configuration; never a lost track).
#[derive(Debug, Error)]
pub enum SlamError {
    /// The feature extractor refused an image.
    #[error("feature extraction: {0}")]
    Features(String),
    /// A configuration value is out of range.
    #[error("SLAM configuration: {0}")]
    Config(String),
    /// A frame cannot be used (wrong size, camera mismatch).
    #[error("frame {index}: {reason}")]
    Frame {
        /// Index of the frame in its sequence.
        index: usize,
        /// What is wrong with it.
        reason: String,
    },
    /// The pose-graph solver failed (for example a graph that is not connected to the fixed node).
    #[error("pose graph: {0}")]
    PoseGraph(String),
    /// A run ended without one tracked frame: every frame was unreadable or had too little valid depth.
    #[error(
        "no frame could be tracked ({unreadable} of {frames} frames unreadable, {without_depth} without depth{})",
        first_reason(.first_unreadable)
    )]
    NothingTracked {
        /// Frames in the run.
        frames: usize,
        /// Frames that could not be read or used.
        unreadable: usize,
        /// Frames skipped for too little valid depth.
        without_depth: usize,
        /// The first unreadable frame's index and reason, which is usually the cause of the others.
        first_unreadable: Option<(usize, String)>,
    },
}

fn first_reason(first: &Option<(usize, String)>) -> String {
    first.as_ref().map(|(frame, reason)| format!("; frame {frame}: {reason}")).unwrap_or_default()
}
