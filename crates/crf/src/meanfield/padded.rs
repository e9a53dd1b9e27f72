//! The mean-field step in f32 for at most 32 classes, each pixel's values in `V` whole eight-lane vectors
//! (padding lanes zero): the operations of the generic step with fused multiply-adds, and the softmax of eight
//! pixels at a time with one pixel per lane. The energies may be planar (the public `[class][pixel]` layout, read
//! eight pixels per vector in that transposed form) and the last step may write planar marginals and labels
//! directly, so inference needs no interleaved copies of U and Q.

use rayon::prelude::*;
use wide::f32x8;

use super::{column_major, DenseCrf, Structure};
use crate::lattice::{PaddedWorkspace, Slicer};
use crate::simd::{self, half, Columns, Row, Rows};

/// The unary energies −log p of a step.
#[derive(Clone, Copy)]
pub(super) enum Energies<'a> {
    /// n × L, pixel-major.
    Interleaved(&'a [f32]),
    /// Eight pixels' energies per class vector, `[group][class][lane]` for pixel 8 group + lane (the last group's
    /// missing pixels zero): the layout of the eight-pixel update's columns, read as one sequential stream with
    /// no transposes. [`blocked_energies`] makes it from planar energies once per inference. (Read in place, the
    /// planes are 23 streams a plane apart, eight values from each per eight pixels: their loads took half of the
    /// update's own time at 640×480.)
    Blocked(&'a [f32]),
}

impl Energies<'_> {
    /// The values, in either layout. Both keep pixels 8 g .. 8 g + 8 (a group) in one contiguous run of
    /// `8 classes` values, at `8 g classes`.
    fn values(&self) -> &[f32] {
        match self {
            Energies::Interleaved(u) | Energies::Blocked(u) => u,
        }
    }
}

/// Planar energies (`[class][pixel]`, `classes` per pixel) in the layout of [`Energies::Blocked`].
pub(super) fn blocked_energies(unary: &[f32], classes: usize) -> Vec<f32> {
    let n = unary.len() / classes;
    let group_len = classes * 8;
    let mut blocked = vec![0f32; n.div_ceil(8) * group_len];
    // Tasks of 64 groups (512 pixels).
    blocked.par_chunks_mut(64 * group_len).enumerate().for_each(|(t, groups)| {
        let first = t * 64 * 8;
        for (g, group) in groups.chunks_exact_mut(group_len).enumerate() {
            let p0 = first + 8 * g;
            let lanes = 8.min(n - p0);
            for (c, lane_values) in group.chunks_exact_mut(8).enumerate() {
                let plane = &unary[c * n + p0..c * n + p0 + lanes];
                // A whole group as one fixed-size copy (a run-time length would be a memcpy call).
                match (lane_values.first_chunk_mut::<8>(), plane.first_chunk::<8>()) {
                    (Some(to), Some(from)) => *to = *from,
                    _ => lane_values[..lanes].copy_from_slice(plane),
                }
            }
        }
    });
    blocked
}

