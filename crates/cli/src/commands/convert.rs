//! `matfusion convert DATASET --out FILE.mcap|FILE.bag`: any dataset (TUM/ICL folder, `matfusion synth` output, a
//! recording) written as a ROS 2 MCAP or ROS 1 bag, with TUM's topic names and ground truth on `/tf`.

use std::path::PathBuf;

use anyhow::Result;
use matfusion_io::write_recording;

use super::{progress_bar, DatasetArgs};

/// Arguments of `convert`.
#[derive(clap::Args)]
pub struct Args {
    /// The dataset to convert.
    #[command(flatten)]
    input: DatasetArgs,
    /// The recording to write: `.mcap` (ROS 2, CDR, zstd chunks) or `.bag` (ROS 1).
    #[arg(long)]
    out: PathBuf,
    /// Write only the first N frames.
    #[arg(long)]
    max_frames: Option<usize>,
}

/// Writes the recording and prints what it holds.
pub fn run(args: &Args) -> Result<()> {
    let dataset = args.input.open()?;
    let frames = args.max_frames.unwrap_or(usize::MAX).min(dataset.len());
    let bar = progress_bar(frames, "convert");
    let written = write_recording(dataset.as_ref(), &args.out, frames, |_| bar.inc(1))?;
    bar.finish_and_clear();
    println!("recording: {}", args.out.display());
    println!("frames: {written}");
    println!(
        "topics: {} {} {} {}",
        matfusion_io::bag::COLOUR_TOPIC,
        matfusion_io::bag::DEPTH_TOPIC,
        matfusion_io::bag::CAMERA_INFO_TOPIC,
        matfusion_io::bag::TF_TOPIC
    );
    println!("ground_truth: {}", if dataset.ground_truth().is_some() { "yes" } else { "no" });
    Ok(())
}
