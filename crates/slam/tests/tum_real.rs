//! SLAM on the real head of TUM fr1/rpy (240 frames, fast rotations, Kinect v1 with rolling shutter).

mod common;

use matfusion_core::{DepthImage, Image, RgbdFrame};
use matfusion_io::{open_dataset, Dataset, DatasetConfig};
use matfusion_slam::{run_sequence, Slam, SlamConfig, SlamError, TrackingState};

fn open() -> Option<Box<dyn Dataset>> {
    let dir = common::shared_data("tum_fr1_rpy_head")?;
    Some(open_dataset(&dir, &DatasetConfig::default()).expect("the shared TUM folder opens"))
}

/// Measured 2.20 cm with the defaults (1.92 cm with the keyframe of every 2.5th frame before keyframe reuse and
/// visibility overlap; Open3D's colour odometry: 6.4 cm on the same frames; a camera that never moves: 5.0 cm). The bound leaves room for platform differences, not for a regression to odometry-level drift.
const ATE_BOUND_M: f64 = 0.028;

#[test]
fn fr1_rpy_head_is_tracked_within_the_ate_bound() {
    let Some(dataset) = open() else { return };
    let ground_truth = dataset.header().ground_truth.clone().expect("fr1/rpy has ground truth");
    let mut slam = Slam::new(SlamConfig::default(), dataset.header().camera).unwrap();
    let report = run_sequence(&mut slam, dataset.len(), |i| dataset.frame(i), |_| {}).unwrap();
    assert!(report.unreadable.is_empty(), "{:?}", report.unreadable);
    assert_eq!(report.trajectory.len(), 240, "every frame tracked: {:?}", report.stats);
    assert_eq!(report.stats.lost_frames, 0);
    assert!(report.stats.loop_closures > 0, "fr1/rpy revisits its views: {:?}", report.stats);
    // The sweeps revisit their views: keyframes are reused, not piled up (94 for 240 frames before reuse).
    assert!(report.stats.keyframes_reused > 0 && report.stats.keyframes < 60, "{:?}", report.stats);
    let ate = common::ate_m(&ground_truth, &report.trajectory);
    assert!(ate < ATE_BOUND_M, "ATE {ate:.4} m ≥ {ATE_BOUND_M} m ({:?})", report.stats);
}

/// Frames 0–59 forward, then the same frames backward: on the way back the camera passes every view of the way
/// out, so the tracker must switch to those keyframes instead of making new ones. Without reuse the way back makes
/// as many keyframes as the way out.
#[test]
fn a_camera_sweeping_back_reuses_its_keyframes() {
    let Some(dataset) = open() else { return };
    let order: Vec<usize> = (0..60).chain((0..60).rev()).collect();
    let read = |k: usize| -> Result<RgbdFrame, matfusion_core::Error> {
        let mut frame = dataset.frame(order[k])?;
        frame.index = k;
        frame.timestamp = k as f64 / 30.0;
        Ok(frame)
    };
    let run = |config: SlamConfig| {
        let mut slam = Slam::new(config, dataset.header().camera).unwrap();
        let mut keyframe_at = Vec::new();
        let report = run_sequence(&mut slam, order.len(), read, |o| keyframe_at.push(o.keyframe)).unwrap();
        let back = keyframe_at[60..].iter().filter(|&&k| k).count();
        (report.stats, back)
    };
    let (reusing, back) = run(SlamConfig::default());
    let mut without = SlamConfig::default();
    without.keyframes.reuse_within = 0.0;
    let (not_reusing, back_without) = run(without);
    assert_eq!(reusing.lost_frames, 0, "{reusing:?}");
    assert!(reusing.keyframes_reused > 0, "{reusing:?}");
    assert!(
        back * 2 <= back_without,
        "keyframes on the way back: {back} reusing, {back_without} not ({not_reusing:?})"
    );
}

/// With motion and overlap thresholds that never ask for a keyframe, the view turns away from the first keyframe
/// until alignment against it fails; the frame before is then promoted to a keyframe and tracking goes on.
#[test]
fn an_untrackable_frame_promotes_the_one_before_it_instead_of_being_lost() {
    let Some(dataset) = open() else { return };
    let mut config = SlamConfig::default();
    config.keyframes.max_translation_m = 10.0;
    config.keyframes.max_rotation_deg = 180.0;
    config.keyframes.min_overlap = 0.0;
    config.keyframes.min_correspondences = 0.0;
    let mut slam = Slam::new(config, dataset.header().camera).unwrap();
    let report = run_sequence(&mut slam, 120, |i| dataset.frame(i), |_| {}).unwrap();
    assert!(report.stats.keyframes_promoted > 0, "{:?}", report.stats);
    assert_eq!(report.stats.lost_frames, 0, "{:?}", report.stats);
    assert_eq!(report.stats.keyframes, report.stats.keyframes_promoted + 1, "{:?}", report.stats);
}

