//! Training: SGD steps on a fixed batch reduce the loss beyond noise; `train` writes its checkpoint, metrics, confusion
//! matrix and model, stops on request with a checkpoint, and resumes from it; saved models load back identically.

use std::sync::atomic::AtomicBool;

use burn::module::Module;
use burn::optim::{GradientsParams, SgdConfig};
use burn::tensor::{Device, Int, Tensor, TensorData};
use matfusion_segment::data::{load_label_folder, make_batch, render_synthetic, SyntheticData};
use matfusion_segment::train::{nll_loss, patch_nll_loss, train, TrainConfig, TrainingData};
use matfusion_segment::{Architecture, ModelCard, SegmentationModel, SegmentationNet};
use matfusion_synth::rng::Rng;
use matfusion_synth::{TextureLibrary, TextureSearch};

fn tiny_data(seed: u64) -> SyntheticData {
    SyntheticData {
        presets: vec!["office".into(), "kitchen".into()],
        seeds: vec![seed],
        frames_per_sequence: 2,
        size: [96, 72],
        ..SyntheticData::default()
    }
}

#[test]
fn sgd_steps_on_a_fixed_batch_reduce_the_loss() {
    let device = Device::flex().autodiff();
    let images = render_synthetic(&tiny_data(8003), &TextureLibrary::load(&TextureSearch::none())).unwrap();
    let batch = make_batch(&images, &[0, 1], [64, 64], None, &mut Rng::new(1));
    let [b, h, w] = batch.shape;
    let rgb = Tensor::<4>::from_data(TensorData::new(batch.rgb, [b, 3, h, w]), &device);
    let labels = Tensor::<3, Int>::from_data(TensorData::new(batch.labels, [b, h, w]), &device);
    let mut net = SegmentationNet::new(Architecture::Lite, 23, None, &device);
    let normalisation = Architecture::Lite.normalisation();
    let mut optim = SgdConfig::new().init();
    let mut losses = Vec::new();
    for _ in 0..12 {
        let loss = nll_loss(net.log_probabilities(rgb.clone(), normalisation).unwrap(), labels.clone(), true);
        losses.push(loss.clone().into_scalar::<f32>());
        let grads = GradientsParams::from_grads(loss.backward(), &net);
        net = optim.step(0.05, net, grads);
    }
    println!("losses: {losses:?}");
    // Zero-initialised scores start at ln 23 = 3.14 exactly; a working backward pass must go well below it.
    assert!((losses[0] - 23f32.ln()).abs() < 1e-3, "{}", losses[0]);
    let last = losses[losses.len() - 1];
    assert!(last < 0.8 * losses[0], "loss {} → {last}", losses[0]);
}

#[test]
fn train_checkpoints_stops_resumes_and_writes_a_loadable_model() {
    let library = TextureLibrary::load(&TextureSearch::none());
    let mut config = TrainConfig::preset("cpu-tiny").unwrap();
    config.synthetic = Some(tiny_data(8004));
    config.validation = tiny_data(8005);
    config.stages[0].iterations = 4;
    config.checkpoint_every = 2;
    let images = render_synthetic(config.synthetic.as_ref().unwrap(), &library).unwrap();
    let validation = render_synthetic(&config.validation, &library).unwrap();
    let data = TrainingData { images, validation, patches: None };
    let card = ModelCard::untrained(Architecture::Lite, None, [96, 72]);
    let out = tempfile::tempdir().unwrap();

    // Stop requested from the start: the first iteration checkpoints and reports the interruption.
    let stop = AtomicBool::new(true);
    let err = train(&config, card.clone(), &data, out.path(), &stop, |_| {}).unwrap_err();
    assert!(err.to_string().contains("interrupted"), "{err}");
    let resume = std::fs::read_to_string(out.path().join("resume.toml")).unwrap();
    assert!(resume.contains("iteration = 1"), "{resume}");

    let stop = AtomicBool::new(false);
    let mut seen = Vec::new();
    let report = train(&config, card, &data, out.path(), &stop, |p| seen.push(p.iteration)).unwrap();
    assert_eq!(seen, vec![2, 3, 4], "resumed after iteration 1");
    assert!(!out.path().join("resume.toml").exists());
    let metrics = std::fs::read_to_string(out.path().join("metrics.csv")).unwrap();
    assert!(metrics.lines().count() >= 2, "{metrics}");
    let confusion = std::fs::read_to_string(out.path().join("confusion.csv")).unwrap();
    assert_eq!(confusion.lines().count(), 24);

    let device = Device::flex();
    let model = SegmentationModel::load(&report.model.display().to_string(), &device).unwrap();
    assert!(model.has_material_classes());
    let again = SegmentationModel::load(&report.model.display().to_string(), &device).unwrap();
    let a = model.predict(&data.validation[0].rgb, None, None, &device).unwrap();
    let b = again.predict(&data.validation[0].rgb, None, None, &device).unwrap();
    assert_eq!(a, b);
    assert!(model.net.num_params() > 3_000_000);
}

