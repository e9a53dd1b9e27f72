//! The shipped default model against a stated accuracy floor on synthetic frames it never saw (seeds 8960–8961 of
//! all five scene presets; training used 8600–8607, validation 8900–8901), with the textures CI installs.

use burn::tensor::Device;
use matfusion_segment::data::{render_synthetic, SyntheticData};
use matfusion_segment::train::evaluate;
use matfusion_segment::SegmentationModel;
use matfusion_synth::{TextureLibrary, TextureSearch};

/// Floors about 0.1 below what the shipped model measured on these 20 frames when it was committed (pixel accuracy
/// 0.950, mean IoU 0.724).
const PIXEL_ACCURACY_FLOOR: f64 = 0.85;
const MEAN_IOU_FLOOR: f64 = 0.60;

#[test]
fn shipped_model_beats_its_floor_on_unseen_synthetic_frames() {
    let library = TextureLibrary::load(&TextureSearch::default());
    if !library.missing_packages().is_empty() {
        assert!(
            std::env::var("CI").as_deref() != Ok("true"),
            "CI: texture packages missing: {:?}",
            library.missing_packages()
        );
        eprintln!(
            "skipped: the synthetic world's texture packages are not installed ({:?})",
            library.missing_packages()
        );
        return;
    }
    let device = Device::flex();
    let model = SegmentationModel::load_default(&device).unwrap();
    assert!(model.has_material_classes());
    assert!(!model.card.trained_on.is_empty() && !model.card.limitations.is_empty());
    let data = SyntheticData { seeds: vec![8960, 8961], frames_per_sequence: 2, ..SyntheticData::default() };
    let frames = render_synthetic(&data, &library).unwrap();
    let scores = evaluate(&model, &frames, &device).unwrap().scores();
    println!("{} frames: {scores:?}", frames.len());
    assert!(scores.pixel_accuracy > PIXEL_ACCURACY_FLOOR, "{scores:?}");
    assert!(scores.mean_iou > MEAN_IOU_FLOOR, "{scores:?}");
}
