//! The run loop end to end on a synthetic room: offline and real time, interruption, corrupt frames.

use std::sync::atomic::{AtomicBool, Ordering};

use matfusion_io::{open_dataset, DatasetConfig};
use matfusion_pipeline::{background_threads, run, write_run, PipelineConfig, Schedule, Segmenter, SimulatedSegmenter};
use matfusion_synth::{write_tum_folder, Preset, Sequence, SynthConfig, TextureLibrary, TextureSearch};

fn synthetic_folder(dir: &std::path::Path, frames: usize) -> std::path::PathBuf {
    let library = TextureLibrary::load(&TextureSearch::default());
    let config =
        SynthConfig { preset: Preset::Office, seed: 8301, frames, width: 320, height: 240, ..Default::default() };
    let sequence = Sequence::new(&config, &library).unwrap();
    let out = dir.join("office");
    write_tum_folder(&sequence, &out, |_| {}).unwrap();
    out
}

fn config() -> PipelineConfig {
    let mut config = PipelineConfig::default();
    config.map.voxel_size = 0.02;
    config
}

#[test]
fn offline_and_realtime_runs_write_every_output() {
    let dir = tempfile::tempdir().unwrap();
    let data = synthetic_folder(dir.path(), 60);
    let dataset = open_dataset(&data, &DatasetConfig::default()).unwrap();
    let stop = AtomicBool::new(false);
    let segmenter = Box::new(SimulatedSegmenter::default());
    let result = run(dataset.as_ref(), 60, &config(), Some(segmenter), Schedule::Offline, &stop, |_| {}).unwrap();
    let s = &result.summary;
    assert_eq!((s.frames, s.frames_tracked, s.dropped_frames), (60, 60, 0), "{s:?}");
    assert!(s.keyframes >= 3 && s.keyframes_labelled == s.keyframes, "{s:?}");
    assert!(s.ate_rmse_m.unwrap() < 0.02, "{s:?}");
    assert!(!s.interrupted && s.unreadable_frames.is_empty());
    assert_eq!(result.keyframes.iter().filter(|k| k.prediction.is_some()).count(), s.keyframes);
    // The stages' ends in the order a run finishes them (the mapper last: it takes the final poses), within its
    // wall time.
    let e = s.ends;
    assert!(0.0 < e.tracking_s && e.tracking_s <= e.optimisation_s && e.optimisation_s <= e.mapping_s, "{e:?}");
    assert!(0.0 < e.segmentation_s && e.segmentation_s <= s.wall_s && e.mapping_s <= s.wall_s, "{e:?} {s:?}");
    let out = dir.path().join("run");
    std::fs::create_dir(&out).unwrap();
    write_run(&out, &result, &config()).unwrap();
    for file in [
        "trajectory.txt",
        "keyframes.txt",
        "map.ply",
        "mesh.ply",
        "materials.csv",
        "summary.json",
        "config.toml",
        "map.mfmap",
    ] {
        assert!(out.join(file).is_file(), "{file}");
    }
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["frames"], 60);
    assert!(summary["realtime_factor"].as_f64().unwrap() > 0.0);
    assert!(summary["ate_rmse_m"].as_f64().unwrap() < 0.02);
    assert_eq!(summary["ends"]["mapping_s"].as_f64(), Some(e.mapping_s));
    // The written config reads back as the effective one.
    assert_eq!(PipelineConfig::from_toml_file(&out.join("config.toml")).unwrap(), config());

    // Real time: every frame is either tracked or counted as dropped, and every keyframe is labelled.
    let segmenter = Box::new(SimulatedSegmenter::default());
    let result = run(dataset.as_ref(), 60, &config(), Some(segmenter), Schedule::Realtime, &stop, |_| {}).unwrap();
    let s = &result.summary;
    assert_eq!(s.frames_tracked + s.dropped_frames + s.lost_frames + s.slam.skipped_frames, 60, "{s:?}");
    assert_eq!(s.keyframes_labelled, s.keyframes);
    // Real time cannot finish before the recording has played (2 s at 30 Hz, less one frame).
    assert!(s.wall_s >= 59.0 / 30.0 - 0.05, "{}", s.wall_s);
    assert!(s.ends.tracking_s >= 59.0 / 30.0 - 0.05, "{:?}", s.ends);
}

