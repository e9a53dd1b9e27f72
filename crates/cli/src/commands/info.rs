//! `matfusion info DATASET`.

use anyhow::Result;
use matfusion_core::material::NUM_MATERIALS;
use matfusion_core::Material;

/// Arguments of `info`.
#[derive(clap::Args)]
pub struct Args {
    /// The dataset.
    #[command(flatten)]
    input: super::DatasetArgs,
    /// Frames whose depth is decoded to measure validity, spread evenly over the sequence (0: all).
    #[arg(long, default_value_t = 30)]
    depth_samples: usize,
}

/// Prints a description of the dataset.
pub fn run(args: &Args) -> Result<()> {
    let dataset = args.input.open()?;
    let n = dataset.len();
    let samples = if args.depth_samples == 0 { n } else { args.depth_samples.min(n) };
    let mut valid_sum = 0.0;
    let mut median_sum = 0.0;
    let mut medians = 0usize;
    let mut classes = [0u64; NUM_MATERIALS + 1];
    for k in 0..samples {
        let index = if samples <= 1 { 0 } else { k * (n - 1) / (samples - 1) };
        let frame = dataset.frame(index)?;
        valid_sum += frame.depth.valid_fraction();
        if let Some(m) = frame.depth.median_raw() {
            median_sum += m as f64 / frame.depth.scale as f64;
            medians += 1;
        }
        if let Some(labels) = &frame.labels {
            for &l in labels.data() {
                classes[(l as usize).min(NUM_MATERIALS)] += 1;
            }
        }
    }
    let (listed_colour, listed_depth) = dataset.listed_images();
    let c = dataset.camera();
    let d = c.distortion;
    let duration = if n > 1 { dataset.timestamp(n - 1) - dataset.timestamp(0) } else { 0.0 };
    println!("dataset: {}", dataset.root().display());
    println!("frames: {n}");
    println!("colour_images: {listed_colour}");
    println!("depth_images: {listed_depth}");
    println!("associated_pairs: {n}");
    println!("duration_s: {duration:.3}");
    println!("fps: {:.2}", if duration > 0.0 { (n - 1) as f64 / duration } else { 0.0 });
    println!("resolution: {}x{}", c.width, c.height);
    println!("intrinsics: fx={} fy={} cx={} cy={}", c.fx, c.fy, c.cx, c.cy);
    println!("distortion: k1={} k2={} p1={} p2={} k3={}", d.k1, d.k2, d.p1, d.p2, d.k3);
    println!("intrinsics_source: {}", dataset.intrinsics_source());
    println!("depth_scale: {}", dataset.depth_scale());
    println!("depth_valid_fraction: {:.4}", valid_sum / samples.max(1) as f64);
    println!("depth_median_m: {:.3}", if medians > 0 { median_sum / medians as f64 } else { 0.0 });
    println!("depth_frames_sampled: {samples}");
    match dataset.ground_truth() {
        Some(gt) => {
            let covered = (0..n).filter(|&i| gt.pose_at(dataset.timestamp(i), 0.1).is_some()).count();
            println!("ground_truth: yes");
            println!("ground_truth_poses: {}", gt.len());
            println!("frames_with_ground_truth: {covered}");
        }
        None => println!("ground_truth: no"),
    }
    println!("labels: {}", if dataset.has_labels() { "yes" } else { "no" });
    let labelled: u64 = classes.iter().sum();
    if labelled > 0 {
        // Class histogram over the sampled frames, fractions of labelled pixels.
        println!("classes_present: {}", classes[..NUM_MATERIALS].iter().filter(|&&c| c > 0).count());
        for (i, count) in classes.iter().enumerate() {
            let name = Material::ALL.get(i).map_or("unknown", |m| m.minc_name());
            println!("class_fraction_{name}: {:.5}", *count as f64 / labelled as f64);
        }
    }
    Ok(())
}
