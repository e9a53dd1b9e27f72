//! `matfusion map DATASET --out DIR`: builds the semantic map of a dataset from known poses (ground truth or a
//! trajectory file), with material probabilities from the dataset's labels through the simulated segmenter
//! until a trained network is used (`matfusion run`), and writes the map, its mesh and the material areas.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{Context, Result};
use matfusion_core::frame::UndistortMap;
use matfusion_core::{ClassProbabilities, StampedPose, Trajectory, NUM_MATERIALS};
use matfusion_eval::simulated::{simulated_probabilities, SimulatedSegmenterConfig};
use matfusion_io::labels::write_label_png;
use matfusion_io::{open_dataset, read_tum_trajectory, write_tum_trajectory, DatasetConfig};
use matfusion_map::export::write_points;
use matfusion_map::{
    material_areas, regularise, surface_points, write_areas_csv, write_labelled_mesh, write_legend_png, write_map,
    DepthView, MapConfig, MapCrfConfig, MeshColouring, SemanticMap,
};
use matfusion_synth::sequence::write_folder_atomically;

use super::progress_bar;

/// Where material probabilities come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Semantics {
    /// Geometry and colour only.
    None,
    /// The simulated segmenter on the dataset's ground-truth labels (view-dependent errors).
    Simulated,
}

/// Arguments of `map`.
#[derive(clap::Args)]
pub struct Args {
    /// Dataset folder (TUM RGB-D or ICL-NUIM layout, or `matfusion synth` output).
    dataset: PathBuf,
    /// Output folder (must not exist or be empty; written completely or not at all).
    #[arg(long)]
    out: PathBuf,
    /// Camera poses (TUM format); default: the dataset's ground truth.
    #[arg(long)]
    trajectory: Option<PathBuf>,
    /// Map settings (TOML, see `MapConfig`).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Voxel edge in metres (overrides the config).
    #[arg(long)]
    voxel_size: Option<f32>,
    /// Every N-th frame is a keyframe (kept, labelled); the others add geometry only.
    #[arg(long, default_value_t = 5)]
    keyframe_every: usize,
    /// Material probabilities.
    #[arg(long, value_enum, default_value_t = Semantics::None)]
    semantics: Semantics,
    /// Regularise the fused labels with the voxel dense CRF before writing.
    #[arg(long)]
    crf: bool,
    /// Use only the first N frames.
    #[arg(long)]
    max_frames: Option<usize>,
}

