//! The permutohedral lattice (Adams, Baek & Davis 2010): fast high-dimensional Gaussian filtering by splatting
//! values onto the vertices of the enclosing simplices of a lattice, blurring along its d + 1 axes, and slicing
//! back. This follows Krähenbühl's implementation (the one inside pydensecrf) step for step, so that results agree
//! with it: the same feature scaling, rounding to the nearest remainder-0 point, barycentric weights, the
//! `[0.5, 1, 0.5]` blur and the final scaling by `1 / (1 + 2^-d)`.
//!
//! Splat, blur and slice all run in parallel without atomics (the splat into one lattice buffer per thread); values
//! are vectorised over the value dimension (the classes).

use std::collections::HashMap;
use std::hash::{BuildHasherDefault, Hash, Hasher};

use rayon::prelude::*;

use crate::real::Real;
use crate::CrfError;

/// Evaluates `$call` with the constants `$dim` = d and `$vertices` = d + 1 for the feature dimensions the system's
/// kernels use (2: smoothness, 3: xyz, 5: bilateral, 6: depth-aware), where the per-vertex loops unroll; both are 0
/// for any other d, which takes the loops' run-time bounds. One place for the choice of the specialised dimensions.
macro_rules! with_simplex_size {
    ($d:expr, $dim:ident, $vertices:ident => $call:expr) => {
        match $d {
            2 => with_simplex_size!(@ 2, 3, $dim, $vertices, $call),
            3 => with_simplex_size!(@ 3, 4, $dim, $vertices, $call),
            5 => with_simplex_size!(@ 5, 6, $dim, $vertices, $call),
            6 => with_simplex_size!(@ 6, 7, $dim, $vertices, $call),
            _ => with_simplex_size!(@ 0, 0, $dim, $vertices, $call),
        }
    };
    (@ $d:literal, $v:literal, $dim:ident, $vertices:ident, $call:expr) => {{
        #[allow(dead_code)]
        const $dim: usize = $d;
        #[allow(dead_code)]
        const $vertices: usize = $v;
        $call
    }};
}

mod padded;
mod simplex8;
pub use padded::PaddedWorkspace;
pub(crate) use padded::Slicer;

/// Largest feature dimension supported (lattice keys pack 16 coordinates).
pub const MAX_DIM: usize = 16;

const NONE: u32 = u32::MAX;

/// The largest remainder-0 coordinate a key holds: its 16-bit lanes, less the d + 1 added along a simplex and the
/// d more of the blur's neighbour lookup (so that no lookup wraps a lane onto a point at the other end).
const KEY_RANGE: f32 = (i16::MAX - 2 * MAX_DIM as i16 - 1) as f32;

/// The largest elevated coordinate the rounding takes: one step of d + 1 beyond the keys' range, where the nearest
/// remainder-0 point may still be in range.
const ELEVATED_RANGE: f32 = KEY_RANGE + MAX_DIM as f32 + 1.0;

/// The error for a feature whose lattice coordinates (largest magnitude `value`) leave the keys' range.
fn too_large(value: f32) -> CrfError {
    CrfError::Invalid(format!("feature values too large for the lattice ({value}); divide positions by their sigma"))
}

/// Axis counts d + 1 up to this have their path sets in one u128 per point and direction (2^(d+1) masks): feature
/// dimensions up to 6, every kernel of the system; larger ones walk the paths.
const PATH_SET_AXES: usize = 7;

/// Pixels per parallel task of the per-pixel passes.
const PIXELS_PER_TASK: usize = 4096;

/// Points per parallel task of the generic filter's blur and slice.
const SLICE_BLOCK: usize = 512;

/// Points per block of [`Lattice::touched_points`].
const RANGE_BLOCK: usize = 1024;

/// A pixel's `K_ii = α Σ_{r ≤ s} b_r b_s P_rs` from its barycentric weights `b` (d + 1) and its simplex's path
/// weights `paths` in block order: for each vertex r its own paths, then the paths between r and each later vertex
/// s (both ways).
#[inline(always)]
fn diagonal(b: &[f32], paths: &[f64]) -> f32 {
    let alpha = slice_alpha(b.len() - 1);
    let (mut sum, mut next) = (0.0f64, 0);
    for (r, &br) in b.iter().enumerate() {
        let br = br as f64;
        sum += br * br * paths[next];
        next += 1;
        for &bs in &b[r + 1..] {
            sum += br * bs as f64 * paths[next];
            next += 1;
        }
    }
    (alpha * sum) as f32
}

/// The slice's factor α = 1 / (1 + 2^-d) of a d-dimensional lattice (Adams et al.: the blur's 1-2-1 kernels along
/// the d + 1 directions leave a constant scaled by 1 + 2^-d; slicing divides that out). One place for the filters,
/// the filter of ones and the self weights' diagonal.
#[inline]
pub(crate) fn slice_alpha(d: usize) -> f64 {
    1.0 / (1.0 + halves()[d])
}

/// 2^-k for a path of k steps (`powi` with a run-time exponent is a library call per path).
#[inline]
fn halves() -> [f64; MAX_DIM + 2] {
    let mut halves = [1f64; MAX_DIM + 2];
    for k in 1..halves.len() {
        halves[k] = halves[k - 1] * 0.5;
    }
    halves
}

/// A lattice point's coordinates (the first d of d + 1; the last is implied by the zero sum), four i16 per word.
#[derive(Clone, Copy, Eq)]
struct Key<const W: usize>([u64; W]);

impl<const W: usize> Hash for Key<W> {
    /// The words themselves (the derived hash adds a length and goes through bytes).
    #[inline(always)]
    fn hash<H: Hasher>(&self, state: &mut H) {
        for &word in &self.0 {
            state.write_u64(word);
        }
    }
}

impl<const W: usize> PartialEq for Key<W> {
    /// Word by word without branches: the derived comparison of a const-length array went through a byte
    /// comparison call, a tenth of the lattice construction time.
    #[inline(always)]
    fn eq(&self, other: &Self) -> bool {
        self.0.iter().zip(&other.0).fold(0, |differ, (a, b)| differ | (a ^ b)) == 0
    }
}

impl<const W: usize> Key<W> {
    fn from_coords(c: &[i16]) -> Self {
        let mut words = [0u64; W];
        for (i, &v) in c.iter().enumerate() {
            words[i / 4] |= (v as u16 as u64) << (16 * (i % 4));
        }
        Key(words)
    }

    fn coords(&self, d: usize) -> [i16; MAX_DIM] {
        let mut c = [0i16; MAX_DIM];
        for (i, v) in c.iter_mut().enumerate().take(d) {
            *v = (self.0[i / 4] >> (16 * (i % 4))) as u16 as i16;
        }
        c
    }
}

/// A fast multiplicative hasher for lattice keys (std's SipHash was a third of the construction time).
#[derive(Default)]
struct KeyHasher(u64);

impl Hasher for KeyHasher {
    fn finish(&self) -> u64 {
        self.0
    }
    fn write(&mut self, bytes: &[u8]) {
        for chunk in bytes.chunks(8) {
            let mut word = [0u8; 8];
            word[..chunk.len()].copy_from_slice(chunk);
            self.write_u64(u64::from_le_bytes(word));
        }
    }
    fn write_u64(&mut self, v: u64) {
        self.0 = (self.0.rotate_left(26) ^ v).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    }
    fn write_usize(&mut self, v: usize) {
        self.write_u64(v as u64);
    }
}

