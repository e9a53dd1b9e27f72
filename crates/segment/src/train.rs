//! Training (`matfusion train --config FILE`): the seed's stages — patch fine-tuning of the backbone classifier on
//! MINC-style patches, FCN-32s → 16s → 8s (for VGG-16; the light network is FCN-8s-style from the start), then the
//! net with the CRF-RNN layer end to end — with SGD, momentum and weight decay, checkpoints and resume, validation
//! scores to a CSV and the final confusion matrix.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use burn::grad_clipping::GradientClippingConfig;
use burn::module::Module;
use burn::optim::decay::WeightDecayConfig;
use burn::optim::momentum::MomentumConfig;
use burn::optim::{GradientsParams, SgdConfig};
use burn::tensor::{Device, Int, Tensor, TensorData};
use matfusion_core::material::NUM_MATERIALS;
use matfusion_eval::segmentation::{ConfusionMatrix, SegmentationScores};
use matfusion_synth::rng::Rng;
use serde::{Deserialize, Serialize};

use crate::data::{make_batch, Augmentation, LabelledImage, PatchData, PatchSet, SyntheticData, IGNORE};
use crate::import::efficientnet::load_efficientnet_lite0;
use crate::import::torch_legacy::read_legacy_checkpoint;
use crate::model::{ModelCard, SegmentationModel, SegmentationNet, MIN_INPUT_SIZE};
use crate::nets::head::SkipLevel;
use crate::nets::{Architecture, Network};
use crate::{ComputeDevice, CrfRnn, CrfRnnConfig, SegmentError};

/// One training stage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct Stage {
    /// Name in logs and the metrics CSV.
    pub name: String,
    /// For the VGG-16 FCNs: the skip level this stage trains (the net is grown to it, FCN's "surgery").
    pub level: Option<SkipLevel>,
    /// CRF-RNN iterations T in this stage (0 = FCN alone).
    pub crf_iterations: usize,
    /// SGD iterations (batches).
    pub iterations: usize,
    /// Learning rate.
    pub learning_rate: f64,
    /// Momentum.
    pub momentum: f64,
    /// L2 weight decay.
    pub weight_decay: f32,
    /// Each parameter's gradient is scaled down to at most this L2 norm (0 = no clipping): fine-tuning with small
    /// batches on CPU otherwise diverges on the occasional extreme batch.
    pub gradient_clip_norm: f32,
    /// Mean loss over labelled pixels (true) or their sum (false, as the reference Caffe FCN solvers).
    pub normalise_loss: bool,
    /// Patch fine-tuning: batches of [`TrainConfig::patches`], one label per patch, the class scores averaged over
    /// the patch (global average pooling: the FCN read as a patch classifier, so the backbone and the scoring layer
    /// learn what MINC's patch CNN learns before the segmentation stages).
    pub patches: bool,
}

impl Default for Stage {
    fn default() -> Self {
        Stage {
            name: "fcn".into(),
            level: None,
            crf_iterations: 0,
            iterations: 1000,
            learning_rate: 0.005,
            momentum: 0.9,
            weight_decay: 5e-4,
            gradient_clip_norm: 1.0,
            normalise_loss: true,
            patches: false,
        }
    }
}

