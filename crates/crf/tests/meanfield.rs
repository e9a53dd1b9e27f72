//! Mean-field inference and its backward pass.

use matfusion_crf::{
    infer, ClassMatrix, DenseCrf, DenseCrfConfig, Kernel, Lattice, MarginalStorage, MeanFieldTrace, Normalization,
    PairwiseTerm,
};

fn noise(seed: u64, n: usize) -> Vec<f64> {
    matfusion_crf::testing::uniform(seed, n)
}

/// A 64 × 48 image, left half red-ish and right half blue-ish with a bump, and its true labels.
fn two_regions() -> (Vec<u8>, Vec<usize>, usize, usize) {
    two_regions_of(64, 48)
}

/// [`two_regions`] at any size.
fn two_regions_of(w: usize, h: usize) -> (Vec<u8>, Vec<usize>, usize, usize) {
    let r = noise(5, w * h * 3);
    let mut rgb = Vec::new();
    let mut truth = Vec::new();
    for y in 0..h {
        for x in 0..w {
            let right = x + (y / 8) % 3 > w / 2;
            let base = if right { [40.0, 60.0, 200.0] } else { [200.0, 50.0, 40.0] };
            let i = (y * w + x) * 3;
            rgb.extend((0..3).map(|c| (base[c] + 30.0 * (r[i + c] - 0.5)) as u8));
            truth.push(right as usize);
        }
    }
    (rgb, truth, w, h)
}

#[test]
fn inference_recovers_two_regions_from_noisy_unaries() {
    let (rgb, truth, w, h) = two_regions();
    let n = w * h;
    // Unaries that are right only 70% of the time (p = 0.6 for the chosen label).
    let flip = noise(7, n);
    let mut unary = vec![0f32; 2 * n];
    for i in 0..n {
        let guess = if flip[i] < 0.7 { truth[i] } else { 1 - truth[i] };
        for c in 0..2 {
            let p: f32 = if c == guess { 0.6 } else { 0.4 };
            unary[c * n + i] = -p.ln();
        }
    }
    let unary_acc = (0..n).filter(|&i| (unary[n + i] < unary[i]) as usize == truth[i]).count() as f64 / n as f64;
    for exclude_self in [false, true] {
        let config = DenseCrfConfig { exclude_self, ..DenseCrfConfig::default() };
        let crf = config.build(&rgb, w, h, 2, None).unwrap();
        let (q, labels) = infer(&crf, &unary, 5).unwrap();
        let acc = labels.iter().zip(&truth).filter(|(&l, &t)| l as usize == t).count() as f64 / n as f64;
        eprintln!("exclude_self {exclude_self}: unary accuracy {unary_acc:.3} -> CRF {acc:.4}");
        assert!(unary_acc < 0.75);
        assert!(acc > 0.99, "exclude_self {exclude_self}: accuracy {acc}");
        // Q is a distribution per pixel.
        for i in 0..n {
            assert!((q[i] + q[n + i] - 1.0).abs() < 1e-5);
        }
    }
}

/// A small CRF with two kernels, full (non-Potts) class matrices and exclusion of self messages.
fn small_crf(l: usize) -> (DenseCrf, usize) {
    let (w, h) = (9, 7);
    let (rgb, _, _, _) = two_regions();
    let rgb: Vec<u8> = rgb[..w * h * 3].to_vec();
    let smooth = matfusion_crf::kernel::position_features(w, h, 2.0);
    let appearance = matfusion_crf::kernel::bilateral_features(&rgb, w, h, 4.0, 20.0);
    let r = noise(11, 3 * l * l);
    let matrix = |k: usize, scale: f64| {
        ClassMatrix::new(l, (0..l * l).map(|i| scale * (r[k * l * l + i] - 0.3)).collect()).unwrap()
    };
    let terms = vec![
        PairwiseTerm {
            kernel: Kernel::new(&smooth, 2, Normalization::Symmetric, true).unwrap(),
            weight: matrix(0, 2.0),
        },
        PairwiseTerm {
            kernel: Kernel::new(&appearance, 5, Normalization::DivideByOnes, false).unwrap(),
            weight: matrix(1, 3.0),
        },
    ];
    (DenseCrf::new(l, terms, matrix(2, 1.5)).unwrap(), w * h)
}