type KeyMap<const W: usize> = HashMap<Key<W>, u32, BuildHasherDefault<KeyHasher>>;

/// A permutohedral lattice built for one set of per-pixel features; filter any number of value images with it.
#[derive(Debug, Clone)]
pub struct Lattice {
    d: usize,
    n: usize,
    m: usize,
    /// For pixel i and simplex vertex r: the lattice point, at `i * (d + 1) + r`.
    vertex: Vec<u32>,
    /// Barycentric weight of that vertex.
    weight: Vec<f32>,
    /// For pixel i and k: the axis of the blur step from its simplex vertex k to vertex k + 1.
    step_axis: Vec<u8>,
    /// Blur neighbours: for axis j and point p, `[n1, n2]` at `j * m + p` (NONE where the lattice has no point).
    neighbours: Vec<[u32; 2]>,
    /// For each block of [`RANGE_BLOCK`] points: the lowest and highest lattice point its simplices touch.
    block_ranges: Vec<(u32, u32)>,
}

impl Lattice {
    /// Builds the lattice for `n = features.len() / d` points with `d`-dimensional features (row-major, one point
    /// after another). Features are in units of the kernel's standard deviation (position / θ).
    pub fn new(features: &[f32], d: usize) -> Result<Self, CrfError> {
        if d == 0 || d > MAX_DIM {
            return Err(CrfError::Invalid(format!("feature dimension {d} outside 1..={MAX_DIM}")));
        }
        if !features.len().is_multiple_of(d) || features.is_empty() {
            return Err(CrfError::Invalid(format!(
                "{} feature values are not a whole number of {d}-vectors",
                features.len()
            )));
        }
        if let Some(i) = crate::real::first_non_finite(features) {
            return Err(CrfError::Invalid(format!("feature {} of point {} is not finite", i % d, i / d)));
        }
        match d.div_ceil(4) {
            1 => Self::build::<1>(features, d),
            2 => Self::build::<2>(features, d),
            3 => Self::build::<3>(features, d),
            _ => Self::build::<4>(features, d),
        }
    }

    fn build<const W: usize>(features: &[f32], d: usize) -> Result<Self, CrfError> {
        let n = features.len() / d;
        let v = d + 1;
        let scales = elevation_scales(d);
        let mut vertex = vec![0u32; n * v];
        let mut weight = vec![0f32; n * v];
        let mut step_axis = vec![0u8; n * v];
        // The points in contiguous pieces, in parallel: each piece finds its points' simplices and numbers the
        // lattice points it meets in order of first appearance. Numbering the pieces' points in piece order then
        // gives every lattice point the number of its first appearance in the whole set: the same numbering as one
        // sequential pass, whatever the piece count (deterministic), with one global insertion per point and piece
        // instead of one per vertex.
        let threads = rayon::current_num_threads().max(1);
        let pieces = (4 * threads).clamp(1, n.div_ceil(4096));
        // A multiple of the thread count where there are more pieces than threads: five on two threads (a 160×120
        // image) left one thread three of them.
        let pieces = if pieces > threads { pieces / threads * threads } else { pieces };
        let piece = n.div_ceil(pieces);
        let local_keys: Vec<Vec<Key<W>>> = vertex
            .par_chunks_mut(piece * v)
            .zip(weight.par_chunks_mut(piece * v))
            .zip(step_axis.par_chunks_mut(piece * v))
            .zip(features.par_chunks(piece * d))
            .map(|(((vx, w), a), f)| with_simplex_size!(d, D, _V => number_piece::<D, W>(f, d, &scales, vx, w, a)))
            .collect::<Result<_, _>>()?;
        let mut index = KeyMap::<W>::with_capacity_and_hasher(local_keys[0].len() * 2, Default::default());
        let mut point_keys: Vec<Key<W>> = Vec::with_capacity(local_keys[0].len() * 2);
        let renumber: Vec<Vec<u32>> = local_keys
            .iter()
            .map(|keys| {
                keys.iter()
                    .map(|key| {
                        let next = point_keys.len() as u32;
                        *index.entry(*key).or_insert_with(|| {
                            point_keys.push(*key);
                            next
                        })
                    })
                    .collect()
            })
            .collect();
        vertex.par_chunks_mut(piece * v).zip(renumber.par_iter()).for_each(|(vx, global)| {
            vx.iter_mut().for_each(|p| *p = global[*p as usize]);
        });
        let m = point_keys.len();
        // Neighbours along axis j: the key moved by +d on j and −1 elsewhere (n1), and the opposite (n2). Only n1
        // is looked up: q is p's n2 exactly when p is q's n1, so n2 follows by inverting n1 (half the hash lookups,
        // which were most of this step's time).
        let mut neighbours = vec![[NONE; 2]; v * m];
        neighbours.par_chunks_mut(m).enumerate().for_each(|(j, row)| {
            row.par_iter_mut().with_min_len(4096).zip(point_keys.par_iter()).for_each(|(out, key)| {
                let mut c = key.coords(d);
                for (k, ck) in c.iter_mut().enumerate().take(d) {
                    *ck = if k == j { ck.wrapping_add(d as i16) } else { ck.wrapping_sub(1) };
                }
                out[0] = index.get(&Key::<W>::from_coords(&c[..d])).copied().unwrap_or(NONE);
            });
            for p in 0..m {
                let n1 = row[p][0];
                if n1 != NONE {
                    row[n1 as usize][1] = p as u32;
                }
            }
        });
        let block_ranges = vertex
            .par_chunks(RANGE_BLOCK * v)
            .map(|block| block.iter().fold((u32::MAX, 0), |(lo, hi), &p| (lo.min(p), hi.max(p))))
            .collect();
        Ok(Lattice { d, n, m, vertex, weight, step_axis, neighbours, block_ranges })
    }

    /// Number of points filtered.
    pub fn len(&self) -> usize {
        self.n
    }

    /// Whether there are no points (never: construction refuses empty input).
    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    /// Number of lattice points.
    pub fn lattice_points(&self) -> usize {
        self.m
    }

    /// The lattice points that the simplices of `points` can touch: a range that holds them all (whole blocks of
    /// [`RANGE_BLOCK`] points are looked at, so it may hold a few more).
    pub(crate) fn touched_points(&self, points: std::ops::Range<usize>) -> std::ops::Range<usize> {
        if points.is_empty() {
            return 0..0;
        }
        let blocks = &self.block_ranges[points.start / RANGE_BLOCK..=(points.end - 1) / RANGE_BLOCK];
        let (lo, hi) = blocks.iter().fold((u32::MAX, 0), |(lo, hi), &(l, h)| (lo.min(l), hi.max(h)));
        lo as usize..hi as usize + 1
    }

    /// Feature dimension.
    pub fn dim(&self) -> usize {
        self.d
    }

