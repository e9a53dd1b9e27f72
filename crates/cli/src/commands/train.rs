//! `matfusion train --config FILE`: train a segmentation model (stages, checkpoints, resume, validation CSV).

use std::path::PathBuf;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

use anyhow::{Context, Result};
use matfusion_segment::data::{load_label_folder, render_synthetic, PatchSet};
use matfusion_segment::train::{train, TrainConfig, TrainingData};
use matfusion_segment::{ComputeDevice, ModelCard};
use matfusion_synth::{TextureLibrary, TextureSearch};

use super::progress_bar;

/// Arguments of `train`.
#[derive(clap::Args)]
pub struct Args {
    /// Training configuration (TOML; `preset = "cpu-lite" | "cpu-tiny" | "seed-gpu"` starts from a preset).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Preset when no config file is given.
    #[arg(long, default_value = "cpu-lite")]
    preset: String,
    /// Output folder: checkpoints, metrics.csv, confusion.csv, model.safetensors + model.toml. A folder with a
    /// `resume.toml` from an interrupted run continues where it stopped.
    #[arg(long)]
    out: PathBuf,
    /// What the model card says the model was trained on (default: described from the config).
    #[arg(long)]
    trained_on: Option<String>,
    /// Where training runs (overrides the config's `device`): `cpu`, `cuda` or `cuda:N` (a build with
    /// `--features cuda`).
    #[arg(long)]
    device: Option<ComputeDevice>,
}

/// Runs `train`.
pub fn run(args: &Args) -> Result<()> {
    let mut config = match &args.config {
        Some(path) => TrainConfig::from_toml_file(path)?,
        None => TrainConfig::preset(&args.preset)
            .with_context(|| format!("unknown preset {:?} (known: {:?})", args.preset, TrainConfig::PRESETS))?,
    };
    if let Some(device) = args.device {
        config.device = device;
    }
    // Before the training frames are rendered (minutes for the larger presets).
    config.device.burn_device()?;
    let library = TextureLibrary::load(&TextureSearch::default());
    let mut images = Vec::new();
    if let Some(synthetic) = &config.synthetic {
        eprintln!("rendering synthetic training frames ({} textures from packages)", library.photographic_count());
        images.extend(render_synthetic(synthetic, &library)?);
    }
    for folder in &config.folders {
        images.extend(load_label_folder(folder)?);
    }
    let validation = render_synthetic(&config.validation, &library)?;
    let patches = config.patches.as_ref().map(PatchSet::open).transpose()?;
    let trained_on = args.trained_on.clone().unwrap_or_else(|| {
        let s = config.synthetic.as_ref();
        format!(
            "initialised from {}; trained on {} images: synthetic material-world frames (presets {:?}, seeds {:?}, {} textures from Debian packages gimp-data/sweethome3d plus procedural ones){}{}",
            config.imagenet_weights.as_ref().map_or("random weights".to_string(), |p| format!("the ImageNet weights {}", p.file_name().unwrap_or_default().to_string_lossy())),
            images.len(),
            s.map(|s| s.presets.clone()).unwrap_or_default(),
            s.map(|s| s.seeds.clone()).unwrap_or_default(),
            library.photographic_count(),
            if config.folders.is_empty() { String::new() } else { format!(" and folders {:?}", config.folders) },
            patches.as_ref().map_or(String::new(), |p| format!("; patch stage: {} patches", p.items.len()))
        )
    });
    let size = config.validation.size;
    let mut card = ModelCard::untrained(config.architecture, None, size);
    card.trained_on = trained_on;
    card.limitations = "Knows only the synthetic world's look: its textures, lighting and object shapes. It has \
        never seen a real photograph with material labels, so on real images expect far lower accuracy than its \
        validation scores; classes rare in the synthetic scenes (hair, skin, sky, food, foliage, water) are weak."
        .into();
    card.training = format!(
        "matfusion train; crop {:?}, batch {}, stages {}",
        config.crop,
        config.batch_size,
        config
            .stages
            .iter()
            .map(|s| format!("{} ({} it, lr {}, CRF T={})", s.name, s.iterations, s.learning_rate, s.crf_iterations))
            .collect::<Vec<_>>()
            .join(" → ")
    );
    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = stop.clone();
        let _ = ctrlc::set_handler(move || stop.store(true, std::sync::atomic::Ordering::SeqCst));
    }
    eprintln!("{} training images, {} validation images", images.len(), validation.len());
    let mut bar = None;
    let mut current_stage = usize::MAX;
    let data = TrainingData { images, validation, patches };
    let report = train(&config, card, &data, &args.out, &stop, |p| {
        if p.stage != current_stage {
            if let Some(b) = bar.take() {
                indicatif::ProgressBar::finish(&b);
            }
            let b = progress_bar(p.iterations, &config.stages[p.stage].name);
            current_stage = p.stage;
            bar = Some(b);
        }
        if let Some(b) = &bar {
            b.set_position(p.iteration as u64);
            b.set_message(format!("loss {:.3} {:.1} img/s", p.loss, p.images_per_s));
        }
    })?;
    if let Some(b) = bar {
        b.finish();
    }
    let s = &report.scores;
    println!("model: {}", report.model.display());
    println!("pixel_accuracy: {:.4}", s.pixel_accuracy);
    println!("mean_accuracy: {:.4}", s.mean_accuracy);
    println!("mean_iou: {:.4}", s.mean_iou);
    println!("fw_iou: {:.4}", s.frequency_weighted_iou);
    for (stage, rate) in &report.throughput {
        println!("images_per_s_{stage}: {rate:.2}");
    }
    Ok(())
}
