//! Map figures. `cargo bench -p matfusion-map --bench map` prints `key: value` lines.
//! - `tsdf`: integration ms/frame and memory at 640×480 on TUM fr1/rpy head with ground-truth poses, 1/2/4 cm voxels,
//!   1 and 2 threads, side by side with Open3D's TSDF integration on the same frames and poses (same run).
//! - `keyframes`: keyframe integration and re-integration with material fusion on TUM frames, ms per keyframe for
//!   320×240 and 640×480 class probabilities and without them.
//! - `fusion`: 3D vs 2D material scores on unseen synthetic rooms with the simulated segmenter: plain vs calibrated
//!   Bayes (floor only, and tempered with α = 0.5), full vs quantised storage, with and without the voxel CRF.
//!
//! `MAP_BENCH=tsdf,keyframes,fusion` picks parts; `MAP_BENCH_VOXELS=0.01,0.02,0.04` the voxel sizes; `MAP_BENCH_PEER=0` skips Open3D; `MAP_BENCH_FRAMES` (default 150) and
//! `MAP_BENCH_SEEDS` (default 8101,8102) set the synthetic runs.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Arc;
use std::time::Instant;

use matfusion_core::{ClassProbabilities, Image, PinholeCamera, Pose, NUM_MATERIALS};
use matfusion_eval::simulated::{simulated_probabilities, SimulatedSegmenterConfig};
use matfusion_io::{open_dataset, DatasetConfig};
use matfusion_map::{
    regularise, DepthView, FusionRule, MapConfig, MapCrfConfig, MapEvaluation, MapScores, ScoredFrame, SemanticMap,
    SemanticStorage,
};
use matfusion_synth::{Preset, Sequence, SynthConfig, TextureLibrary, TextureSearch};

fn wanted(part: &str) -> bool {
    std::env::var("MAP_BENCH").map_or(true, |v| v.split(',').any(|p| p == part))
}

fn load_average() -> String {
    std::fs::read_to_string("/proc/loadavg").map_or("?".into(), |s| s.split_whitespace().next().unwrap_or("?").into())
}

fn shared() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared")
}

struct Frame {
    depth: matfusion_core::DepthImage,
    colour: Image<u8>,
    pose: Pose,
}

/// Open3D's TSDF on the same folder and poses: key → value of its output.
fn open3d(dir: &Path, voxel: f32, backend: &str, threads: usize) -> Option<Vec<(String, String)>> {
    if std::env::var("MAP_BENCH_PEER").is_ok_and(|v| v == "0") {
        return None;
    }
    let venv = std::env::var("BENCH_VENV")
        .map(PathBuf::from)
        .unwrap_or_else(|_| PathBuf::from(std::env::var("HOME").unwrap_or_default()).join(".cache/matfusion-bench"));
    // open3d 0.20.0's legacy ScalableTSDFVolume returns empty meshes: the legacy backend runs in 0.19.0's venv.
    let python = venv.join(if backend == "legacy" { "venv_o3d019/bin/python" } else { "venv/bin/python" });
    let out = std::env::temp_dir().join(format!("matfusion-o3d-tsdf-{}.ply", std::process::id()));
    let run = Command::new(python)
        .arg(shared().join("bench/o3d_tsdf.py"))
        .arg(dir)
        .arg(dir.join("groundtruth.txt"))
        .arg("--out")
        .arg(&out)
        .args(["--voxel", &voxel.to_string(), "--backend", backend, "--threads", &threads.to_string()])
        .output()
        .ok()?;
    let text = String::from_utf8_lossy(&run.stdout);
    let pairs: Vec<(String, String)> =
        text.lines().filter_map(|l| l.split_once(": ").map(|(k, v)| (k.to_string(), v.trim().to_string()))).collect();
    pairs.iter().any(|(k, _)| k == "integrate_ms_per_frame").then_some(pairs)
}