    /// The filter's weight of each point on itself, `K_ii` (the diagonal of the filter as a matrix), exactly.
    ///
    /// With `K = α Sᵀ B_d ⋯ B_0 S`, a unit value at lattice point u reaches v only along paths that move at most one
    /// step per axis blur, in axis order, with weight 1/2 per step. Between two vertices r < s of a point's simplex
    /// the displacement is one `n2` step along each of the axes `a_r … a_{s−1}` (the simplex's own edge directions),
    /// and since the d + 1 axis steps sum to zero, the only other path is one `n1` step along each of the other axes;
    /// a vertex reaches itself by staying, or by a full cycle of `n2` or of `n1` steps. Each path counts when every
    /// lattice point on it exists, which the stored neighbour table answers. Then `K_ii = α Σ_{r,s} b_r b_s
    /// B_{v_r v_s}`. (Exact, also at the sparse fringe of the feature set; used to take a pixel's message to itself
    /// out of the mean-field update.)
    pub fn self_weights(&self) -> Vec<f32> {
        if self.d < PATH_SET_AXES {
            self.self_weights_from_path_sets()
        } else {
            self.self_weights_by_walks()
        }
    }

    /// [`Lattice::self_weights`] with every path looked up in [`Lattice::path_sets`]: a few bit tests per pixel.
    fn self_weights_from_path_sets(&self) -> Vec<f32> {
        match self.d + 1 {
            2 => self.path_set_weights::<2>(),
            3 => self.path_set_weights::<3>(),
            4 => self.path_set_weights::<4>(),
            5 => self.path_set_weights::<5>(),
            6 => self.path_set_weights::<6>(),
            _ => self.path_set_weights::<PATH_SET_AXES>(),
        }
    }

    /// [`Lattice::self_weights_from_path_sets`] for `V = d + 1` axes. With V a constant the vertex pairs unroll
    /// and, up to six axes, every mask is below 64: the bit tests are shifts of one word instead of a u128's
    /// (one pixel's simplex block went from about 1300 instructions to a third of that).
    fn path_set_weights<const V: usize>(&self) -> Vec<f32> {
        debug_assert_eq!(V, self.d + 1);
        let sets = self.path_sets();
        let full = (1u32 << V) - 1;
        let halves = halves();
        let has = |set: u128, mask: u32| {
            let bit = if V < PATH_SET_AXES { (set as u64) >> mask } else { (set >> mask) as u64 };
            (bit & 1) as u32
        };
        let mut self_weights = vec![0f32; self.n];
        self_weights.par_chunks_mut(PIXELS_PER_TASK).enumerate().for_each(|(k, chunk)| {
            let mut block = [0f64; PATH_SET_AXES * (PATH_SET_AXES + 1) / 2];
            let paths = &mut block[..V * (V + 1) / 2];
            let first = k * PIXELS_PER_TASK;
            let vertices = self.vertex[first * V..(first + chunk.len()) * V].as_chunks::<V>().0;
            let edge_axes = self.step_axis[first * V..(first + chunk.len()) * V].as_chunks::<V>().0;
            let weights = self.weight[first * V..(first + chunk.len()) * V].as_chunks::<V>().0;
            let mut previous = None;
            for (((out, vertices), edge_axes), b) in chunk.iter_mut().zip(vertices).zip(edge_axes).zip(weights) {
                // The same block of path weights, in the same order, as `self_weights_by_walks` builds; image
                // neighbours often share their simplex, whose block is then still in `paths`.
                if previous != Some(vertices) {
                    let mut next = 0;
                    for r in 0..V {
                        let [down_r, up_r] = sets[vertices[r] as usize];
                        paths[next] = 1.0 + halves[V] * (has(up_r, full) + has(down_r, full)) as f64;
                        next += 1;
                        let mut edges = 0u32;
                        for s in r + 1..V {
                            edges |= 1 << edge_axes[s - 1];
                            let rest = full ^ edges;
                            let [down_s, up_s] = sets[vertices[s] as usize];
                            // Sums of at most four powers of two: exact in any order.
                            let along = (has(up_r, edges) + has(down_s, edges)) as f64;
                            let back = (has(down_r, rest) + has(up_s, rest)) as f64;
                            paths[next] =
                                halves[edges.count_ones() as usize] * along + halves[rest.count_ones() as usize] * back;
                            next += 1;
                        }
                    }
                    previous = Some(vertices);
                }
                *out = diagonal(b, paths);
            }
        });
        self_weights
    }

    /// For every lattice point and direction (0: `n1` steps, 1: `n2` steps) the set of the one-way paths from it
    /// that exist: bit `mask` is set when the path taking one step along each axis in `mask`, in ascending axis
    /// order (the blur's), meets only existing points. Dynamic programming over a mask's lowest axis j: that path
    /// exists when the neighbour q along j does and q's path for the mask without j does, a mask whose lowest axis
    /// is above j, found in an earlier round. d + 1 rounds of one neighbour lookup per point and direction, against
    /// the walks' chains of dependent lookups (up to d + 1 per path, 2(d + 1)d paths per distinct simplex).
    fn path_sets(&self) -> Vec<[u128; 2]> {
        let (m, v) = (self.m, self.d + 1);
        // The empty path always exists.
        let mut sets = vec![[1u128; 2]; m];
        let mut previous = sets.clone();
        for j in (0..v).rev() {
            // The masks whose lowest axis is above j (the empty one too): the multiples of 2^(j+1) below 2^v.
            let above = (0..1usize << v).step_by(1 << (j + 1)).fold(0u128, |acc, mask| acc | 1 << mask);
            previous.copy_from_slice(&sets);
            let previous = &previous;
            let neighbours = &self.neighbours[j * m..(j + 1) * m];
            sets.par_iter_mut().with_min_len(4096).zip(neighbours.par_iter()).for_each(|(set, pair)| {
                for (direction, &q) in pair.iter().enumerate() {
                    if q != NONE {
                        // Path `mask` from q becomes path `mask | 1 << j` from here: bit mask + 2^j.
                        set[direction] |= (previous[q as usize][direction] & above) << (1 << j);
                    }
                }
            });
        }
        sets
    }

