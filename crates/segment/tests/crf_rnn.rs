//! The CRF-RNN layer through burn: f64 gradient check of its custom backward pass, and agreement of its forward
//! pass with the dense CRF's own inference.

use burn::tensor::{DType, Device, Tensor, TensorData};
use matfusion_crf::{infer, planar_to_interleaved, DenseCrfConfig};
use matfusion_segment::{crf_rnn, CrfRnn, CrfRnnConfig};

fn noise(seed: u64, n: usize) -> Vec<f64> {
    matfusion_crf::testing::uniform(seed, n)
}

fn tensor<const D: usize>(values: &[f64], shape: [usize; D], device: &Device) -> Tensor<D> {
    Tensor::from_data(TensorData::new(values.to_vec(), shape), (device, DType::F64))
}

fn values<const D: usize>(t: Tensor<D>) -> Vec<f64> {
    t.into_data().try_into_vec::<f64>().unwrap()
}

#[test]
fn backward_matches_finite_differences_in_f64() {
    let device = Device::flex().autodiff();
    let (b, l, h, w) = (2usize, 3usize, 5usize, 7usize);
    let logits = noise(1, b * l * h * w).iter().map(|v| 3.0 * v - 1.5).collect::<Vec<_>>();
    // Two colour regions so that the appearance kernel matters.
    let image: Vec<f64> = (0..b * 3 * h * w)
        .map(|i| if (i % w) < w / 2 { 40.0 } else { 200.0 } + 20.0 * noise(2, 1)[0] * (i % 3) as f64)
        .collect();
    let weights = noise(3, 2 * l * l).iter().map(|v| 2.0 * v).collect::<Vec<_>>();
    let compat = noise(4, l * l).iter().map(|v| v - 0.2).collect::<Vec<_>>();
    let target = noise(5, b * l * h * w).iter().map(|v| v - 0.5).collect::<Vec<_>>();
    let config = CrfRnnConfig {
        crf: DenseCrfConfig { sxy_gauss: 2.0, sxy_bilateral: 4.0, srgb: 30.0, ..CrfRnnConfig::default().crf },
        iterations: 5,
        subsample: 1,
    };
    let loss = |lg: Tensor<4>, wt: Tensor<3>, cp: Tensor<2>| -> Tensor<1> {
        let q = crf_rnn(lg, wt, cp, tensor(&image, [b, 3, h, w], &device), config.clone()).unwrap();
        (q * tensor(&target, [b, l, h, w], &device)).sum()
    };
    let lg = tensor(&logits, [b, l, h, w], &device).require_grad();
    let wt = tensor(&weights, [2, l, l], &device).require_grad();
    let cp = tensor(&compat, [l, l], &device).require_grad();
    let grads = loss(lg.clone(), wt.clone(), cp.clone()).backward();
    let (g_logits, g_weights, g_compat) =
        (values(lg.grad(&grads).unwrap()), values(wt.grad(&grads).unwrap()), values(cp.grad(&grads).unwrap()));
    let eval = |lgv: &[f64], wtv: &[f64], cpv: &[f64]| {
        values(loss(tensor(lgv, [b, l, h, w], &device), tensor(wtv, [2, l, l], &device), tensor(cpv, [l, l], &device)))
            [0]
    };
    let eps = 1e-6;
    let check = |name: &str, analytic: &[f64], perturb: &dyn Fn(usize, f64) -> f64, indices: &[usize]| {
        for &i in indices {
            let numeric = (perturb(i, eps) - perturb(i, -eps)) / (2.0 * eps);
            assert!(
                (numeric - analytic[i]).abs() <= 1e-6 * (1.0 + numeric.abs()),
                "{name}[{i}]: numeric {numeric}, analytic {}",
                analytic[i]
            );
        }
    };
    let bump = |v: &[f64], i: usize, d: f64| {
        let mut v = v.to_vec();
        v[i] += d;
        v
    };
    check(
        "logits",
        &g_logits,
        &|i, d| eval(&bump(&logits, i, d), &weights, &compat),
        &[0, 17, 64, 105, b * l * h * w - 1],
    );
    check(
        "weights",
        &g_weights,
        &|i, d| eval(&logits, &bump(&weights, i, d), &compat),
        &(0..2 * l * l).collect::<Vec<_>>(),
    );
    check(
        "compatibility",
        &g_compat,
        &|i, d| eval(&logits, &weights, &bump(&compat, i, d)),
        &(0..l * l).collect::<Vec<_>>(),
    );
}

