//! The permutohedral lattice against its defining properties and against exact dense Gaussian filtering.

use matfusion_crf::{Kernel, Lattice, Normalization};

fn noise(seed: u64, n: usize) -> Vec<f64> {
    matfusion_crf::testing::uniform(seed, n)
}

/// 5-D bilateral features of a small image with a few colour regions, in units of the kernel's sigmas.
fn bilateral(width: usize, height: usize, sxy: f32, srgb: f32) -> Vec<f32> {
    let mut f = Vec::new();
    let r = noise(3, width * height * 3);
    for y in 0..height {
        for x in 0..width {
            let region = (x * 3 / width) + (y * 2 / height);
            let base = [40.0 + 70.0 * region as f32, 200.0 - 50.0 * region as f32, 90.0];
            let i = (y * width + x) * 3;
            f.extend([x as f32 / sxy, y as f32 / sxy]);
            f.extend((0..3).map(|c| (base[c] + 8.0 * r[i + c] as f32) / srgb));
        }
    }
    f
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

#[test]
fn filtering_a_constant_returns_the_constant_after_normalisation() {
    let f = bilateral(30, 20, 4.0, 20.0);
    let kernel = Kernel::new(&f, 5, Normalization::DivideByOnes, false).unwrap();
    let out = kernel.apply(&vec![2.5f64; 600], 1, false);
    assert!(out.iter().all(|v| (v - 2.5).abs() < 1e-6), "{:?}", &out[..5]);
    // Two channels at once filter independently.
    let two: Vec<f64> = (0..600).flat_map(|_| [1.0, -3.0]).collect();
    let out = kernel.apply(&two, 2, false);
    assert!(out.chunks(2).all(|c| (c[0] - 1.0).abs() < 1e-6 && (c[1] + 3.0).abs() < 1e-6));
}

#[test]
fn filtering_is_linear_and_the_reverse_filter_is_its_adjoint() {
    for (d, features) in
        [(2usize, matfusion_crf::kernel::position_features(17, 13, 2.0)), (5, bilateral(17, 13, 5.0, 15.0))]
    {
        let lattice = Lattice::new(&features, d).unwrap();
        let n = lattice.len();
        let (x, y) = (noise(1, n * 3), noise(2, n * 3));
        let kx = lattice.filter(&x, 3, false);
        let ky = lattice.filter(&y, 3, false);
        let combo: Vec<f64> = x.iter().zip(&y).map(|(a, b)| 2.0 * a - 0.5 * b).collect();
        let kc = lattice.filter(&combo, 3, false);
        for i in 0..n * 3 {
            assert!((kc[i] - (2.0 * kx[i] - 0.5 * ky[i])).abs() < 1e-10, "d = {d}: not linear at {i}");
        }
        let kty = lattice.filter(&y, 3, true);
        let (lhs, rhs) = (dot(&kx, &y), dot(&x, &kty));
        assert!((lhs - rhs).abs() < 1e-10 * lhs.abs(), "d = {d}: ⟨Kx, y⟩ = {lhs}, ⟨x, Kᵀy⟩ = {rhs}");
        // The forward filter is not symmetric in general, so the test above is not vacuous.
        let kty_forward = lattice.filter(&y, 3, false);
        assert!(kty.iter().zip(&kty_forward).any(|(a, b)| (a - b).abs() > 1e-9), "d = {d}");
    }
}

/// Exact `Σ_j exp(−|f_i − f_j|² / 2) x_j`.
fn brute_force(features: &[f32], d: usize, x: &[f64]) -> Vec<f64> {
    let n = features.len() / d;
    (0..n)
        .map(|i| {
            (0..n)
                .map(|j| {
                    let d2: f64 =
                        (0..d).map(|k| (features[i * d + k] - features[j * d + k]) as f64).map(|v| v * v).sum();
                    (-0.5 * d2).exp() * x[j]
                })
                .sum()
        })
        .collect()
}

#[test]
fn lattice_approximates_exact_dense_gaussian_filtering() {
    // Adams et al. (2010, sec. 4–5) describe the lattice's blur as a slightly wider, not exactly radially symmetric
    // Gaussian, whose error is a few percent of the filtered signal; normalised filtering (dividing by the filtered
    // ones, as the CRF does) cancels its overall gain. The signal varies at the kernel's scale (a random field
    // smoothed over ~2σ) so that the comparison is about the kernel's shape, not noise averaging.
    let cases =
        [(2usize, matfusion_crf::kernel::position_features(24, 18, 2.0), 0.1), (5, bilateral(24, 18, 4.0, 12.0), 0.1)];
    for (d, features, bound) in cases {
        let n = features.len() / d;
        let field = noise(9, n);
        let x: Vec<f64> = (0..n)
            .map(|i| {
                let (px, py) = ((i % 24) as f64, (i / 24) as f64);
                (0.45 * px).sin() + (0.35 * py).cos() + 0.3 * field[i]
            })
            .collect();
        let lattice = Lattice::new(&features, d).unwrap();
        let (approx, approx_ones) = (lattice.filter(&x, 1, false), lattice.filter(&vec![1.0; n], 1, false));
        let (exact, exact_ones) = (brute_force(&features, d, &x), brute_force(&features, d, &vec![1.0; n]));
        let a: Vec<f64> = (0..n).map(|i| approx[i] / approx_ones[i]).collect();
        let e: Vec<f64> = (0..n).map(|i| exact[i] / exact_ones[i]).collect();
        let mean = e.iter().sum::<f64>() / n as f64;
        let err = (a.iter().zip(&e).map(|(p, q)| (p - q).powi(2)).sum::<f64>() / n as f64).sqrt();
        let spread = (e.iter().map(|q| (q - mean).powi(2)).sum::<f64>() / n as f64).sqrt();
        let gain: f64 = (0..n).map(|i| approx_ones[i] / exact_ones[i]).sum::<f64>() / n as f64;
        eprintln!(
            "d = {d}: RMS error {:.4} of the filtered signal's spread, raw lattice / exact gain {gain:.3}",
            err / spread
        );
        assert!(err / spread < bound, "d = {d}: {}", err / spread);
        // The raw lattice's gain against the exact sum is well below 1 and falls with d (measured: 0.87, 0.54).
        assert!((0.3..1.0).contains(&gain), "d = {d}: gain {gain}");
    }
}

/// Checks `self_weights` against the filter's response to an impulse at every `step`-th point.
fn assert_self_weights_are_the_diagonal(d: usize, features: &[f32], step: usize) {
    let lattice = Lattice::new(features, d).unwrap();
    let n = lattice.len();
    let weights = lattice.self_weights();
    for i in (0..n).step_by(step) {
        let mut impulse = vec![0.0f64; n];
        impulse[i] = 1.0;
        let diagonal = lattice.filter(&impulse, 1, false)[i];
        assert!(
            (diagonal - weights[i] as f64).abs() < 1e-5 * diagonal,
            "d = {d}, point {i}: {diagonal} vs {}",
            weights[i]
        );
    }
}

#[test]
fn self_weights_equal_the_filter_diagonal() {
    assert_self_weights_are_the_diagonal(2, &matfusion_crf::kernel::position_features(16, 12, 1.5), 1);
    assert_self_weights_are_the_diagonal(5, &bilateral(16, 12, 3.0, 10.0), 1);
    // 6-D (the depth-aware bilateral kernel, the largest computed from path sets) and 8-D (walked paths).
    for d in [6, 8] {
        let features: Vec<f32> = noise(9, 150 * d).iter().map(|&v| 3.0 * v as f32).collect();
        assert_self_weights_are_the_diagonal(d, &features, 1);
    }
}

#[test]
fn self_weights_equal_the_filter_diagonal_inside_dense_lattices() {
    // Dense point sets, where most lattice points have all their neighbours (the case computed without walks):
    // a 60 × 45 pixel grid (d = 2) and a 16³ volume (d = 3), one unit apart in feature space.
    let grid = matfusion_crf::kernel::position_features(60, 45, 1.0);
    let volume: Vec<f32> =
        (0..16 * 16 * 16).flat_map(|i| [(i % 16) as f32, (i / 16 % 16) as f32, (i / 256) as f32]).collect();
    assert_self_weights_are_the_diagonal(2, &grid, 37);
    assert_self_weights_are_the_diagonal(3, &volume, 37);
}

#[test]
fn excluding_self_removes_the_diagonal() {
    let features = bilateral(12, 10, 3.0, 10.0);
    let with_self = Kernel::new(&features, 5, Normalization::None, false).unwrap();
    let without = Kernel::new(&features, 5, Normalization::None, true).unwrap();
    let weights = without.lattice().self_weights();
    let x = noise(4, 120);
    let (a, b) = (with_self.apply(&x, 1, false), without.apply(&x, 1, false));
    for i in 0..120 {
        assert!((a[i] - b[i] - weights[i] as f64 * x[i]).abs() < 1e-6);
    }
}

#[test]
fn filtering_zero_channels_gives_nothing() {
    let features = bilateral(6, 5, 3.0, 20.0);
    let lattice = Lattice::new(&features, 5).unwrap();
    assert!(lattice.filter::<f64>(&[], 0, false).is_empty());
    assert!(lattice.filter::<f32>(&[], 0, true).is_empty());
}
