//! Running the tracker over a whole sequence, with frames decoded on a second thread while the current one is
//! tracked (reading a PNG pair costs about as much as tracking it).

use std::sync::mpsc::sync_channel;
use std::time::Instant;

use matfusion_core::{Pose, RgbdFrame};

use crate::error::SlamError;
use crate::system::{FrameOutcome, Slam, SlamStats};

/// The result of a run.
#[derive(Debug, Clone)]
pub struct RunReport {
    /// `(frame index, timestamp, world_from_camera)` of every tracked frame, after the final optimisation.
    pub trajectory: Vec<(usize, f64, Pose)>,
    /// Counters.
    pub stats: SlamStats,
    /// Tracking time of each frame, seconds (reading excluded).
    pub frame_seconds: Vec<f64>,
    /// Frames skipped because they could not be read or used (wrong size, bad timestamp): index and reason.
    pub unreadable: Vec<(usize, String)>,
    /// Wall time of the whole run including reading, seconds.
    pub total_seconds: f64,
}

impl RunReport {
    /// Median tracking time per frame, milliseconds.
    pub fn median_ms(&self) -> f64 {
        let mut t = self.frame_seconds.clone();
        if t.is_empty() {
            return 0.0;
        }
        t.sort_by(f64::total_cmp);
        t[t.len() / 2] * 1e3
    }

    /// Mean tracking time per frame, milliseconds (keyframes, loop closures and optimisations included).
    pub fn mean_ms(&self) -> f64 {
        self.frame_seconds.iter().sum::<f64>() * 1e3 / self.frame_seconds.len().max(1) as f64
    }

    /// Frames per second over the whole run, reading included.
    pub fn fps(&self) -> f64 {
        self.frame_seconds.len() as f64 / self.total_seconds.max(1e-9)
    }
}

/// Tracks frames `0..len` read by `read` (called from a reader thread, in order), calling `on_frame` after each frame
/// given to the tracker (not for those listed as unreadable), then optimises the pose graph once more. A frame that
/// cannot be read or used is skipped and listed in [`RunReport::unreadable`] (a recording with a corrupt PNG in the
/// middle is still tracked; the tracker treats the gap like a fast motion); errors of the configuration or the pose
/// graph stop the run, and so does a run without one tracked frame ([`SlamError::NothingTracked`]).
pub fn run_sequence<E: std::fmt::Display + Send>(
    slam: &mut Slam,
    len: usize,
    read: impl Fn(usize) -> Result<RgbdFrame, E> + Sync,
    mut on_frame: impl FnMut(&FrameOutcome) + Send,
) -> Result<RunReport, SlamError> {
    let start = Instant::now();
    let mut frame_seconds = Vec::with_capacity(len);
    let mut unreadable = Vec::new();
    std::thread::scope(|scope| -> Result<(), SlamError> {
        let (sender, receiver) = sync_channel(3);
        let read = &read;
        scope.spawn(move || {
            for index in 0..len {
                if sender.send((index, read(index).map_err(|e| e.to_string()))).is_err() {
                    break;
                }
            }
        });
        // On a worker of the global pool (`rayon::scope` from outside the pool runs its body there): the tracker's
        // parallel loops then start on the thread that asks for them, instead of each being handed to the pool
        // while the asking thread sleeps until it is woken again.
        rayon::scope(|_| {
            for (index, frame) in receiver {
                let outcome = match frame.map(|frame| slam.track(frame)) {
                    Ok(Ok(outcome)) => outcome,
                    Err(message) | Ok(Err(SlamError::Frame { reason: message, .. })) => {
                        unreadable.push((index, message));
                        continue;
                    }
                    Ok(Err(e)) => return Err(e),
                };
                frame_seconds.push(outcome.seconds);
                on_frame(&outcome);
            }
            Ok(())
        })
    })?;
    slam.finish()?;
    let trajectory = slam.trajectory();
    if trajectory.is_empty() {
        return Err(SlamError::NothingTracked {
            frames: len,
            unreadable: unreadable.len(),
            without_depth: slam.stats().skipped_frames,
            first_unreadable: unreadable.into_iter().next(),
        });
    }
    Ok(RunReport {
        trajectory,
        stats: slam.stats().clone(),
        frame_seconds,
        unreadable,
        total_seconds: start.elapsed().as_secs_f64(),
    })
}
