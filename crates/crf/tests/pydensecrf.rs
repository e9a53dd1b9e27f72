//! Agreement with Krähenbühl's implementation: `../shared/bench/densecrf_bench.py` runs pydensecrf on a real TUM
//! frame (640 × 480, 23 labels, smooth random unaries, Gaussian sxy 3 compat 3, bilateral sxy 80 srgb 13 compat 10)
//! and saves its inputs and outputs; we run the same CRF on the same inputs. Under CI the bench venv (with
//! pydensecrf2) must exist; elsewhere the test is skipped when it does not.

use std::path::PathBuf;
use std::process::Command;

use matfusion_crf::{infer, DenseCrfConfig, MarginalStorage};
use matfusion_io::npy::{read_npy, NpyData};

fn python() -> Option<PathBuf> {
    let venv = std::env::var("BENCH_VENV")
        .map(PathBuf::from)
        .unwrap_or_else(|_| PathBuf::from(std::env::var("HOME").unwrap_or_default()).join(".cache/matfusion-bench"));
    let python = venv.join("venv/bin/python");
    let ok =
        Command::new(&python).args(["-c", "import pydensecrf.densecrf"]).output().is_ok_and(|o| o.status.success());
    if !ok {
        assert!(
            std::env::var("CI").map_or(true, |v| v != "true"),
            "pydensecrf venv {} missing under CI",
            python.display()
        );
        eprintln!("skipping: pydensecrf not installed in {}", python.display());
        return None;
    }
    Some(python)
}

#[test]
fn labels_and_marginals_agree_with_pydensecrf() {
    let Some(python) = python() else { return };
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/bench/densecrf_bench.py");
    assert!(script.exists(), "{} missing", script.display());
    let dir = tempfile::tempdir().unwrap();
    let out = Command::new(python)
        .arg(&script)
        .args(["--repeats", "1", "--iters", "5", "10", "--out-dir"])
        .arg(dir.path())
        .output()
        .unwrap();
    assert!(out.status.success(), "densecrf_bench.py failed: {}", String::from_utf8_lossy(&out.stderr));
    let load = |name: &str| read_npy(&dir.path().join(name)).unwrap();
    let image = load("image.npy");
    let [h, w, 3] = image.shape[..] else { panic!("image shape {:?}", image.shape) };
    let NpyData::U8(rgb) = image.data else { panic!("image is not uint8") };
    let unary = load("unary.npy");
    assert_eq!(unary.shape, vec![23, h, w]);
    // Tolerances per storage of the marginals between iterations: labels agreeing (the issue asks ≥ 99 %), the
    // largest and the mean |ΔQ|. f32 is the same algorithm with another summation order, so it differs by float
    // rounding (measured: all labels, 8.6e-6 / 1.3e-5 at most at 5 / 10 iterations). Binary16 rounds the marginals
    // between steps, which mean field amplifies where two labels nearly tie (measured: 2 / 1 labels differ, at most
    // 2.5e-3 / 1.5e-3, on average 3.5e-7 / 6.0e-7).
    let unary = unary.to_f32();
    // The reference labels and marginals per iteration count.
    let references: Vec<(usize, Vec<i64>, Vec<f32>)> = [5usize, 10]
        .into_iter()
        .map(|i| (i, load(&format!("labels_it{i}.npy")).to_i64().unwrap(), load(&format!("q_it{i}.npy")).to_f32()))
        .collect();
    let cases = [(MarginalStorage::Single, 0.99999, 1e-4, 1e-7), (MarginalStorage::Half, 0.9999, 1e-2, 5e-6)];
    for (storage, min_agree, max_tolerance, mean_tolerance) in cases {
        let crf =
            DenseCrfConfig { marginal_storage: storage, ..Default::default() }.build(&rgb, w, h, 23, None).unwrap();
        for (iterations, reference_labels, reference_q) in &references {
            let (q, labels) = infer(&crf, &unary, *iterations).unwrap();
            let agree = labels.iter().zip(reference_labels).filter(|(&a, &b)| a as i64 == b).count() as f64
                / labels.len() as f64;
            let max_dq = q.iter().zip(reference_q).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
            let mean_dq = q.iter().zip(reference_q).map(|(a, b)| (a - b).abs() as f64).sum::<f64>() / q.len() as f64;
            eprintln!(
                "{storage:?}, {iterations} iterations: labels agree on {agree:.6} of pixels, |ΔQ| at most \
                 {max_dq:.2e}, mean {mean_dq:.2e}"
            );
            assert!(agree >= min_agree, "{storage:?}, {iterations} iterations: agreement {agree}");
            assert!(max_dq < max_tolerance, "{storage:?}, {iterations} iterations: max |ΔQ| {max_dq}");
            assert!(mean_dq < mean_tolerance, "{storage:?}, {iterations} iterations: mean |ΔQ| {mean_dq}");
        }
    }
}
