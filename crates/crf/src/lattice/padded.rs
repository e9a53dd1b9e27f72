//! The forward filter in f32 with each lattice point's values padded to whole eight-lane vectors (`V` of them:
//! 23 classes in three), for mean-field inference. Same splat, blur and slice as the generic filter, but every
//! inner loop is a fixed number of fused multiply-adds on aligned vectors; over 23 classes the generic code
//! compiled to two vectors, a half vector and scalars per lattice row, with separate multiplies and adds.

use rayon::prelude::*;
use wide::f32x8;

use super::{sum_partials, Lattice, Scaling, NONE};
use crate::simd::{axpy_row, load_row_masked, Row};

/// Lattice-sized buffers for [`Lattice::splat_blur_padded`], reused across iterations.
#[derive(Debug, Default)]
pub struct PaddedWorkspace {
    values: Vec<f32x8>,
    next: Vec<f32x8>,
    partial: Vec<Vec<f32x8>>,
    alpha: f32,
}

impl Lattice {
    /// Splats `s_in ⊙ q` (n points × `classes` values, at most 8 `V`) onto the lattice and blurs it, forward,
    /// into `workspace` for [`Lattice::slice_padded`].
    pub(crate) fn splat_blur_padded<const V: usize>(
        &self,
        q: &[f32],
        classes: usize,
        tail: f32x8,
        input_scale: Option<&[f32]>,
        workspace: &mut PaddedWorkspace,
    ) {
        let (d, m, n) = (self.d, self.m, self.n);
        // Each thread splats its pixels into its own buffer, as the generic filter does.
        let parts = rayon::current_num_threads().max(1);
        let chunk = n.div_ceil(parts);
        workspace.partial.resize_with(parts, Vec::new);
        workspace.partial.par_iter_mut().enumerate().for_each(|(t, buffer)| {
            buffer.clear();
            buffer.resize(m * V, f32x8::ZERO);
            let rows = buffer.as_chunks_mut::<V>().0;
            for i in t * chunk..((t + 1) * chunk).min(n) {
                let x = load_row_masked::<V>(q, i * classes, tail);
                let s = input_scale.map_or(1.0, |f| f[i]);
                for r in 0..=d {
                    let e = i * (d + 1) + r;
                    axpy_row(&mut rows[self.vertex[e] as usize], self.weight[e] * s, &x);
                }
            }
        });
        workspace.values.resize(m * V, f32x8::ZERO);
        workspace.next.resize(m * V, f32x8::ZERO);
        let (mut values, mut next) = (std::mem::take(&mut workspace.values), std::mem::take(&mut workspace.next));
        sum_partials(&mut values, &workspace.partial);
        let half = f32x8::splat(0.5);
        for j in 0..=d {
            let neighbours = &self.neighbours[j * m..(j + 1) * m];
            let old = &values;
            next.par_chunks_mut(V).with_min_len(512).zip(neighbours.par_iter()).enumerate().for_each(
                |(p, (acc, pair))| {
                    let mut sum: Row<V> = std::array::from_fn(|k| old[p * V + k]);
                    for &q in pair {
                        if q != NONE {
                            for (k, s) in sum.iter_mut().enumerate() {
                                *s = old[q as usize * V + k].mul_add(half, *s);
                            }
                        }
                    }
                    acc.copy_from_slice(&sum);
                },
            );
            std::mem::swap(&mut values, &mut next);
        }
        workspace.values = values;
        workspace.next = next;
        workspace.alpha = (1.0 / (1.0 + 2f64.powi(-(d as i32)))) as f32;
    }

    /// Point i's filtered values `s_out_i (α Σ_r b_r V(v_r) − w_self_i s_in_i q_i)` after
    /// [`Lattice::splat_blur_padded`] of the same `q` (`q_i`: point i's row, padding zero).
    #[inline(always)]
    pub(crate) fn slice_padded<const V: usize>(
        &self,
        workspace: &PaddedWorkspace,
        i: usize,
        q_i: impl FnOnce() -> Row<V>,
        scaling: &Scaling,
    ) -> Row<V> {
        let d = self.d;
        let s_out = scaling.output.map_or(1.0, |f| f[i]);
        let scale = workspace.alpha * s_out;
        let mut acc = [f32x8::ZERO; V];
        let e = i * (d + 1);
        for (&p, &b) in self.vertex[e..e + d + 1].iter().zip(&self.weight[e..e + d + 1]) {
            axpy_row(&mut acc, b * scale, &workspace.values.as_chunks::<V>().0[p as usize]);
        }
        if let Some(w) = scaling.subtract_self {
            let s_in = scaling.input.map_or(1.0, |f| f[i]);
            axpy_row(&mut acc, -(w[i] * s_in * s_out), &q_i());
        }
        acc
    }
}
