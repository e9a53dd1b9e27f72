//! What the pipeline asks of a segmenter: class probabilities for a keyframe.

use matfusion_core::{ClassProbabilities, Error, Result, RgbdFrame, NUM_MATERIALS};
use matfusion_eval::simulated::{simulated_probabilities, SimulatedSegmenterConfig};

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
