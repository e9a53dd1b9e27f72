//! `matfusion crf`: dense-CRF mean-field inference on one image, in pydensecrf's conventions.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use matfusion_crf::{infer, DenseCrfConfig, DepthPositions, MarginalStorage, Normalization};
use matfusion_io::camera_file::{read_camera_file, Preset};
use matfusion_io::images::{read_colour, read_depth_png};
use matfusion_io::npy::{pending_npy, read_npy, NpyArray, NpyData};

/// Arguments of `crf`.
#[derive(clap::Args)]
pub struct Args {
    /// Colour image: PNG/JPEG, or a `.npy` of shape (H, W, 3) uint8.
    #[arg(long)]
    image: PathBuf,
    /// Unary energies −log p, `.npy` float32 of shape (L, H, W) (float64 is accepted and rounded to float32).
    #[arg(long)]
    unary: PathBuf,
    /// Labels out: `.npy` int32 (H, W), the argmax of Q.
    #[arg(long)]
    out: PathBuf,
    /// Also write the marginals Q, `.npy` float32 (L, H, W).
    #[arg(long)]
    q: Option<PathBuf>,
    /// Mean-field iterations.
    #[arg(long, default_value_t = 5)]
    iters: usize,
    /// Smoothness kernel θγ, pixels.
    #[arg(long, default_value_t = 3.0)]
    sxy_gauss: f32,
    /// Smoothness kernel weight.
    #[arg(long, default_value_t = 3.0)]
    compat_gauss: f32,
    /// Appearance kernel θα, pixels.
    #[arg(long, default_value_t = 80.0)]
    sxy_bilateral: f32,
    /// Appearance kernel θβ, colour units.
    #[arg(long, default_value_t = 13.0)]
    srgb: f32,
    /// Appearance kernel weight.
    #[arg(long, default_value_t = 10.0)]
    compat_bilateral: f32,
    /// Depth-aware variant: a 16-bit depth PNG registered to the image; positions become 3D points.
    #[arg(long)]
    depth: Option<PathBuf>,
    /// Raw depth units per metre.
    #[arg(long, default_value_t = 5000.0, value_parser = super::positive_number::<f32>)]
    depth_scale: f32,
    /// Intrinsics for the depth-aware variant (a camera.toml); default TUM freiburg1.
    #[arg(long)]
    camera: Option<PathBuf>,
    /// Appearance kernel θα in metres (depth-aware variant).
    #[arg(long, default_value_t = 0.3)]
    xyz_sigma: f32,
    /// Smoothness kernel θγ in metres (depth-aware variant).
    #[arg(long, default_value_t = 0.01)]
    xyz_sigma_gauss: f32,
    /// Kernel normalisation: symmetric (pydensecrf), divide-by-ones (CRF-RNN), none.
    #[arg(long, default_value = "symmetric")]
    normalization: String,
    /// Leave each pixel's message to itself out (the seed's Algorithm 1); pydensecrf keeps it.
    #[arg(long)]
    exclude_self: bool,
    /// Marginals between iterations: half (binary16, faster; pydensecrf's labels at all but a few pixels) or f32
    /// (pydensecrf's marginals to float rounding).
    #[arg(long, default_value = "half")]
    marginals: String,
}

fn read_image(path: &Path) -> Result<(Vec<u8>, usize, usize)> {
    if path.extension().is_some_and(|e| e.eq_ignore_ascii_case("npy")) {
        let array = read_npy(path)?;
        let NpyData::U8(data) = array.data else { bail!("{}: image .npy must be uint8", path.display()) };
        let [h, w, 3] = array.shape[..] else {
            bail!("{}: image .npy must have shape (H, W, 3), has {:?}", path.display(), array.shape)
        };
        return Ok((data, w, h));
    }
    let image = read_colour(path)?;
    Ok((image.data().to_vec(), image.width() as usize, image.height() as usize))
}