    /// [`Lattice::self_weights`] by walking every path through the neighbour table (any dimension).
    fn self_weights_by_walks(&self) -> Vec<f32> {
        let (d, m) = (self.d, self.m);
        let v = d + 1;
        // The neighbour table point-major for the walks: the steps of the many walks that start at one point read
        // one cache line.
        let by_point: Vec<[u32; 2]> =
            (0..m * v).into_par_iter().map(|k| self.neighbours[(k % v) * m + k / v]).collect();
        let halves = halves();
        // Weight of the path from `from` that takes one step along each axis of `axes` (ascending: the blur's
        // order), all `n2` steps when `up`, else all `n1`: 2^-steps when every point on it exists, else 0.
        let walk = |from: u32, axes: &[u8], up: bool| -> f64 {
            let mut p = from;
            for &j in axes {
                p = by_point[p as usize * v + j as usize][up as usize];
                if p == NONE {
                    return 0.0;
                }
            }
            halves[axes.len()]
        };
        // Path weights of one simplex: for each vertex its self weight, for each pair r < s the weight both ways.
        // They depend on the simplex only (its vertices fix its edge axes), and neighbouring pixels mostly share
        // simplices, so they are computed once per distinct simplex. Every path moves one way only: the edge path
        // from r to s takes `n2` steps along the edge axes a_r … a_{s−1}, the other path `n1` steps along the rest;
        // from s to r the same axes the other way round.
        let all: Vec<u8> = (0..v as u8).collect();
        // A vertex's own paths (stay, or a full cycle either way) depend on the point only: once per lattice point,
        // not once per simplex it is a vertex of.
        let cycles: Vec<f64> =
            (0..m as u32).into_par_iter().map(|p| walk(p, &all, true) + walk(p, &all, false)).collect();
        let block =
            |i: usize, out: &mut Vec<f64>, walk: &dyn Fn(u32, &[u8], bool) -> f64, cycle: &dyn Fn(u32) -> f64| {
                let vertices = &self.vertex[i * v..(i + 1) * v];
                let edge_axes = &self.step_axis[i * v..(i + 1) * v];
                let (mut edges, mut rest) = ([0u8; MAX_DIM + 1], [0u8; MAX_DIM + 1]);
                for r in 0..v {
                    // r to itself: stay, or a full cycle either way.
                    out.push(1.0 + cycle(vertices[r]));
                    let mut on_edge = 0u32;
                    for s in r + 1..v {
                        on_edge |= 1 << edge_axes[s - 1];
                        let (mut ne, mut nr) = (0, 0);
                        for j in 0..v as u8 {
                            if on_edge & (1 << j) != 0 {
                                edges[ne] = j;
                                ne += 1;
                            } else {
                                rest[nr] = j;
                                nr += 1;
                            }
                        }
                        let (edges, rest) = (&edges[..ne], &rest[..nr]);
                        out.push(
                            walk(vertices[r], edges, true)
                                + walk(vertices[r], rest, false)
                                + walk(vertices[s], edges, false)
                                + walk(vertices[s], rest, true),
                        );
                    }
                }
            };
        // Inside the lattice every path exists and weighs 2^-steps: the same block for every simplex there. A point
        // is inside when every point within d steps of it has all its 2(d + 1) neighbours (a walk has at most d + 1
        // steps); found by d rounds over the neighbour table, so most pixels need no walks at all.
        let all_neighbours = |p: usize, ok: &dyn Fn(u32) -> bool| {
            (0..=d).all(|j| self.neighbours[j * m + p].iter().all(|&q| q != NONE && ok(q)))
        };
        let mut inside: Vec<bool> = (0..m).into_par_iter().map(|p| all_neighbours(p, &|_| true)).collect();
        for _ in 0..d {
            let previous = &inside;
            inside =
                (0..m).into_par_iter().map(|p| previous[p] && all_neighbours(p, &|q| previous[q as usize])).collect();
        }
        let free_walk = |_: u32, axes: &[u8], _: bool| halves[axes.len()];
        let mut interior = Vec::new();
        block(0, &mut interior, &free_walk, &|_| 2.0 * halves[v]);
        // Pixels in contiguous pieces in parallel; within a piece each distinct simplex's block is computed once
        // (image neighbours mostly share simplices: the previous pixel's is checked before the map).
        let size = (d + 1) * (d + 2) / 2;
        let pieces = (4 * rayon::current_num_threads()).clamp(1, self.n.div_ceil(4096));
        let piece = self.n.div_ceil(pieces);
        let mut self_weights = vec![0f32; self.n];
        self_weights.par_chunks_mut(piece).enumerate().for_each(|(k, piece_out)| {
            let mut seen: HashMap<&[u32], usize, BuildHasherDefault<KeyHasher>> = HashMap::default();
            let mut blocks: Vec<f64> = Vec::new();
            let mut last: Option<(&[u32], usize)> = None;
            for (j, out) in piece_out.iter_mut().enumerate() {
                let i = k * piece + j;
                let vertices = &self.vertex[i * (d + 1)..(i + 1) * (d + 1)];
                let paths = if vertices.iter().all(|&v| inside[v as usize]) {
                    &interior[..]
                } else {
                    let at = match last {
                        Some((previous, at)) if previous == vertices => at,
                        _ => {
                            let at = *seen.entry(vertices).or_insert_with(|| {
                                let at = blocks.len();
                                block(i, &mut blocks, &walk, &|p| cycles[p as usize]);
                                at
                            });
                            last = Some((vertices, at));
                            at
                        }
                    };
                    &blocks[at..at + size]
                };
                *out = diagonal(&self.weight[i * v..(i + 1) * v], paths);
            }
        });
        self_weights
    }

    /// Filters `input` (n points × `channels` values, interleaved) with the Gaussian of unit standard deviation in
    /// feature space. `reverse` runs the blur axes in the opposite order, which makes it the exact adjoint
    /// (transpose) of the forward filter: ⟨K x, y⟩ = ⟨x, Kᵀ y⟩.
    ///
    /// # Panics
    /// When `input` does not hold n × `channels` values (a programming error; [`crate::DenseCrf`] checks sizes).
    pub fn filter<T: Real>(&self, input: &[T], channels: usize, reverse: bool) -> Vec<T> {
        let mut out = vec![T::ZERO; self.n * channels];
        self.filter_into(input, channels, reverse, &Scaling::default(), &mut out, &mut Workspace::default());
        out
    }

    /// [`Lattice::filter`] of an image of ones (the normalisers' `K 1`), with the same operations in the same order
    /// and so the same values, but without the generic filter's per-value slicing: for one channel that had been a
    /// sixth of the instructions of building pydensecrf's two kernels at 640×480.
    pub fn filter_ones(&self) -> Vec<f32> {
        let (d, m, n, v) = (self.d, self.m, self.n, self.d + 1);
        let parts = rayon::current_num_threads().max(1);
        let chunk = n.div_ceil(parts);
        let partial: Vec<Vec<f32>> = (0..parts)
            .into_par_iter()
            .map(|t| {
                let mut buffer = vec![0f32; m];
                let points = (t * chunk).min(n)..((t + 1) * chunk).min(n);
                let (vertices, weights) =
                    (&self.vertex[points.start * v..points.end * v], &self.weight[points.start * v..points.end * v]);
                for (&p, &b) in vertices.iter().zip(weights) {
                    buffer[p as usize] += b;
                }
                buffer
            })
            .collect();
        let (mut values, mut next) = (vec![0f32; m], vec![0f32; m]);
        sum_partials(&mut values, &partial, &whole(m, partial.len()));
        for j in 0..=d {
            let neighbours = &self.neighbours[j * m..(j + 1) * m];
            next.par_chunks_mut(SLICE_BLOCK).zip(neighbours.par_chunks(SLICE_BLOCK)).enumerate().for_each(
                |(b, (out, pairs))| {
                    for (k, (acc, pair)) in out.iter_mut().zip(pairs).enumerate() {
                        *acc = values[b * SLICE_BLOCK + k];
                        for &q in pair {
                            if q != NONE {
                                *acc += 0.5 * values[q as usize];
                            }
                        }
                    }
                },
            );
            std::mem::swap(&mut values, &mut next);
        }
        let scale = slice_alpha(d) as f32;
        let mut out = vec![0f32; n];
        out.par_chunks_mut(SLICE_BLOCK).enumerate().for_each(|(b, block)| {
            for (k, o) in block.iter_mut().enumerate() {
                let e = (b * SLICE_BLOCK + k) * v;
                *o = self.vertex[e..e + v]
                    .iter()
                    .zip(&self.weight[e..e + v])
                    .fold(0.0, |acc, (&p, &w)| acc + w * scale * values[p as usize]);
            }
        });
        out
    }

