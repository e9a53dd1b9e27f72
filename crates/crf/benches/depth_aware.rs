//! The seed's kernels over pixel positions against the depth-aware variant (positions = 3D points), and with and
//! without self messages, measured on synthetic frames with ground-truth materials: noisy unaries (smooth random
//! logits plus a bias towards the true class) go through each CRF and the pixel accuracy is printed.
//! Run: `cargo bench -p matfusion-crf --bench depth_aware` (prints `key: value` lines).

use matfusion_crf::{infer, DenseCrfConfig, DepthPositions};
use matfusion_synth::{Preset, Sequence, SynthConfig, TextureLibrary, TextureSearch};

const CLASSES: usize = 23;

/// Smooth noise: white noise box-blurred three times (≈ Gaussian) along x and y.
fn smooth_noise(seed: u64, w: usize, h: usize, radius: usize) -> Vec<f32> {
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    let mut v: Vec<f32> = (0..w * h)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 40) as f32 / (1u64 << 24) as f32 - 0.5
        })
        .collect();
    for _ in 0..3 {
        let mut t = vec![0f32; w * h];
        for y in 0..h {
            for x in 0..w {
                let (a, b) = (x.saturating_sub(radius), (x + radius).min(w - 1));
                t[y * w + x] = (a..=b).map(|k| v[y * w + k]).sum::<f32>() / (b - a + 1) as f32;
            }
        }
        for y in 0..h {
            for x in 0..w {
                let (a, b) = (y.saturating_sub(radius), (y + radius).min(h - 1));
                v[y * w + x] = (a..=b).map(|k| t[k * w + x]).sum::<f32>() / (b - a + 1) as f32;
            }
        }
    }
    let sd = (v.iter().map(|x| x * x).sum::<f32>() / v.len() as f32).sqrt();
    v.iter().map(|x| x / sd).collect()
}

fn main() {
    // As the `matfusion` tool runs (see `matfusion_core::memory`).
    println!("allocator_keeps_freed_memory: {}", matfusion_core::memory::keep_freed_memory());
    let library = TextureLibrary::load(&TextureSearch::default());
    let (w, h) = (320usize, 240usize);
    let mut totals: Vec<(String, f64)> = Vec::new();
    let mut frames = 0;
    for (k, preset) in Preset::ALL.into_iter().enumerate() {
        let config = SynthConfig {
            preset,
            seed: 31,
            frames: 4,
            fps: 0.5,
            width: w as u32,
            height: h as u32,
            ..SynthConfig::default()
        };
        let sequence = Sequence::new(&config, &library).expect("valid config");
        let camera = *sequence.camera();
        for index in 0..config.frames {
            let frame = sequence.render(index);
            let truth = frame.labels.data();
            let n = w * h;
            // Logits: smooth noise per class plus a bias of 1.2 noise standard deviations for the true class.
            let mut unary = vec![0f32; CLASSES * n];
            for c in 0..CLASSES {
                let noise = smooth_noise((k * 100 + index * CLASSES + c) as u64, w, h, 6);
                for i in 0..n {
                    let logit = 1.5 * noise[i] + if truth[i] as usize == c { 1.8 } else { 0.0 };
                    unary[c * n + i] = -logit;
                }
            }
            let depth = DepthPositions {
                depth_m: frame.depth.data().iter().map(|&v| v as f32 / 5000.0).collect(),
                fx: camera.fx as f32,
                fy: camera.fy as f32,
                cx: camera.cx as f32,
                cy: camera.cy as f32,
            };
            let accuracy = |labels: &[i32]| {
                let valid: Vec<usize> = (0..n).filter(|&i| (truth[i] as usize) < CLASSES).collect();
                valid.iter().filter(|&&i| labels[i] == truth[i] as i32).count() as f64 / valid.len() as f64
            };
            let unary_labels: Vec<i32> = (0..n)
                .map(|i| {
                    (0..CLASSES).min_by(|&a, &b| unary[a * n + i].total_cmp(&unary[b * n + i])).unwrap_or(0) as i32
                })
                .collect();
            let mut results = vec![("unary".to_string(), accuracy(&unary_labels))];
            // The pixel sigmas of the 2D kernels expressed in metres at 2 m, this camera's typical depth.
            let at_2m = |px: f32| px * 2.0 / camera.fx as f32;
            let matched =
                DenseCrfConfig { xyz_bilateral: at_2m(80.0), xyz_gauss: at_2m(3.0), ..DenseCrfConfig::default() };
            let variants: [(&str, DenseCrfConfig, bool); 5] = [
                ("crf_2d", DenseCrfConfig::default(), false),
                ("crf_2d_exclude_self", DenseCrfConfig { exclude_self: true, ..DenseCrfConfig::default() }, false),
                ("crf_depth_aware", DenseCrfConfig::default(), true),
                (
                    "crf_depth_aware_exclude_self",
                    DenseCrfConfig { exclude_self: true, ..DenseCrfConfig::default() },
                    true,
                ),
                ("crf_depth_aware_sigmas_matched_at_2m", matched, true),
            ];
            for (name, crf_config, use_depth) in variants {
                let crf = crf_config
                    .build(frame.colour.data(), w, h, CLASSES, use_depth.then_some(&depth))
                    .expect("valid CRF");
                let (_, labels) = infer(&crf, &unary, 5).expect("valid unary");
                results.push((name.to_string(), accuracy(&labels)));
            }
            for (i, (name, acc)) in results.into_iter().enumerate() {
                if totals.len() <= i {
                    totals.push((name, 0.0));
                }
                totals[i].1 += acc;
            }
            frames += 1;
        }
    }
    println!("frames: {frames}");
    println!("size: {w}x{h}");
    for (name, sum) in totals {
        println!("{name}_pixel_accuracy: {:.4}", sum / frames as f64);
    }
}
