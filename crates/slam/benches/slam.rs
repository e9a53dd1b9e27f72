//! SLAM figures: real TUM fr1/rpy head side by side with Open3D's RGB-D odometry (same frames, same run, when the
//! bench venv exists), synthetic loops with and without loop closure, and the pose-graph solve time at 1000
//! keyframes. Run: `cargo bench -p matfusion-slam --bench slam` (prints `key: value` lines).
//! `stages` times each front-end stage per frame on the TUM frames (median ms, on the calling thread's pool).
//! `SLAM_BENCH=tum,synth,graph,stages` picks parts; `SLAM_BENCH_PEER=0` skips Open3D; `SLAM_BENCH_FRAMES=600` sets the
//! synthetic length, `SLAM_BENCH_SEEDS=31,32` the synthetic rooms.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use matfusion_core::se3::se3_exp;
use matfusion_core::{Pose, RgbdFrame, StampedPose, Trajectory};
use matfusion_eval::{absolute_trajectory_error, relative_pose_error};
use matfusion_io::{open_dataset, read_tum_trajectory, DatasetConfig};
use matfusion_slam::pose_graph::{Edge, PoseGraph, PoseGraphConfig};
use matfusion_slam::{run_sequence, RunReport, Slam, SlamConfig};
use matfusion_synth::{PathKind, Preset, Sequence, SynthConfig, TextureLibrary, TextureSearch};
use nalgebra::{Matrix6, Vector6};

fn wanted(part: &str) -> bool {
    std::env::var("SLAM_BENCH").map_or(true, |v| v.split(',').any(|p| p == part))
}

fn load_average() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .map_or("?".into(), |s| s.split_whitespace().next().unwrap_or("?").to_string())
}

fn trajectory(report: &RunReport) -> Trajectory {
    Trajectory::new(
        report
            .trajectory
            .iter()
            .map(|&(_, timestamp, world_from_camera)| StampedPose { timestamp, world_from_camera })
            .collect(),
    )
}

fn print_run(prefix: &str, report: &RunReport, ground_truth: &Trajectory) {
    let estimate = trajectory(report);
    let ate = absolute_trajectory_error(ground_truth, &estimate, 0.02, false).expect("aligns");
    let rpe = relative_pose_error(ground_truth, &estimate, 0.02, 1).expect("rpe");
    let s = &report.stats;
    println!("{prefix}_ate_rmse_m: {:.4}", ate.translation.rmse);
    println!("{prefix}_rpe_trans_rmse_m: {:.4}", rpe.translation.rmse);
    println!("{prefix}_rpe_rot_rmse_deg: {:.3}", rpe.rotation_deg.rmse);
    println!("{prefix}_ms_per_frame_median: {:.2}", report.median_ms());
    println!("{prefix}_fps_incl_io: {:.1}", report.fps());
    println!(
        "{prefix}_counts: frames {} tracked {} keyframes {} loop_closures {} local_edges {} lost {}",
        s.frames,
        report.trajectory.len(),
        s.keyframes,
        s.loop_closures,
        s.local_edges,
        s.lost_frames
    );
}

/// Open3D odometry on the same folder: `(ate_rmse_m, ms_per_frame_odometry_median)`.
fn open3d(dir: &Path, method: &str) -> Option<(f64, f64)> {
    if std::env::var("SLAM_BENCH_PEER").is_ok_and(|v| v == "0") {
        return None;
    }
    let venv = std::env::var("BENCH_VENV")
        .map(PathBuf::from)
        .unwrap_or_else(|_| PathBuf::from(std::env::var("HOME").unwrap_or_default()).join(".cache/matfusion-bench"));
    let bench = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/bench");
    let out = std::env::temp_dir().join(format!("matfusion-o3d-{method}-{}.txt", std::process::id()));
    let run = Command::new(venv.join("venv/bin/python"))
        .arg(bench.join("o3d_odometry.py"))
        .arg(dir)
        .arg("--out")
        .arg(&out)
        .args(["--method", method])
        .output()
        .ok()?;
    let text = String::from_utf8_lossy(&run.stdout);
    let ms = text.lines().find_map(|l| l.strip_prefix("ms_per_frame_odometry_median:")?.trim().parse::<f64>().ok())?;
    let ground_truth = read_tum_trajectory(&dir.join("groundtruth.txt")).ok()?;
    let estimate = read_tum_trajectory(&out).ok()?;
    let _ = std::fs::remove_file(&out);
    let ate = absolute_trajectory_error(&ground_truth, &estimate, 0.02, false).ok()?;
    Some((ate.translation.rmse, ms))
}

