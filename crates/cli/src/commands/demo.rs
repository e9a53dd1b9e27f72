//! `matfusion demo`: the built-in default. Renders a synthetic office sequence (fixed seed, one the shipped model
//! never saw), runs the whole system on it with the shipped model, and scores the map against the scene's ground
//! truth. Needs no downloads and no data files (textures from Debian packages are used when installed).

use std::path::PathBuf;

use anyhow::{Context, Result};
use matfusion_synth::{write_tum_folder, Preset, Sequence, SynthConfig, TextureLibrary, TextureSearch};

use super::segment::ModelArgs;
use super::{eval_map, progress_bar, run, LabelSource};

/// The demo scene's seed (not among the shipped model's training or validation seeds).
const DEMO_SEED: u64 = 8800;

/// Arguments of `demo`.
#[derive(clap::Args)]
pub struct Args {
    /// Output folder (must not exist or be empty); default: a new folder in the system's temporary directory.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Frames of the sequence (30 Hz).
    #[arg(long, default_value_t = 300)]
    frames: usize,
    /// The segmentation network.
    #[command(flatten)]
    model: ModelArgs,
}

/// Runs `demo`.
pub fn run(args: &Args) -> Result<()> {
    let out =
        args.out.clone().unwrap_or_else(|| std::env::temp_dir().join(format!("matfusion-demo-{}", std::process::id())));
    matfusion_io::atomic::check_output_folder(&out)?;
    std::fs::create_dir_all(&out).with_context(|| format!("{}: cannot create the output folder", out.display()))?;
    let dataset = out.join(format!("office_seed{DEMO_SEED}"));
    let library = TextureLibrary::load(&TextureSearch::default());
    let config = SynthConfig { preset: Preset::Office, seed: DEMO_SEED, frames: args.frames, ..SynthConfig::default() };
    let sequence = Sequence::new(&config, &library)?;
    let bar = progress_bar(args.frames, "rendering");
    write_tum_folder(&sequence, &dataset, |_| bar.inc(1))?;
    bar.finish_and_clear();
    let run_dir = out.join("run");
    println!("# matfusion run on a synthetic office (seed {DEMO_SEED}, {} frames)", args.frames);
    run::run(&run::Args {
        input: super::DatasetArgs::folder(dataset.clone()),
        out: run_dir.clone(),
        config: None,
        realtime: false,
        segmenter: LabelSource::Network,
        model: args.model.clone(),
        max_frames: None,
        rerun: None,
    })?;
    println!("# scores against the scene's ground truth");
    eval_map::run(&eval_map::Args { map_dir: run_dir.clone(), dataset, tolerance: 0.05 })?;
    println!("outputs: {}", run_dir.display());
    Ok(())
}