    /// `out = s_out ⊙ (K (s_in ⊙ x) − w_self ⊙ s_in ⊙ x)` with the optional per-point factors of `scaling` folded
    /// into the splat and slice, reusing `workspace`'s buffers (mean-field calls this every iteration; separate
    /// scaling passes and fresh lattice-sized buffers cost as much as the filtering itself).
    pub fn filter_into<T: Real>(
        &self,
        input: &[T],
        channels: usize,
        reverse: bool,
        scaling: &Scaling,
        out: &mut [T],
        workspace: &mut Workspace<T>,
    ) {
        assert_eq!(out.len(), self.n * channels, "output must hold n × channels values"); // caller invariant
        if channels == 0 {
            return; // nothing to filter (and no zero-sized blocks to split the points into)
        }
        self.splat_blur(input, channels, reverse, scaling.input, workspace);
        let filtered = workspace.filtered(channels);
        // Blocks of points per task: one rayon item per point cost more than a one-channel slice itself.
        fn points<T>(b: usize, block: &mut [T], channels: usize, slice: impl Fn(usize, &mut [T])) {
            for (k, o) in block.chunks_exact_mut(channels).enumerate() {
                slice(b * SLICE_BLOCK + k, o);
            }
        }
        let blocks = out.par_chunks_mut(channels * SLICE_BLOCK).enumerate();
        match channels {
            1 => blocks.for_each(|(b, block)| {
                points(b, block, 1, |i, o| self.slice_point::<T, 1>(&filtered, i, o, input, scaling))
            }),
            23 => blocks.for_each(|(b, block)| {
                points(b, block, 23, |i, o| self.slice_point::<T, 23>(&filtered, i, o, input, scaling))
            }),
            _ => blocks.for_each(|(b, block)| {
                points(b, block, channels, |i, o| self.slice_point::<T, 0>(&filtered, i, o, input, scaling))
            }),
        }
    }

    /// The first two phases of the filter: splats `s_in ⊙ input` (n points × `channels` values) onto the lattice
    /// and blurs it; the result stays in `workspace` for [`Lattice::slice_point`]. Split from the slice so that
    /// mean-field inference can consume each pixel's message while it is computed, instead of writing whole message
    /// images and reading them back (that traffic was most of an iteration's time).
    ///
    /// # Panics
    /// When `input` does not hold n × `channels` values (a programming error; [`crate::DenseCrf`] checks sizes).
    pub fn splat_blur<T: Real>(
        &self,
        input: &[T],
        channels: usize,
        reverse: bool,
        input_scale: Option<&[f32]>,
        workspace: &mut Workspace<T>,
    ) {
        assert_eq!(input.len(), self.n * channels, "input must hold n × channels values"); // caller invariant
        match channels {
            1 => self.splat_blur_fixed::<T, 1>(input, channels, reverse, input_scale, workspace),
            23 => self.splat_blur_fixed::<T, 23>(input, channels, reverse, input_scale, workspace),
            _ => self.splat_blur_fixed::<T, 0>(input, channels, reverse, input_scale, workspace),
        }
    }

    /// [`Lattice::splat_blur`] for `C` values per point (0: `channels`, at run time).
    fn splat_blur_fixed<T: Real, const C: usize>(
        &self,
        input: &[T],
        channels: usize,
        reverse: bool,
        input_scale: Option<&[f32]>,
        workspace: &mut Workspace<T>,
    ) {
        let (d, m, n) = (self.d, self.m, self.n);
        let c = if C == 0 { channels } else { C };
        // Splat in pixel order (sequential reads of the large input), each thread into its own lattice buffer,
        // then add the buffers up: no atomics, and the writes stay inside the small lattice.
        let parts = rayon::current_num_threads().max(1);
        let chunk = n.div_ceil(parts);
        workspace.partial.resize_with(parts, Vec::new);
        workspace.partial.par_iter_mut().enumerate().for_each(|(t, buffer)| {
            buffer.clear();
            buffer.resize(m * c, T::ZERO);
            for i in t * chunk..((t + 1) * chunk).min(n) {
                let x = &input[i * c..i * c + c];
                let s = input_scale.map_or(1.0, |f| f[i]);
                for r in 0..=d {
                    let e = i * (d + 1) + r;
                    let p = self.vertex[e] as usize;
                    axpy_fixed::<T, C>(&mut buffer[p * c..p * c + c], T::from_f32(self.weight[e] * s), x);
                }
            }
        });
        workspace.a.resize(m * c, T::ZERO);
        workspace.b.resize(m * c, T::ZERO);
        let (mut values, mut next) = (std::mem::take(&mut workspace.a), std::mem::take(&mut workspace.b));
        sum_partials(&mut values, &workspace.partial, &whole(m * c, workspace.partial.len()));
        let half = T::from_f64(0.5);
        for step in 0..=d {
            let j = if reverse { d - step } else { step };
            let neighbours = &self.neighbours[j * m..(j + 1) * m];
            let old = &values;
            // Blocks of points per task, as the slice's.
            next.par_chunks_mut(c * SLICE_BLOCK).zip(neighbours.par_chunks(SLICE_BLOCK)).enumerate().for_each(
                |(b, (out, pairs))| {
                    for (k, (acc, pair)) in out.chunks_exact_mut(c).zip(pairs).enumerate() {
                        let p = b * SLICE_BLOCK + k;
                        acc.copy_from_slice(&old[p * c..p * c + c]);
                        for &q in pair {
                            if q != NONE {
                                axpy_fixed::<T, C>(acc, half, &old[q as usize * c..q as usize * c + c]);
                            }
                        }
                    }
                },
            );
            std::mem::swap(&mut values, &mut next);
        }
        workspace.a = values;
        workspace.b = next;
        workspace.alpha = slice_alpha(d);
    }

    /// The last phase for point `i`: `out = s_out_i (α Σ_r b_r V(v_r) − w_self_i s_in_i x_i)`, from the blurred
    /// lattice values of [`Lattice::splat_blur`] (`input` and `scaling` as given to it). `C` is the value count
    /// when fixed at compile time (0: `filtered`'s, at run time); fixed, the loops unroll and `out` stays in
    /// registers.
    #[inline(always)]
    pub fn slice_point<T: Real, const C: usize>(
        &self,
        filtered: &Filtered<'_, T>,
        i: usize,
        out: &mut [T],
        input: &[T],
        scaling: &Scaling,
    ) {
        let d = self.d;
        let s_out = T::from_f32(scaling.output.map_or(1.0, |f| f[i]));
        let scale = T::from_f64(filtered.alpha) * s_out;
        let vertices = &self.vertex[i * (d + 1)..(i + 1) * (d + 1)];
        let weights = &self.weight[i * (d + 1)..(i + 1) * (d + 1)];
        let own = scaling.subtract_self.map(|w| {
            let s_in = scaling.input.map_or(1.0, |f| f[i]);
            -(T::from_f32(w[i] * s_in) * s_out)
        });
        if C == 0 {
            let c = filtered.channels;
            out.fill(T::ZERO);
            for (&p, &b) in vertices.iter().zip(weights) {
                axpy(out, T::from_f32(b) * scale, &filtered.values[p as usize * c..p as usize * c + c]);
            }
            if let Some(w) = own {
                axpy(out, w, &input[i * c..i * c + c]);
            }
        } else {
            // A local accumulator: the compiler cannot prove `out` apart from the lattice values, and without that
            // the unrolled loop stayed scalar.
            let mut acc = [T::ZERO; C];
            for (&p, &b) in vertices.iter().zip(weights) {
                let w = T::from_f32(b) * scale;
                for (a, &v) in acc.iter_mut().zip(&filtered.values[p as usize * C..p as usize * C + C]) {
                    *a += w * v;
                }
            }
            if let Some(w) = own {
                for (a, &v) in acc.iter_mut().zip(&input[i * C..i * C + C]) {
                    *a += w * v;
                }
            }
            out.copy_from_slice(&acc);
        }
    }
}

