//! The matfusion run loop (DESIGN.md: the only crate that knows about threads). A reader thread decodes frames;
//! the tracker runs on the calling thread; keyframes go to a segmentation worker and, with their probabilities, to
//! a mapping worker; loop closures send corrected keyframe poses to the mapper. Queues are bounded. Offline, every
//! frame is tracked; in real time, frames arrive at the recording's timestamps and those that find the tracker
//! behind are dropped and counted — keyframes never are.
#![deny(missing_docs)]

pub mod config;
pub mod output;
pub mod report;
#[cfg(feature = "rerun")]
pub mod rerun_log;
pub mod run;
pub mod segmenter;

pub use config::{background_threads, MappingConfig, PipelineConfig, QueueConfig, SegmentationConfig};
pub use output::write_run;
pub use report::write_run_report;
#[cfg(feature = "rerun")]
pub use rerun_log::write_rerun;
pub use run::{run, Progress, RunResult, RunSummary, Schedule, StageEnds, StageThreads, StageTimes};
pub use segmenter::{NetworkSegmenter, Segmenter, SimulatedSegmenter};
