//! Eight-lane f32 kernels for the per-pixel work of mean-field inference (wide's `f32x8`: AVX2 with the
//! workspace's target CPU, SSE or scalar code elsewhere). Over 23 classes the compiler's own vectorisation left
//! the reductions of a softmax as chains of dependent scalar operations (four cycles per add), which made the
//! softmax half of a mean-field update.

use wide::{f32x8, i32x8};

pub(crate) mod half;

const LANES: usize = 8;

/// Loads `values[start..]` (fewer than eight: the rest is `fill`) into one vector.
#[inline(always)]
fn load(values: &[f32], start: usize, fill: f32) -> f32x8 {
    // A whole block as one fixed-size array: the indexed form was eight bounds-checked scalar loads.
    if let Some(block) = values.get(start..).and_then(|rest| rest.first_chunk::<LANES>()) {
        return f32x8::new(*block);
    }
    let mut block = [fill; LANES];
    let rest = &values[start.min(values.len())..];
    block[..rest.len()].copy_from_slice(rest);
    f32x8::new(block)
}

/// Asks the cache for `values[start..start + len]` before it is read (a hint: nothing happens where the range
/// leaves the slice or the target has no prefetch instruction).
#[inline(always)]
pub(crate) fn prefetch(values: &[f32], start: usize, len: usize) {
    #[cfg(target_arch = "x86_64")]
    if let Some(range) = values.get(start..start + len) {
        use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
        // One address per 64-byte line of the range, the last element's included.
        let last = len.saturating_sub(1);
        for k in (0..len).step_by(16).chain(std::iter::once(last)) {
            // SAFETY: the address is inside `range`, and a prefetch changes no state the program can see.
            unsafe { _mm_prefetch::<_MM_HINT_T0>(range.as_ptr().wrapping_add(k).cast()) };
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = (values, start, len);
}

/// Stores the first `values.len() − start` lanes (at most eight) of `v` at `values[start..]`.
#[inline(always)]
fn store(values: &mut [f32], start: usize, v: f32x8) {
    // A whole block as one vector store: a copy of run-time length was a call to memcpy per vector.
    let len = values.len();
    let rest = &mut values[start.min(len)..];
    match rest.first_chunk_mut::<LANES>() {
        Some(block) => *block = v.to_array(),
        None => {
            let kept = rest.len();
            rest.copy_from_slice(&v.to_array()[..kept]);
        }
    }
}

/// e^x for x ≤ 0, lane by lane: the range reduction and polynomial of the scalar
/// [`crate::real::Real::exp_nonpositive`] for f32, so both give the same values.
#[inline(always)]
pub(crate) fn exp_nonpositive(x: f32x8) -> f32x8 {
    const SHIFT: f32 = 12_582_912.0;
    let x = x.fast_max(f32x8::splat(-87.0));
    let t = x.mul_add(f32x8::splat(std::f32::consts::LOG2_E), f32x8::splat(SHIFT));
    let k = t - f32x8::splat(SHIFT);
    let r = k.mul_neg_add(f32x8::splat(1.428_606_8e-6), k.mul_neg_add(f32x8::splat(0.693_145_75), x));
    let mut p = f32x8::splat(0.001_388_889);
    for c in [0.008_333_334, 0.041_666_668, 0.166_666_67, 0.5, 1.0, 1.0] {
        p = p.mul_add(r, f32x8::splat(c));
    }
    let bits: i32x8 = bytemuck::cast(t);
    let exponent = (bits - i32x8::splat(SHIFT.to_bits() as i32) + i32x8::splat(127)) << 23u32;
    bytemuck::cast::<i32x8, f32x8>(exponent) * p
}

/// Softmax of `row` in place, with the maximum subtracted for stability.
#[inline(always)]
pub(crate) fn softmax(row: &mut [f32]) {
    let n = row.len();
    let mut max = f32x8::splat(f32::NEG_INFINITY);
    for start in (0..n).step_by(LANES) {
        max = max.fast_max(load(row, start, f32::NEG_INFINITY));
    }
    let max = f32x8::splat(max.to_array().into_iter().fold(f32::NEG_INFINITY, f32::max));
    let mut sum = f32x8::ZERO;
    for start in (0..n).step_by(LANES) {
        // The tail's padding (−∞, clamped to e^−87 by the exponential) is masked from the sum.
        let e = exp_nonpositive(load(row, start, f32::NEG_INFINITY) - max);
        let e = if n - start < LANES { mask_tail(e, n - start) } else { e };
        sum += e;
        store(row, start, e);
    }
    let inv = f32x8::splat(1.0 / sum.reduce_add());
    for start in (0..n).step_by(LANES) {
        let v = load(row, start, 0.0) * inv;
        store(row, start, v);
    }
}

/// `v` with the lanes from `kept` on set to zero.
#[inline(always)]
fn mask_tail(v: f32x8, kept: usize) -> f32x8 {
    let mut a = v.to_array();
    a[kept..].fill(0.0);
    f32x8::new(a)
}

/// Σ values.
#[inline(always)]
pub(crate) fn sum(values: &[f32]) -> f32 {
    let mut acc = f32x8::ZERO;
    for start in (0..values.len()).step_by(LANES) {
        acc += load(values, start, 0.0);
    }
    acc.reduce_add()
}

/// One pixel's values for up to `8 V` classes, in whole vectors; the lanes past the class count are padding.
pub(crate) type Row<const V: usize> = [f32x8; V];

/// Pixels' rows of marginals as a mean-field step reads them.
#[derive(Clone, Copy)]
pub(crate) enum Rows<'a> {
    /// `classes` f32 values per pixel, one row after the other.
    F32 { values: &'a [f32], classes: usize },
    /// Binary16 rows of whole vectors, padding zero ([`half`]).
    Half(&'a [u16]),
}

impl Rows<'_> {
    /// Pixel i's row, its padding lanes zero.
    #[inline(always)]
    pub(crate) fn row<const V: usize>(self, i: usize, tail: f32x8) -> Row<V> {
        match self {
            Rows::F32 { values, classes } => load_row_masked::<V>(values, i * classes, tail),
            Rows::Half(rows) => half::load_row::<V>(rows, i),
        }
    }
}

/// The lanes of a row's last vector that hold classes (all bits set) and those that are padding (zero), for
/// `classes` values in `V` vectors.
pub(crate) fn tail_mask<const V: usize>(classes: usize) -> f32x8 {
    let kept = classes - LANES * (V - 1);
    f32x8::new(std::array::from_fn(|k| if k < kept { f32::from_bits(u32::MAX) } else { 0.0 }))
}

/// The `classes` values at `values[start..]` as a row; padding lanes hold whatever follows (another pixel's
/// values), or zero past the end of `values`. Whole-vector loads where the slice allows.
#[inline(always)]
pub(crate) fn load_row<const V: usize>(values: &[f32], start: usize) -> Row<V> {
    match values.get(start..start + LANES * V) {
        Some(whole) => {
            let mut row = [f32x8::ZERO; V];
            for (v, block) in row.iter_mut().zip(whole.as_chunks::<LANES>().0) {
                *v = f32x8::new(*block);
            }
            row
        }
        None => std::array::from_fn(|k| load(values, (start + LANES * k).min(values.len()), 0.0)),
    }
}

/// [`load_row`] with the padding lanes zero.
#[inline(always)]
pub(crate) fn load_row_masked<const V: usize>(values: &[f32], start: usize, tail: f32x8) -> Row<V> {
    let mut row = load_row::<V>(values, start);
    row[V - 1] &= tail;
    row
}

/// Stores the first `classes` lanes of `row` at `values[start..]`. With `overrun` the padding lanes may be written
/// too, where `values` is long enough (the caller writes what they covered afterwards): whole-vector stores.
#[inline(always)]
pub(crate) fn store_row<const V: usize>(values: &mut [f32], start: usize, classes: usize, row: &Row<V>, overrun: bool) {
    match values.get_mut(start..start + LANES * V).filter(|_| overrun) {
        Some(whole) => {
            for (v, block) in row.iter().zip(whole.chunks_exact_mut(LANES)) {
                block.copy_from_slice(&v.to_array());
            }
        }
        None => {
            for (k, v) in row.iter().enumerate() {
                let first = start + LANES * k;
                let end = (first + LANES).min(start + classes);
                if first < end {
                    values[first..end].copy_from_slice(&v.to_array()[..end - first]);
                }
            }
        }
    }
}

/// `acc += w · x`, lane by lane (fused multiply-add).
#[inline(always)]
pub(crate) fn axpy_row<const V: usize>(acc: &mut Row<V>, w: f32, x: &Row<V>) {
    let w = f32x8::splat(w);
    for (a, &v) in acc.iter_mut().zip(x) {
        *a = v.mul_add(w, *a);
    }
}

/// Σ over the lanes of a row (padding lanes must be zero).
#[inline(always)]
pub(crate) fn row_sum<const V: usize>(row: &Row<V>) -> f32 {
    row.iter().fold(f32x8::ZERO, |s, &v| s + v).reduce_add()
}

/// Softmax of the class lanes of `row` in place (padding lanes come out zero), the maximum subtracted first.
#[inline(always)]
pub(crate) fn softmax_row<const V: usize>(row: &mut Row<V>, tail: f32x8) {
    row[V - 1] = tail.bitselect(row[V - 1], f32x8::splat(f32::NEG_INFINITY));
    let max = row.iter().fold(row[0], |m, &v| m.fast_max(v));
    let max = f32x8::splat(max.to_array().into_iter().fold(f32::NEG_INFINITY, f32::max));
    for v in row.iter_mut() {
        *v = exp_nonpositive(*v - max);
    }
    row[V - 1] &= tail;
    let inv = f32x8::splat(1.0 / row_sum(row));
    for v in row.iter_mut() {
        *v *= inv;
    }
}

/// Eight pixels' rows transposed: `columns[k][j]` holds class `8k + j` of the eight pixels, one per lane. The
/// softmax and the argmax then run lane-wise over the classes instead of as reductions across lanes (whose
/// dependent shuffles made the per-row softmax latency-bound), and planar images are read and written whole
/// vectors at a time.
pub(crate) type Columns<const V: usize> = [[f32x8; LANES]; V];

/// Rows → columns.
#[inline(always)]
pub(crate) fn transpose_rows<const V: usize>(rows: &[Row<V>; LANES]) -> Columns<V> {
    std::array::from_fn(|k| f32x8::transpose(std::array::from_fn(|r| rows[r][k])))
}

/// Columns → rows.
#[inline(always)]
pub(crate) fn transpose_columns<const V: usize>(columns: &Columns<V>) -> [Row<V>; LANES] {
    let blocks: [[f32x8; LANES]; V] = std::array::from_fn(|k| f32x8::transpose(columns[k]));
    std::array::from_fn(|r| std::array::from_fn(|k| blocks[k][r]))
}

/// Softmax of each lane over the first `classes` columns, in place (the padding columns come out zero).
#[inline(always)]
pub(crate) fn softmax_columns<const V: usize>(columns: &mut Columns<V>, classes: usize) {
    // Loops over the flat slice: `iter().flatten().take(classes)` compiled to a state machine with several
    // branches per vector, as many instructions as the exponentials themselves.
    let (kept, padding) = columns.as_flattened_mut().split_at_mut(classes);
    let max = kept.iter().fold(f32x8::splat(f32::NEG_INFINITY), |m, &c| m.fast_max(c));
    let mut sum = f32x8::ZERO;
    for c in kept.iter_mut() {
        *c = exp_nonpositive(*c - max);
        sum += *c;
    }
    padding.fill(f32x8::ZERO);
    let inv = f32x8::ONE / sum;
    for c in kept.iter_mut() {
        *c *= inv;
    }
}

/// Softmax across `planes` (one slice per class, all of one length) at every position, in place: eight
/// positions per vector, the tail with the missing lanes left out of the maximum and written back only where
/// they exist.
pub(crate) fn softmax_planes(planes: &mut [&mut [f32]]) {
    let len = planes.first().map_or(0, |p| p.len());
    for start in (0..len).step_by(LANES) {
        let mut max = f32x8::splat(f32::NEG_INFINITY);
        for plane in planes.iter() {
            max = max.fast_max(load(plane, start, f32::NEG_INFINITY));
        }
        let mut sum = f32x8::ZERO;
        for plane in planes.iter_mut() {
            let e = exp_nonpositive(load(plane, start, f32::NEG_INFINITY) - max);
            sum += e;
            store(plane, start, e);
        }
        let inv = f32x8::ONE / sum;
        for plane in planes.iter_mut() {
            let v = load(plane, start, 0.0) * inv;
            store(plane, start, v);
        }
    }
}

/// The first class of maximal value in each lane over the first `classes` columns.
#[inline(always)]
pub(crate) fn argmax_columns<const V: usize>(columns: &Columns<V>, classes: usize) -> [i32; LANES] {
    let kept = &columns.as_flattened()[..classes];
    let (mut best, mut index) = (kept[0], f32x8::ZERO);
    for (c, &v) in kept.iter().enumerate().skip(1) {
        let greater = v.simd_gt(best);
        best = greater.bitselect(v, best);
        index = greater.bitselect(f32x8::splat(c as f32), index);
    }
    index.to_array().map(|c| c as i32)
}

/// The first index of the maximum of `values`.
#[inline(always)]
pub(crate) fn argmax(values: &[f32]) -> i32 {
    values.iter().enumerate().fold((0, f32::NEG_INFINITY), |b, (i, &v)| if v > b.1 { (i, v) } else { b }).0 as i32
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::real::Real;

    #[test]
    fn lane_exponentials_equal_the_scalar_ones() {
        let x: Vec<f32> = (0..800).map(|k| -(k as f32) * 0.13).collect();
        for block in x.chunks_exact(LANES) {
            let v = exp_nonpositive(load(block, 0, 0.0)).to_array();
            for (a, &b) in v.iter().zip(block) {
                assert_eq!(a.to_bits(), b.exp_nonpositive().to_bits(), "e^{b}");
            }
        }
    }

    #[test]
    fn softmax_of_any_length_sums_to_one_and_matches_the_definition() {
        for n in [1, 7, 8, 9, 23, 40] {
            let mut row: Vec<f32> = (0..n).map(|k| ((k * 37 % 11) as f32) * 0.7 - 3.0).collect();
            let max = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            let total: f64 = row.iter().map(|&v| ((v - max) as f64).exp()).sum();
            let expected: Vec<f64> = row.iter().map(|&v| ((v - max) as f64).exp() / total).collect();
            softmax(&mut row);
            for (a, b) in row.iter().zip(&expected) {
                assert!((*a as f64 - b).abs() < 1e-6, "length {n}: {a} vs {b}");
            }
            assert!((sum(&row) - 1.0).abs() < 1e-6, "length {n}");
        }
    }
}
