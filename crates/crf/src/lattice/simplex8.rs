//! The enclosing simplices of eight points at once, one point per lane: [`super::simplex`]'s operations in the
//! same order on `f32x8`/`i32x8`, so every lane gets the scalar function's values bit for bit. Point by point, the
//! comparisons of the ranking, the scatter of the barycentric weights by rank and the float-to-integer conversions
//! were most of the simplex, itself about a third of the instructions of building a lattice.

use wide::{f32x8, i32x8};

use super::{vertex_keys, Key, ELEVATED_RANGE, KEY_RANGE, MAX_DIM};

/// Lanes per call.
pub(super) const POINTS: usize = 8;

/// For points p = 0..8 with features `f[p D..(p + 1) D]`: the simplex's vertices into `keys[p][..D + 1]`, its
/// barycentric weights into `weights[p (D + 1)..]` and its steps into `steps[p (D + 1)..]`, as [`super::simplex`]
/// gives them. False (nothing written) when a point's coordinates leave the range of the keys: the caller then
/// takes these points one by one, for the error of the first.
#[allow(clippy::needless_range_loop)] // the index arithmetic follows the scalar code, and the paper's notation
#[inline(always)]
pub(super) fn simplices<const D: usize, const W: usize>(
    f: &[f32],
    scales: &[f32; MAX_DIM + 1],
    keys: &mut [[Key<W>; MAX_DIM + 1]; POINTS],
    weights: &mut [f32],
    steps: &mut [u8],
) -> bool {
    let v = D + 1;
    let feature = |j: usize| f32x8::new(std::array::from_fn(|p| f[p * D + j]));
    // Elevate onto the hyperplane of zero coordinate sum.
    let mut elevated = [f32x8::ZERO; MAX_DIM + 1];
    let mut sum = f32x8::ZERO;
    for j in (1..=D).rev() {
        let cf = feature(j - 1) * f32x8::splat(scales[j]);
        elevated[j] = sum - f32x8::splat(j as f32) * cf;
        sum += cf;
    }
    elevated[0] = sum;
    // The scalar code's refusal before the rounding (negated: NaN is refused too).
    let elevated_limit = f32x8::splat(ELEVATED_RANGE);
    if elevated[..=D].iter().any(|c| !c.abs().simd_le(elevated_limit).all()) {
        return false;
    }
    // The nearest remainder-0 lattice point, by rounding; the factors' sum is the distance off the plane.
    let down = f32x8::splat(1.0 / (D as f32 + 1.0));
    let up = f32x8::splat(D as f32 + 1.0);
    let mut rem0 = [f32x8::ZERO; MAX_DIM + 1];
    let mut total = i32x8::ZERO;
    for i in 0..=D {
        let x = down * elevated[i];
        let (hi, lo) = (x.ceil(), x.floor());
        let k = (hi * up - elevated[i]).simd_lt(elevated[i] - lo * up).select(hi, lo);
        rem0[i] = k * up;
        // k is a whole number: converted exactly (out of the keys' range it is refused below anyway).
        total += k.fast_round_int();
    }
    // Rank of each coordinate's remainder.
    let mut rank = [i32x8::ZERO; MAX_DIM + 1];
    for i in 0..D {
        let di = elevated[i] - rem0[i];
        for j in i + 1..=D {
            // All bits set (−1) where below.
            let below: i32x8 = bytemuck::cast(di.simd_lt(elevated[j] - rem0[j]));
            rank[i] -= below;
            rank[j] += i32x8::splat(1) + below;
        }
    }
    // Bring the point back onto the plane when the rounding left it off.
    let (axes, top) = (i32x8::splat(D as i32 + 1), i32x8::splat(D as i32));
    for i in 0..=D {
        rank[i] += total;
        let under = rank[i].simd_lt(i32x8::ZERO);
        let over = rank[i].simd_gt(top);
        rank[i] = under.select(rank[i] + axes, over.select(rank[i] - axes, rank[i]));
        let (under, over): (f32x8, f32x8) = (bytemuck::cast(under), bytemuck::cast(over));
        rem0[i] = under.select(rem0[i] + up, over.select(rem0[i] - up, rem0[i]));
    }
    let limit = f32x8::splat(KEY_RANGE);
    if rem0[..=D].iter().any(|c| c.abs().simd_gt(limit).any()) {
        return false;
    }
    // Barycentric coordinates: slot s takes +v of the coordinate of rank D − s and −v of that of rank D − s + 1
    // (the ranks are a permutation: one each), as the scalar code's two scattered updates leave it.
    // (Loops to D, not maps of whole MAX_DIM + 1 arrays: those were memcpy calls of half a kilobyte.)
    let mut value = [f32x8::ZERO; MAX_DIM + 1];
    for i in 0..=D {
        value[i] = (elevated[i] - rem0[i]) * down;
    }
    let of_rank = |r: i32| {
        let r = i32x8::splat(r);
        (0..=D).fold(f32x8::ZERO, |acc, i| {
            let mask: f32x8 = bytemuck::cast(rank[i].simd_eq(r));
            mask.select(value[i], acc)
        })
    };
    let mut bary = [f32x8::ZERO; MAX_DIM + 2];
    for s in 1..=D {
        bary[s] = of_rank((D - s) as i32) - of_rank((D - s + 1) as i32);
    }
    bary[0] = of_rank(D as i32) + (f32x8::ONE + (f32x8::ZERO - of_rank(0)));
    for k in 0..v {
        // Vertex k + 1 − vertex k is +1 on every coordinate but −d on the one of rank D − k.
        let r = i32x8::splat(D as i32 - k as i32);
        let step = (0..=D).fold(i32x8::ZERO, |acc, i| rank[i].simd_eq(r).select(i32x8::splat(i as i32), acc));
        let (b, step) = (bary[k].to_array(), step.to_array());
        for p in 0..POINTS {
            weights[p * v + k] = b[p];
            steps[p * v + k] = step[p] as u8;
        }
    }
    let mut origin = [[0u16; MAX_DIM]; POINTS];
    for i in 0..D {
        let c = rem0[i].fast_round_int().to_array();
        for p in 0..POINTS {
            origin[p][i] = c[p] as u16;
        }
    }
    for (p, keys) in keys.iter_mut().enumerate() {
        vertex_keys(origin[p], D, &steps[p * v..p * v + v], &mut keys[..v]);
    }
    true
}

