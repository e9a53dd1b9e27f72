//! Dense-CRF speed, side by side with pydensecrf (Krähenbühl's code) in the same run when the bench venv exists.
//! Run: `cargo bench -p matfusion-crf --bench crf` (prints `key: value` lines). `CRF_BENCH_SIZES=640x480,224x224`
//! picks sizes; `CRF_BENCH_PEER=0` skips pydensecrf; `CRF_BENCH_ROUNDS` (default 5) sets the alternating rounds of
//! the comparison with it.

use std::path::PathBuf;
use std::process::Command;
use std::time::Instant;

use matfusion_crf::kernel::{bilateral_features, position_features};
use matfusion_crf::{
    infer, ClassMatrix, DenseCrf, DenseCrfConfig, DepthPositions, Kernel, KernelWorkspace, MarginalStorage,
    Normalization, PairwiseTerm,
};

fn noise(seed: u64, n: usize) -> Vec<f32> {
    matfusion_crf::testing::uniform_f32(seed, n)
}

/// A real TUM frame resized by nearest neighbour to `w × h`, as RGB bytes.
fn image(w: usize, h: usize) -> Vec<u8> {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../../shared/data/tum_fr1_rpy_head/rgb/1305031237.493702.png");
    let img = match image_rgb(&path) {
        Some(i) => i,
        None => {
            // Said, as the networks bench says it: noise gives every pixel a lattice cell of its own, and the
            // figures then describe a far larger lattice than a camera image's (5× the time at 640×480).
            println!("image: uniform noise ({} unreadable)", path.display());
            return noise(1, w * h * 3).iter().map(|v| (v * 255.0) as u8).collect();
        }
    };
    let (iw, ih, data) = img;
    let mut out = Vec::with_capacity(w * h * 3);
    for y in 0..h {
        for x in 0..w {
            let (sx, sy) = (x * iw / w, y * ih / h);
            out.extend_from_slice(&data[(sy * iw + sx) * 3..(sy * iw + sx) * 3 + 3]);
        }
    }
    out
}

fn image_rgb(path: &std::path::Path) -> Option<(usize, usize, Vec<u8>)> {
    let bytes = std::fs::read(path).ok()?;
    let decoded = png_decode(&bytes)?;
    Some(decoded)
}

fn png_decode(bytes: &[u8]) -> Option<(usize, usize, Vec<u8>)> {
    let img = image::load_from_memory(bytes).ok()?.into_rgb8();
    let (w, h) = img.dimensions();
    Some((w as usize, h as usize, img.into_raw()))
}

fn median_ms(mut f: impl FnMut(), repeats: usize) -> f64 {
    median(
        (0..repeats)
            .map(|_| {
                let t = Instant::now();
                f();
                t.elapsed().as_secs_f64() * 1000.0
            })
            .collect(),
    )
}

/// The middle value (the upper one of an even count; NaN for none).
fn median(mut values: Vec<f64>) -> f64 {
    values.sort_by(f64::total_cmp);
    values.get(values.len() / 2).copied().unwrap_or(f64::NAN)
}

/// pydensecrf's figures for the same size, from `../shared/bench/densecrf_bench.py`.
fn peer(w: usize, h: usize) -> Option<(f64, f64, f64)> {
    if std::env::var("CRF_BENCH_PEER").is_ok_and(|v| v == "0") {
        return None;
    }
    let venv = std::env::var("BENCH_VENV")
        .map(PathBuf::from)
        .unwrap_or_else(|_| PathBuf::from(std::env::var("HOME").unwrap_or_default()).join(".cache/matfusion-bench"));
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/bench/densecrf_bench.py");
    let dir = tempfile::tempdir().ok()?;
    let out = Command::new(venv.join("venv/bin/python"))
        .arg(script)
        .args(["--width", &w.to_string(), "--height", &h.to_string(), "--iters", "5", "10", "--no-save-q"])
        .args(["--repeats", "1", "--out-dir"])
        .arg(dir.path())
        .output()
        .ok()?;
    let text = String::from_utf8_lossy(&out.stdout);
    let get = |k: &str| {
        text.lines().find_map(|l| l.strip_prefix(&format!("{k}: "))).and_then(|v| v.trim().parse::<f64>().ok())
    };
    Some((get("setup_ms_median")?, get("inference_ms_it5_median")?, get("inference_ms_it10_median")?))
}

