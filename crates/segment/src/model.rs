//! A segmentation model: a network, optionally followed by the CRF-RNN layer, with its model card. Stored as
//! safetensors (the parameters) beside a TOML card (architecture, classes, input normalisation, training data,
//! metrics); the default model ships inside the binary.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};

use burn::module::Module;
use burn::store::{ModuleSnapshot, SafetensorsStore};
use burn::tensor::{Device, Tensor, TensorData};
use matfusion_core::material::{Material, NUM_MATERIALS};
use matfusion_core::{ClassProbabilities, Image};
use serde::{Deserialize, Serialize};

use crate::nets::head::SkipLevel;
use crate::nets::layers::channel_softmax;
use crate::nets::{Architecture, InputNormalisation, Network};
use crate::{CrfRnn, CrfRnnConfig, SegmentError};

/// The smallest network input a model card may ask for, pixels (VGG-16's five poolings need 32).
pub const MIN_INPUT_SIZE: u32 = 32;
/// The largest, pixels (a typo such as 50000 would allocate gigabytes before failing).
pub const MAX_INPUT_SIZE: u32 = 4096;

/// What a model file says about itself.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelCard {
    /// The network.
    pub architecture: Architecture,
    /// For the reference VGG FCNs: the head's skip level when it is not the architecture's own (checkpoints of the
    /// FCN-32s / FCN-16s training stages of an FCN-8s).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub skip_level: Option<SkipLevel>,
    /// Class names in output order (the 23 MINC materials for matfusion's models).
    pub classes: Vec<String>,
    /// How RGB is turned into network input.
    pub normalisation: InputNormalisation,
    /// Input size (width, height) the model was trained at and runs at by default.
    pub input_size: [u32; 2],
    /// The CRF-RNN layer's settings, when the model has one.
    pub crf: Option<CrfRnnConfig>,
    /// What the weights were initialised from and trained on, in plain words.
    pub trained_on: String,
    /// What the model will not know.
    pub limitations: String,
    /// How it was trained (stages, iterations, hyper-parameters).
    pub training: String,
    /// Validation scores (pixel_accuracy, mean_accuracy, mean_iou, fw_iou, …) on named data.
    pub metrics: BTreeMap<String, f64>,
}

impl ModelCard {
    /// A card for a new, untrained model of the 23 materials.
    pub fn untrained(architecture: Architecture, crf: Option<CrfRnnConfig>, input_size: [u32; 2]) -> Self {
        ModelCard {
            architecture,
            skip_level: None,
            classes: Material::ALL.iter().map(|m| m.minc_name().to_string()).collect(),
            normalisation: architecture.normalisation(),
            input_size,
            crf,
            trained_on: "nothing yet".into(),
            limitations: "untrained".into(),
            training: String::new(),
            metrics: BTreeMap::new(),
        }
    }
}

/// Network + optional CRF-RNN.
#[derive(Module, Debug)]
pub struct SegmentationNet {
    /// The FCN.
    pub network: Network,
    /// The CRF-RNN layer over the FCN's scores.
    pub crf: Option<CrfRnn>,
}

impl SegmentationNet {
    /// A fresh net for `classes` labels.
    pub fn new(architecture: Architecture, classes: usize, crf: Option<CrfRnnConfig>, device: &Device) -> Self {
        SegmentationNet {
            network: Network::new(architecture, classes, device),
            crf: crf.map(|config| CrfRnn::new(classes, config, device)),
        }
    }

    /// The same net with the CRF-RNN running `iterations` mean-field steps (0 = without the layer).
    pub fn with_crf_iterations(&self, iterations: usize) -> Self {
        let crf = match (&self.crf, iterations) {
            (Some(_), 0) | (None, _) => None,
            (Some(crf), t) => {
                let mut crf = crf.clone();
                crf.config.iterations = t;
                Some(crf)
            }
        };
        SegmentationNet { network: self.network.clone(), crf }
    }

    /// The same net with its CRF-RNN's mean field on a grid `factor` times coarser at inference
    /// ([`CrfRnnConfig::subsample`]; 1: as trained). No effect without the layer.
    pub fn with_crf_subsample(&self, factor: usize) -> Self {
        let mut net = self.clone();
        if let Some(crf) = net.crf.as_mut() {
            crf.config.subsample = factor.max(1);
        }
        net
    }

    /// The CRF-RNN's marginals when the net has the layer, else the network's raw scores, for RGB `image`
    /// [B, 3, H, W] (0–255); the CRF runs at the input's resolution.
    fn forward(&self, image: Tensor<4>, normalisation: InputNormalisation) -> Result<NetOutput, SegmentError> {
        let logits = self.network.forward(normalisation.apply(image.clone()));
        match &self.crf {
            Some(crf) => Ok(NetOutput::Marginals(crf.forward(logits, image)?)),
            None => Ok(NetOutput::Scores(logits)),
        }
    }

