//! Rows of marginals in IEEE half precision (binary16), for the marginals that mean-field inference passes from
//! one step to the next. Each pixel's row is a whole number of eight-lane vectors (`8 V` values, padding zero), so
//! a row converts with one instruction per vector (F16C on the x86-64-v3 target). In f32 their traffic was a fifth
//! of an iteration's time at 640×480: the step writes 28 MB of marginals and both kernels' splats read them back,
//! every iteration, from memory rather than cache.
//!
//! Rounding to binary16 changes a marginal by at most 2⁻¹¹ of itself down to 6·10⁻⁵ and by at most 3·10⁻⁸ below
//! (binary16's subnormals; values under 3·10⁻⁸, far below anything a label depends on, become zero). A message
//! averages many pixels' marginals, so its error is smaller still; the step that reads these rows computes in f32,
//! and the last step's marginals (the result) are f32.

use wide::f32x8;

use super::Row;

/// Eight binary16 values.
type Half8 = [u16; 8];

#[cfg(all(target_arch = "x86_64", target_feature = "f16c"))]
#[inline(always)]
fn widen(h: Half8) -> f32x8 {
    use std::arch::x86_64::{__m128i, __m256, _mm256_cvtph_ps};
    // SAFETY: compiled only for targets with F16C (the cfg above).
    bytemuck::cast::<__m256, f32x8>(unsafe { _mm256_cvtph_ps(bytemuck::cast::<Half8, __m128i>(h)) })
}

#[cfg(all(target_arch = "x86_64", target_feature = "f16c"))]
#[inline(always)]
fn narrow(v: f32x8) -> Half8 {
    use std::arch::x86_64::{__m128i, __m256, _mm256_cvtps_ph, _MM_FROUND_TO_NEAREST_INT};
    let v = bytemuck::cast::<f32x8, __m256>(v);
    // SAFETY: compiled only for targets with F16C (the cfg above).
    bytemuck::cast::<__m128i, Half8>(unsafe { _mm256_cvtps_ph::<_MM_FROUND_TO_NEAREST_INT>(v) })
}

#[cfg(not(all(target_arch = "x86_64", target_feature = "f16c")))]
#[inline(always)]
fn widen(h: Half8) -> f32x8 {
    f32x8::new(h.map(|b| half::f16::from_bits(b).to_f32()))
}

#[cfg(not(all(target_arch = "x86_64", target_feature = "f16c")))]
#[inline(always)]
fn narrow(v: f32x8) -> Half8 {
    v.to_array().map(|x| half::f16::from_f32(x).to_bits())
}

/// Values per pixel of `V`-vector rows.
pub(crate) const fn row_len<const V: usize>() -> usize {
    8 * V
}

/// Values per pixel of the rows for `classes` classes (whole vectors).
pub(crate) const fn row_len_for(classes: usize) -> usize {
    8 * classes.div_ceil(8)
}

/// Pixel i's row of `rows` (`8 V` binary16 values per pixel).
#[inline(always)]
pub(crate) fn load_row<const V: usize>(rows: &[u16], i: usize) -> Row<V> {
    let (blocks, _) = rows[i * row_len::<V>()..(i + 1) * row_len::<V>()].as_chunks::<8>();
    std::array::from_fn(|k| widen(blocks[k]))
}

/// Stores `row` as pixel i's row of `rows`, its last vector's lanes outside `tail` as zero.
#[inline(always)]
pub(crate) fn store_row<const V: usize>(rows: &mut [u16], i: usize, row: &Row<V>, tail: f32x8) {
    let (blocks, _) = rows[i * row_len::<V>()..(i + 1) * row_len::<V>()].as_chunks_mut::<8>();
    for (k, (block, &v)) in blocks.iter_mut().zip(row).enumerate() {
        *block = narrow(if k + 1 == V { v & tail } else { v });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_round_trip_within_half_precision_and_keep_the_padding_zero() {
        // Values from 1 down to 1e-5 and an exact zero; lane 23 is padding.
        let values: Vec<f32> = (0..24).map(|k| if k == 5 { 0.0 } else { 1.0 / (1.0 + k as f32).powf(3.6) }).collect();
        let row: Row<3> = std::array::from_fn(|k| f32x8::new(std::array::from_fn(|j| values[8 * k + j])));
        let tail = super::super::tail_mask::<3>(23);
        let mut rows = vec![0xffffu16; 2 * row_len::<3>()];
        store_row::<3>(&mut rows, 1, &row, tail);
        assert!(rows[..24].iter().all(|&b| b == 0xffff), "pixel 0 untouched");
        let back = load_row::<3>(&rows, 1);
        for k in 0..24 {
            let (a, b) = (row[k / 8].to_array()[k % 8], back[k / 8].to_array()[k % 8]);
            if k < 23 {
                // Round to nearest: within half an ulp, 2⁻¹¹ of the value for normal binary16 values and 2⁻²⁵ for
                // subnormal ones (below 2⁻¹⁴).
                let half_ulp = (a * 2f32.powi(-11)).max(2f32.powi(-25));
                assert!((a - b).abs() <= half_ulp, "value {k}: {a} → {b}");
            } else {
                assert_eq!(b, 0.0, "padding lane");
            }
        }
    }
}
