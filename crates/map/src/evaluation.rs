//! 3D evaluation as the seed's Table III: the fused labels ray-cast into frames with ground-truth labels, scored
//! against them beside the single-frame predictions of the same frames, plus the surface's distance to the
//! ground-truth depth and its completeness.

use matfusion_core::{Error, Image, PinholeCamera, Pose, Result, UNKNOWN_LABEL};
use matfusion_eval::{ConfusionMatrix, SegmentationScores};

use crate::map::SemanticMap;

/// One frame to score: pixels count where the true label is a class and the true depth is within the map's
/// range.
#[derive(Debug, Clone, Copy)]
pub struct ScoredFrame<'a> {
    /// The camera (distortion ignored).
    pub camera: &'a PinholeCamera,
    /// The pose the map was built with for this frame.
    pub world_from_camera: &'a Pose,
    /// Ground-truth labels.
    pub truth_labels: &'a Image<u8>,
    /// Ground-truth depth, metres.
    pub truth_depth: &'a Image<f32>,
    /// The segmenter's own label image of this frame (any size, sampled by nearest neighbour).
    pub prediction: Option<&'a Image<u8>>,
}

/// Accumulates scores over frames.
#[derive(Debug, Clone)]
pub struct MapEvaluation {
    map: ConfusionMatrix,
    frame: ConfusionMatrix,
    frames_with_predictions: usize,
    surface_errors: Vec<f32>,
    reference_pixels: u64,
    complete_pixels: u64,
    tolerance_m: f32,
    /// Sum of the map's label confidence, and of its correctness, over scored pixels with a map label.
    confidence_sum: f64,
    correct_sum: f64,
    labelled_pixels: u64,
}

/// The figures of [`MapEvaluation`].
#[derive(Debug, Clone, PartialEq)]
pub struct MapScores {
    /// Scores of the ray-cast map labels.
    pub map: SegmentationScores,
    /// Scores of the single-frame predictions on the same pixels (when predictions were given).
    pub frame: Option<SegmentationScores>,
    /// Mean |map depth − true depth| where both exist, metres.
    pub surface_error_mean_m: f64,
    /// Median of the same.
    pub surface_error_median_m: f64,
    /// Fraction of pixels with true depth where the map has a surface within the tolerance.
    pub completeness: f64,
    /// Mean probability the map gives its labels, over scored pixels with a map label; compared with
    /// [`Self::map_labelled_accuracy`] it shows over-confidence (Fusion++'s point about the plain product).
    pub map_mean_confidence: f64,
    /// Accuracy over the same pixels.
    pub map_labelled_accuracy: f64,
    /// Confusion matrix of the map labels.
    pub map_confusion: ConfusionMatrix,
    /// Confusion matrix of the single-frame predictions on the same pixels (when predictions were given).
    pub frame_confusion: Option<ConfusionMatrix>,
}

impl MapEvaluation {
    /// An empty evaluation over `classes` classes; a pixel is complete when the map's depth is within
    /// `tolerance_m` of the truth.
    pub fn new(classes: usize, tolerance_m: f32) -> Self {
        MapEvaluation {
            map: ConfusionMatrix::new(classes),
            frame: ConfusionMatrix::new(classes),
            frames_with_predictions: 0,
            surface_errors: Vec::new(),
            reference_pixels: 0,
            complete_pixels: 0,
            tolerance_m,
            confidence_sum: 0.0,
            correct_sum: 0.0,
            labelled_pixels: 0,
        }
    }

    /// Scores one frame (see [`ScoredFrame`]); `what` names the frame in errors.
    pub fn add_frame(&mut self, map: &SemanticMap, frame: &ScoredFrame, what: &str) -> Result<()> {
        let ScoredFrame { camera, world_from_camera, truth_labels, truth_depth, prediction } = *frame;
        let (w, h) = (camera.width, camera.height);
        for (name, size) in [
            ("labels", (truth_labels.width(), truth_labels.height())),
            ("depth", (truth_depth.width(), truth_depth.height())),
        ] {
            if size != (w, h) {
                return Err(Error::Invalid(format!("{what}: {name} are {}x{}, camera {w}x{h}", size.0, size.1)));
            }
        }
        let rendered = map.raycast(camera, world_from_camera);
        let (min, max) = (map.config().min_depth, map.config().max_depth);
        let mut truth = Vec::new();
        let mut fused = Vec::new();
        let mut single = Vec::new();
        for y in 0..h {
            for x in 0..w {
                let i = (y * w + x) as usize;
                let d = truth_depth.data()[i];
                if !(d > min && d < max) {
                    continue;
                }
                let r = rendered.depth.data()[i];
                self.reference_pixels += 1;
                if r > 0.0 {
                    let e = (r - d).abs();
                    self.surface_errors.push(e);
                    if e <= self.tolerance_m {
                        self.complete_pixels += 1;
                    }
                }
                let t = truth_labels.data()[i];
                if t == UNKNOWN_LABEL {
                    continue;
                }
                truth.push(t);
                let label = rendered.labels.data()[i];
                fused.push(label);
                if label != UNKNOWN_LABEL {
                    self.confidence_sum += rendered.confidence.data()[i] as f64;
                    self.correct_sum += (label == t) as u8 as f64;
                    self.labelled_pixels += 1;
                }
                if let Some(p) = prediction {
                    let px = ((x as u64 * p.width() as u64) / w as u64) as u32;
                    let py = ((y as u64 * p.height() as u64) / h as u64) as u32;
                    single.push(p.pixel(px, py)[0]);
                }
            }
        }
        self.map.add(&fused, &truth, UNKNOWN_LABEL)?;
        if prediction.is_some() {
            self.frame.add(&single, &truth, UNKNOWN_LABEL)?;
            self.frames_with_predictions += 1;
        }
        Ok(())
    }

    /// The figures so far.
    pub fn scores(&self) -> MapScores {
        let mut errors = self.surface_errors.clone();
        errors.sort_by(f32::total_cmp);
        let mean = errors.iter().map(|&e| e as f64).sum::<f64>() / errors.len().max(1) as f64;
        let median = errors.get(errors.len() / 2).copied().unwrap_or(0.0) as f64;
        let frame_confusion = (self.frames_with_predictions > 0).then(|| self.frame.clone());
        MapScores {
            map: self.map.scores(),
            frame: frame_confusion.as_ref().map(ConfusionMatrix::scores),
            surface_error_mean_m: mean,
            surface_error_median_m: median,
            completeness: self.complete_pixels as f64 / self.reference_pixels.max(1) as f64,
            map_mean_confidence: self.confidence_sum / self.labelled_pixels.max(1) as f64,
            map_labelled_accuracy: self.correct_sum / self.labelled_pixels.max(1) as f64,
            map_confusion: self.map.clone(),
            frame_confusion,
        }
    }
}
