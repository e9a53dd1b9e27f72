//! `matfusion`: RGB-D SLAM, material segmentation and semantic 3D mapping from the command line.

mod commands;

use std::process::ExitCode;

use clap::{Parser, Subcommand};

/// Exit code for any failure caused by the input (missing or malformed files, bad arguments).
const EXIT_BAD_INPUT: u8 = 2;

#[derive(Parser)]
#[command(name = "matfusion", version, about = "Camera trajectory, dense 3D map and surface materials from RGB-D")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// The built-in default: render a synthetic office, run the whole system with the shipped model, print scores.
    Demo(commands::demo::Args),
    /// Describe an RGB-D dataset (TUM or ICL-NUIM folder, MCAP or ROS 1 bag): frames, intrinsics, depth, ground truth.
    Info(commands::info::Args),
    /// Trajectory error of an estimate against ground truth (both TUM format): ATE RMSE and RPE, as evo computes them.
    EvalTraj(commands::eval_traj::Args),
    /// Segmentation scores of predicted label PNGs against ground-truth label PNGs matched by file name.
    EvalSeg(commands::eval_seg::Args),
    /// RGB-D SLAM over a dataset folder: TUM trajectory out, ATE/RPE printed when the dataset has ground truth.
    Slam(commands::slam::Args),
    /// Run the whole system on a dataset: SLAM, keyframe segmentation, semantic 3D map; all outputs in one folder.
    Run(commands::run::Args),
    /// Build the semantic 3D map of a dataset from known poses (TSDF + per-voxel Bayesian material fusion).
    Map(commands::map::Args),
    /// Score a map against a labelled dataset: ray-cast labels vs single frames, surface error, completeness.
    EvalMap(commands::eval_map::Args),
    /// Dense-CRF mean-field inference on one image (pydensecrf conventions: unary (L, H, W) = −log p, labels (H, W)).
    Crf(commands::crf::Args),
    /// Material segmentation of colour images: label PNG, colour overlay (and probabilities) per image.
    Segment(commands::segment::SegmentArgs),
    /// Material of each image's centre (MINC-2500 patch protocol): `path: class probability`.
    Classify(commands::segment::ClassifyArgs),
    /// Import published backbone weights (EfficientNet-Lite0 `.pth`) into a matfusion model file.
    ImportWeights(commands::import_weights::Args),
    /// Train a material segmentation model (FCN stages, then CRF-RNN end to end) with checkpoints and resume.
    Train(commands::train::Args),
    /// Write a dataset as a ROS 2 MCAP or ROS 1 bag recording (colour, depth, camera info, ground truth on /tf).
    Convert(commands::convert::Args),
    /// Render a synthetic indoor sequence (TUM folder with material labels), or MINC-style training patches.
    Synth(commands::synth::Args),
}

fn main() -> ExitCode {
    matfusion_core::memory::keep_freed_memory();
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_env("MATFUSION_LOG").unwrap_or_else(|_| "warn".into()))
        .with_writer(std::io::stderr)
        // Colour codes only for a terminal: redirected into a log, they are noise.
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
    let cli = match Cli::try_parse() {
        Ok(cli) => cli,
        Err(e) => {
            let code = if e.use_stderr() { EXIT_BAD_INPUT } else { 0 };
            let _ = e.print();
            return ExitCode::from(code);
        }
    };
    let result = match cli.command {
        Command::Demo(args) => commands::demo::run(&args),
        Command::Info(args) => commands::info::run(&args),
        Command::EvalTraj(args) => commands::eval_traj::run(&args),
        Command::EvalSeg(args) => commands::eval_seg::run(&args),
        Command::Segment(args) => commands::segment::segment(&args),
        Command::Classify(args) => commands::segment::classify(&args),
        Command::ImportWeights(args) => commands::import_weights::run(&args),
        Command::Train(args) => commands::train::run(&args),
        Command::Synth(args) => commands::synth::run(&args),
        Command::Convert(args) => commands::convert::run(&args),
        Command::Crf(args) => commands::crf::run(&args),
        Command::Slam(args) => commands::slam::run(&args),
        Command::Run(args) => commands::run::run(&args),
        Command::Map(args) => commands::map::run(&args),
        Command::EvalMap(args) => commands::eval_map::run(&args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            // One line: the chain of causes joined, never a backtrace.
            eprintln!("error: {e:#}");
            ExitCode::from(EXIT_BAD_INPUT)
        }
    }
}