#[test]
fn interruption_and_corrupt_frames_leave_a_complete_map() {
    let dir = tempfile::tempdir().unwrap();
    let data = synthetic_folder(dir.path(), 40);
    // Frame 20's colour image is replaced by garbage.
    let rgb = std::fs::read_to_string(data.join("rgb.txt")).unwrap();
    let name =
        rgb.lines().filter(|l| !l.starts_with('#')).nth(20).unwrap().split_whitespace().nth(1).unwrap().to_string();
    std::fs::write(data.join(&name), b"not a png").unwrap();
    let dataset = open_dataset(&data, &DatasetConfig::default()).unwrap();
    let stop = AtomicBool::new(false);
    let result = run(dataset.as_ref(), 40, &config(), None, Schedule::Offline, &stop, |_| {}).unwrap();
    let s = &result.summary;
    assert_eq!(s.unreadable_frames.len(), 1, "{s:?}");
    assert_eq!(s.unreadable_frames[0].0, 20);
    assert!(s.unreadable_frames[0].1.contains(&name), "{:?}", s.unreadable_frames);
    assert_eq!(s.frames_tracked, 39);

    // Stopping after 15 frames: the map holds what was read, the summary says so.
    let result = run(dataset.as_ref(), 40, &config(), None, Schedule::Offline, &stop, |p| {
        if p.frames >= 15 {
            stop.store(true, Ordering::Relaxed);
        }
    })
    .unwrap();
    let s = &result.summary;
    assert!(s.interrupted && s.frames_tracked < 40 && s.frames_tracked >= 15, "{s:?}");
    assert!(!result.map.grid().is_empty());
    assert!(result.map.mesh().triangles.len() > 100);
}

#[test]
fn a_segmentation_interval_labels_fewer_keyframes_and_counts_the_rest() {
    let dir = tempfile::tempdir().unwrap();
    let data = synthetic_folder(dir.path(), 40);
    let dataset = open_dataset(&data, &DatasetConfig::default()).unwrap();
    let mut config = config();
    config.segmentation.min_interval_s = 1e6;
    let segmenter = Box::new(SimulatedSegmenter::default());
    let stop = AtomicBool::new(false);
    let result = run(dataset.as_ref(), 40, &config, Some(segmenter), Schedule::Offline, &stop, |_| {}).unwrap();
    let s = &result.summary;
    assert!(s.keyframes >= 2, "{s:?}");
    assert_eq!(s.keyframes_labelled, 1, "only the first keyframe is due");
    assert_eq!(s.keyframes_not_segmented, s.keyframes - 1);
    assert_eq!(result.keyframes.iter().filter(|k| k.prediction.is_some()).count(), 1);
    config.segmentation.min_interval_s = f64::NAN;
    assert!(config.validate().is_err());
}

/// The simulated segmenter, noting the size of the rayon pool it is called in.
struct PoolNoting {
    inner: SimulatedSegmenter,
    pool_sizes: std::sync::Arc<std::sync::Mutex<Vec<usize>>>,
}

impl Segmenter for PoolNoting {
    fn name(&self) -> String {
        self.inner.name()
    }

    fn segment(
        &mut self,
        frame: &matfusion_core::RgbdFrame,
    ) -> matfusion_core::Result<matfusion_core::ClassProbabilities> {
        self.pool_sizes.lock().unwrap().push(rayon::current_num_threads());
        self.inner.segment(frame)
    }
}

#[test]
fn the_segmentation_worker_runs_in_a_pool_of_the_configured_size() {
    let dir = tempfile::tempdir().unwrap();
    let data = synthetic_folder(dir.path(), 20);
    let dataset = open_dataset(&data, &DatasetConfig::default()).unwrap();
    let stop = AtomicBool::new(false);
    for threads in [0, 3] {
        let mut config = config();
        config.segmentation.threads = threads;
        let pool_sizes = std::sync::Arc::default();
        let segmenter =
            PoolNoting { inner: SimulatedSegmenter::default(), pool_sizes: std::sync::Arc::clone(&pool_sizes) };
        let result =
            run(dataset.as_ref(), 20, &config, Some(Box::new(segmenter)), Schedule::Offline, &stop, |_| {}).unwrap();
        let expected = if threads == 0 { background_threads() } else { threads };
        let seen = pool_sizes.lock().unwrap().clone();
        assert!(!seen.is_empty() && seen.iter().all(|&n| n == expected), "threads {threads}: {seen:?}");
        let t = result.summary.threads;
        assert_eq!(
            (t.segmentation, t.mapping, t.tracking),
            (expected, background_threads(), rayon::current_num_threads())
        );
    }
    let mut config = config();
    config.mapping.threads = 100_000;
    let error = config.validate().unwrap_err().to_string();
    assert!(error.contains("mapping.threads = 100000"), "{error}");
}

