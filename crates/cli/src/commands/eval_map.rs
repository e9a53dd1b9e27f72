//! `matfusion eval-map MAP_DIR DATASET`: the seed's Table III on ground truth — fused labels ray-cast into the
//! labelled keyframes against the single-frame predictions of the same frames, surface error and completeness.

use std::path::PathBuf;

use anyhow::{Context, Result};
use matfusion_core::{Error, Material, NUM_MATERIALS};
use matfusion_eval::{ConfusionMatrix, SegmentationScores};
use matfusion_io::labels::read_label_png;
use matfusion_io::{open_dataset, read_tum_trajectory, DatasetConfig};
use matfusion_map::{read_map, MapEvaluation, ScoredFrame};
use matfusion_synth::sequence::read_scene_config;
use matfusion_synth::{Sequence, TextureLibrary, TextureSearch};

use super::progress_bar;

/// Arguments of `eval-map`.
#[derive(clap::Args)]
pub struct Args {
    /// Folder written by `matfusion map` or `matfusion run` (map.mfmap, trajectory.txt, keyframes.txt).
    pub(crate) map_dir: PathBuf,
    /// The dataset the map was built from, with label images.
    pub(crate) dataset: PathBuf,
    /// A pixel counts as complete when the map's depth is within this of the truth, metres.
    #[arg(long, default_value_t = 0.05, value_parser = super::positive_number::<f32>)]
    pub(crate) tolerance: f32,
}

/// The labelled keyframes of `keyframes.txt` (`index timestamp file`; `-` marks an unlabelled one).
fn read_keyframes(path: &std::path::Path) -> Result<Vec<(usize, PathBuf)>> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    let mut out = Vec::new();
    for (n, line) in text.lines().enumerate() {
        if line.starts_with('#') || line.trim().is_empty() {
            continue;
        }
        let fields: Vec<&str> = line.split_whitespace().collect();
        let index = fields.first().and_then(|f| f.parse::<usize>().ok());
        match (index, fields.get(2), fields.len()) {
            (Some(_), Some(&"-"), 3) => {}
            (Some(i), Some(file), 3) => out.push((i, path.with_file_name(file))),
            _ => return Err(Error::parse(path, n + 1, "expected `index timestamp file`").into()),
        }
    }
    Ok(out)
}

/// Scores the map and prints `key: value` lines.
pub fn run(args: &Args) -> Result<()> {
    let map = read_map(&args.map_dir.join("map.mfmap"))?;
    let poses = read_tum_trajectory(&args.map_dir.join("trajectory.txt"))?;
    let keyframes = read_keyframes(&args.map_dir.join("keyframes.txt"))?;
    anyhow::ensure!(!keyframes.is_empty(), "{}: no labelled keyframes to evaluate", args.map_dir.display());
    let dataset = open_dataset(&args.dataset, &DatasetConfig::default())?;
    anyhow::ensure!(dataset.has_labels(), "{}: no label images", args.dataset.display());
    // A synthetic dataset is re-rendered for clean depth; otherwise the sensor's depth is the reference.
    let scene = args.dataset.join("scene.toml");
    let library = TextureLibrary::load(&TextureSearch::default());
    let synth_config = scene.exists().then(|| read_scene_config(&scene)).transpose()?;
    let sequence = synth_config.as_ref().map(|c| Sequence::new(c, &library)).transpose()?;
    let mut evaluation = MapEvaluation::new(NUM_MATERIALS, args.tolerance);
    let bar = progress_bar(keyframes.len(), "evaluating");
    for (index, prediction_path) in &keyframes {
        bar.inc(1);
        let what = format!("frame {index}");
        let frame = dataset.frame(*index).with_context(|| what.clone())?.undistorted();
        let labels = frame.labels.as_ref().with_context(|| format!("{what}: no label image"))?;
        let pose = poses
            .pose_at(frame.timestamp, 0.05)
            .with_context(|| format!("{what}: not in {}", args.map_dir.join("trajectory.txt").display()))?;
        let prediction = read_label_png(prediction_path)?;
        let depth = match &sequence {
            Some(s) => s.render(*index).view.depth,
            None => frame.depth.to_metres(),
        };
        let scored = ScoredFrame {
            camera: &frame.camera,
            world_from_camera: &pose,
            truth_labels: labels,
            truth_depth: &depth,
            prediction: Some(&prediction),
        };
        evaluation.add_frame(&map, &scored, &what)?;
    }
    bar.finish_and_clear();
    let scores = evaluation.scores();
    print_scores("map", &scores.map);
    if let Some(frame) = &scores.frame {
        print_scores("frame", frame);
    }
    println!("map_mean_confidence: {:.4}", scores.map_mean_confidence);
    println!("map_labelled_accuracy: {:.4}", scores.map_labelled_accuracy);
    println!("surface_error_mean_m: {:.5}", scores.surface_error_mean_m);
    println!("surface_error_median_m: {:.5}", scores.surface_error_median_m);
    println!("completeness: {:.4}", scores.completeness);
    println!("depth_reference: {}", if sequence.is_some() { "clean render" } else { "sensor depth" });
    println!("frames: {}", keyframes.len());
    print_per_class(&scores.map_confusion, scores.frame_confusion.as_ref());
    Ok(())
}

/// `iou_<class>: map M frame F pixels N` for every class of the ground truth: which materials the map gains or
/// loses against the single frames (the mean scores weigh a class of a few hundred pixels as much as the walls).
fn print_per_class(map: &ConfusionMatrix, frame: Option<&ConfusionMatrix>) {
    let frame_iou = frame.map(ConfusionMatrix::per_class_iou);
    for (class, (iou, pixels)) in map.per_class_iou().into_iter().zip(map.truth_totals()).enumerate() {
        let (Some(iou), Some(material)) = (iou, Material::from_label(class as u8)) else { continue };
        let frame = frame_iou.as_ref().and_then(|f| f[class]).map_or(String::new(), |f| format!(" frame {f:.4}"));
        println!("iou_{}: map {iou:.4}{frame} pixels {pixels}", material.minc_name().replace(' ', "_"));
    }
}

fn print_scores(prefix: &str, s: &SegmentationScores) {
    println!("{prefix}_pixel_acc: {:.4}", s.pixel_accuracy);
    println!("{prefix}_mean_acc: {:.4}", s.mean_accuracy);
    println!("{prefix}_mean_iou: {:.4}", s.mean_iou);
    println!("{prefix}_fw_iou: {:.4}", s.frequency_weighted_iou);
}