fn tum() {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data/tum_fr1_rpy_head");
    let Ok(dataset) = open_dataset(&dir, &DatasetConfig::default()) else {
        println!("tum: skipped ({} missing)", dir.display());
        return;
    };
    let ground_truth = dataset.header().ground_truth.clone().expect("ground truth");
    println!("tum_load_average_at_start: {}", load_average());
    println!("tum_match_distances_avx512: {}", matfusion_slam::matching::distances_use_avx512());
    let mut ours_ms = 0.0;
    for (name, loops) in [("tum_ours", true), ("tum_ours_no_loops", false)] {
        let mut config = SlamConfig::default();
        config.loops.enabled = loops;
        let mut slam = Slam::new(config, dataset.header().camera).expect("config");
        let report = run_sequence(&mut slam, dataset.len(), |i| dataset.frame(i), |_| {}).expect("runs");
        assert!(report.unreadable.is_empty(), "unreadable frames: {:?}", report.unreadable);
        print_run(name, &report, &ground_truth);
        if loops {
            ours_ms = report.median_ms();
        }
    }
    for method in ["color", "t-p2plane"] {
        match open3d(&dir, method) {
            Some((ate, ms)) => {
                println!("tum_open3d_{method}_ate_rmse_m: {ate:.4}");
                println!("tum_open3d_{method}_ms_per_frame_median: {ms:.2}");
                println!("tum_speed_ratio_vs_open3d_{method}: {:.2}", ms / ours_ms);
            }
            None => println!("tum_open3d_{method}: not run (no bench venv with open3d, or SLAM_BENCH_PEER=0)"),
        }
    }
    println!("tum_load_average_at_end: {}", load_average());
}

fn synth() {
    let frames: usize = std::env::var("SLAM_BENCH_FRAMES").ok().and_then(|v| v.parse().ok()).unwrap_or(600);
    let library = TextureLibrary::load(&TextureSearch::default());
    let seeds: Vec<u64> = std::env::var("SLAM_BENCH_SEEDS")
        .ok()
        .map(|v| v.split(',').filter_map(|s| s.parse().ok()).collect())
        .unwrap_or_else(|| vec![31, 32]);
    for (preset, seed) in
        [Preset::Office, Preset::Corridor].into_iter().flat_map(|p| seeds.iter().map(move |&s| (p, s)))
    {
        let mut config = SynthConfig { preset, seed, frames, ..Default::default() };
        config.path.kind = PathKind::Loop;
        let sequence = Sequence::new(&config, &library).expect("scene");
        let start = Instant::now();
        let rendered: Vec<RgbdFrame> = (0..frames).map(|i| sequence.rgbd_frame(i).expect("frame")).collect();
        let ground_truth = Trajectory::new(
            rendered
                .iter()
                .map(|f| StampedPose {
                    timestamp: f.timestamp,
                    world_from_camera: f.ground_truth.expect("synthetic truth"),
                })
                .collect(),
        );
        let name = format!("{}_seed{seed}", preset.name());
        println!("synth_{name}_render_s: {:.1}", start.elapsed().as_secs_f64());
        for (suffix, loops) in [("loops", true), ("no_loops", false)] {
            let mut slam_config = SlamConfig::default();
            slam_config.loops.enabled = loops;
            let mut slam = Slam::new(slam_config, *sequence.camera()).expect("config");
            let report =
                run_sequence(&mut slam, frames, |i| Ok::<_, String>(rendered[i].clone()), |_| {}).expect("runs");
            print_run(&format!("synth_{name}_{suffix}"), &report, &ground_truth);
        }
    }
}

/// Gaussian samples from a seeded LCG (Box–Muller).
struct Normal(u64);