/// Everything `matfusion train` needs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct TrainConfig {
    /// The network.
    pub architecture: Architecture,
    /// ImageNet weights of the backbone (the EfficientNet-Lite0 `.pth` for `lite`); random initialisation if absent.
    pub imagenet_weights: Option<PathBuf>,
    /// Synthetic training frames.
    pub synthetic: Option<SyntheticData>,
    /// Folders of `rgb/` + `labels/` pairs added to the training set.
    pub folders: Vec<PathBuf>,
    /// MINC-2500-style patches for stages with `patches = true`.
    pub patches: Option<PatchData>,
    /// Synthetic validation frames (use seeds that training does not).
    pub validation: SyntheticData,
    /// Training crop (width, height).
    pub crop: [u32; 2],
    /// Images per batch.
    pub batch_size: usize,
    /// Augmentation of training crops.
    pub augmentation: Augmentation,
    /// The stages in order.
    pub stages: Vec<Stage>,
    /// Seed of batch sampling and augmentation.
    pub seed: u64,
    /// Write a checkpoint every this many iterations and at the end of each stage (0 = only when interrupted).
    pub checkpoint_every: usize,
    /// Validate every this many iterations (0 = once per epoch over the training set).
    pub validate_every: usize,
    /// The CRF-RNN's kernels (initial weights; learned in CRF stages).
    pub crf: CrfRnnConfig,
    /// Where training runs: `cpu`, `cuda` or `cuda:N` (a build with the `cuda` feature).
    pub device: ComputeDevice,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig::cpu_lite()
    }
}

impl TrainConfig {
    /// The `cpu-lite` preset (see [`TrainConfig::preset`]).
    fn cpu_lite() -> Self {
        let validation = SyntheticData { seeds: vec![8900, 8901], frames_per_sequence: 4, ..SyntheticData::default() };
        TrainConfig {
            architecture: Architecture::Lite,
            imagenet_weights: None,
            synthetic: Some(SyntheticData::default()),
            folders: Vec::new(),
            patches: None,
            validation,
            crop: [224, 224],
            batch_size: 8,
            augmentation: Augmentation::default(),
            stages: vec![
                Stage { name: "fcn".into(), iterations: 1500, learning_rate: 0.005, ..Stage::default() },
                Stage {
                    name: "crf-rnn".into(),
                    crf_iterations: 5,
                    iterations: 60,
                    learning_rate: 0.001,
                    ..Stage::default()
                },
            ],
            seed: 8000,
            checkpoint_every: 100,
            validate_every: 0,
            crf: training_crf(),
            device: ComputeDevice::Cpu,
        }
    }

