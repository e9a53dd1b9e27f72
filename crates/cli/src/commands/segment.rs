//! `matfusion segment IMAGE… --out DIR` (label PNG, colour overlay, optional probabilities per image) and
//! `matfusion classify IMAGE…` (MINC-2500 protocol: the material of the patch centre).

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use burn::tensor::Device;
use matfusion_core::{ClassProbabilities, Material};
use matfusion_io::npy::{write_npy, NpyArray, NpyData};
use matfusion_pipeline::NetworkSegmenter;
use matfusion_segment::{ComputeDevice, SegmentationModel};

use super::LabelSource;

/// Model options shared by `segment`, `classify`, `run`, `map` and `demo`.
#[derive(clap::Args, Clone)]
pub struct ModelArgs {
    /// `default` (the model built into matfusion) or a `.safetensors` file with its `.toml` card beside it.
    #[arg(long, default_value = "default")]
    pub(crate) model: String,
    /// CRF-RNN mean-field iterations (0 = the network alone); default: the model's own.
    #[arg(long)]
    pub(crate) crf_iters: Option<usize>,
    /// Network input size: 224 (224×224), 320 (320×240) or 500 (500×500); default: the model's.
    #[arg(long)]
    pub(crate) size: Option<u32>,
    /// CRF-RNN mean field on a grid N times coarser per axis, its energies applied back at full resolution
    /// (1 = as trained); default: 2 for the keyframes of `run`, `map` and `demo`, 1 for `segment` and `classify`.
    #[arg(long, value_name = "N")]
    pub(crate) crf_subsample: Option<usize>,
    /// Where the network runs: `cpu`, or `cuda` / `cuda:N` (an NVIDIA GPU; a build with `--features cuda`).
    #[arg(long, default_value = "cpu")]
    pub(crate) device: ComputeDevice,
}

/// A model loaded for `segment` and `classify`, on its device.
pub(crate) struct LoadedModel {
    model: SegmentationModel,
    size: Option<[u32; 2]>,
    crf_iterations: Option<usize>,
    device: Device,
}

impl LoadedModel {
    fn predict(&self, rgb: &matfusion_core::Image<u8>, path: &Path) -> Result<ClassProbabilities> {
        self.model
            .predict(rgb, self.size, self.crf_iterations, &self.device)
            .with_context(|| format!("{}", path.display()))
    }
}

impl ModelArgs {
    /// The input size asked for.
    pub(crate) fn input_size(&self) -> Result<Option<[u32; 2]>> {
        Ok(match self.size {
            None => None,
            Some(224) => Some([224, 224]),
            Some(320) => Some([320, 240]),
            Some(500) => Some([500, 500]),
            Some(other) => bail!("--size {other}: expected 224, 320 or 500"),
        })
    }

    /// `--crf-subsample`, checked.
    fn crf_subsample(&self) -> Result<Option<usize>> {
        match self.crf_subsample {
            Some(n) if !(1..=8).contains(&n) => bail!("--crf-subsample {n}: expected 1 to 8"),
            other => Ok(other),
        }
    }

    fn load(&self) -> Result<LoadedModel> {
        let size = self.input_size()?;
        let device = self.device.burn_device()?;
        let mut model = SegmentationModel::load(&self.model, &device)?;
        if let Some(factor) = self.crf_subsample()? {
            model.net = model.net.with_crf_subsample(factor);
        }
        Ok(LoadedModel { model, size, crf_iterations: self.crf_iters, device })
    }

    /// Refuses a GPU asked for where `labels` (chosen by `flag`) runs no network: it would sit unused, and the
    /// user most likely meant another label source.
    pub(crate) fn check_device_used(&self, labels: LabelSource, flag: &str) -> Result<()> {
        if labels != LabelSource::Network && self.device != ComputeDevice::Cpu {
            let value = format!("{labels:?}").to_lowercase();
            bail!("--device {}: `{flag} {value}` runs no network (the device is for `{flag} network`)", self.device);
        }
        Ok(())
    }

