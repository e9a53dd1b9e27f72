//! Per-pixel class probabilities: what a segmenter produces and what the map fuses.

use crate::error::{Error, Result};
use crate::image::Image;

/// Class probabilities of an image, planar (`[class][row][col]`, DESIGN.md), each pixel's values summing to 1.
/// Its size may differ from the frame it belongs to (networks run at their own resolution); consumers sample it
/// by relative position.
#[derive(Debug, Clone, PartialEq)]
pub struct ClassProbabilities {
    width: u32,
    height: u32,
    classes: usize,
    data: Vec<f32>,
}

impl ClassProbabilities {
    /// Wraps planar probabilities; rejects a wrong length, no classes, and values that are not finite or outside
    /// [0, 1] (a segmenter bug must not reach the map as NaN).
    pub fn new(width: u32, height: u32, classes: usize, data: Vec<f32>) -> Result<Self> {
        let expected = width as usize * height as usize * classes;
        if classes == 0 || width == 0 || height == 0 {
            return Err(Error::Invalid(format!("class probabilities of size {width}x{height}x{classes}: empty")));
        }
        if data.len() != expected {
            return Err(Error::Invalid(format!(
                "class probabilities of size {width}x{height}x{classes} need {expected} values, got {}",
                data.len()
            )));
        }
        // A branch-free pass first (it vectorises; a search that stops at the first bad value does not), the
        // search only to name the value.
        let all_probabilities =
            data.chunks(4096).all(|chunk| chunk.iter().fold(true, |ok, p| ok & (0.0..=1.0).contains(p)));
        if let Some(i) = data.iter().position(|p| !(0.0..=1.0).contains(p)).filter(|_| !all_probabilities) {
            let pixel = i % (width as usize * height as usize);
            return Err(Error::Invalid(format!(
                "class probabilities: value {} of class {} at pixel ({}, {}) is not a probability",
                data[i],
                i / (width as usize * height as usize),
                pixel % width as usize,
                pixel / width as usize
            )));
        }
        Ok(ClassProbabilities { width, height, classes, data })
    }

    /// Probabilities from a softmax over planar logits (numerically stable).
    pub fn from_logits(width: u32, height: u32, classes: usize, logits: &[f32]) -> Result<Self> {
        let n = width as usize * height as usize;
        if logits.len() != n * classes || logits.iter().any(|v| !v.is_finite()) {
            return Err(Error::Invalid(format!(
                "logits of size {width}x{height}x{classes}: {} values or a non-finite one",
                logits.len()
            )));
        }
        let mut data = vec![0.0f32; n * classes];
        for i in 0..n {
            let max = (0..classes).map(|c| logits[c * n + i]).fold(f32::NEG_INFINITY, f32::max);
            let mut sum = 0.0;
            for c in 0..classes {
                let e = (logits[c * n + i] - max).exp();
                data[c * n + i] = e;
                sum += e;
            }
            for c in 0..classes {
                data[c * n + i] /= sum;
            }
        }
        ClassProbabilities::new(width, height, classes, data)
    }

    /// Width in pixels.
    pub fn width(&self) -> u32 {
        self.width
    }

    /// Height in pixels.
    pub fn height(&self) -> u32 {
        self.height
    }

    /// Number of classes.
    pub fn classes(&self) -> usize {
        self.classes
    }

    /// The planar values.
    pub fn data(&self) -> &[f32] {
        &self.data
    }

    /// Probability of `class` at pixel (`x`, `y`).
    pub fn at(&self, x: u32, y: u32, class: usize) -> f32 {
        let n = self.width as usize * self.height as usize;
        self.data[class * n + y as usize * self.width as usize + x as usize]
    }

    /// The pixel of this image that covers pixel (`x`, `y`) of an image of size `width`×`height`.
    pub fn pixel_for(&self, x: u32, y: u32, width: u32, height: u32) -> (u32, u32) {
        let sx = ((x as u64 * self.width as u64) / width.max(1) as u64) as u32;
        let sy = ((y as u64 * self.height as u64) / height.max(1) as u64) as u32;
        (sx.min(self.width - 1), sy.min(self.height - 1))
    }

    /// The most probable class per pixel (the first of equals) and its probability.
    pub fn argmax(&self) -> (Image<u8>, Image<f32>) {
        let n = self.width as usize * self.height as usize;
        let mut labels = Image::filled(self.width, self.height, 1, 0u8);
        let mut confidence = Image::filled(self.width, self.height, 1, 0.0f32);
        let (first, others) = self.data.split_at(n);
        confidence.data_mut().copy_from_slice(first);
        // Plane by plane against a running maximum: contiguous, branch-free selects that vectorise, where a
        // pixel's walk over the classes reads L strided values one at a time (6 % of `matfusion segment`).
        for (c, plane) in others.chunks_exact(n).enumerate() {
            let c = (c + 1).min(254) as u8;
            for ((label, best), &p) in labels.data_mut().iter_mut().zip(confidence.data_mut().iter_mut()).zip(plane) {
                let higher = p > *best;
                *best = if higher { p } else { *best };
                *label = if higher { c } else { *label };
            }
        }
        (labels, confidence)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn softmax_and_argmax() {
        let logits = vec![0.0, 2.0, 1.0, 0.0];
        let p = ClassProbabilities::from_logits(2, 1, 2, &logits).unwrap();
        assert!((p.at(0, 0, 0) + p.at(0, 0, 1) - 1.0).abs() < 1e-6);
        let (labels, conf) = p.argmax();
        assert_eq!(labels.data(), &[1, 0]);
        assert!((conf.data()[1] - 1.0 / (1.0 + (-2.0f32).exp())).abs() < 1e-6);
        assert_eq!(p.pixel_for(639, 479, 640, 480), (1, 0));
    }

    #[test]
    fn argmax_is_each_pixels_first_most_probable_class() {
        // Values on a coarse grid, so that many pixels have equal maxima (the first class of them wins).
        let (w, h, classes) = (7u32, 5u32, 6usize);
        let n = (w * h) as usize;
        let mut state = 12345u64;
        let data: Vec<f32> = (0..n * classes)
            .map(|_| {
                state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                ((state >> 33) % 4) as f32 / 4.0
            })
            .collect();
        let (labels, confidence) = ClassProbabilities::new(w, h, classes, data.clone()).unwrap().argmax();
        let mut ties = 0;
        for i in 0..n {
            let values: Vec<f32> = (0..classes).map(|c| data[c * n + i]).collect();
            let max = values.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
            let first = values.iter().position(|&v| v == max).unwrap();
            ties += usize::from(values.iter().filter(|&&v| v == max).count() > 1);
            assert_eq!((labels.data()[i], confidence.data()[i]), (first as u8, max), "pixel {i}");
        }
        assert!(ties > 0, "the test needs pixels with equal maxima");
    }

    #[test]
    fn a_value_outside_zero_to_one_is_named() {
        let mut data = vec![0.5f32; 2 * 4 * 3];
        data[12 + 5] = 1.5;
        let message = ClassProbabilities::new(4, 3, 2, data).unwrap_err().to_string();
        assert!(message.contains("value 1.5 of class 1 at pixel (1, 1)"), "{message}");
    }

    #[test]
    fn rejects_bad_values() {
        assert!(ClassProbabilities::new(1, 1, 2, vec![0.5, f32::NAN]).is_err());
        assert!(ClassProbabilities::new(1, 1, 2, vec![0.5]).is_err());
        assert!(ClassProbabilities::new(1, 1, 0, vec![]).is_err());
        assert!(ClassProbabilities::from_logits(1, 1, 2, &[0.0, f32::INFINITY]).is_err());
    }
}
