//! Inference time of every network at 224², 320×240 and 500² on this CPU, with and without the CRF-RNN layer
//! (T = 5), side by side with ONNX Runtime on the same FCN-8s graph (`../shared/bench/ort_fcn_bench.py`, random
//! weights, run in the same process tree right after ours); and the shipped default model's scores on synthetic
//! frames it never saw (FCN alone, CRF-RNN 5 and 10 iterations); and, on request, the training throughput of each
//! of the seed's stages on this CPU.
//!
//! Run: `cargo bench -p matfusion-segment --bench networks` (prints `key: value` lines). Environment:
//! `NET_BENCH=speed,accuracy,training` (parts; `training` only when named), `NET_BENCH_NETS=lite,fcn8s-slim,fcn8s,…`,
//! `NET_BENCH_REPEATS` (3), `NET_BENCH_TRAIN_ITERATIONS` (4 per stage), `ORT_PYTHON` (a Python with onnx +
//! onnxruntime; `$BENCH_VENV/venv/bin/python` by default; `none` skips it).

use std::path::PathBuf;
use std::process::Command;
use std::time::Instant;

use burn::tensor::{Device, Distribution, Tensor, TensorData};
use matfusion_segment::data::{render_synthetic, PatchData, PatchSet, SyntheticData};
use matfusion_segment::nets::head::SkipLevel;
use matfusion_segment::train::{evaluate, train, Stage, TrainConfig, TrainingData};
use matfusion_segment::{Architecture, CrfRnn, CrfRnnConfig, ModelCard, Network, SegmentationModel};
use matfusion_synth::patches::{write_patches, PatchConfig};
use matfusion_synth::{Preset, Sequence, SynthConfig, TextureLibrary, TextureSearch};

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn env_list(name: &str, default: &str) -> Vec<String> {
    std::env::var(name).unwrap_or_else(|_| default.into()).split(',').map(|s| s.trim().to_string()).collect()
}

/// The networks of `NET_BENCH_NETS` (`default` without it); an unknown name is reported and skipped.
fn networks(default: &str) -> Vec<Architecture> {
    env_list("NET_BENCH_NETS", default)
        .iter()
        .filter_map(|name| {
            let architecture = Architecture::from_name(name);
            if architecture.is_none() {
                println!("unknown network {name}");
            }
            architecture
        })
        .collect()
}

fn ort_python() -> Option<PathBuf> {
    match std::env::var("ORT_PYTHON") {
        Ok(p) if p == "none" => None,
        Ok(p) => Some(PathBuf::from(p)),
        Err(_) => {
            let venv = std::env::var_os("BENCH_VENV")
                .map(PathBuf::from)
                .or_else(|| std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".cache/matfusion-bench")))?;
            Some(venv.join("venv/bin/python")).filter(|p| p.exists())
        }
    }
}

/// ONNX Runtime ms per forward pass of the reference FCN-8s at `h`×`w` (2 threads).
fn ort_ms(python: &PathBuf, h: usize, w: usize, repeats: usize) -> Option<f64> {
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/../../../shared/bench/ort_fcn_bench.py");
    let out = Command::new(python)
        .args([script, "--net", "fcn8s", "--classes", "23", "--threads", "2"])
        .args(["--repeats", &repeats.to_string(), "--size", &h.to_string(), &w.to_string()])
        .output()
        .ok()?;
    let key = format!("ms_median_{h}x{w}:");
    let text = String::from_utf8_lossy(&out.stdout);
    text.lines().find_map(|l| l.strip_prefix(&key)).and_then(|v| v.trim().parse().ok())
}

/// A real TUM fr1 frame resized (nearest neighbour) to `w × h`, planar RGB 0–255; uniform noise when the shared
/// data is missing (then the CRF figures are a worst case, said on the output).
fn real_frame(w: usize, h: usize) -> Vec<f32> {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../../shared/data/tum_fr1_rpy_head/rgb/1305031237.493702.png");
    let Ok(rgb) = matfusion_io::images::read_colour(&path) else {
        println!("crf_image: uniform noise ({} unreadable)", path.display());
        return matfusion_crf::testing::uniform_f32(9, 3 * w * h).iter().map(|v| 255.0 * v).collect();
    };
    let (iw, ih) = (rgb.width() as usize, rgb.height() as usize);
    let mut planar = vec![0f32; 3 * w * h];
    for y in 0..h {
        for x in 0..w {
            let p = rgb.pixel((x * iw / w) as u32, (y * ih / h) as u32);
            for c in 0..3 {
                planar[c * w * h + y * w + x] = p[c] as f32;
            }
        }
    }
    planar
}

