//! The run loop: a reader thread, the tracker on the calling thread, a segmentation worker and a mapping worker,
//! joined by bounded channels. Frames travel forward once; loop closures send corrected keyframe poses to the
//! mapper, which re-integrates the keyframes that moved. The segmentation and mapping workers each run their
//! parallel loops in a rayon pool of their own (see `in_own_pool`; by default half the cores each); the tracker
//! runs on a worker of the global one.

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, RecvTimeoutError, SyncSender, TrySendError};
use std::sync::Arc;
use std::time::{Duration, Instant};

use serde::Serialize;

use matfusion_core::{
    ClassProbabilities, Error, Image, Pose, Result, RgbdFrame, StampedPose, Trajectory, NUM_MATERIALS,
};
use matfusion_eval::absolute_trajectory_error;
use matfusion_io::Dataset;
use matfusion_map::{KeyframeRecord, SemanticMap};
use matfusion_slam::{Slam, SlamStats};

use crate::config::PipelineConfig;
use crate::segmenter::Segmenter;

/// When frames are processed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Schedule {
    /// Every frame, as fast as possible.
    Offline,
    /// Frames arrive at the recording's timestamps; a frame that finds the tracker's queue full is dropped
    /// (counted). Keyframes are never dropped.
    Realtime,
}

/// Progress reported after each tracked frame.
#[derive(Debug, Clone, Copy)]
pub struct Progress {
    /// Frames handled so far (tracked, lost, dropped or unreadable).
    pub frames: usize,
    /// Frames in the run.
    pub total: usize,
    /// Wall time so far over sequence time so far.
    pub realtime_factor: f64,
}

/// Milliseconds per stage.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct StageTimes {
    /// Reading and decoding a frame (mean).
    pub read_ms_mean: f64,
    /// Tracking a frame (median).
    pub tracking_ms_median: f64,
    /// Tracking a frame (mean).
    pub tracking_ms_mean: f64,
    /// Segmenting a keyframe (mean).
    pub segmentation_ms_mean: f64,
    /// Integrating and fusing a keyframe (mean).
    pub mapping_ms_mean: f64,
    /// Re-integrating keyframes after pose corrections (total).
    pub reintegration_ms_total: f64,
}

/// Threads of each stage's rayon pool.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct StageThreads {
    /// The tracker (the global pool).
    pub tracking: usize,
    /// The segmentation worker.
    pub segmentation: usize,
    /// The mapping worker.
    pub mapping: usize,
}

/// When each stage finished its last work, seconds from the start of the run: the critical path of a run whose
/// real-time factor is above 1 (the stage that finishes last after the tracker is the one behind).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct StageEnds {
    /// The tracker's last frame.
    pub tracking_s: f64,
    /// The final pose-graph optimisation, after the last frame.
    pub optimisation_s: f64,
    /// The segmentation worker's last keyframe.
    pub segmentation_s: f64,
    /// The mapper's last keyframe or re-integration (the final poses' included): the end of the run.
    pub mapping_s: f64,
}

/// What `summary.json` holds.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RunSummary {
    /// Frames in the run.
    pub frames: usize,
    /// Frames with a pose.
    pub frames_tracked: usize,
    /// Keyframes made by the tracker.
    pub keyframes: usize,
    /// Keyframes with material probabilities fused into the map.
    pub keyframes_labelled: usize,
    /// Frames dropped because the tracker was behind (real-time mode only).
    pub dropped_frames: usize,
    /// Frames that could not be read or used, with the reason.
    pub unreadable_frames: Vec<(usize, String)>,
    /// Keyframes not given to the segmenter because of `segmentation.min_interval_s` (they add geometry only).
    pub keyframes_not_segmented: usize,
    /// Keyframes whose segmentation failed, with the reason (they add geometry only).
    pub segmentation_failures: Vec<(usize, String)>,
    /// Frames the tracker lost.
    pub lost_frames: usize,
    /// Loop closures.
    pub loop_closures: usize,
    /// Keyframe re-integrations after pose corrections.
    pub reintegrated_keyframes: usize,
    /// Wall time, seconds.
    pub wall_s: f64,
    /// Time span of the processed frames in the recording, seconds.
    pub sequence_s: f64,
    /// `wall_s / sequence_s` (≤ 1: keeps up with the camera).
    pub realtime_factor: f64,
    /// Per-stage times.
    pub stages: StageTimes,
    /// Per-stage pool sizes.
    pub threads: StageThreads,
    /// When each stage finished.
    pub ends: StageEnds,
    /// Peak resident memory of the process, MB (Linux `VmHWM`; 0 where unknown).
    pub peak_memory_mb: f64,
    /// ATE RMSE against the dataset's ground truth, metres.
    pub ate_rmse_m: Option<f64>,
    /// The segmenter used.
    pub segmenter: String,
    /// Offline or real time.
    pub schedule: Schedule,
    /// Whether the run was stopped early (Ctrl-C); the outputs hold everything up to that point.
    pub interrupted: bool,
    /// The tracker's counters.
    pub slam: SlamStats,
}