    /// Names of [`TrainConfig::preset`].
    pub const PRESETS: [&'static str; 3] = ["cpu-lite", "cpu-tiny", "seed-gpu"];

    /// `cpu-lite`: the shipped default model's recipe (light net from ImageNet weights, 320×240-scale crops, then
    /// CRF-RNN end to end). `cpu-tiny`: a few iterations for tests and smoke runs. `seed-gpu`: FCN-8s on VGG-16
    /// with the reference FCN/CRF-RNN solvers (batch 1, 500×500, unnormalised loss, momentum 0.99,
    /// learning rates 1e-10 / 1e-12 / 1e-14 for 32s/16s/8s and 1e-13 for CRF-RNN, weight decay 5e-4), on the first
    /// CUDA GPU.
    pub fn preset(name: &str) -> Option<Self> {
        let base = TrainConfig::cpu_lite();
        match name {
            "cpu-lite" => Some(base),
            "cpu-tiny" => Some(TrainConfig {
                synthetic: Some(SyntheticData {
                    seeds: vec![8001],
                    frames_per_sequence: 2,
                    size: [96, 72],
                    ..SyntheticData::default()
                }),
                validation: SyntheticData {
                    seeds: vec![8002],
                    presets: vec!["office".into()],
                    frames_per_sequence: 2,
                    size: [96, 72],
                    ..SyntheticData::default()
                },
                crop: [64, 64],
                batch_size: 2,
                stages: vec![Stage { iterations: 4, ..Stage::default() }],
                checkpoint_every: 2,
                ..base
            }),
            "seed-gpu" => {
                let stage = |name: &str, level, crf_iterations, learning_rate, iterations| Stage {
                    name: name.into(),
                    level: Some(level),
                    crf_iterations,
                    iterations,
                    learning_rate,
                    momentum: 0.99,
                    weight_decay: 5e-4,
                    gradient_clip_norm: 0.0,
                    normalise_loss: false,
                    patches: false,
                };
                Some(TrainConfig {
                    architecture: Architecture::Fcn8s,
                    synthetic: Some(SyntheticData { size: [500, 500], ..SyntheticData::default() }),
                    crop: [500, 500],
                    batch_size: 1,
                    augmentation: Augmentation { scale: [1.0, 1.0], ..Augmentation::default() },
                    stages: vec![
                        stage("fcn32s", SkipLevel::Fcn32s, 0, 1e-10, 100_000),
                        stage("fcn16s", SkipLevel::Fcn16s, 0, 1e-12, 100_000),
                        stage("fcn8s", SkipLevel::Fcn8s, 0, 1e-14, 100_000),
                        stage("crf-rnn", SkipLevel::Fcn8s, 5, 1e-13, 100_000),
                    ],
                    checkpoint_every: 1000,
                    device: ComputeDevice::Cuda(0),
                    ..base
                })
            }
            _ => None,
        }
    }

    /// Reads a TOML file; `preset = "NAME"` in it starts from that preset, other keys override it.
    pub fn from_toml_file(path: &Path) -> Result<Self, SegmentError> {
        let text = std::fs::read_to_string(path).map_err(|e| SegmentError::Data(format!("{}: {e}", path.display())))?;
        let mut table: toml::Table =
            toml::from_str(&text).map_err(|e| SegmentError::Data(crate::model::toml_error(path, &text, &e)))?;
        let preset = match table.remove("preset") {
            Some(toml::Value::String(name)) => TrainConfig::preset(&name).ok_or_else(|| {
                SegmentError::Data(format!("{}: unknown preset {name:?} (known: {:?})", path.display(), Self::PRESETS))
            })?,
            Some(_) => return Err(SegmentError::Data(format!("{}: preset must be a string", path.display()))),
            None => TrainConfig::default(),
        };
        let mut merged = toml::Table::try_from(&preset).map_err(|e| SegmentError::Data(e.to_string()))?;
        for (k, v) in table {
            merged.insert(k, v);
        }
        let mut config: TrainConfig =
            merged.try_into().map_err(|e| SegmentError::Data(format!("{}: {e}", path.display())))?;
        // `~/` in a path means the home folder (the shipped model's config names the weights cache that way).
        if let (Some(p), Some(home)) = (&config.imagenet_weights, std::env::var_os("HOME")) {
            if let Ok(rest) = p.strip_prefix("~") {
                config.imagenet_weights = Some(PathBuf::from(home).join(rest));
            }
        }
        config.validate()?;
        Ok(config)
    }

    /// Checks the settings that would otherwise fail deep inside training.
    pub fn validate(&self) -> Result<(), SegmentError> {
        let bad = |m: String| Err(SegmentError::Data(m));
        if self.batch_size == 0 {
            return bad("batch size must be positive".into());
        }
        if self.stages.is_empty() {
            return bad("no training stages".into());
        }
        let too_small = |size: [u32; 2]| size.iter().any(|&v| v < MIN_INPUT_SIZE);
        if let Some(p) = self.patches.as_ref().filter(|p| p.size < MIN_INPUT_SIZE) {
            return bad(format!("[patches] size {} is below {MIN_INPUT_SIZE} pixels", p.size));
        }
        if too_small(self.crop) {
            return bad(format!("crop {:?} is below {MIN_INPUT_SIZE} pixels", self.crop));
        }
        if let Some(d) = self.synthetic.as_ref().filter(|d| too_small(d.size)) {
            return bad(format!("[synthetic] size {:?} is below {MIN_INPUT_SIZE} pixels", d.size));
        }
        if too_small(self.validation.size) {
            return bad(format!("[validation] size {:?} is below {MIN_INPUT_SIZE} pixels", self.validation.size));
        }
        for s in &self.stages {
            if !(s.learning_rate.is_finite() && s.learning_rate > 0.0 && (0.0..1.0).contains(&s.momentum)) {
                return bad(format!("stage {}: learning rate {} / momentum {}", s.name, s.learning_rate, s.momentum));
            }
            if s.level.is_some() && matches!(self.architecture, Architecture::Lite | Architecture::Fcn8sSlim) {
                return bad(format!("stage {}: skip levels apply to the reference VGG FCNs only", s.name));
            }
            if s.patches && (self.patches.is_none() || s.crf_iterations > 0) {
                return bad(format!("stage {}: a patch stage needs [patches] data and no CRF-RNN", s.name));
            }
        }
        Ok(())
    }
}

/// The CRF-RNN's starting point for fine-tuning: kernel weights 1 (smoothness) and 1.5 (appearance) and θα = 40 px
/// for 320×240 input. With CRF-RNN's normalisation (divide by the filtered ones) each message is an average in
/// [0, 1], so pydensecrf's weights 3 and 10 (made for symmetric normalisation at 640×480) put up to 13 nats of
/// smoothing on a half-trained FCN: the first CRF stage measured here started at a loss of 15 and diverged.
fn training_crf() -> CrfRnnConfig {
    let mut crf = CrfRnnConfig::default();
    crf.crf.compat_gauss = 1.0;
    crf.crf.compat_bilateral = 1.5;
    crf.crf.sxy_bilateral = 40.0;
    crf
}

/// Where a training run is.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrainProgress {
    /// Stage index.
    pub stage: usize,
    /// Iteration within the stage (1-based, done).
    pub iteration: usize,
    /// Iterations of the stage.
    pub iterations: usize,
    /// Loss of this batch.
    pub loss: f32,
    /// Training images per second over the stage so far.
    pub images_per_s: f64,
}