#[test]
fn an_mcap_and_a_ros1_bag_of_a_synthetic_sequence_give_the_folders_trajectory() {
    let dir = tempfile::tempdir().unwrap();
    let data = synthetic_folder(dir.path(), 40);
    let folder = open_dataset(&data, &DatasetConfig::default()).unwrap();
    let stop = AtomicBool::new(false);
    let trajectory = |dataset: &dyn matfusion_io::Dataset| {
        let result = run(dataset, 40, &config(), None, Schedule::Offline, &stop, |_| {}).unwrap();
        assert_eq!(result.summary.frames_tracked, 40);
        assert!(result.summary.ate_rmse_m.expect("ground truth") < 0.02, "{:?}", result.summary);
        result.trajectory
    };
    let expected = trajectory(folder.as_ref());
    for name in ["office.mcap", "office.bag"] {
        let path = dir.path().join(name);
        matfusion_io::write_recording(folder.as_ref(), &path, usize::MAX, |_| {}).unwrap();
        let recording = open_dataset(&path, &DatasetConfig::default()).unwrap();
        let got = trajectory(recording.as_ref());
        assert_eq!(got.len(), expected.len(), "{name}");
        for ((i, ta, a), (j, tb, b)) in expected.iter().zip(&got) {
            assert_eq!(i, j, "{name}");
            assert!((ta - tb).abs() < 1e-6, "{name}: frame {i} at {ta} vs {tb}");
            assert!((a.translation.vector - b.translation.vector).norm() < 1e-9, "{name}: frame {i}");
            assert!(a.rotation.angle_to(&b.rotation) < 1e-9, "{name}: frame {i}");
        }
    }
}

/// A dataset that counts the frames read from it.
struct CountingReads {
    inner: Box<dyn matfusion_io::Dataset>,
    reads: std::sync::atomic::AtomicUsize,
}

impl matfusion_io::Dataset for CountingReads {
    fn header(&self) -> &matfusion_io::dataset::DatasetHeader {
        self.inner.header()
    }
    fn len(&self) -> usize {
        self.inner.len()
    }
    fn timestamp(&self, index: usize) -> f64 {
        self.inner.timestamp(index)
    }
    fn frame(&self, index: usize) -> matfusion_core::Result<matfusion_core::RgbdFrame> {
        self.reads.fetch_add(1, Ordering::Relaxed);
        self.inner.frame(index)
    }
    fn listed_images(&self) -> (usize, usize) {
        self.inner.listed_images()
    }
    fn image_paths(&self, index: usize) -> (std::path::PathBuf, std::path::PathBuf) {
        self.inner.image_paths(index)
    }
}

/// The simulated segmenter, taking longer than the two-second recording for the first keyframe, so that the
/// tracker falls behind the camera.
struct SlowStart(SimulatedSegmenter, bool);

impl Segmenter for SlowStart {
    fn name(&self) -> String {
        self.0.name()
    }

    fn segment(
        &mut self,
        frame: &matfusion_core::RgbdFrame,
    ) -> matfusion_core::Result<matfusion_core::ClassProbabilities> {
        if !std::mem::replace(&mut self.1, true) {
            std::thread::sleep(std::time::Duration::from_millis(2500));
        }
        self.0.segment(frame)
    }
}

#[test]
fn real_time_drops_frames_before_reading_them_and_still_labels_every_keyframe() {
    let dir = tempfile::tempdir().unwrap();
    let data = synthetic_folder(dir.path(), 60);
    let dataset =
        CountingReads { inner: open_dataset(&data, &DatasetConfig::default()).unwrap(), reads: Default::default() };
    // One keyframe waiting at most: while the slow segmenter works, the tracker waits for the keyframe queue, and
    // the frames behind it find their own queue full.
    let mut config = config();
    config.queues.keyframes = 1;
    config.queues.frames = 1;
    let stop = AtomicBool::new(false);
    let segmenter = Box::new(SlowStart(SimulatedSegmenter::default(), false));
    let result = run(&dataset, 60, &config, Some(segmenter), Schedule::Realtime, &stop, |_| {}).unwrap();
    let s = &result.summary;
    let keyframes: Vec<usize> = result.keyframes.iter().map(|k| k.index).collect();
    assert!(s.dropped_frames > 0, "keyframes at {keyframes:?}: {s:?}");
    assert_eq!(s.frames_tracked + s.dropped_frames + s.lost_frames + s.slam.skipped_frames, 60, "{s:?}");
    assert_eq!(s.keyframes_labelled, s.keyframes, "{s:?}");
    // Frames dropped for a full queue are not read first (a frame can still be dropped after reading, when the
    // queue fills while it is decoded).
    let reads = dataset.reads.load(Ordering::Relaxed);
    assert!(reads < 60 && reads + s.dropped_frames >= 60, "{reads} read, {} dropped", s.dropped_frames);
}