/// Everything a run produced.
pub struct RunResult {
    /// `(frame index, timestamp, world_from_camera)` of every tracked frame, after the final optimisation.
    pub trajectory: Vec<(usize, f64, Pose)>,
    /// The keyframes, with their single-frame predictions.
    pub keyframes: Vec<KeyframeRecord>,
    /// The map.
    pub map: SemanticMap,
    /// The figures.
    pub summary: RunSummary,
}

/// A keyframe on its way to the segmenter and the mapper.
struct KeyframeJob {
    id: usize,
    frame: Arc<RgbdFrame>,
    world_from_camera: Pose,
}

enum MapperMessage {
    Keyframe(KeyframeJob, Option<ClassProbabilities>),
    /// Latest poses of all keyframes after an optimisation.
    Corrections(Vec<(usize, Pose)>),
}

/// What the mapper hands back.
struct MapperOutcome {
    map: SemanticMap,
    labelled: usize,
    reintegrated: usize,
    mapping_seconds: Vec<f64>,
    reintegration_seconds: f64,
}

/// Runs the whole system over frames `0..frames` of `dataset`. `stop` ends reading early (the frames already read
/// are finished and the map is complete up to them). Errors are for a broken setup (bad configuration, a map that
/// rejects a keyframe) and for a run in which no frame could be tracked (naming the first unreadable one); otherwise
/// unreadable frames and failed segmentations are counted and listed in the summary.
pub fn run(
    dataset: &dyn Dataset,
    frames: usize,
    config: &PipelineConfig,
    segmenter: Option<Box<dyn Segmenter>>,
    schedule: Schedule,
    stop: &AtomicBool,
    mut progress: impl FnMut(Progress) + Send,
) -> Result<RunResult> {
    config.validate()?;
    let frames = frames.min(dataset.len());
    if frames == 0 {
        return Err(Error::Invalid(format!("{}: no frames", dataset.root().display())));
    }
    let slam_error = |e: matfusion_slam::SlamError| Error::Invalid(e.to_string());
    let mut slam = Slam::new(config.slam.clone(), dataset.header().camera).map_err(slam_error)?;
    let map = SemanticMap::new(config.map.clone(), NUM_MATERIALS)?;
    let segmenter_name = segmenter.as_ref().map_or("none".to_string(), |s| s.name());
    let t0 = dataset.timestamp(0);
    let start = Instant::now();
    let dropped = AtomicUsize::new(0);
    let not_segmented = AtomicUsize::new(0);
    let min_interval_s = config.segmentation.min_interval_s;
    let mut unreadable = Vec::new();
    let mut tracking_seconds = Vec::new();
    let mut read_seconds = Vec::new();
    let mut keyframes: Vec<KeyframeRecord> = Vec::new();
    let mut keyframe_slot: HashMap<usize, usize> = HashMap::new();
    let mut handled = 0;
    let mut last_timestamp = t0;
    let mut ends = StageEnds::default();

    let (frame_tx, frame_rx) = sync_channel::<(usize, Result<RgbdFrame>, f64)>(config.queues.frames);
    let frame_queue = FrameQueue { capacity: config.queues.frames, queued: AtomicUsize::new(0) };
    let (job_tx, job_rx) = sync_channel::<KeyframeJob>(config.queues.keyframes);
    let (map_tx, map_rx) = sync_channel::<MapperMessage>(config.queues.keyframes);
    let (prediction_tx, prediction_rx) = std::sync::mpsc::channel::<Prediction>();
    let threads = StageThreads {
        tracking: rayon::current_num_threads(),
        segmentation: config.segmentation.effective_threads(),
        mapping: config.mapping.effective_threads(),
    };

    let mapper_outcome = std::thread::scope(|scope| -> Result<MapperOutcome> {
        let dropped = &dropped;
        let frame_queue = &frame_queue;
        scope.spawn(move || read_frames(dataset, frames, schedule, t0, start, stop, frame_tx, frame_queue, dropped));
        let segment_map_tx = map_tx.clone();
        let not_segmented = &not_segmented;
        let segmentation = scope.spawn(move || {
            in_own_pool("segment", threads.segmentation, || {
                segment_keyframes(segmenter, min_interval_s, not_segmented, job_rx, segment_map_tx, prediction_tx)
            });
            start.elapsed().as_secs_f64()
        });
        let correction_interval_s = config.mapping.correction_interval_s;
        let mapper = scope
            .spawn(move || in_own_pool("map", threads.mapping, || map_keyframes(map, map_rx, correction_interval_s)));

        // The tracker on a worker of the global pool, as `matfusion_slam::run_sequence` runs it.
        rayon::scope(|_| {
            'frames: for (index, frame, read_s) in frame_rx {
                frame_queue.queued.fetch_sub(1, Ordering::AcqRel);
                // Dropped frames never reach this loop, so every index up to this one has been handled.
                handled = index + 1;
                read_seconds.push(read_s);
                let frame = match frame {
                    Ok(frame) => frame,
                    Err(e) => {
                        unreadable.push((index, e.to_string()));
                        continue;
                    }
                };
                last_timestamp = frame.timestamp;
                let timestamp = frame.timestamp;
                let outcome = match slam.track(frame) {
                    Ok(outcome) => outcome,
                    Err(e) => {
                        unreadable.push((index, e.to_string()));
                        continue;
                    }
                };
                tracking_seconds.push(outcome.seconds);
                // Every keyframe made at this frame: usually the frame itself, sometimes also the frame before it
                // (promoted when this one could not be tracked against the reference).
                for kf in &slam.keyframes()[keyframes.len()..] {
                    let job = KeyframeJob {
                        id: kf.id,
                        frame: kf.frame.clone(),
                        world_from_camera: slam.keyframe_pose(kf.id),
                    };
                    keyframe_slot.insert(kf.id, keyframes.len());
                    keyframes.push(KeyframeRecord {
                        index: kf.frame.index,
                        timestamp: kf.frame.timestamp,
                        prediction: None,
                    });
                    // Blocking: keyframes are never dropped (real-time mode drops incoming frames instead).
                    if job_tx.send(job).is_err() {
                        break 'frames;
                    }
                }
                if outcome.loop_closures > 0 && map_tx.send(MapperMessage::Corrections(all_poses(&slam))).is_err() {
                    break;
                }
                let sequence = (timestamp - t0).max(1e-3);
                progress(Progress {
                    frames: handled,
                    total: frames,
                    realtime_factor: start.elapsed().as_secs_f64() / sequence,
                });
            }
        });
        ends.tracking_s = start.elapsed().as_secs_f64();
        drop(job_tx);
        slam.finish().map_err(slam_error)?;
        ends.optimisation_s = start.elapsed().as_secs_f64();
        let _ = map_tx.send(MapperMessage::Corrections(all_poses(&slam)));
        drop(map_tx);
        let outcome = mapper.join().map_err(|_| Error::Invalid("the mapping thread panicked".into()))?;
        ends.mapping_s = start.elapsed().as_secs_f64();
        ends.segmentation_s =
            segmentation.join().map_err(|_| Error::Invalid("the segmentation thread panicked".into()))?;
        outcome
    })?;

    // Single-frame predictions, for eval-map, matched to their keyframes.
    let mut segmentation_seconds = Vec::new();
    let mut segmentation_failures = Vec::new();
    for (id, result, seconds) in prediction_rx {
        let Some(&n) = keyframe_slot.get(&id) else { continue };
        segmentation_seconds.push(seconds);
        match result {
            Some(Ok(labels)) => keyframes[n].prediction = Some(labels),
            Some(Err(e)) => segmentation_failures.push((keyframes[n].index, e.to_string())),
            None => {}
        }
    }
    let trajectory = slam.trajectory();
    if trajectory.is_empty() && !stop.load(Ordering::Relaxed) {
        let nothing = matfusion_slam::SlamError::NothingTracked {
            frames,
            unreadable: unreadable.len(),
            without_depth: slam.stats().skipped_frames,
            first_unreadable: unreadable.first().cloned(),
        };
        return Err(Error::Invalid(format!("{}: {nothing}", dataset.root().display())));
    }
    let wall_s = start.elapsed().as_secs_f64();
    let sequence_s = (last_timestamp - t0).max(1e-3);
    let ate_rmse_m = dataset.ground_truth().and_then(|gt| {
        let poses =
            trajectory.iter().map(|&(_, timestamp, world_from_camera)| StampedPose { timestamp, world_from_camera });
        absolute_trajectory_error(gt, &Trajectory::new(poses.collect()), 0.02, false).ok().map(|a| a.translation.rmse)
    });
    let stats = slam.stats().clone();
    let summary = RunSummary {
        frames,
        frames_tracked: trajectory.len(),
        keyframes: stats.keyframes,
        keyframes_labelled: mapper_outcome.labelled,
        keyframes_not_segmented: not_segmented.load(Ordering::Relaxed),
        dropped_frames: dropped.load(Ordering::Relaxed),
        unreadable_frames: unreadable,
        segmentation_failures,
        lost_frames: stats.lost_frames,
        loop_closures: stats.loop_closures,
        reintegrated_keyframes: mapper_outcome.reintegrated,
        wall_s,
        sequence_s,
        realtime_factor: wall_s / sequence_s,
        stages: StageTimes {
            read_ms_mean: mean_ms(&read_seconds),
            tracking_ms_median: median_ms(&tracking_seconds),
            tracking_ms_mean: mean_ms(&tracking_seconds),
            segmentation_ms_mean: mean_ms(&segmentation_seconds),
            mapping_ms_mean: mean_ms(&mapper_outcome.mapping_seconds),
            reintegration_ms_total: mapper_outcome.reintegration_seconds * 1e3,
        },
        threads,
        ends,
        peak_memory_mb: peak_memory_mb(),
        ate_rmse_m,
        segmenter: segmenter_name,
        schedule,
        interrupted: stop.load(Ordering::Relaxed),
        slam: stats,
    };
    Ok(RunResult { trajectory, keyframes, map: mapper_outcome.map, summary })
}