fn main() {
    // As the `matfusion` tool runs (see `matfusion_core::memory`).
    println!("allocator_keeps_freed_memory: {}", matfusion_core::memory::keep_freed_memory());
    let sizes = std::env::var("CRF_BENCH_SIZES").unwrap_or_else(|_| "640x480,500x500,320x240,224x224".into());
    let threads = rayon::current_num_threads();
    println!("threads: {threads}");
    let labels = 23;
    for size in sizes.split(',') {
        let Some((w, h)) =
            size.split_once('x').and_then(|(a, b)| Some((a.parse::<usize>().ok()?, b.parse::<usize>().ok()?)))
        else {
            continue;
        };
        let n = w * h;
        let rgb = image(w, h);
        let unary: Vec<f32> = noise(2, n * labels).iter().map(|v| -(0.05 + v).ln()).collect();
        let config = DenseCrfConfig::default();
        let tag = format!("{w}x{h}");
        let reps = if n > 200_000 { 3 } else { 5 };
        // A first frame of its size builds both kernels; later frames of that size reuse the smoothness kernel
        // (`Kernel::positions`). The comparison with pydensecrf takes the first-frame figure.
        let first_frame = |build: &dyn Fn()| {
            median_ms(
                || {
                    Kernel::clear_position_cache();
                    build()
                },
                reps,
            )
        };
        let setup = first_frame(&|| drop(config.build(&rgb, w, h, labels, None).unwrap()));
        let setup_stream = median_ms(|| drop(config.build(&rgb, w, h, labels, None).unwrap()), reps);
        let crf = config.build(&rgb, w, h, labels, None).unwrap();
        let it5 = median_ms(|| drop(infer(&crf, &unary, 5).unwrap()), reps);
        let it10 = median_ms(|| drop(infer(&crf, &unary, 10).unwrap()), reps);
        println!("{tag}_setup_ms: {setup:.1}");
        println!("{tag}_setup_stream_ms: {setup_stream:.1}");
        println!("{tag}_it5_ms: {it5:.1}");
        println!("{tag}_it10_ms: {it10:.1}");
        println!("{tag}_total_it5_ms: {:.1}", setup + it5);
        let exclude = DenseCrfConfig { exclude_self: true, ..DenseCrfConfig::default() };
        println!(
            "{tag}_setup_exclude_self_ms: {:.1}",
            first_frame(&|| drop(exclude.build(&rgb, w, h, labels, None).unwrap()))
        );
        // CRF-RNN's layer at inference: no self messages, divide-by-ones, learned (full) class matrices.
        let learned = DenseCrfConfig {
            exclude_self: true,
            normalization: Normalization::DivideByOnes,
            ..DenseCrfConfig::default()
        };
        let matrix = |seed: u64, scale: f64| {
            let values = noise(seed, labels * labels).iter().map(|&v| scale * v as f64).collect();
            ClassMatrix::new(labels, values).unwrap()
        };
        let learned_build = || {
            let [smooth, appearance] = learned.kernels(&rgb, w, h, None).unwrap();
            let terms = vec![
                PairwiseTerm { kernel: smooth, weight: matrix(4, 3.0) },
                PairwiseTerm { kernel: appearance, weight: matrix(5, 10.0) },
            ];
            DenseCrf::new(labels, terms, matrix(6, 1.0)).unwrap()
        };
        let learned_setup = first_frame(&|| drop(learned_build()));
        let learned_setup_stream = median_ms(|| drop(learned_build()), reps);
        let learned_crf = learned_build();
        let interleaved = matfusion_crf::planar_to_interleaved(&unary, labels);
        let learned_it5 = median_ms(|| drop(learned_crf.forward(&interleaved, 5).unwrap()), reps);
        println!("{tag}_crf_rnn_setup_ms: {learned_setup:.1}");
        println!("{tag}_crf_rnn_setup_stream_ms: {learned_setup_stream:.1}");
        // The same setup kernel by kernel: the smoothness kernel depends on the image size only.
        let kernel_setup = |features: &[f32], dim: usize| {
            median_ms(|| drop(Kernel::new(features, dim, Normalization::DivideByOnes, true).unwrap()), reps)
        };
        let smooth_ms = kernel_setup(&position_features(w, h, learned.sxy_gauss), 2);
        let appearance_features = bilateral_features(&rgb, w, h, learned.sxy_bilateral, learned.srgb);
        println!("{tag}_crf_rnn_setup_smooth_kernel_ms: {smooth_ms:.1}");
        println!("{tag}_crf_rnn_setup_appearance_kernel_ms: {:.1}", kernel_setup(&appearance_features, 5));
        println!("{tag}_crf_rnn_it5_ms: {learned_it5:.1}");
        // Components.
        let features = bilateral_features(&rgb, w, h, 80.0, 13.0);
        let bilateral = Kernel::new(&features, 5, Normalization::Symmetric, false).unwrap();
        let gauss = Kernel::new(&position_features(w, h, 3.0), 2, Normalization::Symmetric, false).unwrap();
        let q: Vec<f32> = noise(3, n * labels);
        println!("{tag}_bilateral_lattice_points: {}", bilateral.lattice().lattice_points());
        println!("{tag}_gauss_lattice_points: {}", gauss.lattice().lattice_points());
        println!("{tag}_bilateral_filter_ms: {:.1}", median_ms(|| drop(bilateral.apply(&q, labels, false)), reps));
        println!("{tag}_gauss_filter_ms: {:.1}", median_ms(|| drop(gauss.apply(&q, labels, false)), reps));
        // The filters' first two phases alone (the rest of `*_filter_ms` is the slice into a message image). Both
        // are the generic filter's (the public filter API, f64, more than 32 classes); f32 inference uses the padded
        // rows of `lattice/padded.rs`.
        for (name, kernel) in [("bilateral", &bilateral), ("gauss", &gauss)] {
            let mut workspace = KernelWorkspace::default();
            let ms = median_ms(|| kernel.prepare(&q, labels, &mut workspace), reps);
            println!("{tag}_{name}_splat_blur_ms: {ms:.1}");
        }
        // Depth-aware (6-D appearance, 3-D smoothness) on a synthetic slanted plane.
        let depth = DepthPositions {
            depth_m: (0..n).map(|i| 1.0 + 2.0 * (i % w) as f32 / w as f32).collect(),
            fx: 517.3 * w as f32 / 640.0,
            fy: 516.5 * h as f32 / 480.0,
            cx: w as f32 / 2.0,
            cy: h as f32 / 2.0,
        };
        let depth_setup = median_ms(|| drop(config.build(&rgb, w, h, labels, Some(&depth)).unwrap()), reps);
        let depth_crf = config.build(&rgb, w, h, labels, Some(&depth)).unwrap();
        let depth_it5 = median_ms(|| drop(infer(&depth_crf, &unary, 5).unwrap()), reps);
        println!("{tag}_depth_aware_setup_ms: {depth_setup:.1}");
        println!("{tag}_depth_aware_it5_ms: {depth_it5:.1}");
        compare_with_peer(&tag, w, h, &rgb, &unary, labels);
    }
}

