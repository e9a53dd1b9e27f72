//! The forward filter in f32 with each lattice point's values padded to whole eight-lane vectors (`V` of them:
//! 23 classes in three), for mean-field inference. Same splat, blur and slice as the generic filter, but every
//! inner loop is a fixed number of fused multiply-adds on aligned vectors; over 23 classes the generic code
//! compiled to two vectors, a half vector and scalars per lattice row, with separate multiplies and adds.

use rayon::prelude::*;
use wide::f32x8;

use super::{slice_alpha, sum_partials, Lattice, Scaling, NONE};
use crate::simd::{axpy_row, half, load_row_masked, Row, Rows};

/// Lattice points per parallel task of a blur step.
const BLUR_BLOCK: usize = 1024;

/// Lattice-sized buffers for [`Lattice::splat_blur_padded`], reused across iterations.
#[derive(Debug, Default)]
pub struct PaddedWorkspace {
    values: Vec<f32x8>,
    next: Vec<f32x8>,
    partial: Vec<Vec<f32x8>>,
    alpha: f32,
}

impl Lattice {
    /// Splats `s_in ⊙ q` (n points' rows of at most 8 `V` values) onto the lattice and blurs it, forward, into
    /// `workspace` for [`Slicer`].
    pub(crate) fn splat_blur_padded<const V: usize>(
        &self,
        q: Rows<'_>,
        tail: f32x8,
        input_scale: Option<&[f32]>,
        workspace: &mut PaddedWorkspace,
    ) {
        let (d, m, n) = (self.d, self.m, self.n);
        // Each thread splats its pixels into its own buffer, as the generic filter does, but only over the lattice
        // points its pixels touch: the points are numbered in the order the image's rows first reach them, so a
        // band of rows touches a band of points, and two threads' buffers at 640×480 cover 1.2 (appearance) and
        // 1.0 (smoothness) lattices instead of two, which is as much less to zero and to add up.
        let parts = rayon::current_num_threads().max(1);
        let chunk = n.div_ceil(parts);
        // Both ends clamped: with more threads than the image has chunks of points, the last ones are empty.
        let points = |t: usize| (t * chunk).min(n)..((t + 1) * chunk).min(n);
        let touched: Vec<_> = (0..parts).map(|t| self.touched_points(points(t))).collect();
        workspace.partial.resize_with(parts, Vec::new);
        workspace.partial.par_iter_mut().zip(&touched).enumerate().for_each(|(t, (buffer, touched))| {
            buffer.clear();
            buffer.resize(touched.len() * V, f32x8::ZERO);
            let rows = buffer.as_chunks_mut::<V>().0;
            let first = touched.start;
            // The storage dispatched once per thread, not per row.
            match q {
                Rows::F32 { values, classes } => with_simplex_size!(d, _D, R => self.splat_points::<V, R>(
                    |i| load_row_masked::<V>(values, i * classes, tail), input_scale, points(t), first, rows
                )),
                Rows::Half(half_rows) => with_simplex_size!(d, _D, R => self.splat_points::<V, R>(
                    |i| half::load_row::<V>(half_rows, i), input_scale, points(t), first, rows
                )),
            }
        });
        workspace.values.resize(m * V, f32x8::ZERO);
        workspace.next.resize(m * V, f32x8::ZERO);
        let (mut values, mut next) = (std::mem::take(&mut workspace.values), std::mem::take(&mut workspace.next));
        match workspace.partial.as_mut_slice() {
            // One thread's buffer over every point is the sum: swapped in, not copied (it is zeroed again before
            // its next splat).
            [only] if touched[0] == (0..m) => std::mem::swap(&mut values, only),
            partial => {
                let in_vectors: Vec<_> = touched.iter().map(|r| r.start * V..r.end * V).collect();
                sum_partials(&mut values, partial, &in_vectors)
            }
        }
        let half = f32x8::splat(0.5);
        for j in 0..=d {
            let neighbours = &self.neighbours[j * m..(j + 1) * m];
            let old = values.as_chunks::<V>().0;
            // Blocks of points per task, each point a whole row: per-point rayon items of V vectors cost more
            // instructions than the blur itself.
            let rows = next.as_chunks_mut::<V>().0;
            rows.par_chunks_mut(BLUR_BLOCK).zip(neighbours.par_chunks(BLUR_BLOCK)).enumerate().for_each(
                |(b, (out, pairs))| {
                    for (k, (acc, pair)) in out.iter_mut().zip(pairs).enumerate() {
                        let mut sum = old[b * BLUR_BLOCK + k];
                        for &q in pair {
                            if q != NONE {
                                for (s, &o) in sum.iter_mut().zip(&old[q as usize]) {
                                    *s = o.mul_add(half, *s);
                                }
                            }
                        }
                        *acc = sum;
                    }
                },
            );
            std::mem::swap(&mut values, &mut next);
        }
        workspace.values = values;
        workspace.next = next;
        workspace.alpha = slice_alpha(d) as f32;
    }

