//! Descriptor matching: brute force with Lowe's ratio test and a mutual check, or guided by a predicted pose.

use nalgebra::Point3;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::features::{Descriptor, Features};
use matfusion_core::{PinholeCamera, Pose};

/// Settings of descriptor matching.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MatchConfig {
    /// Largest Hamming distance (of 256 bits) of an accepted match.
    pub max_distance: u32,
    /// Best distance must be below `ratio` × second best (Lowe's ratio test).
    pub ratio: f32,
    /// Search radius around a predicted position, pixels at octave 0 (grows with the keypoint's scale).
    pub guided_radius_px: f32,
}

impl Default for MatchConfig {
    fn default() -> Self {
        MatchConfig { max_distance: 64, ratio: 0.8, guided_radius_px: 15.0 }
    }
}

/// A correspondence between feature `query` of one set and feature `train` of the other.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Match {
    /// Index in the first (query) set.
    pub query: usize,
    /// Index in the second (train) set.
    pub train: usize,
    /// Hamming distance.
    pub distance: u32,
}

/// Hamming distance of two 256-bit descriptors.
#[inline]
pub fn hamming(a: &Descriptor, b: &Descriptor) -> u32 {
    let word = |d: &Descriptor, i: usize| {
        let w = &d[i * 8..];
        u64::from_le_bytes([w[0], w[1], w[2], w[3], w[4], w[5], w[6], w[7]])
    };
    (0..4).map(|i| (word(a, i) ^ word(b, i)).count_ones()).sum()
}

/// Best and second-best distances of `d` against `candidates` (indices into `set`).
fn best_two(d: &Descriptor, set: &[Descriptor], candidates: impl Iterator<Item = usize>) -> Option<(usize, u32, u32)> {
    let mut best = (usize::MAX, u32::MAX, u32::MAX);
    for j in candidates {
        let dist = hamming(d, &set[j]);
        if dist < best.1 {
            best = (j, dist, best.1);
        } else if dist < best.2 {
            best.2 = dist;
        }
    }
    (best.0 != usize::MAX).then_some(best)
}

fn passes(config: &MatchConfig, best: u32, second: u32) -> bool {
    best <= config.max_distance && (second == u32::MAX || (best as f32) < config.ratio * second as f32)
}

/// Brute-force matches that pass the ratio test in both directions and are each other's nearest neighbours.
pub fn match_mutual(query: &Features, train: &Features, config: &MatchConfig) -> Vec<Match> {
    let (q, t) = (&query.descriptors, &train.descriptors);
    if q.is_empty() || t.is_empty() {
        return Vec::new();
    }
    let forward: Vec<_> = q.par_iter().map(|d| best_two(d, t, 0..t.len())).collect();
    let backward: Vec<_> = t.par_iter().map(|d| best_two(d, q, 0..q.len()).map(|b| b.0)).collect();
    forward
        .iter()
        .enumerate()
        .filter_map(|(i, found)| {
            let (j, best, second) = (*found)?;
            (passes(config, best, second) && backward[j] == Some(i)).then_some(Match {
                query: i,
                train: j,
                distance: best,
            })
        })
        .collect()
}

/// A uniform grid over the keypoints of an image, for radius queries.
struct KeypointGrid {
    cell: f32,
    columns: usize,
    rows: usize,
    buckets: Vec<Vec<usize>>,
}

impl KeypointGrid {
    fn new(features: &Features, width: u32, height: u32, cell: f32) -> Self {
        let columns = (width as f32 / cell).ceil().max(1.0) as usize;
        let rows = (height as f32 / cell).ceil().max(1.0) as usize;
        let mut buckets = vec![Vec::new(); columns * rows];
        for (i, k) in features.keypoints.iter().enumerate() {
            let (c, r) = ((k.x / cell) as usize, (k.y / cell) as usize);
            if c < columns && r < rows {
                buckets[r * columns + c].push(i);
            }
        }
        KeypointGrid { cell, columns, rows, buckets }
    }