    /// The keyframe segmenter of `run`, `map` and `demo`.
    pub(crate) fn segmenter(&self) -> Result<NetworkSegmenter> {
        let mut segmenter = NetworkSegmenter::load(&self.model, self.device.burn_device()?)?;
        if let Some(factor) = self.crf_subsample()? {
            segmenter = segmenter.with_crf_subsample(factor);
        }
        segmenter.input_size = self.input_size()?;
        segmenter.crf_iterations = self.crf_iters;
        Ok(segmenter)
    }
}

/// Arguments of `segment`.
#[derive(clap::Args)]
pub struct SegmentArgs {
    /// Colour images (PNG or JPEG).
    #[arg(required = true)]
    images: Vec<PathBuf>,
    /// Output folder: `x.png` labels (material index, 255 none), `x.overlay.png`, and `x.probs.npy` with --probs.
    #[arg(long)]
    out: PathBuf,
    /// Also write the class probabilities (H, W, L) as float32 `.npy`.
    #[arg(long)]
    probs: bool,
    #[command(flatten)]
    model: ModelArgs,
}

/// Runs `segment`. Every output name is checked first (two inputs of one stem, or an output that would replace
/// an input, are refused before anything is written), and the outputs of all images are written into a staging
/// folder inside `--out` and moved into place only once every image succeeded: a bad image in the list leaves
/// `--out` as it was.
pub fn segment(args: &SegmentArgs) -> Result<()> {
    let stems = output_stems(&args.images, &args.out, args.probs)?;
    let model = args.model.load()?;
    let created = !args.out.exists();
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("{}: cannot create the output folder", args.out.display()))?;
    let staging = args.out.join(format!(".matfusion-segment-{}.partial", std::process::id()));
    std::fs::create_dir(&staging)
        .with_context(|| format!("{}: cannot write into the output folder", args.out.display()))?;
    let written = segment_into(args, &model, &stems, &staging).and_then(|lines| {
        for entry in std::fs::read_dir(&staging)? {
            let name = entry?.file_name();
            let to = args.out.join(&name);
            std::fs::rename(staging.join(&name), &to).with_context(|| format!("{}", to.display()))?;
        }
        Ok(lines)
    });
    let _ = std::fs::remove_dir_all(&staging);
    match written {
        Ok(lines) => {
            lines.iter().for_each(|line| println!("{line}"));
            Ok(())
        }
        Err(e) => {
            if created {
                let _ = std::fs::remove_dir(&args.out);
            }
            Err(e)
        }
    }
}

/// The outputs' stem of each image (its file stem), refusing a missing image, two images whose outputs would have
/// one name (the same stem, or `x.png` beside `x.overlay.png`, whose labels are `x.overlay.png`), and an output in
/// `out` that is one of the images.
fn output_stems(images: &[PathBuf], out: &Path, probs: bool) -> Result<Vec<String>> {
    let names = |stem: &str| {
        let mut names = vec![format!("{stem}.png"), format!("{stem}.overlay.png")];
        if probs {
            names.push(format!("{stem}.probs.npy"));
        }
        names
    };
    let mut stems: Vec<String> = Vec::with_capacity(images.len());
    // Each output name with the image that writes it (a map: lists of thousands of frames are common).
    let mut written: std::collections::HashMap<String, usize> = std::collections::HashMap::new();
    for (k, path) in images.iter().enumerate() {
        if !path.is_file() {
            bail!("{}: no such image file", path.display());
        }
        let stem = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| "image".into());
        for name in names(&stem) {
            if let Some(&j) = written.get(&name) {
                bail!(
                    "{} and {} would both write {name} into {}: segment them into different folders",
                    images[j].display(),
                    path.display(),
                    out.display()
                );
            }
            written.insert(name, k);
        }
        stems.push(stem);
    }
    if let Ok(out) = out.canonicalize() {
        let inputs: std::collections::HashSet<PathBuf> = images.iter().filter_map(|p| p.canonicalize().ok()).collect();
        if let Some(output) = written.keys().map(|name| out.join(name)).find(|o| inputs.contains(o)) {
            bail!("{}: an output of segment would replace this input image; choose another --out", output.display());
        }
    }
    Ok(stems)
}