/// Builds and writes the map.
pub fn run(args: &Args) -> Result<()> {
    let mut config = match &args.config {
        Some(path) => MapConfig::from_toml_file(path)?,
        None => MapConfig::default(),
    };
    if let Some(v) = args.voxel_size {
        config.voxel_size = v;
    }
    config.validate()?;
    anyhow::ensure!(args.keyframe_every > 0, "--keyframe-every must be at least 1");
    let dataset = open_dataset(&args.dataset, &DatasetConfig::default())?;
    let poses: Trajectory = match &args.trajectory {
        Some(path) => read_tum_trajectory(path)?,
        None => dataset.ground_truth().cloned().with_context(|| {
            format!("{}: no ground truth; give the poses with --trajectory", args.dataset.display())
        })?,
    };
    if args.semantics == Semantics::Simulated && !dataset.has_labels() {
        anyhow::bail!("{}: --semantics simulated needs a dataset with label images", args.dataset.display());
    }
    let frames = args.max_frames.map_or(dataset.len(), |n| n.min(dataset.len()));
    let mut map = SemanticMap::new(config.clone(), NUM_MATERIALS)?;
    let segmenter = SimulatedSegmenterConfig::default();
    let camera = dataset.header().camera;
    let undistort = (!camera.distortion.is_zero()).then(|| UndistortMap::new(&camera));
    let bar = progress_bar(frames, "mapping");
    let mut used_poses = Vec::new();
    let mut keyframe_predictions = Vec::new();
    let (mut without_pose, mut integrate_ms) = (0, Vec::new());
    for i in 0..frames {
        bar.inc(1);
        let frame = dataset.frame(i)?;
        let frame = match &undistort {
            Some(map) => frame.undistorted_with(map),
            None => frame,
        };
        let Some(pose) = poses.pose_at(frame.timestamp, 0.05) else {
            without_pose += 1;
            continue;
        };
        used_poses.push(StampedPose { timestamp: frame.timestamp, world_from_camera: pose });
        let depth = Arc::new(frame.depth.clone());
        let colour = Arc::new(frame.colour.clone());
        let start = Instant::now();
        if i % args.keyframe_every == 0 {
            let probabilities: Option<ClassProbabilities> = match (args.semantics, &frame.labels) {
                (Semantics::Simulated, Some(labels)) => {
                    Some(simulated_probabilities(labels, NUM_MATERIALS, &segmenter, 7000 + i as u64)?)
                }
                _ => None,
            };
            map.integrate_keyframe(i, depth, colour, frame.camera, pose, probabilities.as_ref())
                .with_context(|| format!("frame {i}"))?;
            if let Some(p) = probabilities {
                keyframe_predictions.push((i, frame.timestamp, p.argmax().0));
            }
        } else {
            let view = DepthView { depth: &depth, colour: &colour, camera: &frame.camera, world_from_camera: &pose };
            map.integrate_frame(&view, &format!("frame {i}"))?;
        }
        integrate_ms.push(start.elapsed().as_secs_f64() * 1e3);
    }
    bar.finish_and_clear();
    anyhow::ensure!(!used_poses.is_empty(), "{}: no frame has a pose", args.dataset.display());
    let crf_voxels = if args.crf { Some(regularise(&mut map, &MapCrfConfig::default())?) } else { None };
    let mesh = map.mesh();
    let points = surface_points(map.grid(), config.voxel_size, config.truncation());
    let areas = material_areas(&mesh);
    write_folder_atomically(&args.out, |dir| {
        write_map(&dir.join("map.mfmap"), &map)?;
        write_points(&dir.join("map.ply"), &points)?;
        write_labelled_mesh(&dir.join("mesh.ply"), &mesh, MeshColouring::Appearance)?;
        write_labelled_mesh(&dir.join("mesh_materials.ply"), &mesh, MeshColouring::Material)?;
        write_areas_csv(&dir.join("materials.csv"), &areas)?;
        write_legend_png(&dir.join("legend.png"))?;
        write_tum_trajectory(&dir.join("trajectory.txt"), &used_poses)?;
        write_predictions(dir, &keyframe_predictions)?;
        let text = toml::to_string(&config).map_err(|e| matfusion_core::Error::Invalid(e.to_string()))?;
        matfusion_io::atomic::write_atomic(&dir.join("config.toml"), |w| std::io::Write::write_all(w, text.as_bytes()))
    })?;
    integrate_ms.sort_by(f64::total_cmp);
    println!("frames: {frames}");
    println!("frames_without_pose: {without_pose}");
    println!("keyframes: {}", map.keyframes().len());
    println!("labelled_keyframes: {}", keyframe_predictions.len());
    println!("blocks: {}", map.grid().len());
    println!("grid_mb: {:.1}", map.grid_bytes() as f64 / 1e6);
    println!("integrate_ms_median: {:.2}", integrate_ms[integrate_ms.len() / 2]);
    println!("mesh_triangles: {}", mesh.triangles.len());
    println!("surface_area_m2: {:.3}", mesh.area());
    if let Some(n) = crf_voxels {
        println!("crf_voxels: {n}");
    }
    println!("out: {}", args.out.display());
    Ok(())
}

/// Keyframe predictions as label PNGs, listed in `keyframes.txt` (`index timestamp file`), for `eval-map`'s
/// single-frame scores.
fn write_predictions(
    dir: &Path,
    predictions: &[(usize, f64, matfusion_core::Image<u8>)],
) -> matfusion_core::Result<()> {
    std::fs::create_dir_all(dir.join("predictions"))
        .map_err(|e| matfusion_core::Error::io(dir.join("predictions"), e))?;
    let mut list = String::from("# keyframe index, timestamp, predicted labels (u8 class, 255 = unknown)\n");
    for (i, t, labels) in predictions {
        let name = format!("predictions/{i:06}.png");
        write_label_png(&dir.join(&name), labels)?;
        list.push_str(&format!("{i} {t:.6} {name}\n"));
    }
    matfusion_io::atomic::write_atomic(&dir.join("keyframes.txt"), |w| std::io::Write::write_all(w, list.as_bytes()))
}
