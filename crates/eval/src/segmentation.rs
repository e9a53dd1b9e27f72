//! Segmentation scores from a confusion matrix, as Long et al. (FCN, 2015) define them.
//!
//! With `n_ij` the number of pixels of true class `i` predicted as `j` and `t_i = Σ_j n_ij` the pixels of class `i`:
//! pixel accuracy `Σ_i n_ii / Σ_i t_i`, mean accuracy `mean_i n_ii / t_i`, mean IU
//! `mean_i n_ii / (t_i + Σ_j n_ji − n_ii)`, frequency-weighted IU `(Σ_k t_k)⁻¹ Σ_i t_i n_ii / (t_i + Σ_j n_ji − n_ii)`.
//! Means run over the classes present in the ground truth (`t_i > 0`); ground-truth pixels with the ignore label
//! are skipped; a prediction that is not a class (e.g. 255, "no label") counts as wrong.

use std::path::Path;

use matfusion_core::{material::label_colour, Error, Image, Result, UNKNOWN_LABEL};

/// Counts of (true class, predicted class) over many pixels.
#[derive(Debug, Clone, PartialEq)]
pub struct ConfusionMatrix {
    classes: usize,
    /// Row-major `classes × (classes + 1)`: the extra column counts predictions that are not a class.
    counts: Vec<u64>,
    /// Ground-truth pixels skipped because their label is neither a class nor the ignore label.
    unscored_truth: u64,
}

/// The four scores of the seed paper's tables, fractions in 0–1.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SegmentationScores {
    /// Fraction of evaluated pixels labelled correctly.
    pub pixel_accuracy: f64,
    /// Mean over present classes of per-class accuracy (recall).
    pub mean_accuracy: f64,
    /// Mean over present classes of intersection over union.
    pub mean_iou: f64,
    /// IU averaged with each class weighted by its pixel frequency.
    pub frequency_weighted_iou: f64,
    /// Number of evaluated pixels (ground truth not ignored).
    pub pixels: u64,
}

impl ConfusionMatrix {
    /// An empty matrix over `classes` classes.
    pub fn new(classes: usize) -> Self {
        ConfusionMatrix { classes, counts: vec![0; classes * (classes + 1)], unscored_truth: 0 }
    }

    /// Number of classes.
    pub fn classes(&self) -> usize {
        self.classes
    }

    fn cols(&self) -> usize {
        self.classes + 1
    }

    /// Pixels of true class `truth` predicted as `predicted` (`predicted == classes` counts non-class predictions).
    pub fn count(&self, truth: usize, predicted: usize) -> u64 {
        self.counts[truth * self.cols() + predicted]
    }

    /// Ground-truth pixels skipped so far whose label is not a class and not the ignore label (a class count that does
    /// not fit the labels: worth telling the user).
    pub fn unscored_truth(&self) -> u64 {
        self.unscored_truth
    }

    /// Scored pixels whose prediction is not a class (counted as wrong).
    pub fn non_class_predictions(&self) -> u64 {
        (0..self.classes).map(|i| self.count(i, self.classes)).sum()
    }

    /// Adds one label image pair. Ground truth equal to `ignore` (or any value that is not a class) is skipped.
    pub fn add(&mut self, predicted: &[u8], truth: &[u8], ignore: u8) -> Result<()> {
        if predicted.len() != truth.len() {
            return Err(Error::Invalid(format!(
                "prediction has {} pixels, ground truth {}",
                predicted.len(),
                truth.len()
            )));
        }
        let cols = self.cols();
        for (&p, &t) in predicted.iter().zip(truth) {
            if t == ignore || t as usize >= self.classes {
                self.unscored_truth += u64::from(t != ignore);
                continue;
            }
            let column = (p as usize).min(self.classes);
            self.counts[t as usize * cols + column] += 1;
        }
        Ok(())
    }

    /// Adds two label images, checking their sizes.
    pub fn add_images(&mut self, predicted: &Image<u8>, truth: &Image<u8>) -> Result<()> {
        if (predicted.width(), predicted.height()) != (truth.width(), truth.height()) {
            return Err(Error::Invalid(format!(
                "prediction is {}x{} but ground truth is {}x{}",
                predicted.width(),
                predicted.height(),
                truth.width(),
                truth.height()
            )));
        }
        self.add(predicted.data(), truth.data(), UNKNOWN_LABEL)
    }

    /// Pixels of each true class (`t_i`).
    pub fn truth_totals(&self) -> Vec<u64> {
        (0..self.classes).map(|i| (0..self.cols()).map(|j| self.count(i, j)).sum()).collect()
    }

    /// Pixels predicted as each class.
    pub fn predicted_totals(&self) -> Vec<u64> {
        (0..self.classes).map(|j| (0..self.classes).map(|i| self.count(i, j)).sum()).collect()
    }

    /// Intersection over union per class; `None` for classes absent from the ground truth.
    pub fn per_class_iou(&self) -> Vec<Option<f64>> {
        let (truth, predicted) = (self.truth_totals(), self.predicted_totals());
        (0..self.classes)
            .map(|i| {
                let hit = self.count(i, i);
                (truth[i] > 0).then(|| hit as f64 / (truth[i] + predicted[i] - hit) as f64)
            })
            .collect()
    }

