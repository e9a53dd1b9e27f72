//! ATE and RPE must equal evo's on the evo test trajectories (`../shared/data/evo_tum_trajectories`).
//!
//! The expected values were printed by evo 1.38.1 (`../shared/bench/setup_venvs.sh` installs it):
//! ```text
//! cd ../shared/data/evo_tum_trajectories
//! ../../bench/ate.sh freiburg1_xyz-groundtruth.txt freiburg1_xyz-rgbdslam.txt
//! ../../bench/ate.sh fr2_desk_groundtruth.txt fr2_desk_ORB.txt
//! ```
//! evo prints 6 decimals, so a value agrees when it is within 5e-7 of the printed one (well inside the 1e-4 m the
//! issue asks for). When evo is installed (always under CI) the test also runs it and compares at full precision.

use std::path::{Path, PathBuf};
use std::process::Command;

use matfusion_eval::{absolute_trajectory_error, relative_pose_error};
use matfusion_io::read_tum_trajectory;

struct Expected {
    gt: &'static str,
    est: &'static str,
    pairs: usize,
    ate_rmse_m: f64,
    rpe_trans_rmse_m: f64,
    rpe_rot_rmse_deg: f64,
}

const CASES: [Expected; 2] = [
    Expected {
        gt: "freiburg1_xyz-groundtruth.txt",
        est: "freiburg1_xyz-rgbdslam.txt",
        pairs: 786,
        ate_rmse_m: 0.013473,
        rpe_trans_rmse_m: 0.005759,
        rpe_rot_rmse_deg: 0.352827,
    },
    Expected {
        gt: "fr2_desk_groundtruth.txt",
        est: "fr2_desk_ORB.txt",
        pairs: 2225,
        ate_rmse_m: 0.008146,
        rpe_trans_rmse_m: 0.003598,
        rpe_rot_rmse_deg: 0.286618,
    },
];

fn data_dir() -> Option<PathBuf> {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data/evo_tum_trajectories");
    if dir.is_dir() {
        return Some(dir);
    }
    assert!(std::env::var("CI").map_or(true, |v| v != "true"), "{} missing under CI", dir.display());
    eprintln!("skipping: {} not found", dir.display());
    None
}

fn ours(dir: &Path, case: &Expected) -> (usize, f64, f64, f64) {
    let gt = read_tum_trajectory(&dir.join(case.gt)).unwrap();
    let est = read_tum_trajectory(&dir.join(case.est)).unwrap();
    let ate = absolute_trajectory_error(&gt, &est, 0.02, false).unwrap();
    let rpe = relative_pose_error(&gt, &est, 0.02, 1).unwrap();
    (ate.pairs, ate.translation.rmse, rpe.translation.rmse, rpe.rotation_deg.rmse)
}

#[test]
fn ate_and_rpe_equal_evo_printed_values() {
    let Some(dir) = data_dir() else { return };
    for case in &CASES {
        let (pairs, ate, rpe_t, rpe_r) = ours(&dir, case);
        assert_eq!(pairs, case.pairs, "{}", case.est);
        assert!((ate - case.ate_rmse_m).abs() <= 5e-7, "{}: ATE {ate} vs evo {}", case.est, case.ate_rmse_m);
        assert!(
            (rpe_t - case.rpe_trans_rmse_m).abs() <= 5e-7,
            "{}: RPE {rpe_t} vs {}",
            case.est,
            case.rpe_trans_rmse_m
        );
        assert!(
            (rpe_r - case.rpe_rot_rmse_deg).abs() <= 5e-7,
            "{}: RPE {rpe_r}° vs {}",
            case.est,
            case.rpe_rot_rmse_deg
        );
    }
}

/// evo's own full-precision RMSE through its Python API, when evo is installed.
fn evo_live(dir: &Path, case: &Expected) -> Option<(f64, f64, f64)> {
    let venv = std::env::var("BENCH_VENV")
        .map(PathBuf::from)
        .unwrap_or_else(|_| PathBuf::from(std::env::var("HOME").unwrap_or_default()).join(".cache/matfusion-bench"));
    let python = venv.join("venv/bin/python");
    if !python.exists() {
        assert!(std::env::var("CI").map_or(true, |v| v != "true"), "evo venv {} missing under CI", python.display());
        return None;
    }
    let script = r#"
import sys
from evo.tools import file_interface
from evo.core import sync, metrics
gt = file_interface.read_tum_trajectory_file(sys.argv[1]); est = file_interface.read_tum_trajectory_file(sys.argv[2])
r, e = sync.associate_trajectories(gt, est, max_diff=0.02)
e.align(r, correct_scale=False)
ape = metrics.APE(metrics.PoseRelation.translation_part); ape.process_data((r, e))
out = [ape.get_statistic(metrics.StatisticsType.rmse)]
for rel in (metrics.PoseRelation.translation_part, metrics.PoseRelation.rotation_angle_deg):
    rpe = metrics.RPE(rel, 1, metrics.Unit.frames, all_pairs=False); rpe.process_data((r, e))
    out.append(rpe.get_statistic(metrics.StatisticsType.rmse))
print(" ".join(repr(v) for v in out))
"#;
    let output =
        Command::new(python).arg("-c").arg(script).arg(dir.join(case.gt)).arg(dir.join(case.est)).output().ok()?;
    assert!(output.status.success(), "evo failed: {}", String::from_utf8_lossy(&output.stderr));
    let v: Vec<f64> = String::from_utf8_lossy(&output.stdout).split_whitespace().map(|s| s.parse().unwrap()).collect();
    Some((v[0], v[1], v[2]))
}

#[test]
fn ate_and_rpe_equal_evo_run_live() {
    let Some(dir) = data_dir() else { return };
    for case in &CASES {
        let Some((ate_evo, rpe_t_evo, rpe_r_evo)) = evo_live(&dir, case) else {
            eprintln!("skipping: evo not installed");
            return;
        };
        let (_, ate, rpe_t, rpe_r) = ours(&dir, case);
        eprintln!("{}: ATE ours {ate:.12} evo {ate_evo:.12}; RPE {rpe_t:.12}/{rpe_t_evo:.12} m, {rpe_r:.12}/{rpe_r_evo:.12} deg", case.est);
        assert!((ate - ate_evo).abs() < 1e-9, "{}: ATE {ate} vs evo {ate_evo}", case.est);
        assert!((rpe_t - rpe_t_evo).abs() < 1e-9);
        assert!((rpe_r - rpe_r_evo).abs() < 1e-7);
    }
}