fn speed() {
    let device = Device::flex();
    let repeats: usize = std::env::var("NET_BENCH_REPEATS").ok().and_then(|v| v.parse().ok()).unwrap_or(3);
    let ort = ort_python();
    println!("threads: {}", rayon::current_num_threads());
    for architecture in networks("lite,fcn8s-slim,fcn32s,fcn8s") {
        let net = Network::new(architecture, 23, &device);
        let crf = CrfRnn::new(23, CrfRnnConfig::default(), &device);
        let coarse_crf = CrfRnn::new(23, CrfRnnConfig { subsample: 2, ..CrfRnnConfig::default() }, &device);
        for (h, w) in [(224usize, 224usize), (240, 320), (500, 500)] {
            let input = Tensor::<4>::random([1, 3, h, w], Distribution::Uniform(-1.0, 1.0), &device);
            // The CRF's cost follows the image (its bilateral lattice has a point per distinct colour cell): a real
            // TUM frame, not noise, which would give every pixel its own cell.
            let image = Tensor::<4>::from_data(TensorData::new(real_frame(w, h), [1, 3, h, w]), &device);
            let _ = net.forward(input.clone()).into_data(); // warm-up
            let (mut plain, mut with_crf, mut with_coarse_crf) = (Vec::new(), Vec::new(), Vec::new());
            for _ in 0..repeats {
                let start = Instant::now();
                let logits = net.forward(input.clone());
                // Reading the data back forces the computation to finish before the clock stops.
                drop(logits.clone().into_data());
                plain.push(start.elapsed().as_secs_f64() * 1e3);
                drop(crf.forward(logits.clone(), image.clone()).expect("shapes fit").into_data());
                with_crf.push(start.elapsed().as_secs_f64() * 1e3);
                let coarse_start = Instant::now();
                drop(coarse_crf.forward(logits, image.clone()).expect("shapes fit").into_data());
                with_coarse_crf.push(plain.last().copied().unwrap_or(0.0) + coarse_start.elapsed().as_secs_f64() * 1e3);
            }
            let key = format!("{}_{}x{}", architecture.name(), w, h);
            println!("{key}_ms: {:.1}", median(plain));
            println!("{key}_crf5_ms: {:.1}", median(with_crf));
            println!("{key}_crf5_subsample2_ms: {:.1}", median(with_coarse_crf));
            if architecture == Architecture::Fcn8s {
                if let Some(python) = &ort {
                    match ort_ms(python, h, w, repeats) {
                        Some(ms) => println!("onnxruntime_fcn8s_{w}x{h}_ms: {ms:.1}"),
                        None => println!("onnxruntime_fcn8s_{w}x{h}_ms: failed"),
                    }
                }
            }
        }
    }
}

fn accuracy() {
    let device = Device::flex();
    let model = SegmentationModel::load_default(&device).expect("the built-in model loads");
    let library = TextureLibrary::load(&TextureSearch::default());
    let data = SyntheticData { seeds: vec![8950, 8951], frames_per_sequence: 4, ..SyntheticData::default() };
    let frames = render_synthetic(&data, &library).expect("renders");
    println!(
        "heldout_frames: {} (presets {:?}, seeds {:?}, {}x{})",
        frames.len(),
        data.presets,
        data.seeds,
        data.size[0],
        data.size[1]
    );
    for (t, subsample) in [(0usize, 1usize), (5, 1), (10, 1), (5, 2), (10, 2)] {
        let net = model.net.with_crf_iterations(t).with_crf_subsample(subsample);
        let variant = SegmentationModel { net, card: model.card.clone() };
        let start = Instant::now();
        let s = evaluate(&variant, &frames, &device).expect("evaluates").scores();
        let ms = start.elapsed().as_secs_f64() * 1e3 / frames.len() as f64;
        let name =
            if subsample == 1 { format!("default_crf{t}") } else { format!("default_crf{t}_subsample{subsample}") };
        println!(
            "{name}: pixel_acc {:.4} mean_acc {:.4} miou {:.4} fwiou {:.4} ms_per_frame {ms:.1}",
            s.pixel_accuracy, s.mean_accuracy, s.mean_iou, s.frequency_weighted_iou
        );
    }
}