fn loss(crf: &DenseCrf, unary: &[f64], target: &[f64], iterations: usize) -> f64 {
    let q = crf.forward(unary, iterations).unwrap().q.pop().unwrap();
    q.iter().zip(target).map(|(a, b)| a * b).sum()
}

#[test]
fn gradients_match_finite_differences() {
    let l = 3;
    let (crf, n) = small_crf(l);
    let unary: Vec<f64> = noise(12, n * l).iter().map(|v| 2.0 * v).collect();
    let target: Vec<f64> = noise(13, n * l).iter().map(|v| v - 0.5).collect();
    let iterations = 5;
    let trace = crf.forward(&unary, iterations).unwrap();
    let grads = crf.backward(&trace, &target).unwrap();
    assert!(crf.backward(&trace, &target[1..]).is_err(), "a gradient of the wrong size is refused");
    assert!(crf.backward(&MeanFieldTrace { q: Vec::new() }, &target).is_err(), "an empty trace is refused");
    let h = 1e-6;
    // Unaries.
    for &k in &[0usize, 7, 31, 100, n * l - 1] {
        let (mut up, mut down) = (unary.clone(), unary.clone());
        up[k] += h;
        down[k] -= h;
        let numeric = (loss(&crf, &up, &target, iterations) - loss(&crf, &down, &target, iterations)) / (2.0 * h);
        assert!(
            (numeric - grads.unary[k]).abs() < 1e-6 * (1.0 + numeric.abs()),
            "unary {k}: {numeric} vs {}",
            grads.unary[k]
        );
    }
    // Kernel weights and compatibility.
    let perturbed = |term: Option<usize>, index: usize, delta: f64| -> f64 {
        let mut terms = crf.terms().to_vec();
        let mut compat = crf.compatibility().values().to_vec();
        match term {
            Some(t) => {
                let mut v = terms[t].weight.values().to_vec();
                v[index] += delta;
                terms[t].weight = ClassMatrix::new(l, v).unwrap();
            }
            None => compat[index] += delta,
        }
        let c = DenseCrf::new(l, terms, ClassMatrix::new(l, compat).unwrap()).unwrap();
        loss(&c, &unary, &target, iterations)
    };
    for term in [Some(0), Some(1), None] {
        for index in [0usize, 1, 5, 8] {
            let numeric = (perturbed(term, index, h) - perturbed(term, index, -h)) / (2.0 * h);
            let analytic = match term {
                Some(t) => grads.weights[t][index],
                None => grads.compatibility[index],
            };
            assert!(
                (numeric - analytic).abs() < 1e-6 * (1.0 + numeric.abs()),
                "{term:?}[{index}]: {numeric} vs {analytic}"
            );
        }
    }
}

#[test]
fn bad_input_is_refused_with_a_reason() {
    let (rgb, _, w, h) = two_regions();
    let config = DenseCrfConfig::default();
    assert!(config.build(&rgb, w, h, 0, None).unwrap_err().to_string().contains("zero labels"));
    assert!(config.build(&rgb[..100], w, h, 2, None).unwrap_err().to_string().contains("image"));
    let crf = config.build(&rgb, w, h, 2, None).unwrap();
    let err = infer(&crf, &vec![0.5f32; 2 * w * h - 2], 5).unwrap_err().to_string();
    assert!(err.contains("unary"), "{err}");
    let mut unary = vec![0.5f32; 2 * w * h];
    unary[77] = f32::NAN;
    let err = infer(&crf, &unary, 5).unwrap_err().to_string();
    assert!(err.contains("not finite") && err.contains("pixel"), "{err}");
    let bad = DenseCrfConfig { srgb: 0.0, ..DenseCrfConfig::default() };
    assert!(bad.build(&rgb, w, h, 2, None).is_err());
    // Planar energies (`infer`'s layout): index 77 is pixel 77 of label 0.
    let err = infer(&crf, &unary, 5).unwrap_err().to_string();
    assert!(err.contains("pixel 77 label 0"), "{err}");
    unary[77] = 0.5;
    unary[w * h + 5] = f32::INFINITY;
    let err = infer(&crf, &unary, 5).unwrap_err().to_string();
    assert!(err.contains("pixel 5 label 1"), "{err}");
    assert!(ClassMatrix::new(0, Vec::new()).is_err());
    assert!(ClassMatrix::new(1, vec![1e39]).unwrap_err().to_string().contains("f32"));
}