/// Where a step writes its marginals.
pub(super) enum Marginals<'a> {
    /// n × L, pixel-major (the next step's input).
    Interleaved(&'a mut [f32]),
    /// Binary16 rows of whole vectors ([`half`]): the next step's input within inference.
    Half(&'a mut [u16]),
    /// L × n, class-major, with each pixel's most probable label.
    Planar { q: &'a mut [f32], labels: &'a mut [i32] },
}

/// Pixels per parallel task.
const BLOCK: usize = 256;

/// One block's share of the output.
enum BlockOut<'a> {
    Rows(&'a mut [f32]),
    Half(&'a mut [u16]),
    Planes(Vec<&'a mut [f32]>, &'a mut [i32]),
}

/// What every pixel's update needs from the step.
struct Step<'a, const V: usize> {
    crf: &'a DenseCrf,
    /// The previous marginals (none for Q⁰ = softmax(−U)).
    q: Option<Rows<'a>>,
    /// Each kernel's messages, times its scalar weight for the Potts model with scalar weights.
    slicers: Vec<Slicer<'a, V>>,
    /// That model's Potts penalty.
    potts: Option<f32>,
    /// Otherwise the products μ W_k, each column as a padded row (for pixels one at a time) ...
    combined: Vec<Vec<Row<V>>>,
    /// ... and as `[block][column j][row 8 block + r]` scalars, padding rows zero (for eight pixels at once).
    combined_blocks: Vec<Vec<f32>>,
    tail: f32x8,
}

impl DenseCrf {
    /// One mean-field step from `q` (none: the initial `Q⁰ = softmax(−U)`) into `out`, for at most 8 `V` classes.
    pub(super) fn step_padded<const V: usize>(
        &self,
        unary: Energies<'_>,
        q: Option<Rows<'_>>,
        out: Marginals<'_>,
        workspaces: &mut Vec<PaddedWorkspace>,
    ) {
        let l = self.classes;
        let n = out.pixels(l);
        let tail = simd::tail_mask::<V>(l);
        workspaces.resize_with(self.terms.len(), PaddedWorkspace::default);
        if let Some(q) = q {
            for (term, workspace) in self.terms.iter().zip(workspaces.iter_mut()) {
                term.kernel.prepare_padded::<V>(q, tail, workspace);
            }
        }
        let step = Step::<V>::new(self, q, workspaces, tail);
        split_blocks::<V>(out, l).into_par_iter().enumerate().for_each(|(b, block)| step.block(b, n, unary, block));
    }
}

impl Marginals<'_> {
    /// The pixels these marginals are for, with `classes` classes.
    pub(super) fn pixels(&self, classes: usize) -> usize {
        match self {
            Marginals::Interleaved(rows) => rows.len() / classes,
            Marginals::Half(rows) => rows.len() / half::row_len_for(classes),
            Marginals::Planar { labels, .. } => labels.len(),
        }
    }
}

