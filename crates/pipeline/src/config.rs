//! The effective configuration of a run (written to `config.toml` in the output folder).

use serde::{Deserialize, Serialize};

use matfusion_core::{Error, Result};
use matfusion_map::MapConfig;
use matfusion_slam::SlamConfig;

/// Queue lengths between the stages.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct QueueConfig {
    /// Decoded frames waiting for the tracker. In real-time mode a frame that finds this queue full is dropped.
    pub frames: usize,
    /// Keyframes waiting for the segmenter. Never dropped: a full queue makes the tracker wait, and real-time mode
    /// then drops incoming frames instead (counted), so every keyframe is labelled.
    pub keyframes: usize,
}

impl Default for QueueConfig {
    fn default() -> Self {
        QueueConfig { frames: 4, keyframes: 16 }
    }
}

/// Which keyframes go through the segmenter.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
pub struct SegmentationConfig {
    /// Segment a keyframe only when at least this many seconds of the recording have passed since the last
    /// segmented one; the others still add geometry and colour to the map and are counted in the summary
    /// (`keyframes_not_segmented`). 0 = every keyframe (default). For fast camera motion on small CPUs, where the
    /// tracker makes more keyframes per second than the network can label.
    pub min_interval_s: f64,
    /// Threads of the segmentation worker's pool; 0 = [`background_threads`] (half the cores, at least one).
    pub threads: usize,
}

/// How the map follows the pose graph.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MappingConfig {
    /// The map moves to corrected poses at most once per this many seconds, when no keyframe waits; the final
    /// poses are always applied at the end. 0 = after every burst of loop closures.
    pub correction_interval_s: f64,
    /// Threads of the mapping worker's pool; 0 = [`background_threads`] (half the cores, at least one).
    pub threads: usize,
}

impl Default for MappingConfig {
    fn default() -> Self {
        MappingConfig { correction_interval_s: 1.0, threads: 0 }
    }
}

/// The largest pool a worker may ask for (a typo such as 1000 would otherwise start a thousand threads).
const MAX_STAGE_THREADS: usize = 256;

/// The default pool size of the segmentation and mapping workers: half of the global pool's threads (the cores),
/// at least one. The tracker, which every frame waits for, keeps the whole global pool. On two cores, pools of two
/// threads for each worker (six workers on two cores) gave `matfusion run` on TUM fr1/rpy a higher real-time factor
/// in 12 of 13 alternating pairs, by 10 % in the median (docs/measurements.md, 2026-12-21 20:32): idle workers
/// spinning for work and three pools taking turns on each core cost more than the workers' parallel loops gain,
/// and the tracker gets a smaller share of the cores.
pub fn background_threads() -> usize {
    (rayon::current_num_threads() / 2).max(1)
}

/// A worker's pool size from its `threads` setting (0 = [`background_threads`]).
fn pool_size(threads: usize) -> usize {
    if threads == 0 {
        background_threads()
    } else {
        threads
    }
}

impl SegmentationConfig {
    /// The segmentation pool's size.
    pub fn effective_threads(&self) -> usize {
        pool_size(self.threads)
    }
}

impl MappingConfig {
    /// The mapping pool's size.
    pub fn effective_threads(&self) -> usize {
        pool_size(self.threads)
    }
}

/// Everything a run is configured by.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
pub struct PipelineConfig {
    /// Queues.
    pub queues: QueueConfig,
    /// Keyframe segmentation.
    pub segmentation: SegmentationConfig,
    /// Re-integration after loop closures.
    pub mapping: MappingConfig,
    /// Tracker.
    pub slam: SlamConfig,
    /// Map.
    pub map: MapConfig,
}

impl PipelineConfig {
    /// Checks every part.
    pub fn validate(&self) -> Result<()> {
        if self.queues.frames == 0 || self.queues.keyframes == 0 {
            return Err(Error::Invalid("pipeline config: queue lengths must be at least 1".into()));
        }
        let interval = self.segmentation.min_interval_s;
        if !(interval.is_finite() && interval >= 0.0) {
            return Err(Error::Invalid(format!("pipeline config: segmentation.min_interval_s = {interval}")));
        }
        let correction = self.mapping.correction_interval_s;
        if !(correction.is_finite() && correction >= 0.0) {
            return Err(Error::Invalid(format!("pipeline config: mapping.correction_interval_s = {correction}")));
        }
        for (key, threads) in [("segmentation", self.segmentation.threads), ("mapping", self.mapping.threads)] {
            if threads > MAX_STAGE_THREADS {
                return Err(Error::Invalid(format!(
                    "pipeline config: {key}.threads = {threads} (0 = automatic, at most {MAX_STAGE_THREADS})"
                )));
            }
        }
        self.slam.validate().map_err(|e| Error::Invalid(format!("pipeline config: slam: {e}")))?;
        self.map.validate()
    }

    /// Reads and validates a TOML file; errors name the file and line.
    pub fn from_toml_file(path: &std::path::Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        let config: PipelineConfig =
            toml::from_str(&text).map_err(|e| Error::parse_at(path, &text, e.span().map(|s| s.start), e.message()))?;
        config.validate().map_err(|e| Error::format(path, e.to_string()))?;
        Ok(config)
    }
}