/// Setup + inference, ours (both storages of the marginals) and pydensecrf's, in alternating rounds of one run
/// each: this machine's speed moves by 2–3× within minutes, and the ratio of two medians measured a minute apart
/// (ours first, then the peer's) showed those moves as much as the code. Prints each round's ratios and their
/// medians.
fn compare_with_peer(tag: &str, w: usize, h: usize, rgb: &[u8], unary: &[f32], labels: usize) {
    let rounds = std::env::var("CRF_BENCH_ROUNDS").ok().and_then(|v| v.parse::<usize>().ok()).unwrap_or(5);
    let ours = |storage: MarginalStorage| {
        let config = DenseCrfConfig { marginal_storage: storage, ..DenseCrfConfig::default() };
        Kernel::clear_position_cache();
        let start = Instant::now();
        let crf = config.build(rgb, w, h, labels, None).unwrap();
        let setup = start.elapsed().as_secs_f64() * 1000.0;
        let it5 = median_ms(|| drop(infer(&crf, unary, 5).unwrap()), 1);
        let it10 = median_ms(|| drop(infer(&crf, unary, 10).unwrap()), 1);
        [setup + it5, setup + it10]
    };
    let mut ratios: Vec<[f64; 4]> = Vec::new();
    for round in 0..rounds {
        let (half, single) = (ours(MarginalStorage::Half), ours(MarginalStorage::Single));
        let Some((p_setup, p5, p10)) = peer(w, h) else { return };
        let peer = [p_setup + p5, p_setup + p10];
        println!(
            "{tag}_round{round}_ms: ours (binary16 marginals) {:.1} / {:.1}, ours (f32) {:.1} / {:.1}, pydensecrf \
             {:.1} / {:.1} (setup + 5 / 10 iterations; pydensecrf setup {p_setup:.1})",
            half[0], half[1], single[0], single[1], peer[0], peer[1]
        );
        ratios.push([peer[0] / half[0], peer[1] / half[1], peer[0] / single[0], peer[1] / single[1]]);
    }
    let each = |k: usize| ratios.iter().map(|r| format!("{:.2}", r[k])).collect::<Vec<_>>().join(" ");
    for (k, name) in ["it5", "it10", "it5_f32_marginals", "it10_f32_marginals"].iter().enumerate() {
        println!(
            "{tag}_speedup_total_{name}: {:.2} (median of rounds: {})",
            median(ratios.iter().map(|r| r[k]).collect()),
            each(k)
        );
    }
}
