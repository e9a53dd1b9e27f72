//! Training and validation data: labelled images rendered from the synthetic material world, or read from
//! folders of image/label PNG pairs (the synth's `frames/{rgb,labels}` and MINC/OpenSurfaces-style full-image
//! labels, 255 = unlabelled), and the augmentation used in training (scale, crop, flip, colour jitter).

use std::path::Path;

use matfusion_core::{Image, NUM_MATERIALS, UNKNOWN_LABEL};
use matfusion_synth::rng::Rng;
use matfusion_synth::{Preset, Sequence, SynthConfig, TextureLibrary};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::SegmentError;

/// Label value that the loss and the metrics ignore.
pub const IGNORE: u8 = UNKNOWN_LABEL;

/// One training image.
#[derive(Debug, Clone)]
pub struct LabelledImage {
    /// RGB.
    pub rgb: Image<u8>,
    /// Class per pixel, [`IGNORE`] where unknown.
    pub labels: Image<u8>,
}

/// Frames rendered from synthetic sequences.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct SyntheticData {
    /// Scene presets (office, lab, kitchen, corridor, decommissioning).
    pub presets: Vec<String>,
    /// Seeds; every preset is rendered with every seed.
    pub seeds: Vec<u64>,
    /// Frames taken from each sequence, spread evenly over its path.
    pub frames_per_sequence: usize,
    /// Length of each sequence's path in frames (at 30 Hz).
    pub sequence_frames: usize,
    /// Image size (width, height).
    pub size: [u32; 2],
}

impl Default for SyntheticData {
    fn default() -> Self {
        SyntheticData {
            presets: Preset::ALL.iter().map(|p| p.name().to_string()).collect(),
            seeds: (8600..8620).collect(),
            frames_per_sequence: 12,
            sequence_frames: 900,
            size: [320, 240],
        }
    }
}

/// Renders the frames of `data` (in parallel), with the textures of `library`.
pub fn render_synthetic(data: &SyntheticData, library: &TextureLibrary) -> Result<Vec<LabelledImage>, SegmentError> {
    let mut configs = Vec::new();
    for name in &data.presets {
        let preset =
            Preset::from_name(name).ok_or_else(|| SegmentError::Data(format!("unknown synthetic preset {name:?}")))?;
        for &seed in &data.seeds {
            configs.push(SynthConfig {
                preset,
                seed,
                frames: data.sequence_frames.max(1),
                width: data.size[0],
                height: data.size[1],
                ..SynthConfig::default()
            });
        }
    }
    let per = data.frames_per_sequence.max(1);
    let jobs: Vec<(usize, usize)> = (0..configs.len()).flat_map(|s| (0..per).map(move |f| (s, f))).collect();
    let sequences: Vec<Sequence> = configs
        .iter()
        .map(|c| Sequence::new(c, library).map_err(|e| SegmentError::Data(e.to_string())))
        .collect::<Result<_, _>>()?;
    Ok(jobs
        .par_iter()
        .map(|&(s, f)| {
            let seq = &sequences[s];
            let frame = seq.render(f * seq.frames() / per + seq.frames() / (2 * per));
            LabelledImage { rgb: frame.colour, labels: frame.labels }
        })
        .collect())
}

/// Image/label pairs from `dir/rgb/*.png` (or `.jpg`) and `dir/labels/<same stem>.png`.
pub fn load_label_folder(dir: &Path) -> Result<Vec<LabelledImage>, SegmentError> {
    let rgb_dir = dir.join("rgb");
    let entries = std::fs::read_dir(&rgb_dir).map_err(|e| SegmentError::Data(format!("{}: {e}", rgb_dir.display())))?;
    let mut names: Vec<_> = entries.filter_map(|e| e.ok()).map(|e| e.path()).filter(|p| p.is_file()).collect();
    names.sort();
    let mut images = Vec::with_capacity(names.len());
    for rgb_path in names {
        let stem = rgb_path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
        let label_path = dir.join("labels").join(format!("{stem}.png"));
        let data_err = |e: matfusion_core::Error| SegmentError::Data(e.to_string());
        let rgb = matfusion_io::images::read_colour(&rgb_path).map_err(data_err)?;
        let labels = matfusion_io::labels::read_label_png(&label_path).map_err(data_err)?;
        if (rgb.width(), rgb.height()) != (labels.width(), labels.height()) {
            return Err(SegmentError::Data(format!(
                "{}: labels are {}x{}, the image {}x{}",
                label_path.display(),
                labels.width(),
                labels.height(),
                rgb.width(),
                rgb.height()
            )));
        }
        // Training gathers the loss at each label: a value outside the classes would index past them.
        if let Some(i) = labels.data().iter().position(|&l| l as usize >= NUM_MATERIALS && l != UNKNOWN_LABEL) {
            let (x, y) = (i as u32 % labels.width(), i as u32 / labels.width());
            return Err(SegmentError::Data(format!(
                "{}: label {} at pixel ({x}, {y}) is no material (0–{} or {UNKNOWN_LABEL} for unlabelled)",
                label_path.display(),
                labels.data()[i],
                NUM_MATERIALS - 1
            )));
        }
        images.push(LabelledImage { rgb, labels });
    }
    if images.is_empty() {
        return Err(SegmentError::Data(format!("{}: no images", rgb_dir.display())));
    }
    Ok(images)
}