/// What a finished run reports.
#[derive(Debug, Clone)]
pub struct TrainReport {
    /// Final validation scores.
    pub scores: SegmentationScores,
    /// Training throughput per stage (images/s).
    pub throughput: Vec<(String, f64)>,
    /// The final model's path.
    pub model: PathBuf,
}

#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
struct Resume {
    stage: usize,
    iteration: usize,
}

/// Negative log-likelihood of `labels` under `log_p` [B, L, H, W], ignoring [`IGNORE`].
pub fn nll_loss(log_p: Tensor<4>, labels: Tensor<3, Int>, normalise: bool) -> Tensor<1> {
    let valid = labels.clone().not_equal_elem(IGNORE as i64);
    let safe = labels.mask_fill(valid.clone().bool_not(), 0);
    let picked: Tensor<3> = log_p.gather(1, safe.unsqueeze_dim::<4>(1)).squeeze_dim::<3>(1);
    let mask = valid.float();
    let total = (picked * mask.clone()).sum().neg();
    if normalise {
        total / mask.sum().clamp_min(1.0)
    } else {
        total
    }
}

/// Patch classification loss: the class scores `logits` [B, L, H, W] averaged over each patch, then the negative
/// log-likelihood of the patch's class `labels` [B], averaged over the batch.
pub fn patch_nll_loss(logits: Tensor<4>, labels: Tensor<1, Int>) -> Tensor<1> {
    let [b, l, _, _] = logits.dims();
    let pooled: Tensor<2> = logits.mean_dim(3).mean_dim(2).reshape([b, l]);
    let log_p = burn::tensor::activation::log_softmax(pooled, 1);
    let picked: Tensor<2> = log_p.gather(1, labels.unsqueeze_dim::<2>(1));
    picked.mean().neg()
}

/// The images of a training run: labelled frames, validation frames, and the patches of patch stages.
#[derive(Debug, Clone, Default)]
pub struct TrainingData {
    /// Training images (segmentation stages).
    pub images: Vec<LabelledImage>,
    /// Validation images.
    pub validation: Vec<LabelledImage>,
    /// Patches (patch stages), decoded per batch.
    pub patches: Option<PatchSet>,
}