/// The seed's training stages for `architecture`: patch fine-tuning, then (VGG-16) FCN-32s → 16s → 8s or (the
/// light net) its FCN, then CRF-RNN end to end with T = 5; `iterations` SGD steps each.
fn training_stages(architecture: Architecture, iterations: usize) -> Vec<Stage> {
    let stage = |name: &str, level, crf_iterations, patches| Stage {
        name: name.into(),
        level,
        crf_iterations,
        iterations,
        learning_rate: 1e-3,
        patches,
        ..Stage::default()
    };
    let mut stages = match architecture {
        Architecture::Lite => vec![stage("patches", None, 0, true), stage("fcn", None, 0, false)],
        // The patch classifier is the 32s net (VGG-16 with fc6/fc7 as convolutions), grown from there.
        _ => vec![
            stage("patches", Some(SkipLevel::Fcn32s), 0, true),
            stage("fcn32s", Some(SkipLevel::Fcn32s), 0, false),
            stage("fcn16s", Some(SkipLevel::Fcn16s), 0, false),
            stage("fcn8s", Some(SkipLevel::Fcn8s), 0, false),
        ],
    };
    let last_level = stages.last().and_then(|s| s.level);
    stages.push(stage("crf-rnn", last_level, 5, false));
    stages
}

/// Training images per second of every stage of [`training_stages`], at the CPU presets' 224² crops (batch 8 for the
/// light net as `cpu-lite`; batch 1 for VGG-16, as the seed trains it) on a few synthetic frames and patches. Each
/// stage's first step is left out of its figure (the first use of every layer's buffers), and so is the validation
/// at its end.
fn training() {
    let iterations: usize =
        std::env::var("NET_BENCH_TRAIN_ITERATIONS").ok().and_then(|v| v.parse().ok()).unwrap_or(4).max(2);
    let library = TextureLibrary::load(&TextureSearch::default());
    let dir = tempfile::tempdir().expect("a temporary folder");
    let synth =
        SynthConfig { preset: Preset::Office, seed: 8030, frames: 60, width: 320, height: 240, ..Default::default() };
    let sequence = Sequence::new(&synth, &library).expect("the office renders");
    let patch_root = dir.path().join("patches");
    let patch_config = PatchConfig { patches: 200, ..Default::default() };
    write_patches(&[sequence], &patch_config, &patch_root, |_| {}).expect("patches written");
    let patch_data = PatchData { folders: vec![patch_root], split: None, size: 224 };
    let frames = |seed: u64, count: usize, size: [u32; 2]| SyntheticData {
        presets: vec!["office".into()],
        seeds: vec![seed],
        frames_per_sequence: count,
        size,
        ..SyntheticData::default()
    };
    let data = TrainingData {
        images: render_synthetic(&frames(8031, 4, [320, 240]), &library).expect("frames render"),
        validation: render_synthetic(&frames(8032, 1, [96, 72]), &library).expect("frames render"),
        patches: Some(PatchSet::open(&patch_data).expect("patches listed")),
    };
    println!("threads: {}", rayon::current_num_threads());
    for architecture in networks("lite,fcn8s") {
        let batch_size = if architecture == Architecture::Lite { 8 } else { 1 };
        let config = TrainConfig {
            architecture,
            patches: Some(patch_data.clone()),
            batch_size,
            stages: training_stages(architecture, iterations),
            checkpoint_every: 0,
            validate_every: iterations,
            ..TrainConfig::default()
        };
        // The clock of each stage's first step and of its last.
        let mut clocks: Vec<(Option<Instant>, Option<Instant>)> = vec![(None, None); config.stages.len()];
        let card = ModelCard::untrained(architecture, None, [224, 224]);
        let out = dir.path().join(architecture.name());
        let stop = std::sync::atomic::AtomicBool::new(false);
        train(&config, card, &data, &out, &stop, |p| {
            let clock = &mut clocks[p.stage];
            match p.iteration {
                1 => clock.0 = Some(Instant::now()),
                i if i == p.iterations => clock.1 = Some(Instant::now()),
                _ => {}
            }
        })
        .expect("training runs");
        for (stage, clock) in config.stages.iter().zip(&clocks) {
            if let (Some(first), Some(last)) = clock {
                let images = (iterations - 1) * batch_size;
                let rate = images as f64 / (*last - *first).as_secs_f64().max(1e-9);
                println!(
                    "train_{}_{}_images_per_s: {rate:.3} (224x224, batch {batch_size})",
                    architecture.name(),
                    stage.name
                );
            }
        }
        let _ = std::fs::remove_dir_all(&out);
    }
}

fn main() {
    // As the `matfusion` tool runs (see `matfusion_core::memory`).
    println!("allocator_keeps_freed_memory: {}", matfusion_core::memory::keep_freed_memory());
    let parts = env_list("NET_BENCH", "speed,accuracy");
    if parts.iter().any(|p| p == "accuracy") {
        accuracy();
    }
    if parts.iter().any(|p| p == "speed") {
        speed();
    }
    if parts.iter().any(|p| p == "training") {
        training();
    }
}