    /// Log class probabilities [B, L, H, W] for RGB `image` [B, 3, H, W] (0–255): log-softmax of the FCN scores,
    /// or log of the CRF-RNN marginals when the net has the layer.
    pub fn log_probabilities(
        &self,
        image: Tensor<4>,
        normalisation: InputNormalisation,
    ) -> Result<Tensor<4>, SegmentError> {
        Ok(match self.forward(image, normalisation)? {
            NetOutput::Marginals(q) => q.clamp_min(1e-8).log(),
            NetOutput::Scores(logits) => burn::tensor::activation::log_softmax(logits, 1),
        })
    }

    /// Class probabilities [B, L, H, W] of images [B, 3, H, W] (values 0–255): the CRF-RNN's marginals, or the
    /// softmax of the network's scores. For inference: the marginals are returned as they are, not through the
    /// logarithm of [`SegmentationNet::log_probabilities`] and a softmax back (at 320×240 that round trip took
    /// 70–90 ms on the CPU, about as long as the light network).
    pub fn probabilities(
        &self,
        image: Tensor<4>,
        normalisation: InputNormalisation,
    ) -> Result<Tensor<4>, SegmentError> {
        Ok(match self.forward(image, normalisation)? {
            NetOutput::Marginals(q) => q,
            NetOutput::Scores(logits) => channel_softmax(logits),
        })
    }
}

/// What the net computes before any normalisation: marginals (with CRF-RNN) or scores.
enum NetOutput {
    /// The CRF-RNN's marginals, already probabilities.
    Marginals(Tensor<4>),
    /// The network's class scores (logits).
    Scores(Tensor<4>),
}

/// Where probabilities are returned.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Resolution {
    /// At the input image's size.
    Image,
    /// At the network's input size.
    Network,
}

/// A loaded model: the net and its card.
#[derive(Debug)]
pub struct SegmentationModel {
    /// Parameters.
    pub net: SegmentationNet,
    /// Description.
    pub card: ModelCard,
}

/// The default model's files, committed under `crates/segment/models/`.
const DEFAULT_WEIGHTS: &[u8] = include_bytes!("../models/default.safetensors");
const DEFAULT_CARD: &str = include_str!("../models/default.toml");

/// The card beside a weights file: `x.safetensors` → `x.toml`.
pub fn card_path(weights: &Path) -> PathBuf {
    weights.with_extension("toml")
}

/// A TOML error in `path` (content `text`) as one line naming the file and line.
pub(crate) fn toml_error(path: &Path, text: &str, e: &toml::de::Error) -> String {
    matfusion_core::Error::parse_at(path, text, e.span().map(|s| s.start), e.message()).to_string()
}

impl SegmentationModel {
    /// The model that ships with matfusion (see its card: `matfusion segment --model default` prints it).
    pub fn load_default(device: &Device) -> Result<Self, SegmentError> {
        let card: ModelCard =
            toml::from_str(DEFAULT_CARD).map_err(|e| SegmentError::Weights(format!("the built-in model card: {e}")))?;
        Self::from_parts(
            card,
            SafetensorsStore::from_bytes(Some(DEFAULT_WEIGHTS.to_vec())),
            "the built-in model",
            device,
        )
    }

    /// `default` or a `.safetensors` path (with its `.toml` card beside it).
    pub fn load(spec: &str, device: &Device) -> Result<Self, SegmentError> {
        if spec == "default" {
            return Self::load_default(device);
        }
        let weights = Path::new(spec);
        // The weights first: a mistyped model path is reported as itself, not as its card beside it.
        if !weights.is_file() {
            return Err(SegmentError::Weights(format!("{}: no such weights file", weights.display())));
        }
        let card_file = card_path(weights);
        let text = std::fs::read_to_string(&card_file)
            .map_err(|e| SegmentError::Weights(format!("{}: cannot read the model card: {e}", card_file.display())))?;
        let card: ModelCard =
            toml::from_str(&text).map_err(|e| SegmentError::Weights(toml_error(&card_file, &text, &e)))?;
        Self::from_parts(card, SafetensorsStore::from_file(weights), &weights.display().to_string(), device)
    }

    fn from_parts(
        card: ModelCard,
        mut store: SafetensorsStore,
        name: &str,
        device: &Device,
    ) -> Result<Self, SegmentError> {
        if card.classes.is_empty() {
            return Err(SegmentError::Weights(format!("{name}: the model card lists no classes")));
        }
        if card.input_size.iter().any(|&v| !(MIN_INPUT_SIZE..=MAX_INPUT_SIZE).contains(&v)) {
            return Err(SegmentError::Weights(format!(
                "{name}: the model card's input_size {:?} is outside {MIN_INPUT_SIZE}–{MAX_INPUT_SIZE} pixels",
                card.input_size
            )));
        }
        let mut net = SegmentationNet::new(card.architecture, card.classes.len(), card.crf.clone(), device);
        if let Some(level) = card.skip_level {
            net.network = net.network.with_level(level, device);
        }
        let result = net.load_from(&mut store).map_err(|e| SegmentError::Weights(format!("{name}: {e}")))?;
        if !result.missing.is_empty() || !result.errors.is_empty() {
            return Err(SegmentError::Weights(format!(
                "{name} does not fit a {} network: missing {:?}, errors {:?}",
                card.architecture.name(),
                result.missing.iter().take(5).collect::<Vec<_>>(),
                result.errors.iter().take(5).collect::<Vec<_>>()
            )));
        }
        Ok(SegmentationModel { net, card })
    }

