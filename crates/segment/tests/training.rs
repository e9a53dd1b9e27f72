//! Training: SGD steps on a fixed batch reduce the loss beyond noise; `train` writes its checkpoint, metrics, confusion
//! matrix and model, stops on request with a checkpoint, and resumes from it; saved models load back identically.

use std::sync::atomic::AtomicBool;

use burn::module::Module;
use burn::optim::{GradientsParams, SgdConfig};
use burn::tensor::{Device, Int, Tensor, TensorData};
use matfusion_segment::data::{make_batch, render_synthetic, SyntheticData};
use matfusion_segment::train::{nll_loss, train, TrainConfig};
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
    let card = ModelCard::untrained(Architecture::Lite, None, [96, 72]);
    let out = tempfile::tempdir().unwrap();

    // Stop requested from the start: the first iteration checkpoints and reports the interruption.
    let stop = AtomicBool::new(true);
    let err = train(&config, card.clone(), &images, &validation, out.path(), &stop, |_| {}).unwrap_err();
    assert!(err.to_string().contains("interrupted"), "{err}");
    let resume = std::fs::read_to_string(out.path().join("resume.toml")).unwrap();
    assert!(resume.contains("iteration = 1"), "{resume}");

    let stop = AtomicBool::new(false);
    let mut seen = Vec::new();
    let report = train(&config, card, &images, &validation, out.path(), &stop, |p| seen.push(p.iteration)).unwrap();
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
    let a = model.predict(&validation[0].rgb, None, None, &device).unwrap();
    let b = again.predict(&validation[0].rgb, None, None, &device).unwrap();
    assert_eq!(a, b);
    assert!(model.net.num_params() > 3_000_000);
}

#[test]
fn bad_model_files_are_refused_with_their_name() {
    let device = Device::flex();
    let dir = tempfile::tempdir().unwrap();
    let weights = dir.path().join("m.safetensors");
    let err = SegmentationModel::load(&weights.display().to_string(), &device).unwrap_err().to_string();
    assert!(err.contains("m.toml"), "{err}");
    let card = ModelCard::untrained(Architecture::Lite, None, [64, 48]);
    std::fs::write(dir.path().join("m.toml"), toml::to_string(&card).unwrap()).unwrap();
    std::fs::write(&weights, b"not safetensors").unwrap();
    let err = SegmentationModel::load(&weights.display().to_string(), &device).unwrap_err().to_string();
    assert!(err.contains("m.safetensors"), "{err}");
}

#[test]
fn seed_stages_grow_fcn32s_into_fcn8s_and_add_the_crf_rnn() {
    let library = TextureLibrary::load(&TextureSearch::none());
    let mut config = TrainConfig::preset("seed-gpu").unwrap();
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
    let out = tempfile::tempdir().unwrap();
    let mut stages = Vec::new();
    let card = ModelCard::untrained(Architecture::Fcn8s, None, [96, 72]);
    let report =
        train(&config, card, &images, &validation, out.path(), &AtomicBool::new(false), |p| stages.push(p.stage))
            .unwrap();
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