    fn within(&self, x: f32, y: f32, radius: f32) -> impl Iterator<Item = usize> + '_ {
        let span = |v: f32, n: usize| {
            let lo = ((v - radius) / self.cell).floor().max(0.0) as usize;
            let hi = (((v + radius) / self.cell).floor().max(0.0) as usize).min(n - 1);
            lo..=hi
        };
        let (cols, rows) = (span(x, self.columns), span(y, self.rows));
        rows.flat_map(move |r| cols.clone().map(move |c| r * self.columns + c))
            .flat_map(move |b| self.buckets[b].iter().copied())
    }
}

/// Matches of 3-D reference points (`points[i]` in the reference frame, `None` where unknown) projected by the
/// predicted `current_from_reference` into the current image: each is compared only with current keypoints within
/// the search radius and of a neighbouring octave. One current keypoint keeps its best reference point only.
pub fn match_by_projection(
    reference: &Features,
    points: &[Option<Point3<f64>>],
    current: &Features,
    current_from_reference: &Pose,
    camera: &PinholeCamera,
    config: &MatchConfig,
) -> Vec<Match> {
    let grid = KeypointGrid::new(current, camera.width, camera.height, config.guided_radius_px.max(4.0));
    let mut best_for_current: Vec<Option<Match>> = vec![None; current.len()];
    for (i, point) in points.iter().enumerate() {
        let Some(p) = point else { continue };
        let Some(pixel) = camera.project(&(current_from_reference * p)) else { continue };
        let octave = reference.keypoints[i].octave;
        let radius = config.guided_radius_px * 1.2f32.powi(octave as i32);
        let near = grid.within(pixel.x as f32, pixel.y as f32, radius).filter(|&j| {
            let k = &current.keypoints[j];
            let (dx, dy) = (k.x - pixel.x as f32, k.y - pixel.y as f32);
            dx * dx + dy * dy <= radius * radius && (k.octave as i32 - octave as i32).abs() <= 1
        });
        let Some((j, best, second)) = best_two(&reference.descriptors[i], &current.descriptors, near) else { continue };
        if passes(config, best, second) && best_for_current[j].is_none_or(|m| best < m.distance) {
            best_for_current[j] = Some(Match { query: i, train: j, distance: best });
        }
    }
    best_for_current.into_iter().flatten().collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::features::Keypoint;

    fn descriptor(seed: u64) -> Descriptor {
        let mut s = seed.wrapping_mul(0x9E3779B97F4A7C15) | 1;
        let mut d = [0u8; 32];
        for b in &mut d {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            *b = s as u8;
        }
        d
    }

    fn features(seeds: &[u64]) -> Features {
        let keypoints = seeds.iter().map(|&s| Keypoint { x: s as f32, y: 0.0, octave: 0, angle: 0.0 }).collect();
        Features { keypoints, descriptors: seeds.iter().map(|&s| descriptor(s)).collect() }
    }

    #[test]
    fn hamming_counts_differing_bits() {
        let a = [0u8; 32];
        let mut b = a;
        b[0] = 0b1011;
        b[31] = 0x80;
        assert_eq!(hamming(&a, &b), 4);
        assert_eq!(hamming(&b, &b), 0);
    }

    #[test]
    fn mutual_matching_pairs_identical_descriptors_and_drops_the_unmatched() {
        let query = features(&[1, 2, 3, 4, 5]);
        let train = features(&[4, 9, 2, 1, 7, 8]);
        let mut found: Vec<_> =
            match_mutual(&query, &train, &MatchConfig::default()).iter().map(|m| (m.query, m.train)).collect();
        found.sort();
        // 1, 2 and 4 occur in both; random 256-bit strings are ~128 bits apart, far above max_distance.
        assert_eq!(found, vec![(0, 3), (1, 2), (3, 0)]);
    }
}
