//! Material fusion on the synthetic world: fusing view-dependent segmenter errors over keyframes beats the
//! single frames, the calibrated rule is as accurate as the plain product and tempering lowers confidence, quantised storage
//! costs little, the voxel CRF adds to it.

use std::sync::Arc;

use matfusion_core::NUM_MATERIALS;
use matfusion_eval::simulated::{simulated_probabilities, SimulatedSegmenterConfig};
use matfusion_map::{
    regularise, FusionRule, MapConfig, MapCrfConfig, MapEvaluation, ScoredFrame, SemanticMap, SemanticStorage,
};
use matfusion_synth::{Preset, Sequence, SynthConfig, TextureLibrary, TextureSearch};

#[test]
fn fusion_beats_single_frames_on_a_synthetic_office() {
    let library = TextureLibrary::load(&TextureSearch::default());
    let config =
        SynthConfig { preset: Preset::Office, seed: 41, frames: 60, width: 320, height: 240, ..Default::default() };
    let sequence = Sequence::new(&config, &library).unwrap();
    let camera = *sequence.camera();
    let keyframes: Vec<_> = (0..config.frames).step_by(3).map(|i| (i, sequence.render(i))).collect();
    let segmenter = SimulatedSegmenterConfig::default();
    let predictions: Vec<_> = keyframes
        .iter()
        .map(|(i, f)| simulated_probabilities(&f.labels, NUM_MATERIALS, &segmenter, 100 + *i as u64).unwrap())
        .collect();
    let run = |rule: FusionRule, exponent: f32, storage: SemanticStorage, crf: bool| {
        let mut map_config = MapConfig { voxel_size: 0.02, ..MapConfig::default() };
        map_config.fusion.rule = rule;
        map_config.fusion.exponent = exponent;
        map_config.fusion.storage = storage;
        let mut map = SemanticMap::new(map_config, NUM_MATERIALS).unwrap();
        for ((i, frame), p) in keyframes.iter().zip(&predictions) {
            let depth = Arc::new(matfusion_core::DepthImage::new(frame.depth.clone(), 5000.0).unwrap());
            let colour = Arc::new(frame.colour.clone());
            map.integrate_keyframe(*i, depth, colour, camera, frame.world_from_camera, Some(p)).unwrap();
        }
        if crf {
            assert!(regularise(&mut map, &MapCrfConfig::default()).unwrap() > 1000);
        }
        let mut evaluation = MapEvaluation::new(NUM_MATERIALS, 0.05);
        for ((i, frame), p) in keyframes.iter().zip(&predictions) {
            let (labels, _) = p.argmax();
            evaluation
                .add_frame(
                    &map,
                    &ScoredFrame {
                        camera: &camera,
                        world_from_camera: &frame.world_from_camera,
                        truth_labels: &frame.labels,
                        truth_depth: &frame.view.depth,
                        prediction: Some(&labels),
                    },
                    &format!("frame {i}"),
                )
                .unwrap();
        }
        evaluation.scores()
    };
    let calibrated = run(FusionRule::Calibrated, 1.0, SemanticStorage::Full, false);
    let tempered = run(FusionRule::Calibrated, 0.5, SemanticStorage::Full, false);
    let plain = run(FusionRule::Plain, 1.0, SemanticStorage::Full, false);
    let quantised = run(FusionRule::Calibrated, 1.0, SemanticStorage::Quantised, false);
    let regularised = run(FusionRule::Calibrated, 1.0, SemanticStorage::Full, true);
    let frame = calibrated.frame.unwrap();
    eprintln!("frame {frame:?}\ncalibrated {:?}\nplain {:?}\nquantised {:?}", calibrated.map, plain.map, quantised.map);
    eprintln!(
        "surface error mean {} median {} completeness {}",
        calibrated.surface_error_mean_m, calibrated.surface_error_median_m, calibrated.completeness
    );
    assert!(calibrated.map.mean_iou > frame.mean_iou + 0.1, "map {:?} frame {frame:?}", calibrated.map);
    assert!(calibrated.map.pixel_accuracy > frame.pixel_accuracy + 0.1);
    assert!(calibrated.map.mean_iou >= plain.map.mean_iou - 0.01, "plain {:?}", plain.map);
    assert!((quantised.map.mean_iou - calibrated.map.mean_iou).abs() < 0.02, "quantised {:?}", quantised.map);
    // Confidence tracks accuracy within 0.15 for the default rule; tempering lowers it at the same accuracy.
    let gap = |s: &matfusion_map::MapScores| s.map_mean_confidence - s.map_labelled_accuracy;
    assert!(gap(&calibrated).abs() < 0.15, "confidence − accuracy {}", gap(&calibrated));
    eprintln!(
        "confidence: plain {} calibrated {} tempered {}; accuracy {}",
        plain.map_mean_confidence,
        calibrated.map_mean_confidence,
        tempered.map_mean_confidence,
        calibrated.map_labelled_accuracy
    );
    assert!(tempered.map_mean_confidence < calibrated.map_mean_confidence - 0.01);
    assert!((tempered.map.mean_iou - calibrated.map.mean_iou).abs() < 0.02);
    assert!(regularised.map.mean_iou > calibrated.map.mean_iou, "map CRF {:?}", regularised.map);
    assert!(calibrated.completeness > 0.9 && calibrated.surface_error_median_m < 0.01);
}
