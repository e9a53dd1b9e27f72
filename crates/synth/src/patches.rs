//! Training data export: MINC-2500-style patches (a folder per class, `labels/train1.txt` etc.) and full-frame
//! label images.

use std::io::Write;
use std::path::{Path, PathBuf};

use matfusion_core::material::NUM_MATERIALS;
use matfusion_core::{Error, Image, Material, Result, UNKNOWN_LABEL};
use matfusion_io::atomic::write_atomic;
use matfusion_io::images::write_png_u8;
use matfusion_io::labels::write_label_png;

use crate::rng::Rng;
use crate::sequence::Sequence;

/// Patch export settings.
#[derive(Debug, Clone, PartialEq)]
pub struct PatchConfig {
    /// Patches to write in total (spread evenly over the classes that appear).
    pub patches: usize,
    /// Side of a patch at 640 pixels of image width (scaled with the width).
    pub side_at_640: u32,
    /// Fraction of a patch's pixels that must share the centre pixel's class.
    pub purity: f64,
    /// Candidate centres tried per frame.
    pub candidates_per_frame: usize,
    /// Every how many frames of the sequence a full frame and its label image are written.
    pub full_frame_every: usize,
}

impl Default for PatchConfig {
    fn default() -> Self {
        PatchConfig { patches: 2300, side_at_640: 96, purity: 0.7, candidates_per_frame: 400, full_frame_every: 10 }
    }
}

/// What was written.
#[derive(Debug, Clone, PartialEq)]
pub struct PatchSummary {
    /// Patches written.
    pub patches: usize,
    /// Patches per class.
    pub per_class: [usize; NUM_MATERIALS],
    /// Frames rendered.
    pub frames: usize,
}

/// Renders frames of `sequence` until every class has its share of patches (or the sequence ends) and writes
/// `out/images/<class>/<class>_NNNNNN.png`, `out/labels/{train1,validate1,test1}.txt` (85/5/10 split, MINC-2500's
/// layout) and `out/frames/{rgb,labels}/NNNNNN.png`.
pub fn write_patches(
    sequence: &Sequence,
    config: &PatchConfig,
    out: &Path,
    mut progress: impl FnMut(usize),
) -> Result<PatchSummary> {
    let camera = sequence.camera();
    let side = (config.side_at_640 * camera.width / 640).max(8);
    if side >= camera.width || side >= camera.height {
        return Err(Error::Invalid(format!(
            "patch side {side} does not fit {}x{} frames",
            camera.width, camera.height
        )));
    }
    let quota = config.patches.div_ceil(NUM_MATERIALS).max(1);
    let mut per_class = [0usize; NUM_MATERIALS];
    let mut written: Vec<String> = Vec::new();
    let mut rng = Rng::derive(sequence.timestamp(0).to_bits(), 0x9A7C);
    let frames_total = sequence.frames();
    let mut frames = 0;
    for dir in ["frames/rgb", "frames/labels", "labels"] {
        std::fs::create_dir_all(out.join(dir)).map_err(|e| Error::io(out.join(dir), e))?;
    }
    for index in 0..frames_total {
        if written.len() >= config.patches {
            break;
        }
        let frame = sequence.render(index);
        frames += 1;
        if index % config.full_frame_every.max(1) == 0 {
            write_png_u8(&out.join(format!("frames/rgb/{index:06}.png")), &frame.colour)?;
            write_label_png(&out.join(format!("frames/labels/{index:06}.png")), &frame.labels)?;
        }
        for _ in 0..config.candidates_per_frame {
            if written.len() >= config.patches {
                break;
            }
            let x0 = rng.below((camera.width - side) as usize) as u32;
            let y0 = rng.below((camera.height - side) as usize) as u32;
            let label = frame.labels.pixel(x0 + side / 2, y0 + side / 2)[0];
            let Some(class) = Material::from_label(label) else { continue };
            if per_class[class as usize] >= quota || purity(&frame.labels, x0, y0, side, label) < config.purity {
                continue;
            }
            per_class[class as usize] += 1;
            let name = format!("images/{0}/{0}_{1:06}.png", class.minc_name(), per_class[class as usize]);
            let path = out.join(&name);
            std::fs::create_dir_all(path.parent().unwrap_or(out)).map_err(|e| Error::io(&path, e))?;
            write_png_u8(&path, &crop(&frame.colour, x0, y0, side))?;
            written.push(name);
            progress(written.len());
        }
    }
    // MINC-2500 split files: one image path per line.
    let mut order: Vec<usize> = (0..written.len()).collect();
    for i in (1..order.len()).rev() {
        order.swap(i, rng.below(i + 1));
    }
    let (n_train, n_val) = (written.len() * 85 / 100, written.len() * 5 / 100);
    let splits: [(&str, &[usize]); 3] = [
        ("train1.txt", &order[..n_train]),
        ("validate1.txt", &order[n_train..n_train + n_val]),
        ("test1.txt", &order[n_train + n_val..]),
    ];
    for (file, ids) in splits {
        let path: PathBuf = out.join("labels").join(file);
        write_atomic(&path, |w| ids.iter().try_for_each(|&i| writeln!(w, "{}", written[i])))?;
    }
    Ok(PatchSummary { patches: written.len(), per_class, frames })
}

fn purity(labels: &Image<u8>, x0: u32, y0: u32, side: u32, label: u8) -> f64 {
    let mut same = 0usize;
    for y in y0..y0 + side {
        for x in x0..x0 + side {
            let l = labels.pixel(x, y)[0];
            same += (l == label && l != UNKNOWN_LABEL) as usize;
        }
    }
    same as f64 / (side * side) as f64
}

fn crop(image: &Image<u8>, x0: u32, y0: u32, side: u32) -> Image<u8> {
    let mut out = Image::filled(side, side, 3, 0u8);
    for y in 0..side {
        for x in 0..side {
            out.pixel_mut(x, y).copy_from_slice(image.pixel(x0 + x, y0 + y));
        }
    }
    out
}
