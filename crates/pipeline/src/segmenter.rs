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

impl NetworkSegmenter {
    /// Loads `default` or a `.safetensors` model; its classes must be the 23 materials in matfusion's order.
    pub fn load(spec: &str) -> Result<Self> {
        let device = burn::tensor::Device::flex();
        let model = matfusion_segment::SegmentationModel::load(spec, &device)
            .map_err(|e| Error::Invalid(format!("model {spec}: {e}")))?;
        if !model.has_material_classes() {
            return Err(Error::Invalid(format!("model {spec}: its classes are not the 23 MINC materials")));
        }
        Ok(NetworkSegmenter { model, device, input_size: None, crf_iterations: None })
    }
}

impl Segmenter for NetworkSegmenter {
    fn name(&self) -> String {
        let crf = self.crf_iterations.or(self.model.card.crf.as_ref().map(|c| c.iterations)).unwrap_or(0);
        format!("{} network, CRF-RNN T={crf}", self.model.card.architecture.name())
    }

    fn segment(&mut self, frame: &RgbdFrame) -> Result<ClassProbabilities> {
        self.model
            .predict_at(&frame.colour, self.input_size, self.crf_iterations, Resolution::Network, &self.device)
            .map_err(|e| Error::Invalid(format!("frame {}: segmentation failed: {e}", frame.index)))
    }
}
