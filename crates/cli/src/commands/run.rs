//! `matfusion run DATASET --out DIR`: the whole system — tracking, keyframe segmentation, semantic mapping — with
//! every output in one folder.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use anyhow::Result;
use matfusion_io::atomic::{check_output_folder, write_folder_atomically};
use matfusion_pipeline::{
    run as run_pipeline, write_run, write_run_report, PipelineConfig, Schedule, Segmenter, SimulatedSegmenter,
};

use super::segment::ModelArgs;
use super::{progress_bar, warn_skipped_frames, LabelSource};

/// Arguments of `run`.
#[derive(clap::Args)]
pub struct Args {
    /// The dataset.
    #[command(flatten)]
    pub(crate) input: super::DatasetArgs,
    /// Output folder (must not exist or be empty).
    #[arg(long)]
    pub(crate) out: PathBuf,
    /// Settings (TOML with optional `[queues]`, `[slam]`, `[map]` tables; see `PipelineConfig`).
    #[arg(long)]
    pub(crate) config: Option<PathBuf>,
    /// Frames arrive at the recording's timestamps; frames the tracker cannot keep up with are dropped (counted).
    #[arg(long)]
    pub(crate) realtime: bool,
    /// Keyframe segmenter: a trained network (see `--model`), the simulated one (synthetic data), or none.
    #[arg(long, value_enum, default_value_t = LabelSource::Network)]
    pub(crate) segmenter: LabelSource,
    /// The network (with `--segmenter network`).
    #[command(flatten)]
    pub(crate) model: ModelArgs,
    /// Use only the first N frames.
    #[arg(long)]
    pub(crate) max_frames: Option<usize>,
    /// Also write the run as a Rerun recording (camera, keyframe images with material labels, map points by
    /// material). Needs a build with `--features rerun`.
    #[arg(long)]
    pub(crate) rerun: Option<PathBuf>,
}

/// Runs the pipeline and writes its outputs; Ctrl-C stops reading and writes what was built so far.
pub fn run(args: &Args) -> Result<()> {
    let config = match &args.config {
        Some(path) => PipelineConfig::from_toml_file(path)?,
        None => PipelineConfig::default(),
    };
    config.validate()?;
    args.model.check_device_used(args.segmenter, "--segmenter")?;
    let dataset = args.input.open()?;
    let segmenter: Option<Box<dyn Segmenter>> = match args.segmenter {
        LabelSource::None => None,
        LabelSource::Simulated => {
            anyhow::ensure!(
                dataset.has_labels(),
                "{}: --segmenter simulated needs label images",
                args.input.dataset.display()
            );
            Some(Box::new(SimulatedSegmenter { seed: 7000, ..Default::default() }))
        }
        LabelSource::Network => Some(Box::new(args.model.segmenter()?)),
    };
    if args.rerun.is_some() && !cfg!(feature = "rerun") {
        anyhow::bail!(
            "--rerun: this matfusion was built without Rerun support (cargo build --release --features rerun)"
        );
    }
    // Before the run, not only when its outputs are written.
    check_output_folder(&args.out)?;
    let stop = Arc::new(AtomicBool::new(false));
    let handler_stop = stop.clone();
    // A second Ctrl-C while the outputs are written kills the process as usual.
    let _ = ctrlc::set_handler(move || {
        if handler_stop.swap(true, Ordering::SeqCst) {
            std::process::exit(130);
        }
    });
    let frames = args.max_frames.map_or(dataset.len(), |n| n.min(dataset.len()));
    let schedule = if args.realtime { Schedule::Realtime } else { Schedule::Offline };
    let bar = progress_bar(frames, "running");
    let result = run_pipeline(dataset.as_ref(), frames, &config, segmenter, schedule, &stop, |p| {
        bar.set_position(p.frames as u64);
        bar.set_message(format!("real-time factor {:.2}", p.realtime_factor));
    });
    bar.finish_and_clear();
    let result = result?;
    let s = &result.summary;
    warn_skipped_frames(&s.unreadable_frames, "summary.json lists them");
    let written = write_folder_atomically(&args.out, |dir| {
        let written = write_run(dir, &result, &config)?;
        write_run_report(&dir.join("report.html"), &result, written.material_areas_m2, dataset.as_ref())?;
        Ok(written)
    })?;
    #[cfg(feature = "rerun")]
    if let Some(path) = &args.rerun {
        matfusion_pipeline::write_rerun(path, &result, dataset.as_ref())?;
        println!("rerun: {}", path.display());
    }
    println!("frames: {}", s.frames);
    println!("frames_tracked: {}", s.frames_tracked);
    println!("keyframes: {}", s.keyframes);
    println!("keyframes_labelled: {}", s.keyframes_labelled);
    println!("keyframes_not_segmented: {}", s.keyframes_not_segmented);
    println!("dropped_frames: {}", s.dropped_frames);
    println!("unreadable_frames: {}", s.unreadable_frames.len());
    println!("lost_frames: {}", s.lost_frames);
    println!("loop_closures: {}", s.loop_closures);
    println!("reintegrated_keyframes: {}", s.reintegrated_keyframes);
    println!("wall_s: {:.2}", s.wall_s);
    println!("sequence_s: {:.2}", s.sequence_s);
    println!("realtime_factor: {:.3}", s.realtime_factor);
    println!("tracking_ms_median: {:.2}", s.stages.tracking_ms_median);
    println!("segmentation_ms_mean: {:.2}", s.stages.segmentation_ms_mean);
    println!("mapping_ms_mean: {:.2}", s.stages.mapping_ms_mean);
    let t = s.threads;
    println!("threads: tracking {} segmentation {} mapping {}", t.tracking, t.segmentation, t.mapping);
    let e = s.ends;
    println!(
        "stages_end_s: tracking {:.2} optimisation {:.2} segmentation {:.2} mapping {:.2}",
        e.tracking_s, e.optimisation_s, e.segmentation_s, e.mapping_s
    );
    println!("peak_memory_mb: {:.0}", s.peak_memory_mb);
    if let Some(ate) = s.ate_rmse_m {
        println!("ate_rmse_m: {ate:.4}");
    }
    println!("mesh_triangles: {}", written.triangles);
    println!("surface_area_m2: {:.3}", written.surface_area_m2);
    println!("interrupted: {}", s.interrupted);
    println!("report: {}", args.out.join("report.html").display());
    println!("out: {}", args.out.display());
    Ok(())
}