#[test]
fn bad_model_files_are_refused_with_their_name() {
    let device = Device::flex();
    let dir = tempfile::tempdir().unwrap();
    let weights = dir.path().join("m.safetensors");
    // A missing model file is named as itself; a present one without its card names the card.
    let err = SegmentationModel::load(&weights.display().to_string(), &device).unwrap_err().to_string();
    assert!(err.contains("m.safetensors: no such weights file"), "{err}");
    std::fs::write(&weights, b"not safetensors").unwrap();
    let err = SegmentationModel::load(&weights.display().to_string(), &device).unwrap_err().to_string();
    assert!(err.contains("m.toml"), "{err}");
    let card = ModelCard::untrained(Architecture::Lite, None, [64, 48]);
    std::fs::write(dir.path().join("m.toml"), toml::to_string(&card).unwrap()).unwrap();
    let err = SegmentationModel::load(&weights.display().to_string(), &device).unwrap_err().to_string();
    assert!(err.contains("m.safetensors"), "{err}");
    // A card whose input size would make a zero-sized or gigantic network input.
    let net = SegmentationNet::new(Architecture::Lite, card.classes.len(), None, &device);
    SegmentationModel { net, card }.save(&weights).unwrap();
    assert!(SegmentationModel::load(&weights.display().to_string(), &device).is_ok());
    let saved: ModelCard = toml::from_str(&std::fs::read_to_string(dir.path().join("m.toml")).unwrap()).unwrap();
    for input_size in [[0, 48], [64, 100_000]] {
        let edited = ModelCard { input_size, ..saved.clone() };
        std::fs::write(dir.path().join("m.toml"), toml::to_string(&edited).unwrap()).unwrap();
        let err = SegmentationModel::load(&weights.display().to_string(), &device).unwrap_err().to_string();
        assert!(err.contains("m.safetensors") && err.contains("input_size"), "{input_size:?}: {err}");
    }
}

#[test]
fn label_folders_with_values_outside_the_materials_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::create_dir_all(dir.path().join("rgb")).unwrap();
    std::fs::create_dir_all(dir.path().join("labels")).unwrap();
    let rgb = matfusion_core::Image::filled(8, 6, 3, 100u8);
    matfusion_io::images::write_png_u8(&dir.path().join("rgb/a.png"), &rgb).unwrap();
    let mut labels = matfusion_core::Image::filled(8, 6, 1, 3u8);
    labels.pixel_mut(0, 0)[0] = 255; // unlabelled: fine
    matfusion_io::labels::write_label_png(&dir.path().join("labels/a.png"), &labels).unwrap();
    assert_eq!(load_label_folder(dir.path()).unwrap().len(), 1);
    labels.pixel_mut(5, 2)[0] = 30;
    matfusion_io::labels::write_label_png(&dir.path().join("labels/a.png"), &labels).unwrap();
    let err = load_label_folder(dir.path()).unwrap_err().to_string();
    assert!(err.contains("a.png") && err.contains("label 30 at pixel (5, 2)"), "{err}");
}

#[test]
fn seed_stages_grow_fcn32s_into_fcn8s_and_add_the_crf_rnn() {
    let library = TextureLibrary::load(&TextureSearch::none());
    let mut config = TrainConfig::preset("seed-gpu").unwrap();
    assert_eq!(config.device, matfusion_segment::ComputeDevice::Cuda(0));
    // The seed's recipe on this machine's CPU (a GPU, when one is lent, runs the same stages).
    config.device = matfusion_segment::ComputeDevice::Cpu;
    config.synthetic = Some(tiny_data(8006));
    config.validation = SyntheticData { presets: vec!["office".into()], frames_per_sequence: 1, ..tiny_data(8007) };
    config.crop = [48, 48];
    for stage in &mut config.stages {
        stage.iterations = 1;
    }
    // FCN-8s has 134 M parameters (538 MB a file): only the final model is written.
    config.checkpoint_every = 0;
    let images = render_synthetic(config.synthetic.as_ref().unwrap(), &library).unwrap();
    let validation = render_synthetic(&config.validation, &library).unwrap();
    let data = TrainingData { images, validation, patches: None };
    let out = tempfile::tempdir().unwrap();
    let mut stages = Vec::new();
    let card = ModelCard::untrained(Architecture::Fcn8s, None, [96, 72]);
    let report = train(&config, card, &data, out.path(), &AtomicBool::new(false), |p| stages.push(p.stage)).unwrap();
    assert_eq!(stages, vec![0, 1, 2, 3]);
    let model = SegmentationModel::load(&report.model.display().to_string(), &Device::flex()).unwrap();
    assert_eq!(model.net.network.head().level, matfusion_segment::nets::head::SkipLevel::Fcn8s);
    assert_eq!(model.card.crf.as_ref().map(|c| c.iterations), Some(5));
    assert!(model.net.crf.is_some());
    let metrics = std::fs::read_to_string(out.path().join("metrics.csv")).unwrap();
    for stage in ["fcn32s", "fcn16s", "fcn8s", "crf-rnn"] {
        assert!(metrics.contains(&format!("\n{stage},1,")), "{metrics}");
    }
}