#[test]
fn features_beyond_the_lattice_keys_are_refused_not_a_panic() {
    // Colour scales this small put the features near 2.6e8 (rounding there drifts the simplex's ranks), and 1e30
    // overflows the sum of the rounding's factors: both are errors, in the scalar and the eight-lane code.
    let tiny_srgb = DenseCrfConfig { srgb: 1e-6, ..DenseCrfConfig::default() };
    for (w, h) in [(1, 1), (4, 4)] {
        let rgb = vec![255u8; w * h * 3];
        let err = tiny_srgb.build(&rgb, w, h, 2, None).unwrap_err().to_string();
        assert!(err.contains("too large"), "{w}x{h}: {err}");
    }
    for d in [2usize, 5] {
        for n in [1usize, 8, 9] {
            let err = Lattice::new(&vec![1e30f32; n * d], d).unwrap_err().to_string();
            assert!(err.contains("too large"), "d = {d}, {n} points: {err}");
        }
    }
}

#[test]
fn f32_inference_works_on_tiny_images_with_more_threads_than_pixels() {
    // Each thread splats a contiguous share of the pixels: with 3 or 16 threads a 1×1 or 5×5 image leaves the
    // last shares empty.
    for threads in [3usize, 16] {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        for (w, h) in [(1usize, 1usize), (2, 2), (5, 5), (10, 10)] {
            let rgb: Vec<u8> = noise(3, w * h * 3).iter().map(|v| (v * 255.0) as u8).collect();
            let l = 3;
            let unary: Vec<f32> = noise(4, l * w * h).iter().map(|&v| -(0.1 + v as f32).ln()).collect();
            let (q, labels) = pool.install(|| {
                let crf = DenseCrfConfig::default().build(&rgb, w, h, l, None).unwrap();
                infer(&crf, &unary, 5).unwrap()
            });
            assert_eq!(labels.len(), w * h);
            for i in 0..w * h {
                let total: f32 = (0..l).map(|c| q[c * w * h + i]).sum();
                assert!((total - 1.0).abs() < 1e-5, "{threads} threads, {w}x{h}, pixel {i}: Q sums to {total}");
            }
        }
    }
}

/// One mean-field step written out from its definition, with whole message images: `Q¹ = softmax(−U − μ Σ_k W_k
/// K̃_k Q⁰)`, in f64 with plain loops.
fn explicit_step(crf: &DenseCrf, unary: &[f64]) -> Vec<f64> {
    let l = crf.classes();
    let n = unary.len() / l;
    let softmax = |z: &mut [f64]| {
        let max = z.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        z.iter_mut().for_each(|v| *v = (*v - max).exp());
        let sum: f64 = z.iter().sum();
        z.iter_mut().for_each(|v| *v /= sum);
    };
    let mut q0 = unary.iter().map(|u| -u).collect::<Vec<_>>();
    q0.chunks_mut(l).for_each(softmax);
    let messages: Vec<Vec<f64>> = crf.terms().iter().map(|t| t.kernel.apply(&q0, l, false)).collect();
    let mu = crf.compatibility().values();
    let mut q1 = vec![0.0; n * l];
    for i in 0..n {
        let mut p = vec![0.0; l];
        for (term, m) in crf.terms().iter().zip(&messages) {
            let w = term.weight.values();
            for a in 0..l {
                p[a] += (0..l).map(|b| w[a * l + b] * m[i * l + b]).sum::<f64>();
            }
        }
        let z = &mut q1[i * l..(i + 1) * l];
        for a in 0..l {
            z[a] = -unary[i * l + a] - (0..l).map(|b| mu[a * l + b] * p[b]).sum::<f64>();
        }
        softmax(z);
    }
    q1
}

/// A CRF over the two-regions image with `config`'s kernels and, when `learned`, random full L×L weights and
/// compatibility (seeded by `seed`), else Potts with scalar weights 3 and 10.
fn crf_with_matrices(config: &DenseCrfConfig, l: usize, learned: bool, seed: u64) -> DenseCrf {
    let (rgb, _, w, h) = two_regions();
    crf_with_matrices_on(&rgb, w, h, config, l, learned, seed)
}