/// The undistorted frames of TUM fr1/rpy head with ground-truth poses, and their camera.
fn tum_frames(dir: &Path) -> (Vec<Frame>, PinholeCamera) {
    let dataset = open_dataset(dir, &DatasetConfig::default()).expect("fr1/rpy head opens");
    let mut frames = Vec::new();
    let mut camera = PinholeCamera::new(1, 1, 1.0, 1.0, 0.0, 0.0);
    let undistort = matfusion_core::frame::UndistortMap::new(&dataset.header().camera);
    for i in 0..dataset.len() {
        let f = dataset.frame(i).expect("frame reads").undistorted_with(&undistort);
        let Some(pose) = f.ground_truth else { continue };
        camera = f.camera;
        frames.push(Frame { depth: f.depth, colour: f.colour, pose });
    }
    (frames, camera)
}

/// Keyframe integration with material fusion and its re-integration after a pose correction, as `matfusion run`
/// does them: every 6th TUM frame (40 keyframes) with class probabilities of a network's output size (softmax of
/// random logits), ms per keyframe; the same without probabilities.
fn keyframes() {
    let (frames, camera) = tum_frames(&shared().join("data/tum_fr1_rpy_head"));
    let frames: Vec<&Frame> = frames.iter().step_by(6).collect();
    let shift = Pose::from_parts(nalgebra::Translation3::new(0.02, 0.0, 0.0), nalgebra::UnitQuaternion::identity());
    for (pw, ph) in [(0, 0), (320u32, 240u32), (640, 480)] {
        let probabilities: Vec<Option<ClassProbabilities>> = (0..frames.len())
            .map(|k| {
                (pw > 0).then(|| {
                    let logits = matfusion_crf::testing::uniform_f32(k as u64 + 1, NUM_MATERIALS * (pw * ph) as usize)
                        .iter()
                        .map(|v| 6.0 * v)
                        .collect::<Vec<f32>>();
                    ClassProbabilities::from_logits(pw, ph, NUM_MATERIALS, &logits).expect("probabilities")
                })
            })
            .collect();
        let mut map = SemanticMap::new(MapConfig::default(), NUM_MATERIALS).expect("map");
        let start = Instant::now();
        for (k, (f, p)) in frames.iter().zip(&probabilities).enumerate() {
            let (depth, colour) = (Arc::new(f.depth.clone()), Arc::new(f.colour.clone()));
            map.integrate_keyframe(k, depth, colour, camera, f.pose, p.as_ref()).expect("keyframe");
        }
        let integrate_ms = start.elapsed().as_secs_f64() * 1e3 / frames.len() as f64;
        let start = Instant::now();
        let moved = map.update_poses(|k| Some(shift * frames[k].pose)).expect("corrected").reintegrated;
        let reintegrate_ms = start.elapsed().as_secs_f64() * 1e3 / moved.max(1) as f64;
        let key = if pw == 0 { "keyframes_unlabelled".to_string() } else { format!("keyframes_{pw}x{ph}") };
        println!("{key}_integrate_ms: {integrate_ms:.1}");
        println!("{key}_reintegrate_ms: {reintegrate_ms:.1} ({moved} keyframes moved)");
    }
}