/// The blurred lattice values left by [`Lattice::splat_blur`] (borrowed from its workspace).
#[derive(Debug, Clone, Copy)]
pub struct Filtered<'a, T> {
    values: &'a [T],
    channels: usize,
    /// The lattice's final scaling `1 / (1 + 2^-d)`.
    alpha: f64,
}

/// Optional per-point factors applied around the filter (see [`Lattice::filter_into`]).
#[derive(Debug, Clone, Copy, Default)]
pub struct Scaling<'a> {
    /// Multiplies the input of each point.
    pub input: Option<&'a [f32]>,
    /// Multiplies the output of each point.
    pub output: Option<&'a [f32]>,
    /// Each point's own weight, subtracted (to exclude self messages).
    pub subtract_self: Option<&'a [f32]>,
}

/// Reusable lattice-sized buffers for [`Lattice::filter_into`].
#[derive(Debug, Default)]
pub struct Workspace<T> {
    a: Vec<T>,
    b: Vec<T>,
    partial: Vec<Vec<T>>,
    alpha: f64,
}

impl<T> Workspace<T> {
    /// The values of the last [`Lattice::splat_blur`] with `channels` values per point.
    pub fn filtered(&self, channels: usize) -> Filtered<'_, T> {
        Filtered { values: &self.a, channels, alpha: self.alpha }
    }
}

/// `values = Σ partial`: the threads' splat buffers, buffer t holding `values[touched[t]]` (zero where no buffer
/// does). In parallel blocks; within a block, each stretch between two range ends has one set of buffers, copied
/// from the first and added from the others in order (where every buffer spans all values: `partial[0] +
/// partial[1] + …`).
fn sum_partials<E>(values: &mut [E], partial: &[Vec<E>], touched: &[std::ops::Range<usize>])
where
    E: Copy + Default + Send + Sync + std::ops::AddAssign,
{
    let mut ends: Vec<usize> = touched.iter().flat_map(|r| [r.start, r.end]).collect();
    ends.sort_unstable();
    ends.dedup();
    values.par_chunks_mut(4096).enumerate().for_each(|(k, block)| {
        let block_start = k * 4096;
        let block_end = block_start + block.len();
        let mut cuts = vec![block_start];
        cuts.extend(ends.iter().copied().filter(|&e| e > block_start && e < block_end));
        cuts.push(block_end);
        for stretch in cuts.windows(2) {
            let (lo, hi) = (stretch[0], stretch[1]);
            let out = &mut block[lo - block_start..hi - block_start];
            let mut covering = partial.iter().zip(touched).filter(|(_, r)| r.start <= lo && r.end >= hi);
            match covering.next() {
                Some((first, range)) => out.copy_from_slice(&first[lo - range.start..hi - range.start]),
                None => out.fill(E::default()),
            }
            for (other, range) in covering {
                for (a, &b) in out.iter_mut().zip(&other[lo - range.start..hi - range.start]) {
                    *a += b;
                }
            }
        }
    });
}

/// Every buffer spanning all `len` values, for [`sum_partials`].
fn whole(len: usize, buffers: usize) -> Vec<std::ops::Range<usize>> {
    vec![0..len; buffers]
}

/// `out += w · x` for `C` values (0: as many as `out` has). With `C` fixed, `x` is copied to a local first: the
/// compiler cannot tell the two slices apart, and without that the unrolled loop stayed scalar.
#[inline(always)]
fn axpy_fixed<T: Real, const C: usize>(out: &mut [T], w: T, x: &[T]) {
    if C == 0 {
        axpy(out, w, x);
    } else {
        let mut local = [T::ZERO; C];
        local.copy_from_slice(&x[..C]);
        for (o, &v) in out[..C].iter_mut().zip(&local) {
            *o += w * v;
        }
    }
}

/// `out += w · x`.
#[inline(always)]
fn axpy<T: Real>(out: &mut [T], w: T, x: &[T]) {
    for (o, &v) in out.iter_mut().zip(x) {
        *o += w * v;
    }
}

/// The simplices of a piece of points (`features`, d per point) into `vertex` (numbers local to the piece, in order
/// of first appearance), `weight` and `axes`; returns the piece's distinct lattice points in that order. A point's
/// vertex usually equals the previous point's vertex of the same remainder (image neighbours share simplices), which
/// is checked before the hash map.
fn number_piece<const D: usize, const W: usize>(
    features: &[f32],
    d: usize,
    scales: &[f32; MAX_DIM + 1],
    vertex: &mut [u32],
    weight: &mut [f32],
    axes: &mut [u8],
) -> Result<Vec<Key<W>>, CrfError> {
    let v = d + 1;
    let mut index = KeyMap::<W>::default();
    let mut keys = Vec::new();
    let mut corners = [[Key::<W>([0; W]); MAX_DIM + 1]; simplex8::POINTS];
    let mut previous = [(Key::<W>([0; W]), NONE); MAX_DIM + 1];
    let n = features.len() / d;
    let mut i = 0;
    while i < n {
        // Eight points' simplices at once where the dimension is fixed; one by one at the end, and where a point
        // is out of range (for its error).
        let group = simplex8::POINTS.min(n - i);
        let (e, f) = (i * v, &features[i * d..(i + group) * d]);
        let eight = D != 0
            && group == simplex8::POINTS
            && simplex8::simplices::<D, W>(
                f,
                scales,
                &mut corners,
                &mut weight[e..e + group * v],
                &mut axes[e..e + group * v],
            );
        if !eight {
            for (p, f) in f.chunks_exact(d).enumerate() {
                let e = e + p * v;
                simplex::<D, W>(f, d, scales, &mut corners[p][..v], &mut weight[e..e + v], &mut axes[e..e + v])?;
            }
        }
        for corners in &corners[..group] {
            for (r, (&key, last)) in corners[..v].iter().zip(previous.iter_mut()).enumerate() {
                if last.1 == NONE || last.0 != key {
                    let next = keys.len() as u32;
                    let number = *index.entry(key).or_insert_with(|| {
                        keys.push(key);
                        next
                    });
                    *last = (key, number);
                }
                vertex[i * v + r] = last.1;
            }
            i += 1;
        }
    }
    Ok(keys)
}

