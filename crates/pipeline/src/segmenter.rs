//! What the pipeline asks of a segmenter: class probabilities for a keyframe.

use matfusion_core::{ClassProbabilities, Error, Result, RgbdFrame, NUM_MATERIALS};
use matfusion_eval::simulated::{simulated_probabilities, SimulatedSegmenterConfig};
use matfusion_segment::model::Resolution;

/// A material segmenter run on keyframes (on its own thread, one keyframe at a time).
pub trait Segmenter: Send {
    /// A short name for summaries.
    fn name(&self) -> String;
    /// Class probabilities of the frame (any resolution; the map samples it by relative position).
    fn segment(&mut self, frame: &RgbdFrame) -> Result<ClassProbabilities>;
}

/// The simulated segmenter of `matfusion-eval` on the frame's ground-truth labels (view-dependent errors): for
/// measuring the pipeline and the fusion on synthetic data before a trained network is used. Frames without
/// labels are an error naming the frame.
#[derive(Debug, Clone, Default)]
pub struct SimulatedSegmenter {
    /// Error model.
    pub config: SimulatedSegmenterConfig,
    /// Mixed with the frame index into each frame's seed.
    pub seed: u64,
}

impl Segmenter for SimulatedSegmenter {
    fn name(&self) -> String {
        "simulated (ground-truth labels with view-dependent errors)".into()
    }

    fn segment(&mut self, frame: &RgbdFrame) -> Result<ClassProbabilities> {
        let labels = frame.labels.as_ref().ok_or_else(|| {
            Error::Invalid(format!("frame {}: the simulated segmenter needs ground-truth labels", frame.index))
        })?;
        simulated_probabilities(
            labels,
            NUM_MATERIALS,
            &self.config,
            self.seed ^ (frame.index as u64).wrapping_mul(0x9E37),
        )
    }
}

/// A trained network (`matfusion-segment`) on each keyframe's colour image; probabilities come at the network's
/// resolution (the map samples them by relative position).
pub struct NetworkSegmenter {
    model: matfusion_segment::SegmentationModel,
    device: burn::tensor::Device,
    /// Network input size (width, height); `None` = the model's.
    pub input_size: Option<[u32; 2]>,
    /// CRF-RNN iterations; `None` = the model's.
    pub crf_iterations: Option<usize>,
}

/// The CRF-RNN grid of a run's keyframe segmentation, [`CrfRnnConfig::subsample`]: the mean field on a grid twice as
/// coarse per axis. On unseen synthetic frames at 320×240 it keeps four fifths of the CRF's gain (mIoU 0.598
/// without the CRF, 0.636 with it as trained, 0.629 on this grid) for about half of its time, and a keyframe's
/// segmentation is the longest chain of a run.
///
/// [`CrfRnnConfig::subsample`]: matfusion_segment::CrfRnnConfig::subsample
pub const RUN_CRF_SUBSAMPLE: usize = 2;

impl NetworkSegmenter {
    /// Loads `default` or a `.safetensors` model; its classes must be the 23 materials in matfusion's order. Its
    /// CRF-RNN runs on the grid of [`RUN_CRF_SUBSAMPLE`]; [`NetworkSegmenter::with_crf_subsample`] changes that.
    /// `device`: where the network runs (`matfusion_segment::ComputeDevice::burn_device`; `Device::flex()` is the
    /// CPU).
    pub fn load(spec: &str, device: burn::tensor::Device) -> Result<Self> {
        let model = matfusion_segment::SegmentationModel::load(spec, &device)
            .map_err(|e| Error::Invalid(format!("model {spec}: {e}")))?;
        if !model.has_material_classes() {
            return Err(Error::Invalid(format!("model {spec}: its classes are not the 23 MINC materials")));
        }
        Ok(NetworkSegmenter { model, device, input_size: None, crf_iterations: None }
            .with_crf_subsample(RUN_CRF_SUBSAMPLE))
    }

    /// The same segmenter with the CRF-RNN's mean field on a grid `factor` times coarser per axis (1: as trained).
    pub fn with_crf_subsample(mut self, factor: usize) -> Self {
        self.model.net = self.model.net.with_crf_subsample(factor);
        self
    }
}

impl Segmenter for NetworkSegmenter {
    fn name(&self) -> String {
        let crf = self.crf_iterations.or(self.model.card.crf.as_ref().map(|c| c.iterations)).unwrap_or(0);
        let grid = match self.model.net.crf.as_ref().map(|c| c.config.subsample) {
            Some(factor) if factor > 1 && crf > 0 => format!(" on a {factor}× coarser grid"),
            _ => String::new(),
        };
        format!("{} network, CRF-RNN T={crf}{grid}", self.model.card.architecture.name())
    }

    fn segment(&mut self, frame: &RgbdFrame) -> Result<ClassProbabilities> {
        self.model
            .predict_at(&frame.colour, self.input_size, self.crf_iterations, Resolution::Network, &self.device)
            .map_err(|e| Error::Invalid(format!("frame {}: segmentation failed: {e}", frame.index)))
    }
}