/// Frames 100–104 lose their depth, 105–109 are black with a flat wall as depth (nothing to align to): tracking
/// must skip the first, report the second as lost, and relocalise on the real frames after.
#[test]
fn black_and_depthless_frames_are_lost_then_relocalised() {
    let Some(dataset) = open() else { return };
    let ground_truth = dataset.header().ground_truth.clone().unwrap();
    let read = |i: usize| -> Result<RgbdFrame, matfusion_core::Error> {
        let mut frame = dataset.frame(i)?;
        let (w, h) = (frame.colour.width(), frame.colour.height());
        if (100..105).contains(&i) {
            frame.depth = DepthImage::new(Image::filled(w, h, 1, 0u16), frame.depth.scale)?;
        } else if (105..110).contains(&i) {
            frame.colour = Image::filled(w, h, 3, 0u8);
            frame.depth = DepthImage::new(Image::filled(w, h, 1, 5000u16), frame.depth.scale)?;
        }
        Ok(frame)
    };
    let mut slam = Slam::new(SlamConfig::default(), dataset.header().camera).unwrap();
    let mut states = Vec::new();
    let report = run_sequence(&mut slam, dataset.len(), read, |o| states.push((o.index, o.state))).unwrap();
    let s = &report.stats;
    assert_eq!(s.skipped_frames, 5, "{s:?}");
    assert!(s.lost_frames >= 5, "{s:?}");
    assert!(s.relocalisations >= 1, "{s:?}");
    assert!(states[100..105].iter().all(|&(_, st)| st == TrackingState::SkippedNoDepth));
    assert!(states[105..110].iter().all(|&(_, st)| st == TrackingState::Lost));
    let tracked_after = states[110..].iter().filter(|&&(_, st)| st == TrackingState::Tracking).count();
    assert!(tracked_after >= 125, "{tracked_after} of 130 frames after the gap tracked");
    // The relocalised trajectory is still one map.
    let ate = common::ate_m(&ground_truth, &report.trajectory);
    assert!(ate < 2.0 * ATE_BOUND_M, "ATE {ate:.4} m after relocalisation");
}

#[test]
fn a_frame_of_the_wrong_size_is_an_error_naming_it_and_a_run_skips_unusable_frames() {
    let Some(dataset) = open() else { return };
    let mut slam = Slam::new(SlamConfig::default(), dataset.header().camera).unwrap();
    let frame = dataset.frame(0).unwrap();
    let small = RgbdFrame {
        colour: Image::filled(320, 240, 3, 0u8),
        depth: DepthImage::new(Image::filled(320, 240, 1, 0u16), 5000.0).unwrap(),
        index: 7,
        ..frame
    };
    match slam.track(small) {
        Err(SlamError::Frame { index: 7, reason }) => assert!(reason.contains("320"), "{reason}"),
        other => panic!("expected a frame error, got {other:?}"),
    }
    // Frames that cannot be read or used are skipped and listed; the frames around them are tracked.
    let mut slam = Slam::new(SlamConfig::default(), dataset.header().camera).unwrap();
    let read = |i: usize| match i {
        2 => Err(matfusion_core::Error::Invalid("truncated".into())),
        3 => Ok(RgbdFrame { index: 3, colour: Image::filled(320, 240, 3, 0u8), ..dataset.frame(3)? }),
        _ => dataset.frame(i),
    };
    let mut tracked = Vec::new();
    let report = run_sequence(&mut slam, 6, read, |o| tracked.push((o.index, o.state))).unwrap();
    assert_eq!(report.unreadable.len(), 2, "{:?}", report.unreadable);
    assert_eq!(report.unreadable[0], (2, "truncated".to_string()));
    assert_eq!(report.unreadable[1].0, 3);
    assert!(report.unreadable[1].1.contains("320"), "{:?}", report.unreadable[1]);
    assert!(tracked.iter().all(|&(_, state)| state == TrackingState::Tracking), "{tracked:?}");
    assert_eq!(tracked.iter().map(|&(i, _)| i).collect::<Vec<_>>(), [0, 1, 4, 5]);
    assert_eq!(report.trajectory.len(), 4);
    // No frame usable: an error that names the first reason, not an empty report.
    let mut slam = Slam::new(SlamConfig::default(), dataset.header().camera).unwrap();
    let unreadable = |i: usize| Err::<RgbdFrame, _>(format!("frame {i} truncated"));
    match run_sequence(&mut slam, 3, unreadable, |_| {}) {
        Err(e @ SlamError::NothingTracked { frames: 3, unreadable: 3, without_depth: 0, .. }) => assert_eq!(
            e.to_string(),
            "no frame could be tracked (3 of 3 frames unreadable, 0 without depth; frame 0: frame 0 truncated)"
        ),
        other => panic!("expected NothingTracked, got {other:?}"),
    }
}

/// Why keyframes are decided by visibility, not by correspondences: during fr1/rpy's fast turns (blur, rolling
/// shutter) a frame is seen almost whole by the frame just before it, yet keeps correspondences (both normals valid
/// and within 30°) for fewer than the 55 % at which a keyframe is due, so that rule made a keyframe of every frame
/// there (measured on frames 38–53: visibility 0.77–0.91, correspondences 0.38–0.51).
#[test]
fn consecutive_frames_in_a_fast_turn_see_each_other_while_correspondences_stay_low() {
    use matfusion_core::Pose;
    use matfusion_slam::icp::{align, IcpConfig};
    use matfusion_slam::pyramid::{FramePyramid, PyramidConfig};
    let Some(dataset) = open() else { return };
    let config = PyramidConfig::default();
    let pyramid = |i: usize| FramePyramid::new(&dataset.frame(i).unwrap(), &config);
    let result = align(&pyramid(42), &pyramid(43), &Pose::identity(), &IcpConfig::default());
    assert!(result.success, "{result:?}");
    let keyframes = SlamConfig::default().keyframes;
    assert!(result.visible > 0.75 && result.visible >= keyframes.min_overlap, "visible {:.3}", result.visible);
    assert!(result.overlap < keyframes.min_overlap, "correspondences {:.3}", result.overlap);
}
