//! Appearance-based place recognition: a bag of binary words (Gálvez-López & Tardós's DBoW idea, flat vocabulary).
//! No vocabulary file can be downloaded, so the vocabulary is trained by k-majority clustering on the sequence's own
//! first keyframes (or on any descriptors a user passes to [`Vocabulary::train`]).

use std::collections::HashMap;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::features::Descriptor;
use crate::matching::{descriptor_words, nearest};

/// Settings of place recognition.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PlaceConfig {
    /// Words in the vocabulary.
    pub words: usize,
    /// k-majority iterations when training.
    pub training_iterations: usize,
    /// The vocabulary is trained once this many keyframes exist (their descriptors are the training set).
    pub train_after_keyframes: usize,
    /// Seed of the training's initial centres.
    pub seed: u64,
}

impl Default for PlaceConfig {
    fn default() -> Self {
        PlaceConfig { words: 512, training_iterations: 8, train_after_keyframes: 8, seed: 5 }
    }
}

/// Visual words: cluster centres of binary descriptors, with the inverse document frequency of each.
#[derive(Debug, Clone)]
pub struct Vocabulary {
    words: Vec<Descriptor>,
    idf: Vec<f32>,
}

/// A normalised tf-idf histogram of words (sorted by word).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct BowVector(pub Vec<(u32, f32)>);

impl Vocabulary {
    /// Trains `config.words` centres by k-majority (k-means with Hamming distance and bitwise-majority centres) on
    /// `documents` (each the descriptors of one image); idf weights come from the same documents.
    pub fn train(documents: &[Vec<Descriptor>], config: &PlaceConfig) -> Option<Self> {
        let all: Vec<Descriptor> = documents.iter().flatten().copied().collect();
        // At least two words (so `nearest` always has one to return), and no more words than descriptors.
        if config.words < 2 || all.len() < config.words {
            return None;
        }
        // Initial centres: a seeded, evenly strided pick (descriptors arrive spatially spread by ORB's quadtree).
        let stride = all.len() as f64 / config.words as f64;
        let offset = (config.seed as f64 * 0.618_033_988).fract() * stride;
        let mut words: Vec<Descriptor> =
            (0..config.words).map(|k| all[((k as f64 * stride + offset) as usize).min(all.len() - 1)]).collect();
        for _ in 0..config.training_iterations {
            let assignment = assign(&words, &all);
            let mut counts = vec![[0u32; 256]; words.len()];
            let mut sizes = vec![0u32; words.len()];
            for (d, &w) in all.iter().zip(&assignment) {
                sizes[w] += 1;
                for (bit, count) in counts[w].iter_mut().enumerate() {
                    *count += ((d[bit / 8] >> (bit % 8)) & 1) as u32;
                }
            }
            for (w, word) in words.iter_mut().enumerate() {
                if sizes[w] == 0 {
                    continue; // keeps its old centre
                }
                let mut centre = [0u8; 32];
                for bit in 0..256 {
                    if 2 * counts[w][bit] > sizes[w] {
                        centre[bit / 8] |= 1 << (bit % 8);
                    }
                }
                *word = centre;
            }
        }
        let mut containing = vec![0u32; words.len()];
        for doc in documents {
            let mut seen = assign(&words, doc);
            seen.sort_unstable();
            seen.dedup();
            for w in seen {
                containing[w] += 1;
            }
        }
        let n = documents.len().max(1) as f32;
        let idf = containing.iter().map(|&c| (n / c.max(1) as f32).ln().max(0.0) + 1e-3).collect();
        Some(Vocabulary { words, idf })
    }

    /// Number of words.
    pub fn len(&self) -> usize {
        self.words.len()
    }

    /// Whether it has no words.
    pub fn is_empty(&self) -> bool {
        self.words.is_empty()
    }

    /// The L1-normalised tf-idf vector of an image's descriptors.
    pub fn transform(&self, descriptors: &[Descriptor]) -> BowVector {
        let mut histogram: HashMap<u32, f32> = HashMap::new();
        let assigned = assign(&self.words, descriptors);
        for w in assigned {
            *histogram.entry(w as u32).or_default() += self.idf[w];
        }
        let total: f32 = histogram.values().sum();
        let mut v: Vec<(u32, f32)> =
            histogram.into_iter().map(|(w, x)| (w, x / total.max(f32::MIN_POSITIVE))).collect();
        v.sort_unstable_by_key(|e| e.0);
        BowVector(v)
    }
}

/// The word nearest to each descriptor (the first of equals); vocabularies have at least two words.
fn assign(words: &[Descriptor], descriptors: &[Descriptor]) -> Vec<usize> {
    let words = descriptor_words(words);
    descriptors.par_iter().map_init(Vec::new, |scratch, d| nearest(&words, d, scratch).map_or(0, |(w, _)| w)).collect()
}

impl BowVector {
    /// DBoW's L1 score `1 − ½ |a − b|₁` of two normalised vectors: 1 for equal histograms, 0 for disjoint ones.
    pub fn score(&self, other: &BowVector) -> f32 {
        let (a, b) = (&self.0, &other.0);
        let (mut i, mut j, mut common) = (0, 0, 0.0);
        while i < a.len() && j < b.len() {
            match a[i].0.cmp(&b[j].0) {
                std::cmp::Ordering::Less => i += 1,
                std::cmp::Ordering::Greater => j += 1,
                std::cmp::Ordering::Equal => {
                    // |x − y| = x + y − 2 min(x, y); the x + y parts sum to 2 over both vectors.
                    common += a[i].1.min(b[j].1);
                    i += 1;
                    j += 1;
                }
            }
        }
        common
    }
}