    /// Splats `points` into `rows` (lattice points `first..`), each through its `R` simplex vertices (0: d + 1
    /// found at run time). With `R` a constant the vertex loop unrolls, without bounds checks on the vertex and
    /// weight slices.
    #[inline(always)]
    fn splat_points<const V: usize, const R: usize>(
        &self,
        q: impl Fn(usize) -> Row<V>,
        input_scale: Option<&[f32]>,
        points: std::ops::Range<usize>,
        first: usize,
        rows: &mut [Row<V>],
    ) {
        let r = if R == 0 { self.d + 1 } else { R };
        let vertices = self.vertex[points.start * r..points.end * r].chunks_exact(r);
        let weights = self.weight[points.start * r..points.end * r].chunks_exact(r);
        for ((i, vertices), weights) in points.zip(vertices).zip(weights) {
            let x = q(i);
            let s = input_scale.map_or(1.0, |f| f[i]);
            for (&p, &b) in vertices.iter().zip(weights) {
                axpy_row(&mut rows[p as usize - first], b * s, &x);
            }
        }
    }

    /// `acc += scale Σ_r b_r V(v_r)` over point i's `R` simplex vertices (0: d + 1 found at run time).
    #[inline(always)]
    fn interpolate_into<const V: usize, const R: usize>(
        &self,
        values: &[Row<V>],
        i: usize,
        scale: f32,
        acc: &mut Row<V>,
    ) {
        let r = if R == 0 { self.d + 1 } else { R };
        for (&p, &b) in self.vertex[i * r..i * r + r].iter().zip(&self.weight[i * r..i * r + r]) {
            axpy_row(acc, b * scale, &values[p as usize]);
        }
    }
}

/// A kernel's messages in one mean-field step, after [`Lattice::splat_blur_padded`]: point i's message is
/// `w s_out_i (α Σ_r b_r V(v_r) − w_self_i s_in_i q_i)` (`w`: a scalar weight of the kernel, 1 for none). What is the
/// same for every point (the workspace's rows, the scalings, α and w) is resolved once, and the dispatch on the
/// dimension once per eight points (a call): per point and kernel, these had cost more instructions than the
/// interpolation's multiply-adds (510 per pixel for the two kernels at 640×480, cachegrind).
pub(crate) struct Slicer<'a, const V: usize> {
    lattice: &'a Lattice,
    values: &'a [Row<V>],
    alpha: f32,
    weight: f32,
    scaling: Scaling<'a>,
}

impl<'a, const V: usize> Slicer<'a, V> {
    pub(crate) fn new(lattice: &'a Lattice, workspace: &'a PaddedWorkspace, scaling: Scaling<'a>, weight: f32) -> Self {
        let values = workspace.values.as_chunks::<V>().0;
        Slicer { lattice, values, alpha: workspace.alpha, weight, scaling }
    }

    /// Adds the messages of points first.. to `acc`, one row each (`q`: a point's row, padding zero; called only
    /// where self messages are subtracted).
    #[inline(always)]
    pub(crate) fn add_messages(&self, first: usize, acc: &mut [Row<V>], q: impl Fn(usize) -> Row<V>) {
        // The same branch for every call on a lattice: predicted, and it lets the vertex loop unroll.
        with_simplex_size!(self.lattice.d, _D, R => self.add_messages_of::<R>(first, acc, &q))
    }

