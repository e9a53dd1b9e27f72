//! `matfusion synth`: render a synthetic material world sequence (or training patches).

use std::path::PathBuf;

use super::progress_bar;
use anyhow::{bail, Context, Result};
use matfusion_core::material::NUM_MATERIALS;
use matfusion_core::Material;
use matfusion_synth::patches::{write_patches, PatchConfig};
use matfusion_synth::sequence::{read_scene_config, write_contact_sheet};
use matfusion_synth::{write_tum_folder, PathKind, Preset, Sequence, SynthConfig, TextureLibrary, TextureSearch};

/// Arguments of `synth`.
#[derive(clap::Args)]
pub struct Args {
    /// Output folder (must not exist or be empty).
    #[arg(long)]
    out: PathBuf,
    /// Scene preset: office, lab, kitchen, corridor, decommissioning.
    #[arg(long, default_value = "office")]
    scene: String,
    /// Seed of the room, path and noise.
    #[arg(long, default_value_t = 7)]
    seed: u64,
    /// Number of frames.
    #[arg(long, default_value_t = 300)]
    frames: usize,
    /// Frame rate, Hz.
    #[arg(long, default_value_t = 30.0)]
    fps: f64,
    /// Image width.
    #[arg(long, default_value_t = 640)]
    width: u32,
    /// Image height.
    #[arg(long, default_value_t = 480)]
    height: u32,
    /// Camera path: handheld, orbit, loop (returns to its start).
    #[arg(long, default_value = "handheld")]
    path: String,
    /// Peak camera speed, m/s.
    #[arg(long, default_value_t = 0.3)]
    speed: f64,
    /// Peak rotation rate, degrees/s (TUM fr1/rpy: about 90).
    #[arg(long, default_value_t = 30.0)]
    rotation_dps: f64,
    /// Write exact depth instead of Kinect-like depth.
    #[arg(long)]
    clean_depth: bool,
    /// Average sub-frame renders (motion blur).
    #[arg(long)]
    motion_blur: bool,
    /// Re-render from a `scene.toml` written by an earlier run (other scene flags are ignored).
    #[arg(long)]
    from_scene: Option<PathBuf>,
    /// Instead of a sequence, write N MINC-2500-style patches (folder per class) and full-frame label images, from
    /// all five presets in turn (`--scene` is ignored; `--frames` frames of each).
    #[arg(long)]
    patches: Option<usize>,
    /// Also write a contact sheet PNG of a few frames with their label overlays.
    #[arg(long)]
    contact_sheet: Option<PathBuf>,
}

fn config_from(args: &Args) -> Result<SynthConfig> {
    if let Some(path) = &args.from_scene {
        return Ok(read_scene_config(path)?);
    }
    let Some(preset) = Preset::from_name(&args.scene) else {
        bail!("unknown scene `{}`: use office, lab, kitchen, corridor or decommissioning", args.scene);
    };
    let kind = match args.path.as_str() {
        "handheld" => PathKind::Handheld,
        "orbit" => PathKind::Orbit,
        "loop" => PathKind::Loop,
        other => bail!("unknown path `{other}`: use handheld, orbit or loop"),
    };
    let mut config = SynthConfig {
        preset,
        seed: args.seed,
        frames: args.frames,
        fps: args.fps,
        width: args.width,
        height: args.height,
        motion_blur: args.motion_blur,
        ..SynthConfig::default()
    };
    config.path.kind = kind;
    config.path.speed_mps = args.speed;
    config.path.rotation_dps = args.rotation_dps;
    config.depth_noise.enabled = !args.clean_depth;
    config.validate()?;
    Ok(config)
}

/// Renders and writes.
pub fn run(args: &Args) -> Result<()> {
    let config = config_from(args)?;
    let library = TextureLibrary::load(&TextureSearch::default());
    let start = std::time::Instant::now();
    if let Some(n) = args.patches {
        let sequences = Preset::ALL
            .into_iter()
            .map(|preset| Sequence::new(&SynthConfig { preset, ..config.clone() }, &library))
            .collect::<matfusion_core::Result<Vec<_>>>()?;
        let bar = progress_bar(n, "patches");
        let patch_config = PatchConfig { patches: n, ..PatchConfig::default() };
        let summary = write_patches(&sequences, &patch_config, &args.out, |k| bar.set_position(k as u64))?;
        bar.finish_and_clear();
        println!("out: {}", args.out.display());
        println!("patches: {}", summary.patches);
        println!("frames_rendered: {}", summary.frames);
        for (class, count) in Material::ALL.iter().zip(summary.per_class) {
            println!("patches_{}: {count}", class.minc_name());
        }
        return Ok(());
    }
    let sequence = Sequence::new(&config, &library)?;
    let bar = progress_bar(config.frames, "rendering");
    let histogram = write_tum_folder(&sequence, &args.out, |k| bar.set_position(k as u64))?;
    bar.finish_and_clear();
    let seconds = start.elapsed().as_secs_f64();
    if let Some(sheet) = &args.contact_sheet {
        write_contact_sheet(&sequence, 6, sheet).with_context(|| format!("{}: contact sheet", sheet.display()))?;
    }
    let total: u64 = histogram.iter().sum();
    println!("out: {}", args.out.display());
    println!("frames: {}", config.frames);
    println!("photographic_textures: {}", library.photographic_count());
    if !library.missing_packages().is_empty() {
        println!("missing_texture_packages: {}", library.missing_packages().join(","));
    }
    println!("render_fps: {:.2}", config.frames as f64 / seconds);
    for (i, count) in histogram.iter().enumerate() {
        let name = if i < NUM_MATERIALS { Material::ALL[i].minc_name() } else { "unknown" };
        println!("class_fraction_{name}: {:.5}", *count as f64 / total.max(1) as f64);
    }
    Ok(())
}
