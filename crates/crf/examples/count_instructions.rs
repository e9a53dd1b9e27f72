//! A fixed amount of CRF work for counting instructions, which this crate's speed work is measured by where wall
//! time is too noisy (a shared machine): run it under cachegrind twice and take the difference, which leaves out
//! the loading and setup.
//!
//! ```text
//! cargo build --release -p matfusion-crf --example count_instructions
//! RAYON_NUM_THREADS=1 valgrind --tool=cachegrind --cache-sim=no target/release/examples/count_instructions potts 5
//! RAYON_NUM_THREADS=1 valgrind --tool=cachegrind --cache-sim=no target/release/examples/count_instructions potts 1
//! ```
//!
//! Modes (the image is the TUM frame of `../shared/bench/densecrf_bench.py`, 23 classes, unaries −ln(0.05 + u)
//! with u uniform):
//! - `potts N`: N iterations of pydensecrf's model at 640×480 (Potts, symmetric normalisation, self messages).
//! - `crf-rnn N`: N iterations of the CRF-RNN layer's inference at 320×240 (learned matrices, no self messages,
//!   divide-by-ones, pixel-major energies).
//! - `appearance N`: N builds of the CRF-RNN appearance kernel at 320×240 (lattice, normaliser, self weights).
//! - `potts-setup N`: N builds of pydensecrf's model at 640×480 (both kernels, the smoothness kernel not reused).

use std::error::Error;
use std::path::PathBuf;

use matfusion_crf::kernel::bilateral_features;
use matfusion_crf::{ClassMatrix, DenseCrf, DenseCrfConfig, Kernel, Normalization, PairwiseTerm};

const CLASSES: usize = 23;

fn main() -> Result<(), Box<dyn Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let (mode, count) = match args.as_slice() {
        [mode, count] => (mode.as_str(), count.parse::<usize>()?),
        _ => return Err("usage: count_instructions potts|crf-rnn|appearance|potts-setup N".into()),
    };
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../../shared/data/tum_fr1_rpy_head/rgb/1305031237.493702.png");
    let image = image::open(&path).map_err(|e| format!("{}: {e}", path.display()))?.into_rgb8();
    let (w, h) = (image.width() as usize, image.height() as usize);
    let rgb = image.into_raw();
    let unary = |n: usize| -> Vec<f32> {
        matfusion_crf::testing::uniform_f32(2, n * CLASSES).iter().map(|v| -(0.05 + v).ln()).collect()
    };
    // Every other pixel of every other row: the network's input size.
    let (w2, h2) = (w / 2, h / 2);
    let half: Vec<u8> = (0..w2 * h2)
        .flat_map(|k| {
            let at = ((k / w2) * 2 * w + (k % w2) * 2) * 3;
            [rgb[at], rgb[at + 1], rgb[at + 2]]
        })
        .collect();
    match mode {
        "potts" => {
            let crf = DenseCrfConfig::default().build(&rgb, w, h, CLASSES, None)?;
            drop(crf.infer_planar(&unary(w * h), count)?);
        }
        "crf-rnn" => {
            let config =
                DenseCrfConfig { exclude_self: true, normalization: Normalization::DivideByOnes, ..Default::default() };
            let [smooth, appearance] = config.kernels(&half, w2, h2, None)?;
            let matrix = |seed: u64, scale: f64| {
                let values = matfusion_crf::testing::uniform_f32(seed, CLASSES * CLASSES);
                ClassMatrix::new(CLASSES, values.iter().map(|&v| scale * v as f64).collect())
            };
            let terms = vec![
                PairwiseTerm { kernel: smooth, weight: matrix(4, 3.0)? },
                PairwiseTerm { kernel: appearance, weight: matrix(5, 10.0)? },
            ];
            let crf = DenseCrf::new(CLASSES, terms, matrix(6, 1.0)?)?;
            let energies = matfusion_crf::planar_to_interleaved(&unary(w2 * h2), CLASSES);
            drop(crf.marginals(&energies, count)?);
        }
        "appearance" => {
            let features = bilateral_features(&half, w2, h2, 80.0, 13.0);
            for _ in 0..count {
                drop(Kernel::new(&features, 5, Normalization::DivideByOnes, true)?);
            }
        }
        "potts-setup" => {
            for _ in 0..count {
                Kernel::clear_position_cache();
                drop(DenseCrfConfig::default().build(&rgb, w, h, CLASSES, None)?);
            }
        }
        other => return Err(format!("unknown mode {other}: potts, crf-rnn, appearance or potts-setup").into()),
    }
    Ok(())
}