#[test]
fn a_patch_stage_trains_the_net_as_a_patch_classifier_on_minc_style_patches() {
    use matfusion_segment::data::{PatchData, PatchSet};
    use matfusion_segment::train::Stage;
    use matfusion_synth::patches::{write_patches, PatchConfig};
    use matfusion_synth::{Preset, Sequence, SynthConfig};

    // MINC-2500's layout (images/<class>/<class>_NNNNNN.png, labels/train1.txt), cut from the synthetic world.
    let library = TextureLibrary::load(&TextureSearch::none());
    let dir = tempfile::tempdir().unwrap();
    let synth =
        SynthConfig { preset: Preset::Office, seed: 8010, frames: 60, width: 160, height: 120, ..Default::default() };
    let sequence = Sequence::new(&synth, &library).unwrap();
    let root = dir.path().join("minc");
    let patch_config = PatchConfig { patches: 400, side_at_640: 160, ..Default::default() };
    write_patches(&[sequence], &patch_config, &root, |_| {}).unwrap();
    let patch_data = PatchData { folders: vec![root.clone()], split: Some("train1".into()), size: 32 };
    let set = PatchSet::open(&patch_data).unwrap();
    assert!(set.items.len() >= 40, "{} patches", set.items.len());
    let classes: std::collections::BTreeSet<u8> = set.items.iter().map(|i| i.1).collect();
    assert!(classes.len() >= 4, "{classes:?}");

    let mut config = TrainConfig::preset("cpu-tiny").unwrap();
    config.synthetic = Some(tiny_data(8011));
    config.validation = tiny_data(8012);
    config.patches = Some(patch_data.clone());
    config.batch_size = 6;
    config.checkpoint_every = 0;
    config.stages = vec![
        Stage { name: "patches".into(), patches: true, iterations: 40, learning_rate: 0.02, ..Stage::default() },
        Stage { name: "fcn".into(), iterations: 2, ..Stage::default() },
    ];
    let data = TrainingData {
        images: render_synthetic(config.synthetic.as_ref().unwrap(), &library).unwrap(),
        validation: render_synthetic(&config.validation, &library).unwrap(),
        patches: Some(set),
    };
    let out = tempfile::tempdir().unwrap();
    let mut losses = Vec::new();
    let card = ModelCard::untrained(Architecture::Lite, None, [96, 72]);
    train(&config, card, &data, out.path(), &AtomicBool::new(false), |p| {
        if p.stage == 0 {
            losses.push(p.loss)
        }
    })
    .unwrap();
    println!("patch losses: {losses:?}");
    // Zero-initialised scores classify every patch as uniform: ln 23 exactly; training must go well below it.
    assert!((losses[0] - 23f32.ln()).abs() < 1e-3, "{}", losses[0]);
    let late = losses[losses.len() - 10..].iter().sum::<f32>() / 10.0;
    assert!(late < 0.85 * 23f32.ln(), "mean of the last 10 patch losses {late}");
    let metrics = std::fs::read_to_string(out.path().join("metrics.csv")).unwrap();
    assert!(metrics.lines().any(|l| l.starts_with("patches,40,")), "{metrics}");

    // The loss itself: uniform scores give ln L whatever the label.
    let device = Device::flex();
    let zero = Tensor::<4>::zeros([2, 23, 3, 3], &device);
    let labels = Tensor::<1, Int>::from_data(TensorData::new(vec![0i64, 22], [2]), &device);
    assert!((patch_nll_loss(zero, labels).into_scalar::<f32>() - 23f32.ln()).abs() < 1e-5);

    // A split list that is missing, and a class MINC does not have, are errors naming them.
    let err =
        PatchSet::open(&PatchData { split: Some("train9".into()), ..patch_data.clone() }).unwrap_err().to_string();
    assert!(err.contains("train9.txt"), "{err}");
    std::fs::create_dir_all(root.join("images/unobtainium")).unwrap();
    std::fs::write(root.join("images/unobtainium/x.png"), b"").unwrap();
    let err = PatchSet::open(&PatchData { split: None, ..patch_data }).unwrap_err().to_string();
    assert!(err.contains("unobtainium") && err.contains("not a MINC class"), "{err}");
}