#[cfg(test)]
mod tests {
    use super::super::{elevation_scales, simplex};
    use super::*;

    fn equal_to_the_scalar_simplex<const D: usize>() {
        let v = D + 1;
        let scales = elevation_scales(D);
        // Random features, whole numbers (on lattice planes: ties in the rounding and the ranks) and halves.
        let noise = crate::testing::uniform_f32(60 + D as u64, 64 * POINTS * D);
        let mut features: Vec<f32> = noise.iter().map(|x| 60.0 * x - 30.0).collect();
        for (k, f) in features.iter_mut().enumerate().skip(16 * POINTS * D).take(32 * POINTS * D) {
            *f = if k % 2 == 0 { f.round() } else { (2.0 * *f).round() / 2.0 };
        }
        for f in features.chunks_exact(POINTS * D) {
            let mut keys = [[Key::<4>([0; 4]); MAX_DIM + 1]; POINTS];
            let (mut weights, mut steps) = (vec![0f32; POINTS * v], vec![0u8; POINTS * v]);
            assert!(simplices::<D, 4>(f, &scales, &mut keys, &mut weights, &mut steps));
            for p in 0..POINTS {
                let mut one = [Key::<4>([0; 4]); MAX_DIM + 1];
                let (mut w, mut s) = ([0f32; MAX_DIM + 1], [0u8; MAX_DIM + 1]);
                simplex::<D, 4>(&f[p * D..p * D + D], D, &scales, &mut one[..v], &mut w[..v], &mut s[..v]).unwrap();
                let (w8, s8) = (&weights[p * v..p * v + v], &steps[p * v..p * v + v]);
                assert!(keys[p][..v] == one[..v], "D = {D}, point {:?}: keys", &f[p * D..p * D + D]);
                assert_eq!(
                    w8.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
                    w[..v].iter().map(|x| x.to_bits()).collect::<Vec<_>>()
                );
                assert_eq!(s8, &s[..v], "D = {D}: steps");
            }
        }
    }

    #[test]
    fn eight_lanes_give_the_scalar_simplex_bit_for_bit() {
        equal_to_the_scalar_simplex::<2>();
        equal_to_the_scalar_simplex::<3>();
        equal_to_the_scalar_simplex::<5>();
        equal_to_the_scalar_simplex::<6>();
    }

    #[test]
    fn a_point_out_of_the_keys_range_is_left_to_the_scalar_code() {
        let mut f = vec![0.5f32; POINTS * 5];
        f[17] = 1e6;
        let mut keys = [[Key::<2>([0; 2]); MAX_DIM + 1]; POINTS];
        let (mut weights, mut steps) = (vec![0f32; POINTS * 6], vec![0u8; POINTS * 6]);
        assert!(!simplices::<5, 2>(&f, &elevation_scales(5), &mut keys, &mut weights, &mut steps));
    }
}
