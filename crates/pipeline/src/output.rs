//! The output folder of a run.

use std::path::Path;

use matfusion_core::{Error, Result, StampedPose};
use matfusion_io::atomic::write_atomic;
use matfusion_io::write_tum_trajectory;
use matfusion_map::{write_keyframes, write_map_folder, MapFolderSummary};

use crate::config::PipelineConfig;
use crate::run::RunResult;

/// Writes `trajectory.txt`, `keyframes.txt` (+ `predictions/`), the map files of
/// [`matfusion_map::write_map_folder`], `summary.json` and `config.toml` into `dir`.
pub fn write_run(dir: &Path, result: &RunResult, config: &PipelineConfig) -> Result<MapFolderSummary> {
    let poses: Vec<StampedPose> = result
        .trajectory
        .iter()
        .map(|&(_, timestamp, world_from_camera)| StampedPose { timestamp, world_from_camera })
        .collect();
    write_tum_trajectory(&dir.join("trajectory.txt"), &poses)?;
    write_keyframes(dir, &result.keyframes)?;
    let written = write_map_folder(dir, &result.map)?;
    let summary = serde_json::to_string_pretty(&result.summary).map_err(|e| Error::Invalid(e.to_string()))?;
    write_atomic(&dir.join("summary.json"), |w| std::io::Write::write_all(w, summary.as_bytes()))?;
    let text = toml::to_string(config).map_err(|e| Error::Invalid(format!("config: {e}")))?;
    write_atomic(&dir.join("config.toml"), |w| std::io::Write::write_all(w, text.as_bytes()))?;
    Ok(written)
}