/// Scores of `model` on `images` at their own size.
pub fn evaluate(
    model: &SegmentationModel,
    images: &[LabelledImage],
    device: &Device,
) -> Result<ConfusionMatrix, SegmentError> {
    let mut confusion = ConfusionMatrix::new(model.card.classes.len());
    for image in images {
        let size = [image.rgb.width(), image.rgb.height()];
        let (labels, _) = model.predict(&image.rgb, Some(size), None, device)?.argmax();
        confusion.add(labels.data(), image.labels.data(), IGNORE).map_err(|e| SegmentError::Data(e.to_string()))?;
    }
    Ok(confusion)
}

fn csv_row(
    file: &mut std::fs::File,
    stage: &str,
    iteration: usize,
    loss: f32,
    s: &SegmentationScores,
) -> Result<(), SegmentError> {
    writeln!(
        file,
        "{stage},{iteration},{loss:.5},{:.5},{:.5},{:.5},{:.5}",
        s.pixel_accuracy, s.mean_accuracy, s.mean_iou, s.frequency_weighted_iou
    )
    .map_err(|e| SegmentError::Data(format!("metrics.csv: {e}")))
}

/// Runs `config` on `data`, writing into `out`:
/// `checkpoint.safetensors`/`.toml` + `resume.toml` while running, `metrics.csv`, `confusion.csv`, and the final
/// `model.safetensors` + `model.toml`. An existing `resume.toml` in `out` continues from its stage and iteration
/// (momentum restarts from zero). `stop` is polled between iterations (Ctrl-C: a checkpoint is written).
pub fn train(
    config: &TrainConfig,
    card_template: ModelCard,
    data: &TrainingData,
    out: &Path,
    stop: &std::sync::atomic::AtomicBool,
    mut progress: impl FnMut(TrainProgress),
) -> Result<TrainReport, SegmentError> {
    config.validate()?;
    let (train, validation) = (&data.images[..], &data.validation[..]);
    if train.is_empty() || validation.is_empty() {
        return Err(SegmentError::Data("no training or no validation images".into()));
    }
    let patches = match (&data.patches, config.stages.iter().any(|s| s.patches)) {
        (Some(p), true) if !p.items.is_empty() => Some(p),
        (_, true) => return Err(SegmentError::Data("a patch stage but no patches".into())),
        _ => None,
    };
    std::fs::create_dir_all(out).map_err(|e| SegmentError::Data(format!("{}: {e}", out.display())))?;
    let inference_device = config.device.burn_device()?;
    let device = inference_device.clone().autodiff();
    let classes = NUM_MATERIALS;
    let checkpoint = out.join("checkpoint.safetensors");
    let resume_path = out.join("resume.toml");
    let resume: Option<Resume> = std::fs::read_to_string(&resume_path).ok().and_then(|t| toml::from_str(&t).ok());

    let mut net = match resume {
        Some(_) => SegmentationModel::load(&checkpoint.display().to_string(), &device)?.net,
        None => {
            let mut net = SegmentationNet::new(config.architecture, classes, None, &device);
            if let (Some(path), Network::Lite(lite)) = (&config.imagenet_weights, &mut net.network) {
                load_efficientnet_lite0(&mut lite.backbone, &read_legacy_checkpoint(path)?)?;
            }
            net
        }
    };
    let metrics_path = out.join("metrics.csv");
    let fresh = !metrics_path.exists() || resume.is_none();
    let mut metrics = std::fs::OpenOptions::new()
        .create(true)
        .append(!fresh)
        .write(true)
        .truncate(fresh)
        .open(&metrics_path)
        .map_err(|e| SegmentError::Data(format!("{}: {e}", metrics_path.display())))?;
    if fresh {
        writeln!(metrics, "stage,iteration,loss,pixel_accuracy,mean_accuracy,mean_iou,fw_iou")
            .map_err(|e| SegmentError::Data(e.to_string()))?;
    }
    let crop = [config.crop[0] as usize, config.crop[1] as usize];
    let epoch = train.len().div_ceil(config.batch_size).max(1);
    let validate_every = if config.validate_every == 0 { epoch } else { config.validate_every };
    let mut throughput = Vec::new();
    let mut scores = None;
    let start_stage = resume.map_or(0, |r| r.stage);
    for (si, stage) in config.stages.iter().enumerate().skip(start_stage) {
        if let Some(level) = stage.level {
            net.network = net.network.with_level(level, &device);
        }
        net.crf = match (stage.crf_iterations, net.crf.take()) {
            (0, _) => None,
            (t, Some(mut crf)) => {
                crf.config.iterations = t;
                Some(crf)
            }
            (t, None) => Some(CrfRnn::new(classes, CrfRnnConfig { iterations: t, ..config.crf.clone() }, &device)),
        };
        let stage_crf = net.crf.as_ref().map(|c| c.config.clone());
        let stage_level = stage.level;
        let card = |iteration: usize| ModelCard {
            architecture: config.architecture,
            skip_level: stage_level,
            crf: stage_crf.clone(),
            training: format!("{}; stage {} iteration {iteration}", card_template.training, stage.name),
            ..card_template.clone()
        };
        let mut optim = SgdConfig::new()
            .with_momentum(Some(MomentumConfig::new().with_momentum(stage.momentum).with_dampening(0.0)))
            .with_weight_decay(Some(WeightDecayConfig::new(stage.weight_decay)))
            .with_gradient_clipping(
                (stage.gradient_clip_norm > 0.0).then_some(GradientClippingConfig::Norm(stage.gradient_clip_norm)),
            )
            .init();
        let first = match resume {
            Some(r) if r.stage == si => r.iteration,
            _ => 0,
        };
        let mut rng = Rng::derive(config.seed, (si * 1_000_003 + first) as u64);
        let started = Instant::now();
        for it in first..stage.iterations {
            let (loss, b) = match patches.filter(|_| stage.patches) {
                Some(set) => {
                    let side = config.patches.as_ref().map_or(224, |p| p.size) as usize;
                    let picked: Vec<usize> = (0..config.batch_size).map(|_| rng.below(set.items.len())).collect();
                    let loaded = picked.iter().map(|&i| set.load(i)).collect::<Result<Vec<_>, _>>()?;
                    let all: Vec<usize> = (0..loaded.len()).collect();
                    let batch = make_batch(&loaded, &all, [side, side], Some(&config.augmentation), &mut rng);
                    let [b, h, w] = batch.shape;
                    let rgb = Tensor::<4>::from_data(TensorData::new(batch.rgb, [b, 3, h, w]), &device);
                    let classes: Vec<i64> = picked.iter().map(|&i| set.items[i].1 as i64).collect();
                    let labels = Tensor::<1, Int>::from_data(TensorData::new(classes, [b]), &device);
                    let logits = net.network.forward(card_template.normalisation.apply(rgb));
                    (patch_nll_loss(logits, labels), b)
                }
                None => {
                    let indices: Vec<usize> = (0..config.batch_size).map(|_| rng.below(train.len())).collect();
                    let batch = make_batch(train, &indices, crop, Some(&config.augmentation), &mut rng);
                    let [b, h, w] = batch.shape;
                    let rgb = Tensor::<4>::from_data(TensorData::new(batch.rgb, [b, 3, h, w]), &device);
                    let labels = Tensor::<3, Int>::from_data(TensorData::new(batch.labels, [b, h, w]), &device);
                    let log_p = net.log_probabilities(rgb, card_template.normalisation)?;
                    (nll_loss(log_p, labels, stage.normalise_loss), b)
                }
            };
            let last_loss = loss.clone().into_scalar::<f32>();
            if !last_loss.is_finite() {
                return Err(SegmentError::Data(format!(
                    "stage {} iteration {}: the loss diverged",
                    stage.name,
                    it + 1
                )));
            }
            let grads = GradientsParams::from_grads(loss.backward(), &net);
            net = optim.step(stage.learning_rate, net, grads);
            let done = it + 1;
            let images_per_s = ((done - first) * b) as f64 / started.elapsed().as_secs_f64().max(1e-9);
            progress(TrainProgress {
                stage: si,
                iteration: done,
                iterations: stage.iterations,
                loss: last_loss,
                images_per_s,
            });
            let interrupted = stop.load(std::sync::atomic::Ordering::SeqCst);
            let periodic =
                config.checkpoint_every > 0 && (done % config.checkpoint_every == 0 || done == stage.iterations);
            if periodic || interrupted {
                let model = SegmentationModel { net: net.valid(), card: card(done) };
                model.save(&checkpoint)?;
                let state = toml::to_string(&Resume { stage: si, iteration: done })
                    .map_err(|e| SegmentError::Data(e.to_string()))?;
                matfusion_io::atomic::write_atomic(&resume_path, |f| f.write_all(state.as_bytes()))
                    .map_err(|e| SegmentError::Data(e.to_string()))?;
            }
            if interrupted {
                return Err(SegmentError::Data(format!(
                    "interrupted in stage {} at iteration {done}: checkpoint written, run again to resume",
                    stage.name
                )));
            }
            if done % validate_every == 0 || done == stage.iterations {
                let model = SegmentationModel { net: net.valid(), card: card(done) };
                let confusion = evaluate(&model, validation, &inference_device)?;
                let s = confusion.scores();
                csv_row(&mut metrics, &stage.name, done, last_loss, &s)?;
                scores = Some((s, confusion));
            }
        }
        throughput.push((
            stage.name.clone(),
            (stage.iterations.saturating_sub(first) * config.batch_size) as f64
                / started.elapsed().as_secs_f64().max(1e-9),
        ));
    }
    let (scores, confusion) = match scores {
        Some(s) => s,
        None => {
            let model = SegmentationModel { net: net.valid(), card: card_template.clone() };
            let confusion = evaluate(&model, validation, &inference_device)?;
            (confusion.scores(), confusion)
        }
    };
    write_confusion_csv(&out.join("confusion.csv"), &confusion)?;
    let mut card = card_template;
    card.crf = net.crf.as_ref().map(|c| c.config.clone());
    card.skip_level = config.stages.iter().rev().find_map(|s| s.level);
    card.metrics.insert("validation_pixel_accuracy".into(), scores.pixel_accuracy);
    card.metrics.insert("validation_mean_accuracy".into(), scores.mean_accuracy);
    card.metrics.insert("validation_mean_iou".into(), scores.mean_iou);
    card.metrics.insert("validation_fw_iou".into(), scores.frequency_weighted_iou);
    let model_path = out.join("model.safetensors");
    SegmentationModel { net: net.valid(), card }.save(&model_path)?;
    let _ = std::fs::remove_file(&resume_path);
    Ok(TrainReport { scores, throughput, model: model_path })
}

/// The confusion matrix as CSV: one row per true class, one column per predicted class.
pub fn write_confusion_csv(path: &Path, confusion: &ConfusionMatrix) -> Result<(), SegmentError> {
    let n = confusion.classes();
    let names: Vec<String> = (0..n)
        .map(|c| {
            matfusion_core::Material::from_label(c as u8).map_or(format!("class{c}"), |m| m.minc_name().to_string())
        })
        .collect();
    let mut text = format!("truth\\predicted,{}\n", names.join(","));
    for (t, name) in names.iter().enumerate() {
        let row: Vec<String> = (0..n).map(|p| confusion.count(t, p).to_string()).collect();
        text.push_str(&format!("{name},{}\n", row.join(",")));
    }
    matfusion_io::atomic::write_atomic(path, |f| f.write_all(text.as_bytes()))
        .map_err(|e| SegmentError::Data(e.to_string()))
}