fn all_poses(slam: &Slam) -> Vec<(usize, Pose)> {
    slam.keyframes().iter().map(|k| (k.id, slam.keyframe_pose(k.id))).collect()
}

/// The frames between the reader and the tracker: the channel's capacity and how many are in it (the channel
/// itself does not say), so that real time can drop a frame before decoding it.
struct FrameQueue {
    capacity: usize,
    queued: AtomicUsize,
}

/// The reader thread: decodes frames in order; in real time it waits for each frame's timestamp and drops a frame
/// that finds the queue full, before decoding it: a tracker that is behind leaves the reader's core to the other
/// stages instead of to frames that are thrown away (a colour and a depth PNG each).
#[allow(clippy::too_many_arguments)]
fn read_frames(
    dataset: &dyn Dataset,
    frames: usize,
    schedule: Schedule,
    t0: f64,
    start: Instant,
    stop: &AtomicBool,
    frame_tx: SyncSender<(usize, Result<RgbdFrame>, f64)>,
    queue: &FrameQueue,
    dropped: &AtomicUsize,
) {
    for index in 0..frames {
        if stop.load(Ordering::Relaxed) {
            break;
        }
        if schedule == Schedule::Realtime {
            // A gap past Duration's range (a bogus timestamp centuries on) is not waited for.
            let due = Duration::try_from_secs_f64((dataset.timestamp(index) - t0).max(0.0)).ok();
            if let Some(wait) = due.and_then(|due| due.checked_sub(start.elapsed())) {
                std::thread::sleep(wait);
            }
            if queue.queued.load(Ordering::Acquire) >= queue.capacity {
                dropped.fetch_add(1, Ordering::Relaxed);
                continue;
            }
        }
        let read_start = Instant::now();
        let frame = dataset.frame(index);
        let item = (index, frame, read_start.elapsed().as_secs_f64());
        // Counted before it is sent, so that the tracker's count of it never comes first.
        queue.queued.fetch_add(1, Ordering::AcqRel);
        // Err(true): the tracker has gone; Err(false): the queue was full (real time only).
        let sent = match schedule {
            Schedule::Offline => frame_tx.send(item).map_err(|_| true),
            Schedule::Realtime => frame_tx.try_send(item).map_err(|e| matches!(e, TrySendError::Disconnected(_))),
        };
        if let Err(disconnected) = sent {
            queue.queued.fetch_sub(1, Ordering::AcqRel);
            if disconnected {
                break;
            }
            dropped.fetch_add(1, Ordering::Relaxed);
        }
    }
}

