//! A keyframe's segmentation as `matfusion run` does it (the built-in model at its input size, CRF-RNN on the
//! grid of a run, probabilities at the network's resolution), N times: for counting instructions under cachegrind,
//! where wall time is too noisy (a shared machine). Run it with two counts and take the difference, which leaves
//! out the model loading.
//!
//! ```text
//! cargo build --release -p matfusion-segment --example keyframe_instructions
//! RAYON_NUM_THREADS=1 valgrind --tool=cachegrind --cache-sim=no target/release/examples/keyframe_instructions 3
//! RAYON_NUM_THREADS=1 valgrind --tool=cachegrind --cache-sim=no target/release/examples/keyframe_instructions 1
//! ```

use std::error::Error;
use std::path::PathBuf;

use burn::tensor::Device;
use matfusion_segment::model::Resolution;
use matfusion_segment::SegmentationModel;

/// The grid of `matfusion run`'s keyframes (`matfusion_pipeline::RUN_CRF_SUBSAMPLE`, a crate this one does not see).
const RUN_CRF_SUBSAMPLE: usize = 2;

fn main() -> Result<(), Box<dyn Error>> {
    let count: usize = std::env::args().nth(1).ok_or("usage: keyframe_instructions N")?.parse()?;
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../../shared/data/tum_fr1_rpy_head/rgb/1305031237.493702.png");
    let rgb = matfusion_io::images::read_colour(&path)?;
    let device = Device::flex();
    let mut model = SegmentationModel::load_default(&device)?;
    model.net = model.net.with_crf_subsample(RUN_CRF_SUBSAMPLE);
    for _ in 0..count {
        drop(model.predict_at(&rgb, None, None, Resolution::Network, &device)?);
    }
    Ok(())
}