fn tsdf() {
    let dir = shared().join("data/tum_fr1_rpy_head");
    let (frames, camera) = tum_frames(&dir);
    println!("tsdf_frames: {} ({}x{}, ground-truth poses, undistorted)", frames.len(), camera.width, camera.height);
    println!("tsdf_load_average_start: {}", load_average());
    let voxels: Vec<f32> = std::env::var("MAP_BENCH_VOXELS")
        .unwrap_or_else(|_| "0.01,0.02,0.04".into())
        .split(',')
        .filter_map(|v| v.parse().ok())
        .collect();
    for voxel in voxels {
        for threads in [1usize, 2] {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().expect("pool");
            let config = MapConfig { voxel_size: voxel, ..MapConfig::default() };
            let mut map = SemanticMap::new(config, NUM_MATERIALS).expect("map");
            let mut ms = Vec::new();
            let (mut band_blocks, mut updated) = (0, 0);
            pool.install(|| {
                for (i, f) in frames.iter().enumerate() {
                    let view =
                        DepthView { depth: &f.depth, colour: &f.colour, camera: &camera, world_from_camera: &f.pose };
                    let start = Instant::now();
                    let stats = map.integrate_frame(&view, &format!("frame {i}")).expect("integrates");
                    band_blocks += stats.blocks;
                    if std::env::var("MAP_BENCH_TRACE").is_ok() {
                        eprintln!(
                            "trace {i} {:.2} ms allocated {} blocks {}",
                            start.elapsed().as_secs_f64() * 1e3,
                            stats.allocated,
                            stats.blocks
                        );
                    }
                    updated += stats.voxels_updated;
                    ms.push(start.elapsed().as_secs_f64() * 1e3);
                }
            });
            let mean = ms.iter().sum::<f64>() / ms.len() as f64;
            ms.sort_by(f64::total_cmp);
            let key = format!("tsdf_ours_{}cm_{threads}t", (voxel * 100.0).round());
            println!("{key}_ms_per_frame_median: {:.2}", ms[ms.len() / 2]);
            println!("{key}_ms_per_frame_mean: {mean:.2}");
            if threads == 2 {
                let blocks = map.grid().len();
                println!("{key}_blocks: {blocks} ({} voxels)", blocks * 512);
                let n = frames.len();
                println!("{key}_per_frame: {} band blocks, {} voxels updated", band_blocks / n, updated / n);
                println!("{key}_grid_mb: {:.1}", map.grid_bytes() as f64 / 1e6);
                let mesh = map.mesh();
                println!("{key}_mesh_triangles: {}", mesh.triangles.len());
            }
        }
        for (backend, threads) in [("tensor", 1), ("tensor", 2), ("legacy", 1)] {
            let key = format!("tsdf_open3d_{backend}_{}cm_{threads}t", (voxel * 100.0).round());
            match open3d(&dir, voxel, backend, threads) {
                Some(pairs) => {
                    for (k, v) in pairs {
                        if [
                            "integrate_ms_per_frame",
                            "active_voxel_data_mb",
                            "allocated_voxels",
                            "peak_rss_mb",
                            "mesh_triangles",
                            "open3d_version",
                        ]
                        .contains(&k.as_str())
                        {
                            println!("{key}_{k}: {v}");
                        }
                    }
                }
                None => println!("{key}: not run (no bench venv with open3d, or MAP_BENCH_PEER=0)"),
            }
        }
    }
    println!("tsdf_load_average_end: {}", load_average());
}

