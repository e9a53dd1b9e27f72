//! `matfusion map DATASET --out DIR`: builds the semantic map of a dataset from known poses (ground truth or a
//! trajectory file), with material probabilities from the dataset's labels through the simulated segmenter
//! until a trained network is used (`matfusion run`), and writes the map, its mesh and the material areas.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use anyhow::{Context, Result};
use matfusion_core::frame::UndistortMap;
use matfusion_core::{ClassProbabilities, StampedPose, Trajectory, NUM_MATERIALS};
use matfusion_eval::simulated::{simulated_probabilities, SimulatedSegmenterConfig};
use matfusion_io::atomic::{check_output_folder, write_folder_atomically};
use matfusion_io::{read_tum_trajectory, write_tum_trajectory};
use matfusion_map::{
    regularise, write_keyframes, write_map_folder, DepthView, KeyframeRecord, MapConfig, MapCrfConfig, SemanticMap,
};

use matfusion_pipeline::Segmenter;

use super::segment::ModelArgs;
use super::{progress_bar, LabelSource};

/// Arguments of `map`.
#[derive(clap::Args)]
pub struct Args {
    /// The dataset.
    #[command(flatten)]
    input: super::DatasetArgs,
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
    #[arg(long, value_enum, default_value_t = LabelSource::None)]
    semantics: LabelSource,
    /// The network (with `--semantics network`).
    #[command(flatten)]
    model: ModelArgs,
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
    args.model.check_device_used(args.semantics, "--semantics")?;
    check_output_folder(&args.out)?;
    let dataset = args.input.open()?;
    let poses: Trajectory = match &args.trajectory {
        Some(path) => read_tum_trajectory(path)?,
        None => dataset.ground_truth().cloned().with_context(|| {
            format!("{}: no ground truth; give the poses with --trajectory", args.input.dataset.display())
        })?,
    };
    if args.semantics == LabelSource::Simulated && !dataset.has_labels() {
        anyhow::bail!("{}: --semantics simulated needs a dataset with label images", args.input.dataset.display());
    }
    let frames = args.max_frames.map_or(dataset.len(), |n| n.min(dataset.len()));
    let mut map = SemanticMap::new(config.clone(), NUM_MATERIALS)?;
    let segmenter = SimulatedSegmenterConfig::default();
    let mut network = match args.semantics {
        LabelSource::Network => Some(args.model.segmenter()?),
        _ => None,
    };
    let camera = dataset.header().camera;
    let undistort = (!camera.distortion.is_zero()).then(|| UndistortMap::new(&camera));
    let bar = progress_bar(frames, "mapping");
    let mut used_poses = Vec::new();
    let mut keyframes = Vec::new();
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
                (LabelSource::Simulated, Some(labels)) => {
                    Some(simulated_probabilities(labels, NUM_MATERIALS, &segmenter, 7000 + i as u64)?)
                }
                (LabelSource::Network, _) => match network.as_mut() {
                    Some(net) => Some(net.segment(&frame)?),
                    None => None,
                },
                _ => None,
            };
            map.integrate_keyframe(i, depth, colour, frame.camera, pose, probabilities.as_ref())
                .with_context(|| format!("frame {i}"))?;
            let prediction = probabilities.map(|p| p.argmax().0);
            keyframes.push(KeyframeRecord { index: i, timestamp: frame.timestamp, prediction });
        } else {
            let view = DepthView { depth: &depth, colour: &colour, camera: &frame.camera, world_from_camera: &pose };
            map.integrate_frame(&view, &format!("frame {i}"))?;
        }
        integrate_ms.push(start.elapsed().as_secs_f64() * 1e3);
    }
    bar.finish_and_clear();
    anyhow::ensure!(!used_poses.is_empty(), "{}: no frame has a pose", args.input.dataset.display());
    let crf_voxels = if args.crf { Some(regularise(&mut map, &MapCrfConfig::default())?) } else { None };
    let written = write_folder_atomically(&args.out, |dir| {
        let written = write_map_folder(dir, &map)?;
        write_tum_trajectory(&dir.join("trajectory.txt"), &used_poses)?;
        write_keyframes(dir, &keyframes)?;
        let text = toml::to_string(&config).map_err(|e| matfusion_core::Error::Invalid(e.to_string()))?;
        matfusion_io::atomic::write_atomic(&dir.join("config.toml"), |w| {
            std::io::Write::write_all(w, text.as_bytes())
        })?;
        Ok(written)
    })?;
    integrate_ms.sort_by(f64::total_cmp);
    println!("frames: {frames}");
    println!("frames_without_pose: {without_pose}");
    println!("keyframes: {}", map.keyframes().len());
    println!("labelled_keyframes: {}", keyframes.iter().filter(|k| k.prediction.is_some()).count());
    println!("blocks: {}", map.grid().len());
    println!("grid_mb: {:.1}", map.grid_bytes() as f64 / 1e6);
    println!("integrate_ms_median: {:.2}", integrate_ms[integrate_ms.len() / 2]);
    println!("mesh_triangles: {}", written.triangles);
    println!("surface_area_m2: {:.3}", written.surface_area_m2);
    if let Some(n) = crf_voxels {
        println!("crf_voxels: {n}");
    }
    println!("out: {}", args.out.display());
    Ok(())
}