/// Runs inference and writes the outputs.
pub fn run(args: &Args) -> Result<()> {
    let normalization = match args.normalization.as_str() {
        "symmetric" => Normalization::Symmetric,
        "divide-by-ones" => Normalization::DivideByOnes,
        "none" => Normalization::None,
        other => bail!("unknown normalization `{other}`: use symmetric, divide-by-ones or none"),
    };
    let marginal_storage = match args.marginals.as_str() {
        "half" => MarginalStorage::Half,
        "f32" => MarginalStorage::Single,
        other => bail!("unknown --marginals `{other}`: use half or f32"),
    };
    let (rgb, width, height) = read_image(&args.image)?;
    let unary = read_npy(&args.unary)?;
    // Integers are not energies: most likely a label file given by mistake.
    if !matches!(unary.data, NpyData::F32(_) | NpyData::F64(_)) {
        bail!("{}: unary must be float32 (or float64) energies, is {}", args.unary.display(), unary.data.dtype_name());
    }
    let [classes, uh, uw] = unary.shape[..] else {
        bail!("{}: unary must have shape (L, H, W), has {:?}", args.unary.display(), unary.shape)
    };
    if (uh, uw) != (height, width) {
        bail!(
            "{}: unary is {uw}x{uh} but the image {} is {width}x{height}",
            args.unary.display(),
            args.image.display()
        );
    }
    if classes == 0 {
        bail!("{}: unary has zero labels", args.unary.display());
    }
    let depth = match &args.depth {
        None => None,
        Some(path) => {
            let raw = read_depth_png(path)?;
            if (raw.width() as usize, raw.height() as usize) != (width, height) {
                bail!(
                    "{}: depth is {}x{} but the image is {width}x{height}",
                    path.display(),
                    raw.width(),
                    raw.height()
                );
            }
            let camera = match &args.camera {
                Some(c) => read_camera_file(c)?.camera,
                None => Preset::TumFreiburg1.camera(),
            };
            Some(DepthPositions {
                depth_m: raw.data().iter().map(|&v| v as f32 / args.depth_scale).collect(),
                fx: camera.fx as f32,
                fy: camera.fy as f32,
                cx: camera.cx as f32,
                cy: camera.cy as f32,
            })
        }
    };
    let config = DenseCrfConfig {
        iterations: args.iters,
        sxy_gauss: args.sxy_gauss,
        compat_gauss: args.compat_gauss,
        sxy_bilateral: args.sxy_bilateral,
        srgb: args.srgb,
        compat_bilateral: args.compat_bilateral,
        xyz_bilateral: args.xyz_sigma,
        xyz_gauss: args.xyz_sigma_gauss,
        normalization,
        exclude_self: args.exclude_self,
        marginal_storage,
    };
    let start = Instant::now();
    let crf = config.build(&rgb, width, height, classes, depth.as_ref())?;
    let setup = start.elapsed();
    let (q, labels) = infer(&crf, &unary.to_f32(), args.iters).with_context(|| args.unary.display().to_string())?;
    let total = start.elapsed();
    // Both outputs are written before either appears: one that cannot be written leaves neither.
    let q_file = match &args.q {
        Some(q_path) => {
            Some(pending_npy(q_path, &NpyArray { shape: vec![classes, height, width], data: NpyData::F32(q) })?)
        }
        None => None,
    };
    pending_npy(&args.out, &NpyArray { shape: vec![height, width], data: NpyData::I32(labels) })?.commit()?;
    if let Some(file) = q_file {
        file.commit()?;
    }
    println!("pixels: {}", width * height);
    println!("labels: {classes}");
    println!("iterations: {}", args.iters);
    println!("setup_ms: {:.1}", setup.as_secs_f64() * 1000.0);
    println!("inference_ms: {:.1}", (total - setup).as_secs_f64() * 1000.0);
    println!("total_ms: {:.1}", total.as_secs_f64() * 1000.0);
    println!("threads: {}", rayon_threads());
    Ok(())
}

fn rayon_threads() -> usize {
    std::env::var("RAYON_NUM_THREADS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
}