impl Normal {
    fn sample(&mut self) -> f64 {
        let mut u = || {
            self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((self.0 >> 11) as f64 + 0.5) / (1u64 << 53) as f64
        };
        let (a, b) = (u(), u());
        (-2.0 * a.ln()).sqrt() * (std::f64::consts::TAU * b).cos()
    }

    fn perturb(&mut self, p: Pose) -> Pose {
        p * se3_exp(&Vector6::from_fn(|i, _| if i < 3 { 0.02 } else { 0.01 } * self.sample()))
    }
}

/// A 1000-keyframe graph: ten laps of a ring rising floor by floor, odometry noise, a loop edge every 10 nodes to
/// the lap below.
fn graph() {
    let n = 1000;
    let mut noise = Normal(99);
    let truth: Vec<Pose> = (0..n)
        .map(|k| {
            let a = (k % 100) as f64 / 100.0 * std::f64::consts::TAU;
            se3_exp(&Vector6::new(5.0 * a.cos(), 5.0 * a.sin(), 0.3 * (k / 100) as f64, 0.0, 0.0, a))
        })
        .collect();
    let information = Matrix6::from_diagonal(&Vector6::new(2500.0, 2500.0, 2500.0, 1e4, 1e4, 1e4));
    let mut graph = PoseGraph::new();
    let mut chained = truth[0];
    graph.add_node(chained);
    let mut edges = Vec::new();
    for k in 1..n {
        let m = noise.perturb(truth[k - 1].inverse() * truth[k]);
        chained *= m;
        graph.add_node(chained);
        edges.push(Edge { from: k - 1, to: k, measurement: m, information, huber: None });
    }
    for k in (100..n).step_by(10) {
        let m = noise.perturb(truth[k - 100].inverse() * truth[k]);
        edges.push(Edge { from: k - 100, to: k, measurement: m, information, huber: Some(3.0) });
    }
    let edge_count = edges.len();
    for e in edges {
        graph.add_edge(e).expect("valid edge");
    }
    let first = graph.optimise(&PoseGraphConfig::default()).expect("solves");
    // Moving the solved nodes (as new measurements would) and solving again reuses the symbolic factorisation.
    for p in graph.nodes.iter_mut().skip(1) {
        *p *= se3_exp(&Vector6::new(0.001, 0.0, 0.0, 0.0, 0.0, 0.001));
    }
    let second = graph.optimise(&PoseGraphConfig::default()).expect("solves");
    println!("graph_nodes: {n}");
    println!("graph_edges: {edge_count}");
    println!(
        "graph_first_solve_ms: {:.1} ({} iterations, cost {:.3e} -> {:.3e})",
        first.seconds * 1e3,
        first.iterations,
        first.initial_cost,
        first.final_cost
    );
    println!(
        "graph_resolve_ms_cached_symbolic: {:.1} ({} iterations, reused {})",
        second.seconds * 1e3,
        second.iterations,
        second.reused_symbolic
    );
}

/// Median milliseconds of `f` over `repeats` runs. Each result is dropped only after the next run, as a tracker
/// drops the previous frame's data while it works on the next: freed buffers are then reused. (Dropping each result
/// at once lets the allocator return its pages to the system and fault them in again on the next run, which on this
/// virtual machine made the pyramid look 2.6× slower than it is in a run.)
fn median_ms<T>(repeats: usize, mut f: impl FnMut() -> T) -> f64 {
    let mut previous = None;
    let mut times: Vec<f64> = (0..repeats)
        .map(|_| {
            let start = Instant::now();
            let result = std::hint::black_box(f());
            let ms = start.elapsed().as_secs_f64() * 1e3;
            previous = Some(result);
            ms
        })
        .collect();
    drop(previous);
    times.sort_by(f64::total_cmp);
    times[times.len() / 2]
}