/// A keyframe's single-frame prediction for the outputs: its id, its labels (or the segmenter's error; none
/// without a segmenter) and the seconds segmentation took.
type Prediction = (usize, Option<Result<Image<u8>>>, f64);

/// The segmentation worker: probabilities for each keyframe due (see `SegmentationConfig::min_interval_s`),
/// forwarded with it to the mapper; keyframes not due go to the mapper without probabilities and are counted.
fn segment_keyframes(
    mut segmenter: Option<Box<dyn Segmenter>>,
    min_interval_s: f64,
    not_segmented: &AtomicUsize,
    jobs: Receiver<KeyframeJob>,
    map_tx: SyncSender<MapperMessage>,
    predictions: std::sync::mpsc::Sender<Prediction>,
) {
    let mut last_segmented: Option<f64> = None;
    for job in jobs {
        let due = last_segmented.is_none_or(|t| job.frame.timestamp - t >= min_interval_s);
        let probabilities = match segmenter.as_mut() {
            Some(s) if due => {
                last_segmented = Some(job.frame.timestamp);
                let start = Instant::now();
                let result = s.segment(&job.frame);
                let seconds = start.elapsed().as_secs_f64();
                // Only the labels wait for the end of the run: the probabilities (7 MB at 320×240) go on to the
                // mapper, which keeps them in 16-bit form.
                let labels = result.as_ref().map(|p| p.argmax().0).map_err(|e| Error::Invalid(e.to_string()));
                let _ = predictions.send((job.id, Some(labels), seconds));
                result.ok()
            }
            Some(_) => {
                not_segmented.fetch_add(1, Ordering::Relaxed);
                None
            }
            None => {
                let _ = predictions.send((job.id, None, 0.0));
                None
            }
        };
        if map_tx.send(MapperMessage::Keyframe(job, probabilities)).is_err() {
            break;
        }
    }
}

