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

/// (index, best distance, second-best distance) before any candidate.
const NO_BEST: (usize, u32, u32) = (usize::MAX, u32::MAX, u32::MAX);

/// Takes candidate `j` at distance `dist` into `best` (the first of equal distances stays best).
#[inline]
fn keep_best_two(best: &mut (usize, u32, u32), j: usize, dist: u32) {
    if dist < best.1 {
        *best = (j, dist, best.1);
    } else if dist < best.2 {
        best.2 = dist;
    }
}

/// Best and second-best distances of `d` against `candidates` (indices into `set`).
fn best_two(d: &Descriptor, set: &[Descriptor], candidates: impl Iterator<Item = usize>) -> Option<(usize, u32, u32)> {
    let mut best = NO_BEST;
    for j in candidates {
        keep_best_two(&mut best, j, hamming(d, &set[j]));
    }
    (best.0 != usize::MAX).then_some(best)
}

fn passes(config: &MatchConfig, best: u32, second: u32) -> bool {
    best <= config.max_distance && (second == u32::MAX || (best as f32) < config.ratio * second as f32)
}

/// Query rows per parallel task of [`match_mutual`]: each task keeps its own column minima (one entry per train
/// descriptor), so larger blocks mean fewer of them to merge.
const MUTUAL_BLOCK: usize = 64;

/// One row block of [`match_mutual`]: each row's (best column, best, second-best distance), and each column's
/// (best distance, row) within the block.
type BlockBest = (Vec<(usize, u32, u32)>, Vec<(u32, usize)>);

/// Brute-force matches that pass the ratio test (query side) and are each other's nearest neighbours. One pass over
/// the distance matrix: each row's best two and each column's best are found together (the column minima of the
/// row blocks are merged in row order, so ties go to the lowest index as a column scan would).
pub fn match_mutual(query: &Features, train: &Features, config: &MatchConfig) -> Vec<Match> {
    let (q, t) = (&query.descriptors, &train.descriptors);
    if q.is_empty() || t.is_empty() {
        return Vec::new();
    }
    let blocks: Vec<BlockBest> = q
        .par_chunks(MUTUAL_BLOCK)
        .enumerate()
        .map(|(block, rows)| {
            let mut column_best = vec![(u32::MAX, usize::MAX); t.len()];
            let row_best = rows
                .iter()
                .enumerate()
                .map(|(k, d)| {
                    let i = block * MUTUAL_BLOCK + k;
                    let mut best = NO_BEST;
                    for (j, (e, column)) in t.iter().zip(&mut column_best).enumerate() {
                        let dist = hamming(d, e);
                        keep_best_two(&mut best, j, dist);
                        if dist < column.0 {
                            *column = (dist, i);
                        }
                    }
                    best
                })
                .collect();
            (row_best, column_best)
        })
        .collect();
    let mut backward = vec![(u32::MAX, usize::MAX); t.len()];
    for (_, columns) in &blocks {
        for (b, &c) in backward.iter_mut().zip(columns) {
            if c.0 < b.0 {
                *b = c;
            }
        }
    }
    blocks
        .iter()
        .flat_map(|(rows, _)| rows)
        .enumerate()
        .filter_map(|(i, &(j, best, second))| {
            (passes(config, best, second) && backward[j].1 == i).then_some(Match { query: i, train: j, distance: best })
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
    fn one_pass_mutual_matching_equals_matching_in_both_directions() {
        // Rows 200–299 repeat rows 0–99 (ties between row blocks for the column minima); the train set holds
        // copies of 150 of them with 0–19 bits flipped, and 50 unrelated descriptors.
        let query = features(&(0..300).map(|i| i % 200).collect::<Vec<_>>());
        let mut train = features(&(0..150).chain(1000..1050).collect::<Vec<_>>());
        for (j, d) in train.descriptors.iter_mut().enumerate().take(150) {
            for bit in 0..j % 20 {
                d[bit * 3 % 32] ^= 1 << (bit % 8);
            }
        }
        let config = MatchConfig::default();
        let (q, t) = (&query.descriptors, &train.descriptors);
        let backward: Vec<usize> = t.iter().map(|d| best_two(d, q, 0..q.len()).map_or(usize::MAX, |b| b.0)).collect();
        let expected: Vec<Match> = q
            .iter()
            .enumerate()
            .filter_map(|(i, d)| {
                let (j, best, second) = best_two(d, t, 0..t.len())?;
                (passes(&config, best, second) && backward[j] == i).then_some(Match {
                    query: i,
                    train: j,
                    distance: best,
                })
            })
            .collect();
        assert!(expected.len() >= 100, "the case must have matches: {}", expected.len());
        assert_eq!(match_mutual(&query, &train, &config), expected);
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