/// One synthetic run's keyframes: rendered frames and simulated predictions.
fn fusion_run(seed: u64, preset: Preset, frames: usize) {
    let library = TextureLibrary::load(&TextureSearch::default());
    let config = SynthConfig { preset, seed, frames, width: 640, height: 480, ..Default::default() };
    let sequence = Sequence::new(&config, &library).expect("sequence");
    let camera = *sequence.camera();
    let keyframes: Vec<_> = (0..frames).step_by(5).map(|i| (i, sequence.render(i))).collect();
    let segmenter = SimulatedSegmenterConfig::default();
    let predictions: Vec<_> = keyframes
        .iter()
        .map(|(i, f)| {
            simulated_probabilities(&f.labels, NUM_MATERIALS, &segmenter, seed * 1000 + *i as u64).expect("p")
        })
        .collect();
    let score = |map: &SemanticMap| -> MapScores {
        let mut evaluation = MapEvaluation::new(NUM_MATERIALS, 0.05);
        for ((i, f), p) in keyframes.iter().zip(&predictions) {
            let labels = p.argmax().0;
            evaluation
                .add_frame(
                    map,
                    &ScoredFrame {
                        camera: &camera,
                        world_from_camera: &f.world_from_camera,
                        truth_labels: &f.labels,
                        truth_depth: &f.view.depth,
                        prediction: Some(&labels),
                    },
                    &format!("frame {i}"),
                )
                .expect("scores");
        }
        evaluation.scores()
    };
    let prefix = format!("fusion_{}_s{seed}", preset.name());
    let mut printed_frame = false;
    for (name, rule, exponent, storage) in [
        ("plain", FusionRule::Plain, 1.0, SemanticStorage::Full),
        ("calibrated", FusionRule::Calibrated, 1.0, SemanticStorage::Full),
        ("calibrated_alpha0.5", FusionRule::Calibrated, 0.5, SemanticStorage::Full),
        ("calibrated_quantised", FusionRule::Calibrated, 1.0, SemanticStorage::Quantised),
    ] {
        let mut map_config = MapConfig { voxel_size: 0.01, ..MapConfig::default() };
        map_config.fusion.rule = rule;
        map_config.fusion.exponent = exponent;
        map_config.fusion.storage = storage;
        let mut map = SemanticMap::new(map_config, NUM_MATERIALS).expect("map");
        let mut fuse_ms = 0.0;
        for ((i, f), p) in keyframes.iter().zip(&predictions) {
            let depth = Arc::new(matfusion_core::DepthImage::new(f.depth.clone(), 5000.0).expect("depth"));
            let start = Instant::now();
            map.integrate_keyframe(*i, depth, Arc::new(f.colour.clone()), camera, f.world_from_camera, Some(p))
                .expect("kf");
            fuse_ms += start.elapsed().as_secs_f64() * 1e3;
        }
        let s = score(&map);
        if !printed_frame {
            let fr = s.frame.expect("frame scores");
            println!(
                "{prefix}_frame: pixel_acc {:.4} mean_acc {:.4} mean_iou {:.4} fw_iou {:.4}",
                fr.pixel_accuracy, fr.mean_accuracy, fr.mean_iou, fr.frequency_weighted_iou
            );
            println!("{prefix}_keyframes: {} of {frames} frames", keyframes.len());
            println!(
                "{prefix}_surface_error_mean_m: {:.5} median {:.5} completeness {:.4}",
                s.surface_error_mean_m, s.surface_error_median_m, s.completeness
            );
            printed_frame = true;
        }
        let m = &s.map;
        println!(
            "{prefix}_map_{name}: pixel_acc {:.4} mean_acc {:.4} mean_iou {:.4} fw_iou {:.4}",
            m.pixel_accuracy, m.mean_accuracy, m.mean_iou, m.frequency_weighted_iou
        );
        println!(
            "{prefix}_map_{name}_confidence: mean {:.4} vs accuracy {:.4} on pixels with a map label",
            s.map_mean_confidence, s.map_labelled_accuracy
        );
        println!(
            "{prefix}_map_{name}_ms_per_keyframe (TSDF + material fusion): {:.1} grid_mb {:.1}",
            fuse_ms / keyframes.len() as f64,
            map.grid_bytes() as f64 / 1e6
        );
        if name == "calibrated" {
            let start = Instant::now();
            let voxels = regularise(&mut map, &MapCrfConfig::default()).expect("crf");
            let crf_s = start.elapsed().as_secs_f64();
            let m = score(&map).map;
            println!("{prefix}_map_calibrated_crf: pixel_acc {:.4} mean_acc {:.4} mean_iou {:.4} fw_iou {:.4} ({voxels} voxels, {crf_s:.1} s)", m.pixel_accuracy, m.mean_accuracy, m.mean_iou, m.frequency_weighted_iou);
        }
    }
}

fn main() {
    // As the `matfusion` tool runs (see `matfusion_core::memory`).
    println!("allocator_keeps_freed_memory: {}", matfusion_core::memory::keep_freed_memory());
    if std::env::args().any(|a| a == "--list") {
        return;
    }
    if wanted("tsdf") {
        tsdf();
    }
    if wanted("keyframes") {
        keyframes();
    }
    if wanted("fusion") {
        let frames = std::env::var("MAP_BENCH_FRAMES").ok().and_then(|v| v.parse().ok()).unwrap_or(150);
        let seeds: Vec<u64> = std::env::var("MAP_BENCH_SEEDS")
            .unwrap_or_else(|_| "8101,8102".into())
            .split(',')
            .filter_map(|s| s.parse().ok())
            .collect();
        println!("fusion_load_average_start: {}", load_average());
        for (k, &seed) in seeds.iter().enumerate() {
            let preset = if k % 2 == 0 { Preset::Office } else { Preset::Kitchen };
            fusion_run(seed, preset, frames);
        }
        println!("fusion_load_average_end: {}", load_average());
    }
}