/// The mapping worker: integrates keyframes with their latest known poses and re-integrates moved ones.
///
/// Keyframes come first. A pose correction is held until the queue is empty and at least `correction_interval_s`
/// have passed since the map last moved; the corrections that arrive meanwhile supersede it (each holds the pose of
/// every keyframe made so far), so the map moves once, to the last. The last correction, with the final poses, is
/// always applied. Loop closures come in bursts, and each re-integration removes and adds every keyframe it moves.
fn map_keyframes(
    mut map: SemanticMap,
    messages: Receiver<MapperMessage>,
    correction_interval_s: f64,
) -> Result<MapperOutcome> {
    let mut latest: HashMap<usize, Pose> = HashMap::new();
    let (mut labelled, mut reintegrated, mut reintegration_seconds) = (0, 0, 0.0);
    let mut mapping_seconds = Vec::new();
    let mut pending = false;
    let mut last_moved: Option<Instant> = None;
    let interval = Duration::try_from_secs_f64(correction_interval_s.max(0.0)).unwrap_or(Duration::MAX);
    // Re-integrates the keyframes the latest poses moved, counting them and the time it takes.
    let mut move_to_latest = |map: &mut SemanticMap, latest: &HashMap<usize, Pose>| -> Result<()> {
        let start = Instant::now();
        reintegrated += map.update_poses(|id| latest.get(&id).copied())?.reintegrated;
        reintegration_seconds += start.elapsed().as_secs_f64();
        Ok(())
    };
    loop {
        let wait = last_moved.map_or(Duration::ZERO, |t| interval.saturating_sub(t.elapsed()));
        let message = if !pending {
            messages.recv().ok()
        } else {
            match messages.recv_timeout(wait) {
                Ok(message) => Some(message),
                Err(RecvTimeoutError::Timeout) => {
                    move_to_latest(&mut map, &latest)?;
                    (pending, last_moved) = (false, Some(Instant::now()));
                    continue;
                }
                Err(RecvTimeoutError::Disconnected) => None,
            }
        };
        match message {
            Some(MapperMessage::Keyframe(job, probabilities)) => {
                let start = Instant::now();
                let pose = latest.get(&job.id).copied().unwrap_or(job.world_from_camera);
                let frame = &job.frame;
                map.integrate_keyframe(
                    job.id,
                    Arc::new(frame.depth.clone()),
                    Arc::new(frame.colour.clone()),
                    frame.camera,
                    pose,
                    probabilities.as_ref(),
                )?;
                labelled += probabilities.is_some() as usize;
                mapping_seconds.push(start.elapsed().as_secs_f64());
            }
            Some(MapperMessage::Corrections(poses)) => {
                latest.extend(poses);
                pending = true;
            }
            None => break,
        }
    }
    if pending {
        move_to_latest(&mut map, &latest)?;
    }
    Ok(MapperOutcome { map, labelled, reintegrated, mapping_seconds, reintegration_seconds })
}