    /// The four scores; all 0 when no pixel was evaluated.
    pub fn scores(&self) -> SegmentationScores {
        let truth = self.truth_totals();
        let total: u64 = truth.iter().sum();
        let iou = self.per_class_iou();
        let present: Vec<usize> = (0..self.classes).filter(|&i| truth[i] > 0).collect();
        if present.is_empty() {
            return SegmentationScores {
                pixel_accuracy: 0.0,
                mean_accuracy: 0.0,
                mean_iou: 0.0,
                frequency_weighted_iou: 0.0,
                pixels: 0,
            };
        }
        let correct: u64 = (0..self.classes).map(|i| self.count(i, i)).sum();
        let n = present.len() as f64;
        SegmentationScores {
            pixel_accuracy: correct as f64 / total as f64,
            mean_accuracy: present.iter().map(|&i| self.count(i, i) as f64 / truth[i] as f64).sum::<f64>() / n,
            mean_iou: present.iter().map(|&i| iou[i].unwrap_or(0.0)).sum::<f64>() / n,
            frequency_weighted_iou: present.iter().map(|&i| truth[i] as f64 * iou[i].unwrap_or(0.0)).sum::<f64>()
                / total as f64,
            pixels: total,
        }
    }

    /// Draws the matrix with rows (truth) normalised to sum 1, white = 0 to dark blue = 1, `cell` pixels per entry,
    /// with each class's colour in a strip left of its row and above its column. Columns are the classes only.
    pub fn to_image(&self, cell: u32) -> Image<u8> {
        let n = self.classes as u32;
        let side = (n + 1) * cell;
        let mut image = Image::filled(side, side, 3, 255u8);
        let truth = self.truth_totals();
        for i in 0..n {
            let colour = label_colour(i as u8);
            fill(&mut image, 0, (i + 1) * cell, cell, colour);
            fill(&mut image, (i + 1) * cell, 0, cell, colour);
            for j in 0..n {
                let value = if truth[i as usize] > 0 {
                    self.count(i as usize, j as usize) as f64 / truth[i as usize] as f64
                } else {
                    0.0
                };
                fill(&mut image, (j + 1) * cell, (i + 1) * cell, cell, heat(value));
            }
        }
        image
    }

    /// Writes [`ConfusionMatrix::to_image`] as a PNG, atomically.
    pub fn write_png(&self, path: &Path, cell: u32) -> Result<()> {
        matfusion_io::images::write_png_u8(path, &self.to_image(cell))
    }
}

fn heat(value: f64) -> [u8; 3] {
    let v = value.clamp(0.0, 1.0);
    let mix = |a: f64, b: f64| (a + (b - a) * v).round() as u8;
    [mix(255.0, 8.0), mix(255.0, 48.0), mix(255.0, 107.0)]
}

fn fill(image: &mut Image<u8>, x0: u32, y0: u32, size: u32, colour: [u8; 3]) {
    // One pixel of white margin keeps neighbouring cells apart.
    for y in y0..y0 + size.saturating_sub(1) {
        for x in x0..x0 + size.saturating_sub(1) {
            image.pixel_mut(x, y).copy_from_slice(&colour);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scores_on_a_hand_worked_example() {
        // Truth:      0 0 0 0 1 1 2 255
        // Prediction: 0 0 1 255 1 1 1 0
        let truth = [0u8, 0, 0, 0, 1, 1, 2, 255];
        let pred = [0u8, 0, 1, 255, 1, 1, 1, 0];
        let mut m = ConfusionMatrix::new(4);
        m.add(&pred, &truth, 255).unwrap();
        let s = m.scores();
        // 4 of 7 evaluated pixels right.
        assert_eq!(s.pixels, 7);
        assert!((s.pixel_accuracy - 4.0 / 7.0).abs() < 1e-12);
        // Class accuracies 2/4, 2/2, 0/1 over the 3 present classes (class 3 absent from truth).
        assert!((s.mean_accuracy - (0.5 + 1.0 + 0.0) / 3.0).abs() < 1e-12);
        // IU: class 0: 2 / (4 + 2 - 2) = 0.5; class 1: 2 / (2 + 4 - 2) = 0.5; class 2: 0.
        assert!((s.mean_iou - (0.5 + 0.5 + 0.0) / 3.0).abs() < 1e-12);
        assert!((s.frequency_weighted_iou - (4.0 * 0.5 + 2.0 * 0.5 + 0.0) / 7.0).abs() < 1e-12);
        assert_eq!(m.per_class_iou()[3], None);
        assert!(m.add(&pred[..3], &truth, 255).is_err());
    }

    #[test]
    fn perfect_prediction_scores_one_and_the_image_shows_the_diagonal() {
        let truth: Vec<u8> = (0..23u8).flat_map(|c| std::iter::repeat_n(c, (c as usize + 1) * 3)).collect();
        let mut m = ConfusionMatrix::new(23);
        m.add(&truth, &truth, 255).unwrap();
        let s = m.scores();
        assert_eq!((s.pixel_accuracy, s.mean_accuracy, s.mean_iou, s.frequency_weighted_iou), (1.0, 1.0, 1.0, 1.0));
        let image = m.to_image(4);
        assert_eq!(image.width(), 24 * 4);
        assert_eq!(image.pixel(4 + 1, 4 + 1), heat(1.0));
        assert_eq!(image.pixel(8 + 1, 4 + 1), heat(0.0));
        assert_eq!(image.pixel(0, 4), label_colour(0));
    }
}