/// [`crf_with_matrices`] on any image.
fn crf_with_matrices_on(
    rgb: &[u8],
    w: usize,
    h: usize,
    config: &DenseCrfConfig,
    l: usize,
    learned: bool,
    seed: u64,
) -> DenseCrf {
    let r = noise(seed, 3 * l * l);
    let full = |k: usize, scale: f64| {
        ClassMatrix::new(l, (0..l * l).map(|i| scale * (r[k * l * l + i] - 0.3)).collect()).unwrap()
    };
    let [smooth, appearance] = config.kernels(rgb, w, h, None).unwrap();
    let (w1, w2, mu) = if learned {
        (full(0, 2.0), full(1, 3.0), full(2, 1.5))
    } else {
        (ClassMatrix::scaled_identity(l, 3.0), ClassMatrix::scaled_identity(l, 10.0), ClassMatrix::potts(l, 1.0))
    };
    let terms = vec![PairwiseTerm { kernel: smooth, weight: w1 }, PairwiseTerm { kernel: appearance, weight: w2 }];
    DenseCrf::new(l, terms, mu).unwrap()
}

#[test]
fn a_step_with_learned_matrices_equals_its_definition() {
    // 23 classes (the MINC count, which has its own unrolled code path) and 5 (the general one), Potts and full.
    for l in [23usize, 5] {
        let (_, _, w, h) = two_regions();
        let unary: Vec<f64> = noise(22, w * h * l).iter().map(|v| 3.0 * v).collect();
        let config =
            DenseCrfConfig { exclude_self: true, normalization: Normalization::DivideByOnes, ..Default::default() };
        for learned in [true, false] {
            let crf = crf_with_matrices(&config, l, learned, 21);
            let ours = crf.forward(&unary, 1).unwrap();
            let expected = explicit_step(&crf, &unary);
            let worst = ours.last().iter().zip(&expected).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
            assert!(worst < 1e-12, "L = {l}, learned = {learned}: max |ΔQ| {worst:e}");
        }
    }
}

#[test]
fn f32_inference_equals_the_f64_reference_for_any_class_count() {
    // f32 runs the vectorised step (classes padded to whole eight-lane vectors, up to 32 classes), f64 the generic
    // one: the same marginals to f32 precision, for class counts around the vector boundaries, Potts and learned
    // matrices, with and without self messages. 64 × 48 pixels: several whole pixel blocks; 37 × 23: a short last
    // block, which ends in a group of fewer than eight pixels (the steps take eight at a time).
    for (w, h, l) in
        [1usize, 2, 4, 7, 8, 9, 23, 32, 33].map(|l| (64, 48, l)).into_iter().chain([(37, 23, 23), (37, 23, 9)])
    {
        let (rgb, _, _, _) = two_regions_of(w, h);
        let unary: Vec<f64> = noise(32, w * h * l).iter().map(|v| 3.0 * v).collect();
        let unary32: Vec<f32> = unary.iter().map(|&v| v as f32).collect();
        let (symmetric, by_ones) = (Normalization::Symmetric, Normalization::DivideByOnes);
        for (learned, exclude_self, normalization) in
            [(false, false, symmetric), (true, true, symmetric), (false, true, symmetric), (false, true, by_ones)]
        {
            let config = DenseCrfConfig { exclude_self, normalization, ..Default::default() };
            let crf = crf_with_matrices_on(&rgb, w, h, &config, l, learned, 31);
            let single = crf.clone().with_marginal_storage(MarginalStorage::Single);
            let reference = crf.marginals(&unary, 5).unwrap();
            let ours = single.marginals(&unary32, 5).unwrap();
            let worst = ours.iter().zip(&reference).map(|(&a, &b)| (a as f64 - b).abs()).fold(0.0, f64::max);
            assert!(worst < 2e-5, "L = {l}, learned = {learned}, exclude_self = {exclude_self}: max |ΔQ| {worst:e}");
            // Binary16 marginals between the steps: within their rounding, as amplified by the steps after it.
            let half = crf.clone().with_marginal_storage(MarginalStorage::Half).marginals(&unary32, 5).unwrap();
            let worst_half = half.iter().zip(&reference).map(|(&a, &b)| (a as f64 - b).abs()).fold(0.0, f64::max);
            assert!(
                worst_half < 2e-3,
                "L = {l}, learned = {learned}, exclude_self = {exclude_self}: binary16 max |ΔQ| {worst_half:e}"
            );
            // Planar in and out (`infer`'s layout, which the f32 steps read and write directly) gives the same
            // marginals and their argmax, also for zero and one iterations, with either storage.
            let n = w * h;
            let planar = matfusion_crf::interleaved_to_planar(&unary32, l);
            for (crf, iterations) in [&single, &crf].into_iter().flat_map(|c| [0, 1, 5].map(|i| (c, i))) {
                let (q_planar, labels) = crf.infer_planar(&planar, iterations).unwrap();
                let q = crf.marginals(&unary32, iterations).unwrap();
                for i in 0..n {
                    let row = &q[i * l..(i + 1) * l];
                    for c in 0..l {
                        let (a, b) = (q_planar[c * n + i], row[c]);
                        assert!(
                            (a - b).abs() < 1e-5,
                            "L = {l}, {iterations} iterations, pixel {i} class {c}: {a} vs {b}"
                        );
                    }
                    let best = row.iter().enumerate().fold(0, |b, (c, &v)| if v > row[b] { c } else { b });
                    assert_eq!(labels[i] as usize, best, "L = {l}, {iterations} iterations, pixel {i}");
                }
            }
        }
    }
}