/// The factors that elevate a feature onto the hyperplane of zero coordinate sum (Adams et al. p. 5), scaled so
/// that the lattice's blur is a unit-variance Gaussian: `scale[j]` for j = 1..=d.
fn elevation_scales(d: usize) -> [f32; MAX_DIM + 1] {
    let mut scales = [0f32; MAX_DIM + 1];
    for (j, s) in scales.iter_mut().enumerate().take(d + 1).skip(1) {
        *s = (d as f32 + 1.0) * (2.0f32 / 3.0).sqrt() / ((j as f32) * (j as f32 + 1.0)).sqrt();
    }
    scales
}

/// Feature `f` (d values) elevated onto the hyperplane of zero coordinate sum in d + 1 dimensions.
#[inline(always)]
fn elevate(f: &[f32], d: usize, scales: &[f32; MAX_DIM + 1]) -> [f32; MAX_DIM + 1] {
    let mut elevated = [0f32; MAX_DIM + 1];
    let mut sum = 0f32;
    for j in (1..=d).rev() {
        let cf = f[j - 1] * scales[j];
        elevated[j] = sum - j as f32 * cf;
        sum += cf;
    }
    elevated[0] = sum;
    elevated
}

/// The d + 1 lattice points of the simplex enclosing feature `f` into `keys`, their barycentric weights into
/// `weights`, and for k = 0..=d into `steps` the axis along which vertex k + 1 is one `n2` blur step from vertex k.
/// `D` is the dimension when fixed at compile time, 0 when only `dim` knows it.
#[allow(clippy::needless_range_loop)] // the index arithmetic follows the paper's notation
#[inline(always)]
fn simplex<const D: usize, const W: usize>(
    f: &[f32],
    dim: usize,
    scales: &[f32; MAX_DIM + 1],
    keys: &mut [Key<W>],
    weights: &mut [f32],
    steps: &mut [u8],
) -> Result<(), CrfError> {
    let d = if D == 0 { dim } else { D };
    let elevated = elevate(f, d, scales);
    // Refused before the rounding: far outside the keys' range the factors' sum overflows and rounding errors
    // drift the ranks out of 0..=d. (Infinite and NaN coordinates are refused too.)
    if let Some(c) = elevated[..=d].iter().find(|c| c.is_nan() || c.abs() > ELEVATED_RANGE) {
        return Err(too_large(c.abs()));
    }
    // The nearest remainder-0 lattice point, by rounding.
    let down = 1.0 / (d as f32 + 1.0);
    let up = d as f32 + 1.0;
    let mut rem0 = [0f32; MAX_DIM + 1];
    let mut total = 0i32;
    for i in 0..=d {
        let v = down * elevated[i];
        let (hi, lo) = (v.ceil(), v.floor());
        // The multiple of d + 1 as its factor k: the sum of the factors is the point's distance off the plane.
        let k = if hi * up - elevated[i] < elevated[i] - lo * up { hi } else { lo };
        rem0[i] = k * up;
        total += k as i32;
    }
    // Rank of each coordinate's remainder (the permutation that names the simplex).
    let mut rank = [0i32; MAX_DIM + 1];
    for i in 0..d {
        let di = elevated[i] - rem0[i];
        for j in i + 1..=d {
            // Without branches: the comparisons are data-dependent and mispredicted half the time.
            let below = (di < elevated[j] - rem0[j]) as i32;
            rank[i] += below;
            rank[j] += 1 - below;
        }
    }
    // Bring the point back onto the plane when the rounding left it off.
    for i in 0..=d {
        rank[i] += total;
        if rank[i] < 0 {
            rank[i] += d as i32 + 1;
            rem0[i] += d as f32 + 1.0;
        } else if rank[i] > d as i32 {
            rank[i] -= d as i32 + 1;
            rem0[i] -= d as f32 + 1.0;
        }
    }
    // Barycentric coordinates (p. 10).
    let mut bary = [0f32; MAX_DIM + 2];
    for i in 0..=d {
        let v = (elevated[i] - rem0[i]) * down;
        let r = rank[i] as usize;
        bary[d - r] += v;
        bary[d - r + 1] -= v;
    }
    bary[0] += 1.0 + bary[d + 1];
    if rem0[..=d].iter().any(|c| c.abs() > KEY_RANGE) {
        return Err(too_large(rem0[..=d].iter().fold(0f32, |m, c| m.max(c.abs()))));
    }
    // Vertex k + 1 − vertex k is +1 on every coordinate but −d on the one of rank d − k: an n2 step along it.
    for (i, &r) in rank.iter().enumerate().take(d + 1) {
        steps[d - r as usize] = i as u8;
    }
    let mut lanes = [0u16; MAX_DIM];
    for i in 0..d {
        lanes[i] = rem0[i] as i32 as u16;
    }
    for (weight, &b) in weights.iter_mut().zip(&bary) {
        *weight = b;
    }
    vertex_keys(lanes, d, steps, keys);
    Ok(())
}

