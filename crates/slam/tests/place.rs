//! Place recognition and keypoint lifting on the synthetic world.

use matfusion_slam::features::{grey_of, FeatureExtractor, OrbConfig, OrbExtractor};
use matfusion_slam::keyframe::lift_features;
use matfusion_slam::place::{PlaceConfig, Vocabulary};
use matfusion_slam::pyramid::{intensity_of, PyramidConfig};
use matfusion_synth::{PathKind, Preset, Sequence, SynthConfig, TextureLibrary, TextureSearch};

#[test]
fn the_same_place_scores_above_another_place_and_keypoints_lift_to_the_truth() {
    let library = TextureLibrary::load(&TextureSearch::default());
    let mut config = SynthConfig { preset: Preset::Office, seed: 44, frames: 240, ..Default::default() };
    config.path.kind = PathKind::Loop;
    config.depth_noise.enabled = false;
    let sequence = Sequence::new(&config, &library).unwrap();
    let orb = OrbExtractor::new(&OrbConfig::default());
    let indices = [0, 4, 60, 100, 140, 180, 236];
    let frames: Vec<_> = indices.iter().map(|&i| sequence.rgbd_frame(i).unwrap()).collect();
    let features: Vec<_> = frames
        .iter()
        .map(|f| orb.extract(&grey_of(&intensity_of(&f.colour)), f.colour.width(), f.colour.height()).unwrap())
        .collect();
    assert!(features.iter().all(|f| f.len() > 300), "{:?}", features.iter().map(|f| f.len()).collect::<Vec<_>>());

    let documents: Vec<_> = features.iter().map(|f| f.descriptors.clone()).collect();
    let vocabulary = Vocabulary::train(&documents, &PlaceConfig { words: 256, ..Default::default() }).unwrap();
    let bows: Vec<_> = features.iter().map(|f| vocabulary.transform(&f.descriptors)).collect();
    let self_score = bows[0].score(&bows[0]);
    assert!((self_score - 1.0).abs() < 1e-4, "{self_score}");
    // Frame 4 is a step away from 0, and 236 closes the loop back to 0; 60–180 look elsewhere in the room.
    let near = bows[0].score(&bows[1]).min(bows[0].score(&bows[6]));
    let far = (2..6).map(|k| bows[0].score(&bows[k])).fold(0.0f32, f32::max);
    assert!(near > far, "near {near:.3}, best of the others {far:.3}");

    // Lifted keypoints land on the rendered surface: project back with the ground-truth depth.
    let camera = *sequence.camera();
    let points = lift_features(&features[0], &frames[0], &camera, &PyramidConfig::default());
    let lifted = points.iter().flatten().count();
    assert!(lifted > features[0].len() / 3, "{lifted} of {} lifted", features[0].len());
    for (k, p) in features[0].keypoints.iter().zip(&points) {
        if let Some(p) = p {
            let pixel = camera.project(p).unwrap();
            assert!((pixel.x - k.x as f64).abs() < 1e-6 && (pixel.y - k.y as f64).abs() < 1e-6);
            assert!(p.z >= 0.3 && p.z <= 5.0);
        }
    }
}