#[test]
fn potts_initialised_layer_equals_dense_crf_inference() {
    let device = Device::flex();
    let (l, h, w) = (4usize, 24usize, 32usize);
    let logits: Vec<f32> = noise(7, l * h * w).iter().map(|v| (4.0 * v - 2.0) as f32).collect();
    let rgb: Vec<u8> = noise(8, h * w * 3).iter().map(|v| (v * 255.0) as u8).collect();
    // [1, 3, H, W] planes from interleaved bytes.
    let image: Vec<f32> =
        (0..3).flat_map(|c| (0..h * w).map(move |i| (c, i))).map(|(c, i)| rgb[i * 3 + c] as f32).collect();
    let config = CrfRnnConfig::default();
    let layer = CrfRnn::new(l, config.clone(), &device);
    let q = layer
        .forward(
            Tensor::from_data(TensorData::new(logits.clone(), [1, l, h, w]), &device),
            Tensor::from_data(TensorData::new(image, [1, 3, h, w]), &device),
        )
        .unwrap();
    let q: Vec<f32> = q.into_data().try_into_vec::<f32>().unwrap();
    let crf = config.crf.build(&rgb, w, h, l, None).unwrap();
    let unary: Vec<f32> = logits.iter().map(|v| -v).collect();
    let (expected, _) = infer(&crf, &unary, config.iterations).unwrap();
    let max = q.iter().zip(&expected).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
    assert!(max < 1e-5, "max |ΔQ| {max}");
    // The layer refuses mismatched shapes instead of panicking.
    let bad = layer.forward(
        Tensor::from_data(TensorData::new(logits, [1, l, h, w]), &device),
        Tensor::zeros([1, 3, h, w + 1], &device),
    );
    assert!(bad.is_err());
    for bad_value in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
        let mut with_bad = logits_for_nan(l, h, w);
        with_bad[3] = bad_value;
        let refused = layer.forward(
            Tensor::from_data(TensorData::new(with_bad, [1, l, h, w]), &device),
            Tensor::zeros([1, 3, h, w], &device),
        );
        assert!(refused.unwrap_err().to_string().contains("not finite"), "{bad_value}");
    }
    let _ = planar_to_interleaved(&[0f32; 4], 2);
}

fn logits_for_nan(l: usize, h: usize, w: usize) -> Vec<f32> {
    vec![0.5; l * h * w]
}

#[test]
fn a_coarse_grid_mean_field_recovers_regions_and_follows_the_full_one() {
    // Two colour regions split by a slanted edge, noisy logits favouring the true region's class by 1, an odd
    // size (partial cells at the right and bottom).
    let device = Device::flex();
    let (l, h, w) = (3usize, 23usize, 37usize);
    let truth: Vec<usize> = (0..h * w).map(|i| usize::from(i % w > w / 3 + (i / w) / 2)).collect();
    let image: Vec<f32> = (0..3)
        .flat_map(|c| truth.iter().map(move |&t| if t == 1 { 190.0 - 10.0 * c as f32 } else { 50.0 + 15.0 * c as f32 }))
        .collect();
    let noise = matfusion_crf::testing::uniform_f32(7, l * h * w);
    let logits: Vec<f32> =
        (0..l * h * w).map(|k| 3.0 * noise[k] - 1.5 + f32::from(truth[k % (h * w)] == k / (h * w))).collect();
    let labels = |q: &[f32]| -> Vec<usize> {
        (0..h * w).map(|i| (0..l).max_by(|&a, &b| q[a * h * w + i].total_cmp(&q[b * h * w + i])).unwrap()).collect()
    };
    let accuracy = |found: &[usize]| found.iter().zip(&truth).filter(|(a, b)| a == b).count() as f64 / (h * w) as f64;
    let crf = |subsample: usize| -> Vec<f32> {
        let config = CrfRnnConfig {
            crf: DenseCrfConfig { sxy_gauss: 3.0, sxy_bilateral: 20.0, srgb: 20.0, ..CrfRnnConfig::default().crf },
            subsample,
            ..CrfRnnConfig::default()
        };
        let layer = CrfRnn::new(l, config, &device);
        let q = layer
            .forward(
                Tensor::from_data(TensorData::new(logits.clone(), [1, l, h, w]), &device),
                Tensor::from_data(TensorData::new(image.clone(), [1, 3, h, w]), &device),
            )
            .unwrap();
        q.into_data().try_into_vec::<f32>().unwrap()
    };
    let (full, coarse) = (crf(1), crf(2));
    for i in 0..h * w {
        let sum: f32 = (0..l).map(|c| coarse[c * h * w + i]).sum();
        assert!((sum - 1.0).abs() < 1e-5, "pixel {i}: probabilities sum to {sum}");
    }
    let unary = accuracy(&labels(&logits));
    let (full_labels, coarse_labels) = (labels(&full), labels(&coarse));
    let agreement = full_labels.iter().zip(&coarse_labels).filter(|(a, b)| a == b).count() as f64 / (h * w) as f64;
    assert!(unary < 0.85, "the logits alone must be visibly wrong: {unary}");
    assert!(accuracy(&coarse_labels) > 0.97, "coarse grid {} vs logits {unary}", accuracy(&coarse_labels));
    assert!(agreement > 0.95, "coarse and full grids agree on {agreement} of the pixels");
}
