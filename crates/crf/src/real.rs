//! The float types the filters run in: f32 for inference, f64 for gradient checks.

use std::ops::{Add, AddAssign, Div, Mul, Neg, Sub};

/// A floating-point element type.
pub trait Real:
    Copy
    + Send
    + Sync
    + Default
    + PartialOrd
    + std::fmt::Debug
    + Add<Output = Self>
    + AddAssign
    + Sub<Output = Self>
    + Mul<Output = Self>
    + Div<Output = Self>
    + Neg<Output = Self>
    + 'static
{
    /// Zero.
    const ZERO: Self;
    /// One.
    const ONE: Self;
    /// Conversion from f64.
    fn from_f64(v: f64) -> Self;
    /// Conversion to f64.
    fn to_f64(self) -> f64;
    /// Conversion from f32.
    fn from_f32(v: f32) -> Self;
    /// e^self for self ≤ 0 (softmax after subtracting the maximum), fast: f32 uses a branch-free polynomial that
    /// the compiler vectorises (relative error below 3e-7, about 2 ulp; `f32::exp` is a libm call per value and was a fifth of
    /// the inference time); f64 uses `exp` itself, so gradient checks are exact.
    fn exp_nonpositive(self) -> Self;
    /// Softmax of `row` in place, with the maximum subtracted for stability (f32: eight lanes at a time).
    fn softmax(row: &mut [Self]);
    /// Σ values (f32: in eight lanes).
    fn sum(values: &[Self]) -> Self;
    /// The values as f32 when that is the type (inference then takes the vectorised f32 path).
    fn as_f32(values: &[Self]) -> Option<&[f32]>;
    /// [`Real::as_f32`], mutable.
    fn as_f32_mut(values: &mut [Self]) -> Option<&mut [f32]>;
    /// Whether finite.
    fn is_finite(self) -> bool;
}

macro_rules! impl_real {
    ($t:ty, $exp_nonpositive:path, $softmax:path, $sum:path, $as_f32:expr, $as_f32_mut:expr) => {
        impl Real for $t {
            const ZERO: Self = 0.0;
            const ONE: Self = 1.0;
            #[inline]
            fn from_f64(v: f64) -> Self {
                v as $t
            }
            #[inline]
            fn to_f64(self) -> f64 {
                self as f64
            }
            #[inline]
            fn from_f32(v: f32) -> Self {
                v as $t
            }
            #[inline(always)]
            fn exp_nonpositive(self) -> Self {
                $exp_nonpositive(self)
            }
            #[inline(always)]
            fn softmax(row: &mut [Self]) {
                $softmax(row)
            }
            #[inline(always)]
            fn sum(values: &[Self]) -> Self {
                $sum(values)
            }
            #[inline(always)]
            fn as_f32(values: &[Self]) -> Option<&[f32]> {
                $as_f32(values)
            }
            #[inline(always)]
            fn as_f32_mut(values: &mut [Self]) -> Option<&mut [f32]> {
                $as_f32_mut(values)
            }
            #[inline]
            fn is_finite(self) -> bool {
                <$t>::is_finite(self)
            }
        }
    };
}

impl_real!(f32, exp_f32_nonpositive, crate::simd::softmax, crate::simd::sum, Some, Some);
impl_real!(f64, f64::exp, softmax_scalar, sum_scalar, |_| None, |_| None);

/// The index of the first non-finite value, if any. Checked in parallel blocks without an early exit (vectorised);
/// the position is searched only when a block failed: a plain search was 2 % of building pydensecrf's kernels.
pub(crate) fn first_non_finite<T: Real>(values: &[T]) -> Option<usize> {
    use rayon::prelude::*;
    let finite = values.par_chunks(1 << 14).all(|block| block.iter().fold(true, |ok, v| ok & v.is_finite()));
    (!finite).then(|| values.iter().position(|v| !v.is_finite())).flatten()
}

/// Softmax in place, one value at a time (f64: the gradient checks' exact reference).
#[inline]
fn softmax_scalar<T: Real>(row: &mut [T]) {
    let max = row.iter().fold(row[0], |m, &v| if v > m { v } else { m });
    for v in row.iter_mut() {
        *v = (*v - max).exp_nonpositive();
    }
    let inv = T::ONE / sum_scalar(row);
    row.iter_mut().for_each(|v| *v = *v * inv);
}

#[inline]
fn sum_scalar<T: Real>(values: &[T]) -> T {
    values.iter().fold(T::ZERO, |s, &v| s + v)
}

/// e^x for x ≤ 0 by range reduction x = k ln 2 + r, |r| ≤ ln 2 / 2, and a degree-6 polynomial for e^r in Horner
/// form, every step a fused multiply-add (9 fewer operations than separate products and sums, and one rounding
/// each). Written without casts or NaN-aware min/max so that the compiler vectorises loops over it: k is rounded by
/// adding 1.5·2^23, whose float bits then hold k as an integer, and 2^k is built from those bits.
#[inline(always)]
fn exp_f32_nonpositive(x: f32) -> f32 {
    const SHIFT: f32 = 12_582_912.0;
    let x = if x < -87.0 { -87.0 } else { x };
    let t = x.mul_add(std::f32::consts::LOG2_E, SHIFT);
    let k = t - SHIFT;
    let r = (-k).mul_add(1.428_606_8e-6, (-k).mul_add(0.693_145_75, x));
    let mut p = 0.001_388_889f32;
    for c in [0.008_333_334, 0.041_666_668, 0.166_666_67, 0.5, 1.0, 1.0] {
        p = p.mul_add(r, c);
    }
    let exponent = t.to_bits().wrapping_sub(SHIFT.to_bits()).wrapping_add(127) << 23;
    f32::from_bits(exponent) * p
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fast_exp_is_accurate_on_the_softmax_range() {
        let mut worst = 0f64;
        for i in 0..200_000 {
            let x = -(i as f32) * 4.4e-4; // 0 … −88
            let exact = (x as f64).exp();
            let approx = exp_f32_nonpositive(x) as f64;
            if exact > 1e-37 {
                worst = worst.max(((approx - exact) / exact).abs());
            }
        }
        assert!(worst < 3e-7, "worst relative error {worst}");
        assert_eq!(exp_f32_nonpositive(0.0), 1.0);
        assert!(exp_f32_nonpositive(-1000.0) < 1e-37);
    }
}