/// Runs a stage in a rayon pool of its own with `threads` threads, so that its parallel loops queue behind its own
/// work only: in the shared global pool the tracker's short loops waited behind a segmentation's long ones
/// (tracking took 57 ms per frame during a run, 17 ms alone). The OS shares the cores between the pools. Falls back
/// to the global pool if a pool cannot be made.
fn in_own_pool<R: Send>(stage: &str, threads: usize, f: impl FnOnce() -> R + Send) -> R {
    let stage = stage.to_string();
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads.max(1))
        .thread_name(move |i| format!("{stage}-{i}"))
        .build();
    match pool {
        Ok(pool) => pool.install(f),
        Err(_) => f(),
    }
}

fn mean_ms(seconds: &[f64]) -> f64 {
    seconds.iter().sum::<f64>() / seconds.len().max(1) as f64 * 1e3
}

fn median_ms(seconds: &[f64]) -> f64 {
    let mut s = seconds.to_vec();
    s.sort_by(f64::total_cmp);
    s.get(s.len() / 2).copied().unwrap_or(0.0) * 1e3
}

/// Peak resident set size from `/proc/self/status` (Linux), MB.
fn peak_memory_mb() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find_map(|l| l.strip_prefix("VmHWM:"))
                .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<f64>().ok())
        })
        .map_or(0.0, |kb| kb / 1024.0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use matfusion_core::{DepthImage, Image, PinholeCamera};
    use matfusion_map::MapConfig;

    #[test]
    fn a_burst_of_corrections_moves_the_map_once_to_the_last() {
        let (w, h) = (32u32, 24u32);
        let depth =
            DepthImage::new(Image::from_vec(w, h, 1, vec![5000u16; (w * h) as usize]).unwrap(), 5000.0).unwrap();
        let colour = Image::from_vec(w, h, 3, vec![90u8; (w * h * 3) as usize]).unwrap();
        let camera = PinholeCamera::new(w, h, 30.0, 30.0, 15.5, 11.5);
        let frame = Arc::new(RgbdFrame::new(0, 0.0, colour, depth, camera).unwrap());
        let at = |x: f64| Pose::translation(x, 0.0, 0.0);
        let (tx, rx) = sync_channel(8);
        tx.send(MapperMessage::Keyframe(KeyframeJob { id: 4, frame, world_from_camera: at(0.0) }, None)).unwrap();
        tx.send(MapperMessage::Corrections(vec![(4, at(0.05))])).unwrap();
        tx.send(MapperMessage::Corrections(vec![(4, at(0.10))])).unwrap();
        drop(tx);
        let outcome = map_keyframes(SemanticMap::new(MapConfig::default(), NUM_MATERIALS).unwrap(), rx, 0.0).unwrap();
        assert_eq!(outcome.reintegrated, 1);
        let moved = outcome.map.keyframes()[0].world_from_camera;
        assert!((moved.translation.vector.x - 0.10).abs() < 1e-12, "{moved:?}");
    }
}