#[test]
fn a_pixel_alone_in_feature_space_gets_no_messages_without_self_messages() {
    // A grey image with one red pixel, far from every other in the appearance kernel's colour space: without its
    // self message nothing is left but the rounding of the lattice sums, which normalisation must not amplify
    // (it used to, by up to 1e20: arbitrary messages that changed with the order of the sums).
    let (w, h, l) = (16usize, 16usize, 3usize);
    let lone = 8 * w + 8;
    let mut rgb = vec![128u8; w * h * 3];
    rgb[lone * 3..lone * 3 + 3].copy_from_slice(&[255, 0, 0]);
    let features = matfusion_crf::kernel::bilateral_features(&rgb, w, h, 80.0, 13.0);
    let q: Vec<f32> = noise(41, w * h * l).iter().map(|&v| v as f32).collect();
    for normalization in [Normalization::Symmetric, Normalization::DivideByOnes] {
        let kernel = Kernel::new(&features, 5, normalization, true).unwrap();
        let m = kernel.apply(&q, l, false);
        assert_eq!(&m[lone * l..(lone + 1) * l], &[0.0; 3], "{normalization:?}");
        // Everyone else has neighbours: messages of the size of Q (a weighted mean of its values, here).
        let others = (0..w * h).filter(|&i| i != lone).flat_map(|i| m[i * l..(i + 1) * l].to_vec());
        assert!(others.into_iter().all(|v| v.is_finite() && v > 0.0 && v < 2.0), "{normalization:?}");
    }
}

#[test]
fn layout_helpers_take_lengths_that_are_not_whole_planes() {
    // Fewer values than classes, and a remainder: nothing to do, or the remainder left as it was; no panic.
    let mut short = [1.0f32, 2.0];
    matfusion_crf::softmax_planar(&mut short, 3);
    assert_eq!(short, [1.0, 2.0]);
    let mut ragged = [0.0f32, 0.0, 5.0];
    matfusion_crf::softmax_planar(&mut ragged, 2);
    assert_eq!(ragged, [0.5, 0.5, 5.0]);
    assert_eq!(matfusion_crf::interleaved_to_planar(&[1.0f32, 2.0], 3), vec![0.0, 0.0]);
}

#[test]
fn planar_softmax_equals_the_definition() {
    // Class counts around the vector width, pixel counts with a tail and several parallel blocks, scores far apart.
    for (l, n) in [(1usize, 7usize), (3, 8), (23, 1203), (9, 515)] {
        let scores: Vec<f32> = noise(41, l * n).iter().map(|v| (40.0 * v - 20.0) as f32).collect();
        let mut ours = scores.clone();
        matfusion_crf::softmax_planar(&mut ours, l);
        for i in 0..n {
            let column: Vec<f64> = (0..l).map(|c| scores[c * n + i] as f64).collect();
            let max = column.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            let total: f64 = column.iter().map(|v| (v - max).exp()).sum();
            for c in 0..l {
                let expected = (column[c] - max).exp() / total;
                let got = ours[c * n + i] as f64;
                assert!(
                    (got - expected).abs() < 1e-6 * (1.0 + expected),
                    "L = {l}, pixel {i}, class {c}: {got} vs {expected}"
                );
            }
        }
    }
}
