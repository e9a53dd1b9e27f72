//! `matfusion eval-seg --pred DIR --gt DIR`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use matfusion_core::material::NUM_MATERIALS;
use matfusion_eval::ConfusionMatrix;
use matfusion_io::labels::read_label_png;

/// Arguments of `eval-seg`.
#[derive(clap::Args)]
pub struct Args {
    /// Folder of predicted label PNGs (8-bit, class index per pixel).
    #[arg(long)]
    pred: PathBuf,
    /// Folder of ground-truth label PNGs with the same file names (255 = ignore).
    #[arg(long)]
    gt: PathBuf,
    /// Write the row-normalised confusion matrix as a PNG here.
    #[arg(long)]
    confusion: Option<PathBuf>,
    /// Number of classes (23 for MINC).
    #[arg(long, default_value_t = NUM_MATERIALS)]
    classes: usize,
}

fn png_files(dir: &Path) -> Result<BTreeMap<String, PathBuf>> {
    let entries = std::fs::read_dir(dir).with_context(|| format!("{}: cannot read folder", dir.display()))?;
    let mut files = BTreeMap::new();
    for entry in entries {
        let path = entry.with_context(|| format!("{}: cannot read folder", dir.display()))?.path();
        if path.extension().is_some_and(|e| e.eq_ignore_ascii_case("png")) {
            if let Some(name) = path.file_name() {
                files.insert(name.to_string_lossy().into_owned(), path);
            }
        }
    }
    Ok(files)
}

/// Prints the four scores over all ground-truth images.
pub fn run(args: &Args) -> Result<()> {
    if args.classes == 0 || args.classes > 255 {
        bail!("--classes must be 1..=255, is {}", args.classes);
    }
    let truth = png_files(&args.gt)?;
    if truth.is_empty() {
        bail!("{}: no ground-truth label PNGs", args.gt.display());
    }
    let predictions = png_files(&args.pred)?;
    let mut matrix = ConfusionMatrix::new(args.classes);
    for (name, gt_path) in &truth {
        let Some(pred_path) = predictions.get(name) else {
            bail!("{}: no prediction for ground truth {}", args.pred.join(name).display(), gt_path.display());
        };
        let gt = read_label_png(gt_path)?;
        let pred = read_label_png(pred_path)?;
        matrix.add_images(&pred, &gt).with_context(|| pred_path.display().to_string())?;
    }
    let s = matrix.scores();
    // Write the optional output before printing, so a failure prints nothing half-finished.
    if let Some(path) = &args.confusion {
        matrix.write_png(path, 16)?;
    }
    println!("pixel_acc: {:.6}", s.pixel_accuracy);
    println!("mean_acc: {:.6}", s.mean_accuracy);
    println!("mean_iou: {:.6}", s.mean_iou);
    println!("fw_iou: {:.6}", s.frequency_weighted_iou);
    println!("pixels: {}", s.pixels);
    println!("images: {}", truth.len());
    let unmatched = predictions.keys().filter(|k| !truth.contains_key(*k)).count();
    if unmatched > 0 {
        println!("predictions_without_ground_truth: {unmatched}");
    }
    // Labels beyond --classes usually mean the wrong class count: such ground truth is not scored and such
    // predictions are scored as wrong, as before, but now said.
    let (unscored, non_class) = (matrix.unscored_truth(), matrix.non_class_predictions());
    if unscored > 0 {
        println!("truth_pixels_not_a_class: {unscored}");
        eprintln!("warning: {unscored} ground-truth pixels have labels of {} or more (not 255) and were not scored: is --classes {} right?", args.classes, args.classes);
    }
    if non_class > 0 {
        println!("predicted_pixels_not_a_class: {non_class}");
        eprintln!(
            "warning: {non_class} predicted pixels have labels of {} or more and were scored as wrong",
            args.classes
        );
    }
    Ok(())
}