/// The simplex's vertices into `keys` (d + 1): the canonical simplex's vertices permuted by rank, one from the other
/// by the `steps` of [`simplex`]. Vertex 0 is the remainder-0 point (its first d coordinates in `lanes`, 16-bit
/// wrapping), and each next one adds 1 to every coordinate and takes d + 1 off the coordinate of the step. The
/// coordinates are the lanes of the key's words (little-endian): written coordinate by coordinate
/// (`rem0 + k − (d + 1)` where the rank exceeds d − k) and packed into the words, the vertices had been a third of
/// the simplex's instructions.
#[inline(always)]
fn vertex_keys<const W: usize>(mut lanes: [u16; MAX_DIM], d: usize, steps: &[u8], keys: &mut [Key<W>]) {
    let back = (d as u16 + 1).wrapping_neg();
    let mut ones = [0u16; MAX_DIM];
    ones[..d].fill(1);
    for (key, &step) in keys.iter_mut().zip(steps).take(d + 1) {
        let words: [[u8; 8]; MAX_DIM / 4] = bytemuck::cast(lanes.map(u16::to_le));
        *key = Key(std::array::from_fn(|w| u64::from_le_bytes(words[w])));
        // One pass over all the lanes, the step's taken off where the lane number matches (an axis of d, the
        // implied coordinate, matches none), so the lanes stay in a vector register. Taking it off the one lane
        // in place (`lanes[axis] -= d + 1`) was a 16-bit store that the next key's 64-bit loads could not take
        // from the store buffer: a stall per vertex, 10–20 % of building the appearance lattice at 640×480.
        let axis = step as usize;
        for k in 0..MAX_DIM {
            let step_lane = if k == axis && k < d { back } else { 0 };
            lanes[k] = lanes[k].wrapping_add(ones[k]).wrapping_add(step_lane);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Image-like 5-D features on a 200-pixel-wide grid: smooth (neighbours share simplices) plus noise.
    pub(super) fn features(n: usize) -> Vec<f32> {
        let noise = crate::testing::uniform_f32(7, n);
        (0..n)
            .flat_map(|i| {
                let (x, y) = ((i % 200) as f32, (i / 200) as f32);
                [x / 9.0, y / 9.0, 3.0 * (x / 30.0).sin(), 3.0 * (y / 20.0).cos(), 2.0 * noise[i]]
            })
            .collect()
    }

    #[test]
    fn self_weights_from_path_sets_equal_the_walks_bit_for_bit() {
        // Sparse image-like lattices in 5-D and 6-D (no point has all its neighbours), a dense 2-D grid, and 1-D.
        let five = features(30_000);
        let six: Vec<f32> =
            five.chunks(5).enumerate().flat_map(|(i, f)| [f, &[(i % 7) as f32 * 0.6]].concat()).collect();
        let grid = crate::kernel::position_features(120, 90, 1.3);
        let line: Vec<f32> = (0..500).map(|i| (i as f32 * 0.37).sin() * 20.0).collect();
        for (d, f) in [(5, &five), (6, &six), (2, &grid), (1, &line)] {
            let lattice = Lattice::new(f, d).unwrap();
            let (fast, walks) = (lattice.self_weights_from_path_sets(), lattice.self_weights_by_walks());
            assert_eq!(fast.len(), lattice.len());
            let differ = fast.iter().zip(&walks).filter(|(a, b)| a.to_bits() != b.to_bits()).count();
            assert_eq!(differ, 0, "d = {d}: {differ} of {} pixels differ", fast.len());
            assert!(fast.iter().all(|w| *w > 0.0 && w.is_finite()), "d = {d}");
        }
    }

    #[test]
    fn simplex_vertices_are_lattice_points_whose_weighted_sum_is_the_elevated_feature() {
        // Vertex k of the enclosing simplex is a remainder-k point (every coordinate ≡ k mod d + 1, the last one
        // implied by the zero sum), and its barycentric weights rebuild the elevated feature from the vertices.
        for d in [1usize, 2, 3, 5, 6, 8, 16] {
            let (v, scales) = (d + 1, elevation_scales(d));
            let noise = crate::testing::uniform_f32(40 + d as u64, 300 * d);
            for f in noise.chunks_exact(d).map(|f| f.iter().map(|x| 40.0 * x - 20.0).collect::<Vec<f32>>()) {
                let mut keys = [Key::<4>([0; 4]); MAX_DIM + 1];
                let (mut weights, mut steps) = ([0f32; MAX_DIM + 1], [0u8; MAX_DIM + 1]);
                simplex::<0, 4>(&f, d, &scales, &mut keys[..v], &mut weights[..v], &mut steps[..v]).unwrap();
                let elevated = elevate(&f, d, &scales);
                let mut rebuilt = [0f64; MAX_DIM + 1];
                for (k, (key, &b)) in keys[..v].iter().zip(&weights[..v]).enumerate() {
                    let mut c: Vec<i64> = key.coords(d)[..d].iter().map(|&x| x as i64).collect();
                    c.push(-c.iter().sum::<i64>());
                    for (i, &x) in c.iter().enumerate() {
                        assert_eq!(x.rem_euclid(v as i64), k as i64, "d = {d}, vertex {k}, coordinate {i}: {c:?}");
                        rebuilt[i] += b as f64 * x as f64;
                    }
                    assert!(b > -1e-5, "d = {d}: weight {b}");
                }
                let total: f32 = weights[..v].iter().sum();
                assert!((total - 1.0).abs() < 1e-4, "d = {d}: weights sum to {total}");
                for i in 0..v {
                    let err = (rebuilt[i] - elevated[i] as f64).abs();
                    assert!(err < 1e-3 * (1.0 + elevated[i].abs() as f64), "d = {d}, coordinate {i}: {err}");
                }
            }
        }
    }

    #[test]
    fn the_filter_of_ones_equals_the_generic_filter_bit_for_bit() {
        for (d, f) in [(5, features(20_000)), (2, crate::kernel::position_features(90, 70, 1.7))] {
            let lattice = Lattice::new(&f, d).unwrap();
            for threads in [1, 2, 3] {
                let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
                let (fast, generic) =
                    pool.install(|| (lattice.filter_ones(), lattice.filter(&vec![1.0f32; lattice.len()], 1, false)));
                let differ = fast.iter().zip(&generic).filter(|(a, b)| a.to_bits() != b.to_bits()).count();
                assert_eq!(differ, 0, "d = {d}, {threads} threads: {differ} of {} values differ", fast.len());
            }
        }
    }

    #[test]
    fn blur_neighbours_are_the_points_one_step_along_each_axis() {
        // Every lattice point's key from its pixels' simplices, then each axis's n1 and n2 looked up directly.
        for (d, f) in [(5, features(20_000)), (2, crate::kernel::position_features(90, 70, 1.7))] {
            let lattice = Lattice::new(&f, d).unwrap();
            let (v, m) = (d + 1, lattice.m);
            let scales = elevation_scales(d);
            let mut keys = vec![[0i16; MAX_DIM]; m];
            for (i, fi) in f.chunks_exact(d).enumerate() {
                let mut corners = [Key::<2>([0; 2]); MAX_DIM + 1];
                let (mut w, mut a) = ([0f32; MAX_DIM + 1], [0u8; MAX_DIM + 1]);
                simplex::<0, 2>(fi, d, &scales, &mut corners[..v], &mut w[..v], &mut a[..v]).unwrap();
                for (r, key) in corners[..v].iter().enumerate() {
                    keys[lattice.vertex[i * v + r] as usize] = key.coords(d);
                }
            }
            let number: HashMap<[i16; MAX_DIM], u32> = keys.iter().enumerate().map(|(p, k)| (*k, p as u32)).collect();
            assert_eq!(number.len(), m, "d = {d}: distinct keys");
            let (mut found, mut missing) = (0, 0);
            for j in 0..v {
                for (p, key) in keys.iter().enumerate() {
                    let step = |sign: i16| {
                        let mut c = *key;
                        for (k, ck) in c.iter_mut().enumerate().take(d) {
                            *ck += sign * if k == j { d as i16 } else { -1 };
                        }
                        number.get(&c).copied().unwrap_or(NONE)
                    };
                    let expected = [step(1), step(-1)];
                    assert_eq!(lattice.neighbours[j * m + p], expected, "d = {d}, axis {j}, point {p}");
                    found += expected.iter().filter(|&&q| q != NONE).count();
                    missing += expected.iter().filter(|&&q| q == NONE).count();
                }
            }
            // Both kinds occur: the test sees real neighbours and the lattice's fringe.
            assert!(found > 0 && missing > 0, "d = {d}: {found} neighbours, {missing} missing");
        }
    }

    #[test]
    fn lattice_points_are_numbered_by_first_appearance_whatever_the_thread_count() {
        let (n, d) = (40_000, 5);
        let f = features(n);
        let build = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            pool.install(|| Lattice::new(&f, d).unwrap())
        };
        let one = build(1);
        // In pixel order, each vertex is a point seen before or the next new number.
        let mut seen = 0u32;
        for &p in &one.vertex {
            assert!(p <= seen, "vertex {p} skips numbers (next new one is {seen})");
            seen = seen.max(p + 1);
        }
        assert_eq!(seen as usize, one.m);
        for threads in [2, 3] {
            let other = build(threads);
            assert_eq!(other.vertex, one.vertex, "{threads} threads");
            assert_eq!(other.neighbours, one.neighbours, "{threads} threads");
        }
    }
}