    /// Writes `weights` (safetensors) and its card beside it, each atomically.
    pub fn save(&self, weights: &Path) -> Result<(), SegmentError> {
        let fail = |e: String| SegmentError::Weights(format!("{}: {e}", weights.display()));
        let mut store = SafetensorsStore::from_bytes(None);
        self.net.save_into(&mut store).map_err(|e| fail(e.to_string()))?;
        let bytes = store.get_bytes().map_err(|e| fail(e.to_string()))?;
        let card = toml::to_string_pretty(&self.card).map_err(|e| fail(e.to_string()))?;
        matfusion_io::atomic::write_atomic(weights, |w| w.write_all(&bytes)).map_err(|e| fail(e.to_string()))?;
        matfusion_io::atomic::write_atomic(&card_path(weights), |w| w.write_all(card.as_bytes()))
            .map_err(|e| fail(e.to_string()))?;
        Ok(())
    }

    /// Class probabilities for an RGB image at the model's input size (`size` overrides it), resized back to the
    /// image's size. `crf_iterations` overrides the CRF-RNN's T (0 = FCN alone).
    pub fn predict(
        &self,
        rgb: &Image<u8>,
        size: Option<[u32; 2]>,
        crf_iterations: Option<usize>,
        device: &Device,
    ) -> Result<ClassProbabilities, SegmentError> {
        self.predict_at(rgb, size, crf_iterations, Resolution::Image, device)
    }

    /// As [`SegmentationModel::predict`], with the probabilities at `resolution`: the network's own resolution
    /// saves the upsampling of all classes where the consumer samples by relative position (the 3D map).
    pub fn predict_at(
        &self,
        rgb: &Image<u8>,
        size: Option<[u32; 2]>,
        crf_iterations: Option<usize>,
        resolution: Resolution,
        device: &Device,
    ) -> Result<ClassProbabilities, SegmentError> {
        let (w, h) = (rgb.width() as usize, rgb.height() as usize);
        if rgb.channels() != 3 || w == 0 || h == 0 {
            return Err(SegmentError::Shape(format!("expected an RGB image, got {}x{}x{}", w, h, rgb.channels())));
        }
        let [nw, nh] = size.unwrap_or(self.card.input_size).map(|v| v as usize);
        let image = image_tensor(rgb, device);
        let image = if [nw, nh] == [w, h] { image } else { resize(image, nh, nw) };
        let net = match crf_iterations {
            None => std::borrow::Cow::Borrowed(&self.net),
            Some(t) => std::borrow::Cow::Owned(self.net.with_crf_iterations(t)),
        };
        let (ow, oh) = match resolution {
            Resolution::Image => (w, h),
            Resolution::Network => (nw, nh),
        };
        let probs = if [nw, nh] == [ow, oh] {
            net.probabilities(image, self.card.normalisation)?
        } else {
            // Log-probabilities are interpolated, then normalised again.
            channel_softmax(resize(net.log_probabilities(image, self.card.normalisation)?, oh, ow))
        };
        let classes = self.card.classes.len();
        let data: Vec<f32> = probs
            .into_data()
            .try_to_vec::<f32>()
            .map_err(|e| SegmentError::Shape(format!("reading probabilities: {e:?}")))?;
        ClassProbabilities::new(ow as u32, oh as u32, classes, data)
            .map_err(|e| SegmentError::Shape(format!("network output: {e}")))
    }

    /// Whether the model's classes are matfusion's 23 materials in order.
    pub fn has_material_classes(&self) -> bool {
        self.card.classes.len() == NUM_MATERIALS
            && self.card.classes.iter().zip(Material::ALL.iter()).all(|(c, m)| c == m.minc_name())
    }
}

/// [1, 3, H, W] tensor of an interleaved RGB image, values 0–255.
pub fn image_tensor(rgb: &Image<u8>, device: &Device) -> Tensor<4> {
    let (w, h) = (rgb.width() as usize, rgb.height() as usize);
    let mut planar = vec![0.0f32; 3 * w * h];
    for (i, px) in rgb.data().chunks_exact(3).enumerate() {
        for c in 0..3 {
            planar[c * w * h + i] = px[c] as f32;
        }
    }
    Tensor::from_data(TensorData::new(planar, [1, 3, h, w]), device)
}

/// Bilinear resize of [B, C, H, W] to [B, C, h, w], corners aligned (burn's default, which the models were trained
/// with; on the CPU at inference [`crate::nets::cpu_resize::bilinear_resize`], the same values).
pub fn resize(t: Tensor<4>, h: usize, w: usize) -> Tensor<4> {
    crate::nets::cpu_resize::bilinear_resize(t, h, w)
}
