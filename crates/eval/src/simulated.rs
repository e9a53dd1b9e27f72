//! A simulated segmenter for evaluating fusion before (or independently of) a trained network: per-pixel class
//! probabilities made from ground-truth labels with view-dependent errors. Each frame's image is cut into tiles
//! on a grid with a random offset; a fraction of the tiles is confidently assigned a wrong class, and every pixel
//! gets Gaussian logit noise. Errors are independent across frames, so this measures what fusion can gain when
//! a segmenter's mistakes depend on the view — not what it gains against a segmenter that is consistently wrong.

use matfusion_core::{ClassProbabilities, Image, Result, UNKNOWN_LABEL};

/// Parameters of the simulated segmenter.
#[derive(Debug, Clone, PartialEq)]
pub struct SimulatedSegmenterConfig {
    /// Output is the label image's size divided by this (networks run below the camera's resolution).
    pub downsample: u32,
    /// Tile edge, output pixels.
    pub tile: u32,
    /// Fraction of tiles given a wrong class.
    pub wrong_tile_fraction: f64,
    /// Logit added to the true class.
    pub true_logit: f32,
    /// Logit added to a wrong tile's class.
    pub wrong_logit: f32,
    /// Standard deviation of the per-pixel, per-class logit noise.
    pub noise: f32,
}

impl Default for SimulatedSegmenterConfig {
    fn default() -> Self {
        SimulatedSegmenterConfig {
            downsample: 2,
            tile: 24,
            wrong_tile_fraction: 0.3,
            true_logit: 3.0,
            wrong_logit: 4.5,
            noise: 1.0,
        }
    }
}

/// SplitMix64: small, seedable, good enough for noise.
struct SplitMix(u64);

impl SplitMix {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    fn unit(&mut self) -> f64 {
        (self.next() >> 11) as f64 / (1u64 << 53) as f64
    }
    fn normal(&mut self) -> f32 {
        let (u, v) = (self.unit().max(1e-300), self.unit());
        ((-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()) as f32
    }
}

/// Probabilities for `labels` (class per pixel, [`UNKNOWN_LABEL`] = no class) over `classes` classes.
pub fn simulated_probabilities(
    labels: &Image<u8>,
    classes: usize,
    config: &SimulatedSegmenterConfig,
    seed: u64,
) -> Result<ClassProbabilities> {
    let factor = config.downsample.max(1);
    let (w, h) = ((labels.width() / factor).max(1), (labels.height() / factor).max(1));
    let n = (w * h) as usize;
    let mut rng = SplitMix(seed ^ 0x5EED_5E6E_0000_0000);
    let tile = config.tile.max(1);
    let (ox, oy) = ((rng.next() % tile as u64) as u32, (rng.next() % tile as u64) as u32);
    let (tiles_x, tiles_y) = ((w + ox) / tile + 1, (h + oy) / tile + 1);
    let wrong: Vec<Option<usize>> = (0..tiles_x * tiles_y)
        .map(|_| {
            let is_wrong = rng.unit() < config.wrong_tile_fraction;
            let class = (rng.next() % classes as u64) as usize;
            is_wrong.then_some(class)
        })
        .collect();
    let mut logits = vec![0.0f32; n * classes];
    for y in 0..h {
        for x in 0..w {
            let i = (y * w + x) as usize;
            let label = labels.pixel(
                (x * factor + factor / 2).min(labels.width() - 1),
                (y * factor + factor / 2).min(labels.height() - 1),
            )[0];
            if label != UNKNOWN_LABEL && (label as usize) < classes {
                logits[label as usize * n + i] += config.true_logit;
            }
            if let Some(c) = wrong[(((y + oy) / tile) * tiles_x + (x + ox) / tile) as usize] {
                logits[c * n + i] += config.wrong_logit;
            }
            for c in 0..classes {
                logits[c * n + i] += config.noise * rng.normal();
            }
        }
    }
    ClassProbabilities::from_logits(w, h, classes, &logits)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn errors_follow_the_configured_fraction() {
        let labels = Image::filled(320, 240, 1, 3u8);
        let config = SimulatedSegmenterConfig::default();
        let mut correct = 0.0;
        for seed in 0..10 {
            let p = simulated_probabilities(&labels, 23, &config, seed).unwrap();
            let (argmax, _) = p.argmax();
            correct += argmax.data().iter().filter(|&&l| l == 3).count() as f64 / argmax.data().len() as f64;
        }
        let accuracy = correct / 10.0;
        // About 1 − 0.3 × 22/23 of the tiles are right, less the pixels that noise flips.
        assert!((0.55..0.8).contains(&accuracy), "{accuracy}");
        let a = simulated_probabilities(&labels, 23, &config, 1).unwrap();
        let b = simulated_probabilities(&labels, 23, &config, 2).unwrap();
        assert_ne!(a, b);
    }
}
