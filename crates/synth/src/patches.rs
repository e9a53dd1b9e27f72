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

/// Renders frames of the sequences in turn (frame 0 of each, then frame 1, …) until every class has its share of
/// patches or the sequences end, and writes `out/images/<class>/<class>_NNNNNN.png`,
/// `out/labels/{train1,validate1,test1}.txt` (85/5/10 split, MINC-2500's layout) and
/// `out/frames/{rgb,labels}/S_NNNNNN.png` (sequence S), all or nothing (`out` must not exist or be empty). A patch is the largest of five nested squares around a
/// random pixel that is pure enough, resampled to the full side (small objects such as fruit would never fill a
/// full-size patch), as MINC's patches are resampled from photographs of varying scale.
pub fn write_patches(
    sequences: &[Sequence],
    config: &PatchConfig,
    out: &Path,
    progress: impl FnMut(usize),
) -> Result<PatchSummary> {
    matfusion_io::atomic::write_folder_atomically(out, |dir| write_patches_into(sequences, config, dir, progress))
}

fn write_patches_into(
    sequences: &[Sequence],
    config: &PatchConfig,
    out: &Path,
    mut progress: impl FnMut(usize),
) -> Result<PatchSummary> {
    let Some(first) = sequences.first() else {
        return Err(Error::Invalid("no sequence to take patches from".into()));
    };
    let camera = *first.camera();
    if sequences.iter().any(|s| *s.camera() != camera) {
        return Err(Error::Invalid("all sequences must share one camera".into()));
    }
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
    let mut rng = Rng::derive(sequences.len() as u64, 0x9A7C);
    let frames_total = sequences.iter().map(Sequence::frames).max().unwrap_or(0);
    let mut frames = 0;
    for dir in ["frames/rgb", "frames/labels", "labels"] {
        std::fs::create_dir_all(out.join(dir)).map_err(|e| Error::io(out.join(dir), e))?;
    }
    'frames: for index in 0..frames_total {
        for (s, sequence) in sequences.iter().enumerate().filter(|(_, q)| index < q.frames()) {
            if written.len() >= config.patches {
                break 'frames;
            }
            let frame = sequence.render(index);
            frames += 1;
            if index % config.full_frame_every.max(1) == 0 {
                write_png_u8(&out.join(format!("frames/rgb/{s}_{index:06}.png")), &frame.colour)?;
                write_label_png(&out.join(format!("frames/labels/{s}_{index:06}.png")), &frame.labels)?;
            }
            // Candidate centres are drawn per class from that class's pixels, so rare classes (hair, water) get
            // their share instead of the walls taking every random pick.
            let mut pixels_of: Vec<Vec<(u32, u32)>> = vec![Vec::new(); NUM_MATERIALS];
            for y in (side / 2..camera.height - side / 2).step_by(2) {
                for x in (side / 2..camera.width - side / 2).step_by(2) {
                    if let Some(class) = Material::from_label(frame.labels.pixel(x, y)[0]) {
                        pixels_of[class as usize].push((x, y));
                    }
                }
            }
            let tries = config.candidates_per_frame / NUM_MATERIALS + 1;
            for (class, pixels) in Material::ALL.into_iter().zip(&pixels_of).filter(|(_, p)| !p.is_empty()) {
                let label = class.label();
                for _ in 0..tries {
                    if written.len() >= config.patches || per_class[class as usize] >= quota {
                        break;
                    }
                    let (cx, cy) = pixels[rng.below(pixels.len())];
                    let Some(crop_side) = [side, side * 2 / 3, side / 2, side / 3, side / 4]
                        .into_iter()
                        .filter(|&c| c >= 8)
                        .find(|&c| purity(&frame.labels, cx - c / 2, cy - c / 2, c, label) >= config.purity)
                    else {
                        continue;
                    };
                    per_class[class as usize] += 1;
                    let name = format!("images/{0}/{0}_{1:06}.png", class.minc_name(), per_class[class as usize]);
                    let path = out.join(&name);
                    std::fs::create_dir_all(path.parent().unwrap_or(out)).map_err(|e| Error::io(&path, e))?;
                    let patch = crop_resized(&frame.colour, cx - crop_side / 2, cy - crop_side / 2, crop_side, side);
                    write_png_u8(&path, &patch)?;
                    written.push(name);
                    progress(written.len());
                }
            }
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

/// The `crop × crop` square at (`x0`, `y0`) resampled bilinearly to `side × side`.
fn crop_resized(image: &Image<u8>, x0: u32, y0: u32, crop: u32, side: u32) -> Image<u8> {
    let mut out = Image::filled(side, side, 3, 0u8);
    let scale = crop as f32 / side as f32;
    for y in 0..side {
        for x in 0..side {
            let (sx, sy) = (((x as f32 + 0.5) * scale - 0.5).max(0.0), ((y as f32 + 0.5) * scale - 0.5).max(0.0));
            let (ix, iy) = (sx.floor() as u32, sy.floor() as u32);
            let (fx, fy) = (sx - ix as f32, sy - iy as f32);
            let (ix1, iy1) = ((ix + 1).min(crop - 1), (iy + 1).min(crop - 1));
            for c in 0..3 {
                let at = |px: u32, py: u32| image.pixel(x0 + px, y0 + py)[c] as f32;
                let top = at(ix, iy) * (1.0 - fx) + at(ix1, iy) * fx;
                let bottom = at(ix, iy1) * (1.0 - fx) + at(ix1, iy1) * fx;
                out.pixel_mut(x, y)[c] = (top * (1.0 - fy) + bottom * fy).round() as u8;
            }
        }
    }
    out
}