/// Per-stage time of the front end on consecutive TUM frames: undistortion, pyramid, ORB, matching, RANSAC and
/// one dense alignment, each the median over frame pairs; on 1 thread (CPU cost) and on the default pool.
fn stages() {
    use matfusion_slam::features::{grey_of, FeatureExtractor, OrbConfig, OrbExtractor};
    use matfusion_slam::icp::{align, IcpConfig};
    use matfusion_slam::keyframe::lift_features;
    use matfusion_slam::matching::{match_mutual, MatchConfig};
    use matfusion_slam::pyramid::{intensity_of, FramePyramid, PyramidConfig};
    use matfusion_slam::ransac::{ransac_rigid, RansacConfig};

    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data/tum_fr1_rpy_head");
    let Ok(dataset) = open_dataset(&dir, &DatasetConfig::default()) else {
        println!("stages: skipped ({} missing)", dir.display());
        return;
    };
    let pairs = 20;
    let map = matfusion_core::frame::UndistortMap::new(&dataset.header().camera);
    let camera = dataset.header().camera.undistorted();
    let (pyramid_config, icp_config) = (PyramidConfig::default(), IcpConfig::default());
    let orb = OrbExtractor::new(&OrbConfig::default());
    let raw: Vec<RgbdFrame> = (0..=pairs).map(|i| dataset.frame(i * 5).expect("frame")).collect();
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().expect("pool");
        pool.install(|| {
            let undistorted: Vec<RgbdFrame> = raw
                .iter()
                .map(|f| RgbdFrame {
                    colour: map.remap_colour(&f.colour),
                    depth: matfusion_core::DepthImage { raw: map.remap_depth(&f.depth.raw), scale: f.depth.scale },
                    camera,
                    ..f.clone()
                })
                .collect();
            let pyramids: Vec<_> = undistorted.iter().map(|f| FramePyramid::new(f, &pyramid_config)).collect();
            let features: Vec<_> = undistorted
                .iter()
                .map(|f| {
                    orb.extract(&grey_of(&intensity_of(&f.colour)), f.colour.width(), f.colour.height()).expect("orb")
                })
                .collect();
            let points: Vec<_> =
                undistorted.iter().zip(&features).map(|(f, k)| lift_features(k, f, &camera, &pyramid_config)).collect();
            let mut times = [0.0f64; 7];
            let mut all: Vec<[f64; 7]> = Vec::new();
            for i in 0..pairs {
                let f = &raw[i + 1];
                times[0] = median_ms(7, || map.remap_colour(&f.colour));
                times[1] = median_ms(7, || map.remap_depth(&f.depth.raw));
                times[2] = median_ms(7, || FramePyramid::new(&undistorted[i + 1], &pyramid_config));
                let u = &undistorted[i + 1];
                times[3] = median_ms(7, || {
                    orb.extract(&grey_of(&intensity_of(&u.colour)), u.colour.width(), u.colour.height())
                });
                let matches = match_mutual(&features[i], &features[i + 1], &MatchConfig::default());
                times[4] = median_ms(7, || match_mutual(&features[i], &features[i + 1], &MatchConfig::default()));
                let (source, target): (Vec<_>, Vec<_>) =
                    matches.iter().filter_map(|m| Some((points[i + 1][m.train]?, points[i][m.query]?))).unzip();
                let fit = ransac_rigid(&source, &target, &RansacConfig::default());
                times[5] = median_ms(7, || ransac_rigid(&source, &target, &RansacConfig::default()));
                let initial = fit.map_or(Pose::identity(), |f| f.target_from_source);
                times[6] = median_ms(7, || align(&pyramids[i], &pyramids[i + 1], &initial, &icp_config));
                all.push(times);
            }
            let names = ["remap_colour", "remap_depth", "pyramid", "orb", "match_mutual", "ransac", "align"];
            for (k, name) in names.iter().enumerate() {
                let mut v: Vec<f64> = all.iter().map(|t| t[k]).collect();
                v.sort_by(f64::total_cmp);
                println!("stages_{threads}t_{name}_ms: {:.3}", v[v.len() / 2]);
            }
        });
    };
    println!("stages_load_average_at_start: {}", load_average());
    println!("stages_match_distances_avx512: {}", matfusion_slam::matching::distances_use_avx512());
    run(1);
    run(rayon::current_num_threads());
}

fn main() {
    // As the `matfusion` tool runs (see `matfusion_core::memory`).
    println!("allocator_keeps_freed_memory: {}", matfusion_core::memory::keep_freed_memory());
    if wanted("stages") {
        stages();
    }
    if wanted("graph") {
        graph();
    }
    if wanted("tum") {
        tum();
    }
    if wanted("synth") {
        synth();
    }
}