/// MINC-2500-style material patches: `ROOT/images/<class>/<file>` with the class named as MINC does (`brick`,
/// `polishedstone`, …), optionally restricted to a split list `ROOT/labels/<split>.txt` (`images/brick/brick_000001.jpg`
/// per line), as MINC-2500 ships them and `matfusion synth --patches` writes them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct PatchData {
    /// Dataset roots.
    pub folders: Vec<std::path::PathBuf>,
    /// Split list name (`train1`); all images when absent.
    pub split: Option<String>,
    /// Side of the square training crops (MINC's patches are 362 px; the seed trains at 224).
    pub size: u32,
}

impl Default for PatchData {
    fn default() -> Self {
        PatchData { folders: Vec::new(), split: Some("train1".into()), size: 224 }
    }
}

/// Patches listed but not decoded: MINC-2500 is 57 500 images of 362² (22 GB as pixels), so a batch decodes its own.
#[derive(Debug, Clone, Default)]
pub struct PatchSet {
    /// (image, class label) pairs.
    pub items: Vec<(std::path::PathBuf, u8)>,
}

impl PatchSet {
    /// Lists the patches of every folder of `data`; unknown class folders and missing split files are errors.
    pub fn open(data: &PatchData) -> Result<Self, SegmentError> {
        let class_of =
            |name: &str| matfusion_core::Material::ALL.iter().find(|m| m.minc_name() == name).map(|m| m.label());
        let mut items = Vec::new();
        for root in &data.folders {
            let relative: Vec<String> = match &data.split {
                Some(split) => {
                    let list = root.join("labels").join(format!("{split}.txt"));
                    let text = std::fs::read_to_string(&list)
                        .map_err(|e| SegmentError::Data(format!("{}: {e}", list.display())))?;
                    text.lines().map(str::trim).filter(|l| !l.is_empty()).map(String::from).collect()
                }
                None => {
                    let images = root.join("images");
                    let mut all = Vec::new();
                    let classes = std::fs::read_dir(&images)
                        .map_err(|e| SegmentError::Data(format!("{}: {e}", images.display())))?;
                    for class in classes.filter_map(|e| e.ok()).filter(|e| e.path().is_dir()) {
                        let name = class.file_name().to_string_lossy().into_owned();
                        let files = std::fs::read_dir(class.path())
                            .map_err(|e| SegmentError::Data(format!("{}: {e}", class.path().display())))?;
                        for file in files.filter_map(|e| e.ok()) {
                            all.push(format!("images/{name}/{}", file.file_name().to_string_lossy()));
                        }
                    }
                    all.sort();
                    all
                }
            };
            for line in relative {
                let class = line.split('/').nth(1).unwrap_or_default();
                let label = class_of(class).ok_or_else(|| {
                    SegmentError::Data(format!("{}: {line}: `{class}` is not a MINC class", root.display()))
                })?;
                items.push((root.join(&line), label));
            }
        }
        if items.is_empty() {
            return Err(SegmentError::Data(format!("no patches in {:?}", data.folders)));
        }
        Ok(PatchSet { items })
    }

    /// Decodes patch `i` as a labelled image whose every pixel carries the patch's class.
    pub fn load(&self, i: usize) -> Result<LabelledImage, SegmentError> {
        let (path, label) = &self.items[i];
        let rgb = matfusion_io::images::read_colour(path).map_err(|e| SegmentError::Data(e.to_string()))?;
        let labels = Image::filled(rgb.width(), rgb.height(), 1, *label);
        Ok(LabelledImage { rgb, labels })
    }
}