/// Segments every image into `dir` (outputs named by `stems`); returns the line to print for each.
fn segment_into(args: &SegmentArgs, model: &LoadedModel, stems: &[String], dir: &Path) -> Result<Vec<String>> {
    let mut lines = Vec::with_capacity(stems.len());
    for (path, stem) in args.images.iter().zip(stems) {
        let rgb = matfusion_io::images::read_colour(path)?;
        let probs = model.predict(&rgb, path)?;
        let (labels, confidence) = probs.argmax();
        matfusion_io::labels::write_label_png(&dir.join(format!("{stem}.png")), &labels)?;
        let overlay = matfusion_core::material::label_overlay(&rgb, &labels, 0.55);
        matfusion_io::images::write_png_u8(&dir.join(format!("{stem}.overlay.png")), &overlay)?;
        if args.probs {
            let (w, h, l) = (probs.width() as usize, probs.height() as usize, probs.classes());
            let data = (0..w * h)
                .flat_map(|i| (0..l).map(move |c| (i, c)))
                .map(|(i, c)| probs.at((i % w) as u32, (i / w) as u32, c))
                .collect();
            write_npy(
                &dir.join(format!("{stem}.probs.npy")),
                &NpyArray { shape: vec![h, w, l], data: NpyData::F32(data) },
            )?;
        }
        let mean_conf = confidence.data().iter().sum::<f32>() / confidence.data().len().max(1) as f32;
        lines.push(format!(
            "{}: {} mean_confidence {mean_conf:.3}",
            path.display(),
            args.out.join(format!("{stem}.png")).display()
        ));
    }
    Ok(lines)
}

/// Arguments of `classify`.
#[derive(clap::Args)]
pub struct ClassifyArgs {
    /// Colour images (e.g. MINC-2500 patches).
    #[arg(required = true)]
    images: Vec<PathBuf>,
    #[command(flatten)]
    model: ModelArgs,
}

/// Runs `classify`: argmax of the mean probability over the central quarter (half width × half height).
pub fn classify(args: &ClassifyArgs) -> Result<()> {
    let model = args.model.load()?;
    for path in &args.images {
        let rgb = matfusion_io::images::read_colour(path)?;
        let probs = model.predict(&rgb, path)?;
        let (class, p) = central_class(&probs);
        let name = Material::from_label(class as u8).map_or(format!("class{class}"), |m| m.minc_name().to_string());
        println!("{}: {name} {p:.4}", path.display());
    }
    Ok(())
}

/// The class with the largest mean probability over the central quarter of the image, and that mean.
pub fn central_class(probs: &ClassProbabilities) -> (usize, f32) {
    let (w, h) = (probs.width() as usize, probs.height() as usize);
    let (x0, x1, y0, y1) = (w / 4, (3 * w).div_ceil(4).max(w / 4 + 1), h / 4, (3 * h).div_ceil(4).max(h / 4 + 1));
    let mut sums = vec![0.0f64; probs.classes()];
    for y in y0..y1.min(h) {
        for x in x0..x1.min(w) {
            for (c, s) in sums.iter_mut().enumerate() {
                *s += probs.at(x as u32, y as u32, c) as f64;
            }
        }
    }
    let count = ((y1.min(h) - y0) * (x1.min(w) - x0)).max(1) as f64;
    let (best, sum) = sums.iter().enumerate().fold((0, f64::MIN), |b, (c, &s)| if s > b.1 { (c, s) } else { b });
    (best, (sum / count) as f32)
}
