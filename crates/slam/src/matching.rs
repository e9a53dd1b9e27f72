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
    hamming_words(&words(a), &words(b))
}

/// A descriptor as four little-endian 64-bit words.
#[inline]
fn words(d: &Descriptor) -> [u64; 4] {
    std::array::from_fn(|i| {
        let w = &d[i * 8..];
        u64::from_le_bytes([w[0], w[1], w[2], w[3], w[4], w[5], w[6], w[7]])
    })
}

#[inline(always)]
fn hamming_words(a: &[u64; 4], b: &[u64; 4]) -> u32 {
    (0..4).map(|i| (a[i] ^ b[i]).count_ones()).sum()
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

/// Bits of a row's index within its block in the packed column minima of [`match_mutual`].
const BLOCK_ROW_BITS: u32 = 6;

/// Query rows per parallel task of [`match_mutual`]: each task keeps its own column minima (one entry per train
/// descriptor), so larger blocks mean fewer of them to merge. 64 rows let a column's minimum pack distance (≤ 256)
/// and row into one u16.
const MUTUAL_BLOCK: usize = 1 << BLOCK_ROW_BITS;

/// One row block of [`match_mutual`]: each row's (best column, best, second-best distance), and each column's
/// packed minimum within the block (`distance << BLOCK_ROW_BITS | row in block`).
type BlockBest = (Vec<(usize, u32, u32)>, Vec<u16>);

/// Lanes of the per-lane minima in [`best_two_of_row`] (one AVX2 register of u16).
const ROW_LANES: usize = 16;

/// Takes `x` into the two smallest values `(best, second)` so far (equal values count twice).
#[inline(always)]
fn take_smallest_two(best: &mut u16, second: &mut u16, x: u16) {
    *second = (*second).min((*best).max(x));
    *best = (*best).min(x);
}

/// (best index, best, second-best distance) of one row of distances (`u32::MAX` for a missing second), the first
/// of equal distances being the best, as [`keep_best_two`] keeps them. The two smallest are kept per lane without
/// branches (the loop vectorises) and merged at the end; then one scan finds where the best is.
fn best_two_of_row(distances: &[u16]) -> (usize, u32, u32) {
    let (mut best, mut second) = ([u16::MAX; ROW_LANES], [u16::MAX; ROW_LANES]);
    let chunks = distances.chunks_exact(ROW_LANES);
    let tail = chunks.remainder();
    for chunk in chunks {
        for l in 0..ROW_LANES {
            take_smallest_two(&mut best[l], &mut second[l], chunk[l]);
        }
    }
    let (mut b, mut s) = (u16::MAX, u16::MAX);
    for x in best.into_iter().chain(second).chain(tail.iter().copied()) {
        take_smallest_two(&mut b, &mut s, x);
    }
    let index = distances.iter().position(|&d| d == b).unwrap_or(usize::MAX);
    // Distances are at most 256, so u16::MAX only ever means "none".
    let widen = |v: u16| if v == u16::MAX { u32::MAX } else { v as u32 };
    (index, widen(b), widen(s))
}

/// Whether this CPU computes descriptor distances with AVX-512's population count (F and VPOPCNTDQ), or with the
/// portable loop: benchmarks print it, since brute-force matching is several times faster with it.
pub fn distances_use_avx512() -> bool {
    #[cfg(target_arch = "x86_64")]
    return std::arch::is_x86_feature_detected!("avx512vpopcntdq") && std::arch::is_x86_feature_detected!("avx512f");
    #[cfg(not(target_arch = "x86_64"))]
    return false;
}

/// Hamming distances of `query` to every descriptor of `train`, into `out` (same length).
fn row_distances(query: &[u64; 4], train: &[[u64; 4]], out: &mut [u16]) {
    #[cfg(target_arch = "x86_64")]
    if distances_use_avx512() {
        // SAFETY: the features the function is compiled for were just detected on this CPU.
        unsafe { avx512::row_distances(query, train, out) };
        return;
    }
    row_distances_portable(query, train, out);
}

fn row_distances_portable(query: &[u64; 4], train: &[[u64; 4]], out: &mut [u16]) {
    for (d, e) in out.iter_mut().zip(train) {
        *d = hamming_words(query, e) as u16;
    }
}

/// Distances with AVX-512's 64-bit population count: two descriptors per register, eight distances per step, seven
/// times as fast as the AVX2 loop the compiler makes of [`hamming_words`] (0.21 vs 1.52 ms for 1005 × 1005 TUM
/// descriptors on one core of an AMD Zen 5).
#[cfg(target_arch = "x86_64")]
mod avx512 {
    use std::arch::x86_64::*;

    /// The same as [`super::row_distances_portable`].
    ///
    /// # Safety
    /// The CPU must have AVX-512 F and VPOPCNTDQ.
    #[target_feature(enable = "avx512f,avx512vpopcntdq")]
    pub(super) unsafe fn row_distances(query: &[u64; 4], train: &[[u64; 4]], out: &mut [u16]) {
        // SAFETY: 32 bytes read from a [u64; 4].
        let q = _mm512_broadcast_i64x4(unsafe { _mm256_loadu_si256(query.as_ptr().cast()) });
        let even = _mm512_setr_epi64(0, 2, 4, 6, 8, 10, 12, 14);
        let odd = _mm512_setr_epi64(1, 3, 5, 7, 9, 11, 13, 15);
        // Adjacent pairs of 64-bit lanes of (a, b) added: eight sums, a's first.
        let pair_sums =
            |a, b| _mm512_add_epi64(_mm512_permutex2var_epi64(a, even, b), _mm512_permutex2var_epi64(a, odd, b));
        let mut groups = train.chunks_exact(8);
        let mut outs = out.chunks_exact_mut(8);
        for (group, out) in (&mut groups).zip(&mut outs) {
            let ptr: *const __m512i = group.as_ptr().cast();
            // SAFETY: the group is 8 × 32 bytes, four 64-byte reads.
            let counts: [__m512i; 4] = std::array::from_fn(|k| {
                _mm512_popcnt_epi64(_mm512_xor_si512(unsafe { _mm512_loadu_si512(ptr.add(k)) }, q))
            });
            let sums = pair_sums(pair_sums(counts[0], counts[1]), pair_sums(counts[2], counts[3]));
            // SAFETY: eight u16 written to a chunk of eight.
            unsafe { _mm_storeu_si128(out.as_mut_ptr().cast(), _mm512_cvtepi64_epi16(sums)) };
        }
        super::row_distances_portable(query, groups.remainder(), outs.into_remainder());
    }
}

/// Descriptors as 64-bit words: the form [`nearest`] searches.
pub(crate) fn descriptor_words(set: &[Descriptor]) -> Vec<[u64; 4]> {
    set.iter().map(words).collect()
}

/// The descriptor of `set` ([`descriptor_words`]) nearest to `d` (the first of equals) and its distance; `None`
/// for an empty set. `distances` is scratch space, reused between calls.
pub(crate) fn nearest(set: &[[u64; 4]], d: &Descriptor, distances: &mut Vec<u16>) -> Option<(usize, u32)> {
    distances.resize(set.len(), 0);
    row_distances(&words(d), set, distances);
    let (index, best, _) = best_two_of_row(distances);
    (index != usize::MAX).then_some((index, best))
}

/// Brute-force matches that pass the ratio test (query side) and are each other's nearest neighbours. One pass over
/// the distance matrix: each row's best two and each column's best are found together (the column minima of the
/// row blocks are merged in row order, so ties go to the lowest index as a column scan would). The distances of a
/// row go to a small buffer first and the minima are taken over it without branches: against one loop with a
/// compare-and-branch per distance, 1005 × 1005 TUM descriptors on one core of an AMD Zen 5 took 3.8 → 2.4 ms with
/// the portable distance loop and 3.8 → 0.8 ms with AVX-512's population count (the same matches).
pub fn match_mutual(query: &Features, train: &Features, config: &MatchConfig) -> Vec<Match> {
    let (q, t) = (&query.descriptors, &train.descriptors);
    if q.is_empty() || t.is_empty() {
        return Vec::new();
    }
    let train_words = descriptor_words(t);
    let blocks: Vec<BlockBest> = q
        .par_chunks(MUTUAL_BLOCK)
        .map(|rows| {
            let mut column_best = vec![u16::MAX; t.len()];
            let mut distances = vec![0u16; t.len()];
            let row_best = rows
                .iter()
                .enumerate()
                .map(|(k, d)| {
                    row_distances(&words(d), &train_words, &mut distances);
                    for (column, &dist) in column_best.iter_mut().zip(&distances) {
                        *column = (*column).min(dist << BLOCK_ROW_BITS | k as u16);
                    }
                    best_two_of_row(&distances)
                })
                .collect();
            (row_best, column_best)
        })
        .collect();
    let mut backward = vec![(u16::MAX, usize::MAX); t.len()];
    for (b, (_, columns)) in blocks.iter().enumerate() {
        for (best, &packed) in backward.iter_mut().zip(columns) {
            let distance = packed >> BLOCK_ROW_BITS;
            if distance < best.0 {
                *best = (distance, b * MUTUAL_BLOCK + (packed as usize & (MUTUAL_BLOCK - 1)));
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
    fn row_distances_equal_the_portable_loop_at_every_length() {
        let train: Vec<[u64; 4]> = (0..45).map(|s| words(&descriptor(s))).collect();
        let query = words(&descriptor(99));
        for n in [0, 1, 7, 8, 9, 16, 45] {
            let (mut fast, mut portable) = (vec![0u16; n], vec![0u16; n]);
            row_distances(&query, &train[..n], &mut fast);
            row_distances_portable(&query, &train[..n], &mut portable);
            assert_eq!(fast, portable, "{n} train descriptors");
            assert!(portable.iter().zip(&train).all(|(&d, e)| d as u32 == hamming_words(&query, e)));
        }
    }

    #[test]
    fn nearest_is_the_first_of_the_closest_descriptors() {
        let mut set: Vec<Descriptor> = (0..30).map(descriptor).collect();
        let query = descriptor(7);
        set[21] = query; // a second exact copy after index 7: the first one wins
        let mut scratch = Vec::new();
        assert_eq!(nearest(&descriptor_words(&set), &query, &mut scratch), Some((7, 0)));
        let far = descriptor(500);
        let expected = set.iter().enumerate().map(|(i, d)| (hamming(&far, d), i)).min().map(|(d, i)| (i, d));
        assert_eq!(nearest(&descriptor_words(&set), &far, &mut scratch), expected);
        assert_eq!(nearest(&[], &far, &mut scratch), None);
    }

    #[test]
    fn best_two_of_a_row_equals_the_branching_scan() {
        // Short rows, rows with a tail after the 16 lanes, ties for the best (the first must win) and for the second.
        let mut rows: Vec<Vec<u16>> =
            vec![vec![], vec![7], vec![5, 5], vec![9, 3, 3, 8], (0..16).map(|i| 40 - i).collect()];
        for n in [17, 33, 100] {
            rows.push((0..n).map(|i| ((i * 37 + 11) % 61 + 20) as u16).collect());
        }
        rows.push((0..50).map(|i| if i == 20 || i == 45 { 2 } else { 90 }).collect());
        for row in rows {
            let mut expected = NO_BEST;
            for (j, &d) in row.iter().enumerate() {
                keep_best_two(&mut expected, j, d as u32);
            }
            assert_eq!(best_two_of_row(&row), expected, "{row:?}");
        }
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