/// Random augmentation of training crops.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct Augmentation {
    /// Scale range (uniform).
    pub scale: [f32; 2],
    /// Mirror left-right with probability ½.
    pub flip: bool,
    /// Brightness and contrast jitter amplitude (0.2 = ±20 %).
    pub colour_jitter: f32,
}

impl Default for Augmentation {
    fn default() -> Self {
        Augmentation { scale: [0.7, 1.3], flip: true, colour_jitter: 0.2 }
    }
}

/// A batch in tensor layout: RGB planar [B, 3, H, W] 0–255 and labels [B, H, W].
#[derive(Debug, Clone)]
pub struct Batch {
    /// Images.
    pub rgb: Vec<f32>,
    /// Labels (i64 for the loss's gather).
    pub labels: Vec<i64>,
    /// B, H, W.
    pub shape: [usize; 3],
}

/// A `crop` = (width, height) window of `image` after random scaling and flipping (bilinear colour, nearest labels;
/// pixels outside the image are ignored), appended to `batch`.
fn push_augmented(
    image: &LabelledImage,
    crop: [usize; 2],
    aug: Option<&Augmentation>,
    rng: &mut Rng,
    batch: &mut Batch,
) {
    let (w, h) = (image.rgb.width() as usize, image.rgb.height() as usize);
    let [cw, ch] = crop;
    let (scale, flip, gain, bias) = match aug {
        Some(a) => {
            let s = rng.range(a.scale[0] as f64, a.scale[1] as f64) as f32;
            let j = a.colour_jitter as f64;
            (s, a.flip && rng.chance(0.5), 1.0 + rng.range(-j, j) as f32, 128.0 * rng.range(-j, j) as f32 * 0.5)
        }
        None => (1.0, false, 1.0, 0.0),
    };
    let (sw, sh) = (w as f32 * scale, h as f32 * scale);
    let ox = if aug.is_some() { rng.range(0.0, (sw - cw as f32).max(0.0) as f64) as f32 } else { 0.0 };
    let oy = if aug.is_some() { rng.range(0.0, (sh - ch as f32).max(0.0) as f64) as f32 } else { 0.0 };
    let plane = cw * ch;
    let base = batch.rgb.len();
    batch.rgb.resize(base + 3 * plane, 0.0);
    let src = image.rgb.data();
    for y in 0..ch {
        for x in 0..cw {
            let xs = if flip { cw - 1 - x } else { x };
            let fx = (ox + xs as f32 + 0.5) / scale - 0.5;
            let fy = (oy + y as f32 + 0.5) / scale - 0.5;
            let inside = fx > -0.5 && fy > -0.5 && fx < w as f32 - 0.5 && fy < h as f32 - 0.5;
            let label = if inside {
                image.labels.data()[(fy.round().clamp(0.0, h as f32 - 1.0) as usize) * w
                    + fx.round().clamp(0.0, w as f32 - 1.0) as usize]
            } else {
                IGNORE
            };
            batch.labels.push(label as i64);
            if !inside {
                continue;
            }
            let (x0, y0) = (fx.floor().max(0.0) as usize, fy.floor().max(0.0) as usize);
            let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
            let (ax, ay) = ((fx - x0 as f32).clamp(0.0, 1.0), (fy - y0 as f32).clamp(0.0, 1.0));
            for c in 0..3 {
                let at = |xx: usize, yy: usize| src[(yy * w + xx) * 3 + c] as f32;
                let v = (at(x0, y0) * (1.0 - ax) + at(x1, y0) * ax) * (1.0 - ay)
                    + (at(x0, y1) * (1.0 - ax) + at(x1, y1) * ax) * ay;
                batch.rgb[base + c * plane + y * cw + x] = ((v - 128.0) * gain + 128.0 + bias).clamp(0.0, 255.0);
            }
        }
    }
}

/// A batch of `indices` of `images`, augmented (training) or the top-left `crop` as is (validation, `aug` None).
pub fn make_batch(
    images: &[LabelledImage],
    indices: &[usize],
    crop: [usize; 2],
    aug: Option<&Augmentation>,
    rng: &mut Rng,
) -> Batch {
    let mut batch = Batch { rgb: Vec::new(), labels: Vec::new(), shape: [indices.len(), crop[1], crop[0]] };
    for &i in indices {
        push_augmented(&images[i], crop, aug, rng, &mut batch);
    }
    batch
}