/// The output divided into the blocks' disjoint parts.
fn split_blocks<const V: usize>(out: Marginals<'_>, l: usize) -> Vec<BlockOut<'_>> {
    match out {
        Marginals::Interleaved(rows) => rows.chunks_mut(l * BLOCK).map(BlockOut::Rows).collect(),
        Marginals::Half(rows) => rows.chunks_mut(half::row_len::<V>() * BLOCK).map(BlockOut::Half).collect(),
        Marginals::Planar { q, labels } => crate::plane_pieces(q, l, BLOCK)
            .into_iter()
            .zip(labels.chunks_mut(BLOCK))
            .map(|(planes, labels)| BlockOut::Planes(planes, labels))
            .collect(),
    }
}

impl<'a, const V: usize> Step<'a, V> {
    /// The step from `q` with the kernels' splats and blurs of it in `workspaces`: the class matrices in the forms
    /// the per-pixel updates use.
    fn new(crf: &'a DenseCrf, q: Option<Rows<'a>>, workspaces: &'a [PaddedWorkspace], tail: f32x8) -> Self {
        let l = crf.classes;
        let scalar_weights: Option<Vec<f32>> = crf
            .terms
            .iter()
            .map(|t| match t.weight.structure {
                Structure::Scaled(w) => Some(w as f32),
                _ => None,
            })
            .collect();
        let potts = match crf.compatibility.structure {
            Structure::Potts(a) => Some(a as f32),
            _ => None,
        };
        let (products, potts, weights): (Vec<Vec<f64>>, _, _) = match (scalar_weights, potts) {
            (Some(weights), Some(a)) => (Vec::new(), Some(a), weights),
            _ => {
                let products = crf.terms.iter().map(|t| crf.compatibility.times(&t.weight)).collect();
                (products, None, vec![1.0; crf.terms.len()])
            }
        };
        let slicers = crf
            .terms
            .iter()
            .zip(workspaces)
            .zip(weights)
            .map(|((term, workspace), w)| term.kernel.slicer::<V>(workspace, w))
            .collect();
        let combined = products
            .iter()
            .map(|product| {
                let columns: Vec<f32> = column_major(product, l);
                columns.chunks_exact(l).map(|c| simd::load_row_masked::<V>(c, 0, tail)).collect()
            })
            .collect();
        let combined_blocks = products.iter().map(|product| row_blocks::<V>(product, l)).collect();
        Step { crf, q, slicers, potts, combined, combined_blocks, tail }
    }

    /// Pixel i's row of the previous marginals (padding zero), for the self messages.
    #[inline(always)]
    fn q_row(&self, q: Rows<'_>, i: usize) -> Row<V> {
        q.row::<V>(i, self.tail)
    }

    /// The pairwise part of pixel i's update, `Z_i + U_i`: `−μ Σ_k W_k M_k` (Potts: `a (P_i − Σ_j P_ij)`).
    #[inline(always)]
    fn pairwise(&self, i: usize) -> Row<V> {
        let mut z = [f32x8::ZERO; V];
        let Some(q) = self.q else { return z };
        let q_row = |i| self.q_row(q, i);
        match self.potts {
            Some(a) => {
                let mut p = [f32x8::ZERO; V];
                for slicer in &self.slicers {
                    slicer.add_messages(i, std::slice::from_mut(&mut p), q_row);
                }
                potts_energies(&p, a)
            }
            None => {
                for (slicer, columns) in self.slicers.iter().zip(&self.combined) {
                    let mut message = [f32x8::ZERO; V];
                    slicer.add_messages(i, std::slice::from_mut(&mut message), q_row);
                    for (column, &mj) in columns.iter().zip(&flatten(&message)) {
                        let mj = f32x8::splat(mj);
                        for (zv, &c) in z.iter_mut().zip(column) {
                            *zv = mj.mul_neg_add(c, *zv);
                        }
                    }
                }
                z
            }
        }
    }

    /// [`Step::pairwise`] of pixels i0..i0 + 8 for the Potts model with scalar weights.
    #[inline(always)]
    fn pairwise_potts8(&self, i0: usize, a: f32) -> [Row<V>; 8] {
        let mut p = [[f32x8::ZERO; V]; 8];
        if let Some(q) = self.q {
            for slicer in &self.slicers {
                slicer.add_messages(i0, &mut p, |i| self.q_row(q, i));
            }
        }
        p.map(|p| potts_energies(&p, a))
    }

    /// [`Step::pairwise`] of pixels i0..i0 + 8 for full matrices, transposed (one pixel per lane). Class c's
    /// accumulator takes the same multiply-adds in the same order as lane c of the row form, so the values are
    /// the same; but the row form's 2L² multiply-adds per pixel formed V dependent chains, where here eight
    /// classes' chains run side by side (one thread, 23 classes, a random-colour 320×240 image: 30–38 ms per step
    /// instead of 37–44).
    #[inline(always)]
    fn pairwise_columns(&self, i0: usize) -> Columns<V> {
        let mut z: Columns<V> = [[f32x8::ZERO; 8]; V];
        let Some(q) = self.q else { return z };
        let l = self.crf.classes;
        for (slicer, product) in self.slicers.iter().zip(&self.combined_blocks) {
            let mut messages = [[f32x8::ZERO; V]; 8];
            slicer.add_messages(i0, &mut messages, |i| self.q_row(q, i));
            let messages = simd::transpose_rows(&messages);
            let messages = &messages.as_flattened()[..l];
            for (block, (z_block, rows)) in z.iter_mut().zip(product.chunks_exact(8 * l)).enumerate() {
                if 8 * block >= l {
                    break;
                }
                let mut acc = *z_block;
                for (&m_j, column) in messages.iter().zip(rows.as_chunks::<8>().0) {
                    for (a, &c) in acc.iter_mut().zip(column) {
                        *a = f32x8::splat(c).mul_neg_add(m_j, *a);
                    }
                }
                *z_block = acc;
            }
        }
        z
    }

    /// The pixels of block b: eight at a time transposed (one pixel per lane), the rest row by row.
    fn block(&self, b: usize, n: usize, unary: Energies<'_>, mut out: BlockOut<'_>) {
        let l = self.crf.classes;
        let first = b * BLOCK;
        let count = BLOCK.min(n - first);
        let mut k = 0;
        while k + 8 <= count {
            let i0 = first + k;
            // The next group's energies, brought in while these eight pixels' messages are sliced: in a profile at
            // 640×480 a fifth of this function's samples sat on their loads, which the hardware prefetcher had
            // not started in time.
            simd::prefetch(unary.values(), (i0 + 8) * l, 8 * l);
            let mut columns = if let Some(a) = self.potts {
                let mut rows = self.pairwise_potts8(i0, a);
                if let Energies::Interleaved(u) = unary {
                    for (r, row) in rows.iter_mut().enumerate() {
                        for (z, &uv) in row.iter_mut().zip(&simd::load_row::<V>(u, (i0 + r) * l)) {
                            *z -= uv;
                        }
                    }
                }
                simd::transpose_rows(&rows)
            } else {
                let mut columns = self.pairwise_columns(i0);
                if let Energies::Interleaved(u) = unary {
                    let rows: [Row<V>; 8] = std::array::from_fn(|r| simd::load_row::<V>(u, (i0 + r) * l));
                    for (z, &uv) in
                        columns.as_flattened_mut().iter_mut().zip(simd::transpose_rows(&rows).as_flattened())
                    {
                        *z -= uv;
                    }
                }
                columns
            };
            if let Energies::Blocked(u) = unary {
                let group = &u[i0 * l..(i0 + 8) * l];
                for (z, &uv) in columns.as_flattened_mut()[..l].iter_mut().zip(group.as_chunks::<8>().0) {
                    *z -= f32x8::new(uv);
                }
            }
            simd::softmax_columns(&mut columns, l);
            match &mut out {
                BlockOut::Rows(o) => {
                    // Whole-vector stores run into the next pixel's row, which is written right after; the block's
                    // last row is stored exactly.
                    for (r, z) in simd::transpose_columns(&columns).iter().enumerate() {
                        simd::store_row(o, (k + r) * l, l, z, k + r + 1 < count);
                    }
                }
                BlockOut::Half(o) => {
                    for (r, z) in simd::transpose_columns(&columns).iter().enumerate() {
                        half::store_row(o, k + r, z, self.tail);
                    }
                }
                BlockOut::Planes(planes, labels) => {
                    for (plane, z) in planes.iter_mut().zip(columns.as_flattened()) {
                        plane[k..k + 8].copy_from_slice(&z.to_array());
                    }
                    labels[k..k + 8].copy_from_slice(&simd::argmax_columns(&columns, l));
                }
            }
            k += 8;
        }
        for k in k..count {
            let i = first + k;
            let mut z = self.pairwise(i);
            let u_i = match unary {
                Energies::Interleaved(u) => simd::load_row::<V>(u, i * l),
                Energies::Blocked(u) => {
                    let group = &u[(i / 8) * 8 * l..];
                    let mut values = [0f32; 32];
                    for (c, v) in values.iter_mut().enumerate().take(l) {
                        *v = group[c * 8 + i % 8];
                    }
                    simd::load_row::<V>(&values, 0)
                }
            };
            for (zv, &uv) in z.iter_mut().zip(&u_i) {
                *zv -= uv;
            }
            simd::softmax_row(&mut z, self.tail);
            match &mut out {
                BlockOut::Rows(o) => simd::store_row(o, k * l, l, &z, k + 1 < count),
                BlockOut::Half(o) => half::store_row(o, k, &z, self.tail),
                BlockOut::Planes(planes, labels) => {
                    let values = flatten(&z);
                    for (plane, &v) in planes.iter_mut().zip(&values) {
                        plane[k] = v;
                    }
                    labels[k] = simd::argmax(&values[..l]);
                }
            }
        }
    }
}

/// `a (P − Σ_j P_j)`: the Potts compatibility applied to weighted messages `p` (padding lanes zero).
#[inline(always)]
fn potts_energies<const V: usize>(p: &Row<V>, a: f32) -> Row<V> {
    let (sum, a) = (f32x8::splat(simd::row_sum(p)), f32x8::splat(a));
    p.map(|pv| (pv - sum) * a)
}

/// An L×L matrix (row-major f64) as f32 in blocks of eight rows, each block column by column: `[block][j][r]`
/// holds entry (8 block + r, j); rows past L are zero.
fn row_blocks<const V: usize>(matrix: &[f64], l: usize) -> Vec<f32> {
    let mut blocks = vec![0f32; 8 * V * l];
    for (c, row) in matrix.chunks_exact(l).enumerate() {
        for (j, &v) in row.iter().enumerate() {
            blocks[((c / 8) * l + j) * 8 + c % 8] = v as f32;
        }
    }
    blocks
}

/// A row's lanes in order (up to 32 values).
#[inline(always)]
fn flatten<const V: usize>(row: &Row<V>) -> [f32; 32] {
    let mut values = [0f32; 32];
    for (k, v) in row.iter().enumerate() {
        values[8 * k..8 * k + 8].copy_from_slice(&v.to_array());
    }
    values
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{ClassMatrix, DenseCrfConfig, Normalization, PairwiseTerm};

    /// The transposed products against the row form for `l` classes in `V` vectors.
    fn transposed_products_equal_the_row_form<const V: usize>(l: usize) {
        let (w, h) = (40usize, 24usize);
        let rgb: Vec<u8> = crate::testing::uniform_f32(5, w * h * 3).iter().map(|v| (v * 255.0) as u8).collect();
        let config =
            DenseCrfConfig { exclude_self: true, normalization: Normalization::DivideByOnes, ..Default::default() };
        let matrix = |seed: u64| {
            let values = crate::testing::uniform_f32(seed, l * l).iter().map(|&v| 2.0 * v as f64 - 1.0).collect();
            ClassMatrix::new(l, values).unwrap()
        };
        let [smooth, appearance] = config.kernels(&rgb, w, h, None).unwrap();
        let terms = vec![
            PairwiseTerm { kernel: smooth, weight: matrix(1) },
            PairwiseTerm { kernel: appearance, weight: matrix(2) },
        ];
        let crf = DenseCrf::new(l, terms, matrix(3)).unwrap();
        let q = crate::testing::uniform_f32(4, w * h * l);
        let mut workspaces = vec![PaddedWorkspace::default(), PaddedWorkspace::default()];
        let tail = simd::tail_mask::<V>(l);
        for (term, workspace) in crf.terms.iter().zip(workspaces.iter_mut()) {
            term.kernel.prepare_padded::<V>(Rows::F32 { values: &q, classes: l }, tail, workspace);
        }
        let step = Step::<V>::new(&crf, Some(Rows::F32 { values: &q, classes: l }), &workspaces, tail);
        assert!(!step.combined_blocks.is_empty(), "L = {l}: full matrices take the transposed path");
        for i0 in [0, 8, 256, w * h - 8] {
            let columns = step.pairwise_columns(i0);
            let rows = simd::transpose_rows(&std::array::from_fn(|r| step.pairwise(i0 + r)));
            for (c, (a, b)) in columns.iter().flatten().zip(rows.iter().flatten()).enumerate().take(l) {
                let (a, b) = (a.to_array().map(f32::to_bits), b.to_array().map(f32::to_bits));
                assert_eq!(a, b, "L = {l}, pixels {i0}.., class {c}");
            }
        }
    }

    #[test]
    fn eight_pixels_at_once_give_the_row_forms_values_bit_for_bit() {
        // Full (learned) matrices: 23 classes in three vectors, 11 in two (more padding): the transposed products
        // take the same multiply-adds in the same order as the per-pixel ones.
        transposed_products_equal_the_row_form::<3>(23);
        transposed_products_equal_the_row_form::<2>(11);
    }
}