    #[inline(always)]
    fn add_messages_of<const R: usize>(&self, first: usize, acc: &mut [Row<V>], q: &impl Fn(usize) -> Row<V>) {
        for (k, a) in acc.iter_mut().enumerate() {
            self.add_message_of::<R>(first + k, a, q);
        }
    }

    #[inline(always)]
    fn add_message_of<const R: usize>(&self, i: usize, acc: &mut Row<V>, q: &impl Fn(usize) -> Row<V>) {
        let scale = self.weight * self.scaling.output.map_or(1.0, |f| f[i]);
        // Summed in registers and added once: accumulated into `acc` itself (the caller's array, in memory), each
        // vertex's multiply-adds stored and reloaded it.
        let mut sum = [f32x8::ZERO; V];
        self.lattice.interpolate_into::<V, R>(self.values, i, self.alpha * scale, &mut sum);
        if let Some(w) = self.scaling.subtract_self {
            let s_in = self.scaling.input.map_or(1.0, |f| f[i]);
            axpy_row(&mut sum, -(w[i] * s_in * scale), &q(i));
        }
        for (a, s) in acc.iter_mut().zip(sum) {
            *a += s;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::tests::features;
    use super::*;
    use crate::simd::tail_mask;

    #[test]
    fn touched_points_hold_every_vertex_of_any_range_of_points() {
        let lattice = Lattice::new(&features(9_000), 5).unwrap();
        let v = lattice.d + 1;
        for (start, end) in [(0, 9_000), (0, 1), (1_023, 1_025), (2_500, 6_001), (8_999, 9_000), (4_000, 4_000)] {
            let range = lattice.touched_points(start..end);
            for &p in &lattice.vertex[start * v..end * v] {
                assert!(range.contains(&(p as usize)), "points {start}..{end}: vertex {p} outside {range:?}");
            }
        }
        assert_eq!(lattice.touched_points(0..9_000), 0..lattice.lattice_points());
    }

    #[test]
    fn sums_of_buffers_over_overlapping_and_missing_ranges_are_the_plain_sums() {
        // Three buffers over points 2..9, 5..14 and 14..14 of 16 (points 0, 1, 14 and 15 in none), one vector
        // per row.
        let ranges = [2..9, 5..14, 14..14];
        let value = |t: usize, p: usize| f32x8::splat((10 * t + p) as f32 + 0.25);
        let partial: Vec<Vec<f32x8>> =
            ranges.iter().enumerate().map(|(t, r)| r.clone().map(|p| value(t, p)).collect()).collect();
        let mut values = vec![f32x8::splat(-1.0); 16];
        sum_partials(&mut values, &partial, &ranges);
        for (p, got) in values.iter().enumerate() {
            let expected = ranges
                .iter()
                .enumerate()
                .filter(|(_, r)| r.contains(&p))
                .fold(f32x8::ZERO, |acc, (t, _)| acc + value(t, p));
            assert_eq!(got.to_array(), expected.to_array(), "point {p}");
        }
    }

    #[test]
    fn the_splat_and_blur_agree_on_any_thread_count() {
        // Each thread sums its own pixels' splats first, so the roundings, not the values, depend on the count.
        let (n, classes) = (9_000, 11);
        let lattice = Lattice::new(&features(n), 5).unwrap();
        let q = crate::testing::uniform_f32(12, n * classes);
        let scale = crate::testing::uniform_f32(13, n);
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            let mut workspace = PaddedWorkspace::default();
            let rows = Rows::F32 { values: &q, classes };
            pool.install(|| {
                lattice.splat_blur_padded::<2>(rows, tail_mask::<2>(classes), Some(&scale), &mut workspace)
            });
            workspace.values.iter().flat_map(|v| v.to_array()).collect::<Vec<f32>>()
        };
        let one = run(1);
        let largest = one.iter().fold(0f32, |m, v| m.max(v.abs()));
        assert!(largest > 0.0);
        for threads in [2, 3, 5] {
            let other = run(threads);
            assert_eq!(other.len(), one.len());
            let worst = one.iter().zip(&other).fold(0f32, |m, (a, b)| m.max((a - b).abs()));
            assert!(worst <= 1e-5 * largest, "{threads} threads: differ by {worst} (largest value {largest})");
        }
    }
}
