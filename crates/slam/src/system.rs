//! The tracker and its back end: per frame, features + RANSAC for an initial pose, dense alignment against the
//! current keyframe, keyframe selection, loop closure and pose-graph optimisation, tracking loss and relocalisation.

use std::sync::Arc;
use std::time::Instant;

use matfusion_core::frame::UndistortMap;
use matfusion_core::se3::{rotation_angle, se3_log};
use matfusion_core::{DepthImage, PinholeCamera, Pose, RgbdFrame};
use nalgebra::{Matrix6, Point3};
use serde::{Deserialize, Serialize};

use crate::error::SlamError;
use crate::features::{grey_of, FeatureExtractor, Features, OrbConfig, OrbExtractor};
use crate::icp::{align, IcpConfig, IcpResult};
use crate::keyframe::{lift_features, Keyframe, KeyframeConfig, PyramidCache};
use crate::matching::{match_by_projection, match_mutual, MatchConfig};
use crate::place::{PlaceConfig, Vocabulary};
use crate::pose_graph::{adjoint, Edge, PoseGraph, PoseGraphConfig, Summary};
use crate::pyramid::{intensity_of, FramePyramid, PyramidConfig};
use crate::ransac::{ransac_rigid, RansacConfig, RansacFit};

/// Loop-closure settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LoopConfig {
    /// Search for loop closures (and extra constraints to nearby keyframes) at every new keyframe.
    pub enabled: bool,
    /// Keyframes whose centre is within this distance of the new keyframe's are candidates, metres.
    pub max_distance_m: f64,
    /// … and whose viewing direction is within this angle, degrees.
    pub max_angle_deg: f64,
    /// At most this many nearby candidates are verified (closest first).
    pub max_nearby: usize,
    /// Best-scoring appearance candidates verified, at least `min_keyframe_gap` keyframes back.
    pub appearance_candidates: usize,
    /// An appearance candidate must score at least this fraction of the new keyframe's score against its
    /// predecessor (DBoW's normalisation: the score a certain match reaches in this scene).
    pub min_relative_score: f32,
    /// Edges to keyframes this many or more keyframes back count as loop closures (nearer ones are local edges).
    pub min_keyframe_gap: usize,
    /// RANSAC inliers a candidate needs.
    pub min_inliers: usize,
    /// Dense overlap a verified candidate needs.
    pub min_overlap: f32,
    /// Huber threshold of loop edges on the Mahalanobis distance (robust against a wrong closure).
    pub huber: f64,
    /// Consistency gate: a closure may move the new keyframe relative to the candidate, against the current graph,
    /// by at most `gate_m + gate_m_per_motion × motion` metres and `gate_deg + gate_deg_per_motion × motion`
    /// degrees, where `motion` is the chain's motion between them (see `Keyframe::motion`). Corridors and offices
    /// repeat doors and textures; an aliased closure a door away fails this gate.
    pub gate_m: f64,
    /// See `gate_m`.
    pub gate_m_per_motion: f64,
    /// See `gate_m`.
    pub gate_deg: f64,
    /// See `gate_m`.
    pub gate_deg_per_motion: f64,
    /// Second consistency gate: the correction's squared Mahalanobis distance under the covariance the chain of
    /// tracking edges between the two keyframes has by its own edges' information (plus the closure's own) must not
    /// exceed this. The motion gate assumes a drift rate; a chain whose alignments were certain drifts far less, and
    /// on a 600-frame synthetic corridor (seed 33) an aliased closure 0.9 m along the corridor's repeated doors
    /// passed the motion gate (distance 17–45 σ by the chain) and pulled the trajectory 0.22 m off. The information
    /// of real alignments is optimistic: true closures on TUM fr1/rpy reach 28, hence 100 rather than χ²₆'s 22.5.
    pub gate_chi2: f64,
}

impl Default for LoopConfig {
    fn default() -> Self {
        LoopConfig {
            enabled: true,
            max_distance_m: 0.6,
            max_angle_deg: 35.0,
            max_nearby: 1,
            appearance_candidates: 2,
            min_relative_score: 0.6,
            min_keyframe_gap: 8,
            min_inliers: 25,
            min_overlap: 0.3,
            huber: 3.0,
            gate_m: 0.05,
            gate_m_per_motion: 0.05,
            gate_deg: 2.0,
            gate_deg_per_motion: 1.0,
            gate_chi2: 100.0,
        }
    }
}

/// Tracking-loss and relocalisation settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrackingConfig {
    /// A frame with less valid depth than this fraction is skipped (counted, not tracked).
    pub min_valid_depth: f64,
    /// Fewest guided matches before falling back to brute-force matching against the keyframe.
    pub min_guided_matches: usize,
    /// Largest plausible motion between consecutive frames; a larger dense result is a divergence, metres.
    pub max_frame_translation_m: f64,
    /// … degrees.
    pub max_frame_rotation_deg: f64,
    /// Keyframes tried when relocalising (best appearance scores first; all when there is no vocabulary yet).
    pub relocalisation_candidates: usize,
    /// After this many lost frames without relocalisation, a new keyframe is started at the last pose with a weak
    /// edge to the old map (the map continues instead of stopping; loop closure can still correct it).
    pub reinitialise_after_lost: usize,
    /// Distance-equivalent count of independent points behind an ICP information matrix (dense residuals are
    /// strongly correlated; using all of them would make every edge look far more certain than it is).
    pub effective_points: f64,
    /// Keyframe pyramids kept for alignment (the rest are rebuilt from their frames when needed).
    pub cached_pyramids: usize,
    /// When the alignment started from the RANSAC pose ends farther than this from the constant-velocity
    /// prediction, the alignment is also run from the prediction and the one with more correspondences is kept
    /// (a poor RANSAC pose can lead ICP into a wrong minimum), metres.
    pub cross_check_m: f64,
    /// … degrees.
    pub cross_check_deg: f64,
}

impl Default for TrackingConfig {
    fn default() -> Self {
        TrackingConfig {
            min_valid_depth: 0.1,
            min_guided_matches: 40,
            max_frame_translation_m: 0.3,
            max_frame_rotation_deg: 30.0,
            relocalisation_candidates: 5,
            reinitialise_after_lost: 30,
            effective_points: 400.0,
            cached_pyramids: 12,
            cross_check_m: 0.03,
            cross_check_deg: 3.0,
        }
    }
}

/// Everything the SLAM system can be tuned by (loadable from TOML; every field has a default).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SlamConfig {
    /// Resample frames to an ideal pinhole camera first (needed for lenses with distortion, e.g. TUM fr1).
    pub undistort: bool,
    /// Depth pyramid.
    pub pyramid: PyramidConfig,
    /// ORB extractor.
    pub orb: OrbConfig,
    /// Descriptor matching.
    pub matching: MatchConfig,
    /// RANSAC.
    pub ransac: RansacConfig,
    /// Dense alignment.
    pub icp: IcpConfig,
    /// Keyframe selection.
    pub keyframes: KeyframeConfig,
    /// Loop closure.
    pub loops: LoopConfig,
    /// Place recognition.
    pub place: PlaceConfig,
    /// Pose-graph optimiser.
    pub graph: PoseGraphConfig,
    /// Loss and relocalisation.
    pub tracking: TrackingConfig,
}

impl Default for SlamConfig {
    fn default() -> Self {
        SlamConfig {
            undistort: true,
            pyramid: PyramidConfig::default(),
            orb: OrbConfig::default(),
            matching: MatchConfig::default(),
            ransac: RansacConfig::default(),
            icp: IcpConfig::default(),
            keyframes: KeyframeConfig::default(),
            loops: LoopConfig::default(),
            place: PlaceConfig::default(),
            graph: PoseGraphConfig::default(),
            tracking: TrackingConfig::default(),
        }
    }
}

impl SlamConfig {
    /// Checks value ranges.
    pub fn validate(&self) -> Result<(), SlamError> {
        let bad = |what: &str| Err(SlamError::Config(what.to_string()));
        if self.pyramid.levels == 0 || self.pyramid.finest_level > 3 {
            return bad("pyramid.levels must be ≥ 1 and pyramid.finest_level ≤ 3");
        }
        if !(self.pyramid.min_depth_m > 0.0 && self.pyramid.max_depth_m > self.pyramid.min_depth_m) {
            return bad("pyramid depth range must satisfy 0 < min_depth_m < max_depth_m");
        }
        if self.icp.iterations.is_empty() || self.icp.iterations.iter().all(|&n| n == 0) {
            return bad("icp.iterations must list at least one level with iterations");
        }
        if !(self.icp.noise_depth_m >= 0.0 && self.icp.noise_depth_m.is_finite()) {
            return bad("icp.noise_depth_m must be a finite depth ≥ 0");
        }
        if !(self.tracking.cross_check_m >= 0.0 && self.tracking.cross_check_deg >= 0.0) {
            return bad("tracking.cross_check_m and cross_check_deg must be ≥ 0 (infinite turns the cross-check off)");
        }
        if self.orb.max_features < 8 || self.orb.levels == 0 || self.orb.scale_factor <= 1.0 {
            return bad("orb needs max_features ≥ 8, levels ≥ 1, scale_factor > 1");
        }
        if self.ransac.inlier_threshold_m <= 0.0 || !(0.0..1.0).contains(&self.ransac.confidence) {
            return bad("ransac needs inlier_threshold_m > 0 and confidence in [0, 1)");
        }
        if self.place.words < 2 {
            return bad("place.words must be ≥ 2");
        }
        Ok(())
    }
}

/// The tracker's state after a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum TrackingState {
    /// The frame was aligned to the map.
    Tracking,
    /// Alignment failed (too few inliers, dense divergence); the frame has no pose.
    Lost,
    /// The frame had too little valid depth and was not tracked.
    SkippedNoDepth,
}

/// What happened to one frame.
#[derive(Debug, Clone)]
pub struct FrameOutcome {
    /// Index of the frame.
    pub index: usize,
    /// State after it.
    pub state: TrackingState,
    /// `world_from_camera` at the time of tracking (later optimisation moves it; see [`Slam::trajectory`]).
    pub world_from_camera: Option<Pose>,
    /// Whether it became a keyframe.
    pub keyframe: bool,
    /// Loop closures found at this frame.
    pub loop_closures: usize,
    /// Whether the tracker relocalised at this frame.
    pub relocalised: bool,
    /// Tracking time, seconds.
    pub seconds: f64,
}

/// One frame's pose, kept relative to its keyframe so pose-graph corrections carry over to every frame.
#[derive(Debug, Clone, Copy)]
struct FramePose {
    index: usize,
    timestamp: f64,
    keyframe: usize,
    keyframe_from_camera: Pose,
}

/// Counters over a run.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct SlamStats {
    /// Frames given to the tracker.
    pub frames: usize,
    /// Keyframes made.
    pub keyframes: usize,
    /// Loop-closure edges (to keyframes at least `min_keyframe_gap` back).
    pub loop_closures: usize,
    /// Extra edges to nearby, recent keyframes.
    pub local_edges: usize,
    /// Frames with no pose because tracking was lost.
    pub lost_frames: usize,
    /// Frames skipped for lack of depth.
    pub skipped_frames: usize,
    /// Relocalisations after loss.
    pub relocalisations: usize,
    /// Restarts after long loss.
    pub reinitialisations: usize,
    /// Pose-graph optimisations run.
    pub optimisations: usize,
    /// Frames whose initial pose came from RANSAC on features (the rest used the constant-velocity prediction).
    pub ransac_initialised: usize,
    /// Frames aligned from both the RANSAC pose and the prediction because the first result was far from the
    /// prediction ([`TrackingConfig::cross_check_m`]).
    pub cross_checks: usize,
    /// … of which the alignment from the prediction won.
    pub cross_checks_to_prediction: usize,
    /// Keyframe decisions that switched to an existing keyframe instead of making a new one.
    pub keyframes_reused: usize,
    /// Frames made keyframes after the fact because the frame after them could not be tracked against the reference.
    pub keyframes_promoted: usize,
}

/// Motion credited to a reinitialisation after long loss, in the units of [`Keyframe::motion`].
const UNKNOWN_MOTION: f64 = 1000.0;

/// Whether `to` is within `max_m` metres and `max_deg` degrees of `from`.
fn within(from: &Pose, to: &Pose, max_m: f64, max_deg: f64) -> bool {
    let step = from.inverse() * to;
    step.translation.vector.norm() <= max_m && rotation_angle(&step).to_degrees() <= max_deg
}

/// Motion of one step in the units of [`Keyframe::motion`]: metres plus 1 m per 100° of rotation.
fn motion_of(step: &Pose) -> f64 {
    step.translation.vector.norm() + rotation_angle(step).to_degrees() / 100.0
}

/// Frame data prepared for tracking.
struct Prepared {
    /// The frame with undistorted depth and camera; when the tracker undistorts, its colour is undistorted only
    /// once it becomes a keyframe ([`Slam::add_keyframe`]): tracking uses the intensity, undistorted on its own (one
    /// channel instead of three), and only keyframes' colour goes on to the segmenter and the map.
    frame: Arc<RgbdFrame>,
    pyramid: Arc<FramePyramid>,
    features: Features,
    /// `features` lifted to 3-D in this frame (once per frame: tracking, relocalisation and the keyframe share it).
    points: Vec<Option<Point3<f64>>>,
}

/// The RGB-D SLAM system. Feed frames in order with [`Slam::track`]; read poses with [`Slam::trajectory`].
/// Not shareable across threads while tracking (`&mut self`); it parallelises internally with rayon.
pub struct Slam {
    config: SlamConfig,
    camera: PinholeCamera,
    undistort: Option<UndistortMap>,
    extractor: Box<dyn FeatureExtractor>,
    keyframes: Vec<Keyframe>,
    pyramids: PyramidCache,
    graph: PoseGraph,
    vocabulary: Option<Vocabulary>,
    frames: Vec<FramePose>,
    state: TrackingState,
    reference: Option<usize>,
    last_keyframe_from_camera: Pose,
    /// `previous_from_current` of the last tracked step, for the constant-velocity prediction.
    velocity: Pose,
    lost_since: usize,
    /// The last tracked frame that did not become a keyframe, with its reference, pose and alignment: promoted to
    /// a keyframe when the next frame cannot be tracked against the reference (see [`Slam::track`]).
    previous: Option<Tracked>,
    stats: SlamStats,
}

/// A tracked frame kept for promotion to a keyframe.
struct Tracked {
    prepared: Prepared,
    reference: usize,
    reference_from_camera: Pose,
    icp: IcpResult,
}

impl Slam {
    /// A SLAM system for frames from `camera`, with kornia's ORB.
    pub fn new(config: SlamConfig, camera: PinholeCamera) -> Result<Self, SlamError> {
        let extractor = Box::new(OrbExtractor::new(&config.orb));
        Self::with_extractor(config, camera, extractor)
    }

    /// As [`Slam::new`] with another feature extractor.
    pub fn with_extractor(
        config: SlamConfig,
        camera: PinholeCamera,
        extractor: Box<dyn FeatureExtractor>,
    ) -> Result<Self, SlamError> {
        config.validate()?;
        camera.validate().map_err(|e| SlamError::Config(e.to_string()))?;
        // Dense alignment needs a few rows and columns of neighbours at its finest level.
        let min_side = 8u32 << config.pyramid.finest_level;
        if camera.width < min_side || camera.height < min_side {
            return Err(SlamError::Config(format!(
                "camera image {}×{} is too small to track: at least {min_side}×{min_side} pixels with pyramid.finest_level {}",
                camera.width, camera.height, config.pyramid.finest_level
            )));
        }
        let cached_pyramids = config.tracking.cached_pyramids;
        let undistort = (config.undistort && !camera.distortion.is_zero()).then(|| UndistortMap::new(&camera));
        Ok(Slam {
            config,
            camera,
            undistort,
            extractor,
            keyframes: Vec::new(),
            pyramids: PyramidCache::new(cached_pyramids),
            graph: PoseGraph::new(),
            vocabulary: None,
            frames: Vec::new(),
            state: TrackingState::Lost,
            reference: None,
            last_keyframe_from_camera: Pose::identity(),
            velocity: Pose::identity(),
            lost_since: 0,
            previous: None,
            stats: SlamStats::default(),
        })
    }

    /// The camera tracking works in (the input camera without distortion).
    pub fn tracking_camera(&self) -> PinholeCamera {
        self.camera.undistorted()
    }

    /// Counters so far.
    pub fn stats(&self) -> &SlamStats {
        &self.stats
    }

    /// The keyframes so far.
    pub fn keyframes(&self) -> &[Keyframe] {
        &self.keyframes
    }

    /// The pose graph over the keyframes (node `k` is keyframe `k`).
    pub fn pose_graph(&self) -> &PoseGraph {
        &self.graph
    }

    /// `world_from_keyframe` of keyframe `id`, as optimised so far.
    pub fn keyframe_pose(&self, id: usize) -> Pose {
        self.graph.nodes[id]
    }

    /// `(frame index, timestamp, world_from_camera)` of every tracked frame, with the latest optimised keyframes.
    pub fn trajectory(&self) -> Vec<(usize, f64, Pose)> {
        self.frames
            .iter()
            .map(|f| (f.index, f.timestamp, self.graph.nodes[f.keyframe] * f.keyframe_from_camera))
            .collect()
    }

    /// Optimises the pose graph a last time (call after the last frame).
    pub fn finish(&mut self) -> Result<Option<Summary>, SlamError> {
        if self.graph.edges.is_empty() {
            return Ok(None);
        }
        self.optimise().map(Some)
    }

    fn optimise(&mut self) -> Result<Summary, SlamError> {
        self.stats.optimisations += 1;
        self.graph.optimise(&self.config.graph)
    }

    fn check_frame(&self, frame: &RgbdFrame) -> Result<(), SlamError> {
        let (w, h) = (frame.colour.width(), frame.colour.height());
        if (w, h) != (self.camera.width, self.camera.height) || (frame.depth.width(), frame.depth.height()) != (w, h) {
            return Err(SlamError::Frame {
                index: frame.index,
                reason: format!(
                    "colour {w}×{h}, depth {}×{} but the camera is {}×{}",
                    frame.depth.width(),
                    frame.depth.height(),
                    self.camera.width,
                    self.camera.height
                ),
            });
        }
        if !frame.timestamp.is_finite() {
            return Err(SlamError::Frame { index: frame.index, reason: "timestamp is not finite".into() });
        }
        Ok(())
    }

    fn prepare(&self, frame: RgbdFrame) -> Result<Prepared, SlamError> {
        let intensity = intensity_of(&frame.colour);
        let (intensity, frame) = match &self.undistort {
            Some(map) => {
                let (intensity, raw) =
                    rayon::join(|| map.remap_intensity(&intensity), || map.remap_depth(&frame.depth.raw));
                let depth = DepthImage { raw, scale: frame.depth.scale };
                (intensity, RgbdFrame { depth, camera: frame.camera.undistorted(), ..frame })
            }
            None => (intensity, RgbdFrame { camera: frame.camera.undistorted(), ..frame }),
        };
        let (w, h) = (frame.colour.width(), frame.colour.height());
        let (pyramid, features) = rayon::join(
            || FramePyramid::from_intensity(&frame.depth, &intensity, &frame.camera, &self.config.pyramid),
            || self.extractor.extract(&grey_of(&intensity), w, h),
        );
        let features = features?;
        let points = lift_features(&features, &frame, &self.tracking_camera(), &self.config.pyramid);
        Ok(Prepared { frame: Arc::new(frame), pyramid: Arc::new(pyramid), features, points })
    }

    /// Tracks one frame. Errors are for unusable input only; a failed alignment is [`TrackingState::Lost`].
    pub fn track(&mut self, frame: RgbdFrame) -> Result<FrameOutcome, SlamError> {
        let start = Instant::now();
        self.check_frame(&frame)?;
        self.stats.frames += 1;
        let (index, timestamp) = (frame.index, frame.timestamp);
        let mut outcome = FrameOutcome {
            index,
            state: TrackingState::SkippedNoDepth,
            world_from_camera: None,
            keyframe: false,
            loop_closures: 0,
            relocalised: false,
            seconds: 0.0,
        };
        if frame.depth.valid_fraction() < self.config.tracking.min_valid_depth {
            self.stats.skipped_frames += 1;
            outcome.seconds = start.elapsed().as_secs_f64();
            return Ok(outcome);
        }
        let tracking = self.state == TrackingState::Tracking && self.reference.is_some();
        let prepared = self.prepare(frame)?;

        let Some(reference) = self.reference.filter(|_| !self.keyframes.is_empty()) else {
            // The first usable frame founds the map.
            let id = self.add_keyframe(prepared, Pose::identity(), 0.0);
            self.record(index, timestamp, id, Pose::identity());
            return Ok(self.finish_outcome(outcome, start, true));
        };

        let mut promoted = None;
        let mut result = if tracking { self.track_against(reference, &prepared) } else { None };
        if tracking && result.is_none() {
            promoted = self.promote_previous()?;
            result = promoted.and_then(|(id, _)| self.track_against(id, &prepared));
        }
        if let Some((id, parent)) = promoted {
            outcome.loop_closures += self.close_loops(id, parent)?;
        }
        let result = if tracking {
            result
        } else {
            self.relocalise(&prepared).inspect(|_| {
                outcome.relocalised = true;
                self.stats.relocalisations += 1;
            })
        };

        let Some((reference, keyframe_from_camera, icp)) = result else {
            self.state = TrackingState::Lost;
            self.previous = None;
            self.stats.lost_frames += 1;
            self.lost_since += 1;
            if self.lost_since >= self.config.tracking.reinitialise_after_lost {
                self.reinitialise(prepared, index, timestamp)?;
                return Ok(self.finish_outcome(outcome, start, true));
            }
            outcome.state = TrackingState::Lost;
            outcome.seconds = start.elapsed().as_secs_f64();
            return Ok(outcome);
        };
        self.lost_since = 0;
        self.state = TrackingState::Tracking;
        if tracking {
            self.velocity = self.last_keyframe_from_camera.inverse() * keyframe_from_camera;
        } else {
            self.velocity = Pose::identity();
        }
        self.reference = Some(reference);
        self.last_keyframe_from_camera = keyframe_from_camera;
        self.record(index, timestamp, reference, keyframe_from_camera);

        let kf = &self.config.keyframes;
        let moved = keyframe_from_camera.translation.vector.norm() > kf.max_translation_m
            || rotation_angle(&keyframe_from_camera).to_degrees() > kf.max_rotation_deg
            || icp.visible < kf.min_overlap
            || icp.overlap < kf.min_correspondences
            || outcome.relocalised;
        let tracked = Tracked { prepared, reference, reference_from_camera: keyframe_from_camera, icp };
        let tracked = if moved && !outcome.relocalised { self.reuse_keyframe(tracked)? } else { Err(tracked) };
        let tracked = match tracked {
            Ok(reused) => {
                self.previous = Some(reused);
                return Ok(self.finish_outcome(outcome, start, false));
            }
            Err(tracked) => tracked,
        };
        if moved {
            let id = self.keyframe_from(tracked)?;
            outcome.loop_closures += self.close_loops(id, reference)?;
            return Ok(self.finish_outcome(outcome, start, true));
        }
        self.previous = Some(tracked);
        Ok(self.finish_outcome(outcome, start, false))
    }

    /// Switches tracking to an existing keyframe near the frame instead of making a new one, when one aligns densely
    /// with enough overlap and where the tracking chain puts it (see [`KeyframeConfig::reuse_within`]). The frame's
    /// two alignments join the old and the new reference in the pose graph. Returns the frame as tracked against
    /// the reused keyframe, or (`Err`) unchanged when none fits.
    fn reuse_keyframe(&mut self, tracked: Tracked) -> Result<Result<Tracked, Tracked>, SlamError> {
        let (reference, reference_from_camera) = (tracked.reference, tracked.reference_from_camera);
        let config = self.config.keyframes.clone();
        if config.reuse_within <= 0.0 {
            return Ok(Err(tracked));
        }
        let world_from_camera = self.graph.nodes[reference] * reference_from_camera;
        // The nearest keyframe in units of the keyframe thresholds, if within `reuse_within` of both.
        let nearest = (0..self.keyframes.len())
            .filter(|&k| k != reference)
            .filter_map(|k| {
                let relative = self.graph.nodes[k].inverse() * world_from_camera;
                let t = relative.translation.vector.norm() / config.max_translation_m;
                let r = rotation_angle(&relative).to_degrees() / config.max_rotation_deg;
                (t <= config.reuse_within && r <= config.reuse_within).then_some((k, relative, t + r))
            })
            .min_by(|a, b| a.2.total_cmp(&b.2));
        let Some((candidate, predicted, _)) = nearest else {
            return Ok(Err(tracked));
        };
        let pyramid = self.pyramids.get(&self.keyframes[candidate], &self.config.pyramid);
        let aligned = align(&pyramid, &tracked.prepared.pyramid, &predicted, &self.config.icp);
        let correction = predicted.inverse() * aligned.reference_from_current;
        if !aligned.success
            || aligned.visible < config.reuse_min_overlap
            || correction.translation.vector.norm() > config.reuse_gate_m
            || rotation_angle(&correction).to_degrees() > config.reuse_gate_deg
        {
            return Ok(Err(tracked));
        }
        // reference_from_candidate through the frame; the weaker of the two alignments bounds its certainty.
        let measurement = reference_from_camera * aligned.reference_from_current.inverse();
        let (a, b) = (self.information(&tracked.icp), self.information(&aligned));
        let information = if a.trace() < b.trace() { a } else { b };
        self.graph.add_edge(Edge {
            from: reference,
            to: candidate,
            measurement,
            information,
            huber: Some(self.config.loops.huber),
        })?;
        self.reference = Some(candidate);
        self.last_keyframe_from_camera = aligned.reference_from_current;
        if let Some(frame) = self.frames.last_mut() {
            frame.keyframe = candidate;
            frame.keyframe_from_camera = aligned.reference_from_current;
        }
        self.stats.keyframes_reused += 1;
        let reference_from_camera = aligned.reference_from_current;
        Ok(Ok(Tracked { prepared: tracked.prepared, reference: candidate, reference_from_camera, icp: aligned }))
    }

    fn finish_outcome(&self, mut outcome: FrameOutcome, start: Instant, keyframe: bool) -> FrameOutcome {
        outcome.state = TrackingState::Tracking;
        outcome.keyframe = keyframe;
        outcome.world_from_camera = self.frames.last().map(|f| self.graph.nodes[f.keyframe] * f.keyframe_from_camera);
        outcome.seconds = start.elapsed().as_secs_f64();
        outcome
    }

    fn record(&mut self, index: usize, timestamp: f64, keyframe: usize, keyframe_from_camera: Pose) {
        self.frames.push(FramePose { index, timestamp, keyframe, keyframe_from_camera });
    }

    /// Information of an ICP edge: its Gauss–Newton matrix over the residual variance, scaled to the effective
    /// number of independent points, and moved from ICP's left perturbation `Z ← exp(δ) Z` to the pose graph's
    /// error `e = Ad(Z⁻¹) δ`.
    fn information(&self, icp: &IcpResult) -> Matrix6<f64> {
        let sigma = (icp.rmse_m as f64).max(0.003);
        let scale = self.config.tracking.effective_points / icp.correspondences.max(1) as f64 / (sigma * sigma);
        let ad = adjoint(&icp.reference_from_current);
        let info = ad.transpose() * icp.hessian * ad * scale;
        // Guard the solver against a degenerate scene (a single plane leaves directions unconstrained).
        info + Matrix6::identity() * 1e-3 * info.trace().max(1.0) / 6.0
    }

    fn add_keyframe(&mut self, prepared: Prepared, world_from_camera: Pose, motion: f64) -> usize {
        let Prepared { frame, pyramid, features, points } = prepared;
        let frame = match &self.undistort {
            Some(map) => {
                let mut frame = Arc::unwrap_or_clone(frame);
                frame.colour = map.remap_colour(&frame.colour);
                Arc::new(frame)
            }
            None => frame,
        };
        let id = self.graph.add_node(world_from_camera);
        let bow = self.vocabulary.as_ref().map(|v| v.transform(&features.descriptors));
        self.keyframes.push(Keyframe { id, frame, features, points, bow, motion });
        self.pyramids.insert(id, pyramid);
        self.reference = Some(id);
        self.state = TrackingState::Tracking;
        self.last_keyframe_from_camera = Pose::identity();
        self.previous = None;
        self.stats.keyframes += 1;
        if self.vocabulary.is_none() && self.keyframes.len() >= self.config.place.train_after_keyframes {
            let documents: Vec<_> = self.keyframes.iter().map(|k| k.features.descriptors.clone()).collect();
            if let Some(vocabulary) = Vocabulary::train(&documents, &self.config.place) {
                for k in &mut self.keyframes {
                    k.bow = Some(vocabulary.transform(&k.features.descriptors));
                }
                self.vocabulary = Some(vocabulary);
            }
        }
        id
    }

    fn reinitialise(&mut self, prepared: Prepared, index: usize, timestamp: f64) -> Result<(), SlamError> {
        let last = self.frames.last().map(|f| (f.keyframe, f.keyframe_from_camera));
        let (anchor, anchor_from_camera) = last.unwrap_or((0, Pose::identity()));
        let world_from_camera = self.graph.nodes[anchor] * anchor_from_camera;
        // The motion while lost is unknown: open the loop gates for closures across the gap.
        let motion = self.keyframes[anchor].motion + UNKNOWN_MOTION;
        let id = self.add_keyframe(prepared, world_from_camera, motion);
        // A weak edge (1 m, ~60° standard deviations) keeps the graph connected without pretending to know the motion.
        let information = Matrix6::from_diagonal(&nalgebra::Vector6::new(1.0, 1.0, 1.0, 1.0, 1.0, 1.0));
        self.graph.add_edge(Edge {
            from: anchor,
            to: id,
            measurement: anchor_from_camera,
            information,
            huber: None,
        })?;
        self.record(index, timestamp, id, Pose::identity());
        self.velocity = Pose::identity();
        self.lost_since = 0;
        self.stats.reinitialisations += 1;
        Ok(())
    }

    /// RANSAC `keyframe_from_camera` from a frame's features and their 3-D points; guided by `prior` when there is one.
    fn feature_pose(
        &self,
        keyframe: &Keyframe,
        features: &Features,
        points: &[Option<Point3<f64>>],
        prior: Option<&Pose>,
        min_inliers: usize,
    ) -> Option<RansacFit> {
        let camera = self.tracking_camera();
        let mut matches = prior.map_or_else(Vec::new, |keyframe_from_camera| {
            let camera_from_keyframe = keyframe_from_camera.inverse();
            match_by_projection(
                &keyframe.features,
                &keyframe.points,
                features,
                &camera_from_keyframe,
                &camera,
                &self.config.matching,
            )
        });
        if matches.len() < self.config.tracking.min_guided_matches {
            matches = match_mutual(&keyframe.features, features, &self.config.matching);
        }
        // RANSAC pairs (current point, keyframe point) of the matches where both have depth.
        let (source, target): (Vec<_>, Vec<_>) =
            matches.iter().filter_map(|m| Some((points[m.train]?, keyframe.points[m.query]?))).unzip();
        let config = RansacConfig { min_inliers, ..self.config.ransac.clone() };
        ransac_rigid(&source, &target, &config)
    }

    fn plausible(&self, from: &Pose, to: &Pose) -> bool {
        let tracking = &self.config.tracking;
        within(from, to, tracking.max_frame_translation_m, tracking.max_frame_rotation_deg)
    }

    /// Aligns the frame to the reference keyframe: RANSAC initial pose where features allow, else the
    /// constant-velocity prediction; the dense result is checked for overlap and plausible motion. A result from
    /// the RANSAC pose far from the prediction is cross-checked against the alignment from the prediction: the one
    /// with more correspondences wins. (On quarter-size synthetic frames RANSAC poses up to 33 cm off led ICP
    /// into minima 13–27 cm from the truth with half the overlap, which the plausibility bounds let through.)
    fn track_against(&mut self, reference: usize, prepared: &Prepared) -> Option<(usize, Pose, IcpResult)> {
        let predicted = self.last_keyframe_from_camera * self.velocity;
        let keyframe = &self.keyframes[reference];
        let fit = self.feature_pose(
            keyframe,
            &prepared.features,
            &prepared.points,
            Some(&predicted),
            self.config.ransac.min_inliers,
        );
        let reference_pyramid = self.pyramids.get(keyframe, &self.config.pyramid);
        let usable = |icp: IcpResult| {
            (icp.success && self.plausible(&self.last_keyframe_from_camera, &icp.reference_from_current)).then_some(icp)
        };
        let from_features = fit.as_ref().and_then(|fit| {
            usable(align(&reference_pyramid, &prepared.pyramid, &fit.target_from_source, &self.config.icp))
        });
        let tracking = &self.config.tracking;
        let agrees = |icp: &IcpResult| {
            within(&predicted, &icp.reference_from_current, tracking.cross_check_m, tracking.cross_check_deg)
        };
        // (result, whether it started from the RANSAC pose)
        let best = match from_features {
            Some(icp) if agrees(&icp) => Some((icp, true)),
            from_features => {
                let from_prediction =
                    usable(align(&reference_pyramid, &prepared.pyramid, &predicted, &self.config.icp));
                match (from_features, from_prediction) {
                    (Some(a), Some(b)) => {
                        self.stats.cross_checks += 1;
                        if b.overlap > a.overlap {
                            self.stats.cross_checks_to_prediction += 1;
                            Some((b, false))
                        } else {
                            Some((a, true))
                        }
                    }
                    (Some(a), None) => Some((a, true)),
                    (None, b) => b.map(|b| (b, false)),
                }
            }
        };
        let (icp, from_ransac) = best?;
        self.stats.ransac_initialised += from_ransac as usize;
        Some((reference, icp.reference_from_current, icp))
    }

    /// Makes the last tracked frame a keyframe after the fact; returns its id and its reference. Used when a frame
    /// cannot be tracked against the reference (a fast turn away from it): the frame is then tracked against the one
    /// before it, a one-frame baseline, instead of being lost. The promoted keyframe joins the graph like any other
    /// (odometry edge, loop search).
    fn promote_previous(&mut self) -> Result<Option<(usize, usize)>, SlamError> {
        let Some(tracked) = self.previous.take() else {
            return Ok(None);
        };
        let reference = tracked.reference;
        let id = self.keyframe_from(tracked)?;
        self.stats.keyframes_promoted += 1;
        Ok(Some((id, reference)))
    }

    /// Makes the most recently recorded frame, tracked as `tracked`, a keyframe: a graph node where the tracking put
    /// it, the odometry edge from its reference, and the frame's record re-expressed against itself.
    fn keyframe_from(&mut self, tracked: Tracked) -> Result<usize, SlamError> {
        let Tracked { prepared, reference, reference_from_camera, icp } = tracked;
        let world_from_camera = self.graph.nodes[reference] * reference_from_camera;
        let motion = self.keyframes[reference].motion + motion_of(&reference_from_camera);
        let id = self.add_keyframe(prepared, world_from_camera, motion);
        let information = self.information(&icp);
        self.graph.add_edge(Edge {
            from: reference,
            to: id,
            measurement: reference_from_camera,
            information,
            huber: None,
        })?;
        if let Some(frame) = self.frames.last_mut() {
            // The keyframe is that frame: it is its own reference from now on.
            frame.keyframe = id;
            frame.keyframe_from_camera = Pose::identity();
        }
        Ok(id)
    }

    /// Tries the keyframes that look most like the frame, by appearance when a vocabulary exists.
    fn relocalise(&mut self, prepared: &Prepared) -> Option<(usize, Pose, IcpResult)> {
        let features = &prepared.features;
        let mut candidates: Vec<(usize, f32)> = match &self.vocabulary {
            Some(v) => {
                let bow = v.transform(&features.descriptors);
                self.keyframes.iter().map(|k| (k.id, k.bow.as_ref().map_or(0.0, |b| b.score(&bow)))).collect()
            }
            None => self.keyframes.iter().rev().map(|k| (k.id, 0.0)).collect(),
        };
        candidates.sort_by(|a, b| b.1.total_cmp(&a.1));
        candidates.truncate(self.config.tracking.relocalisation_candidates);
        for (id, _) in candidates {
            let keyframe = &self.keyframes[id];
            let Some(fit) =
                self.feature_pose(keyframe, &prepared.features, &prepared.points, None, self.config.loops.min_inliers)
            else {
                continue;
            };
            let pyramid = self.pyramids.get(keyframe, &self.config.pyramid);
            let icp = align(&pyramid, &prepared.pyramid, &fit.target_from_source, &self.config.icp);
            if icp.success && self.plausible(&fit.target_from_source, &icp.reference_from_current) {
                return Some((id, icp.reference_from_current, icp));
            }
        }
        None
    }

    /// Squared Mahalanobis distance of a closure's `correction` of `node(j)⁻¹ node(id)` under the covariance of the
    /// tracking chain between them plus the closure's own (`information`); 0 without a chain (the motion gate
    /// alone decides then).
    fn chain_distance(&self, j: usize, id: usize, correction: &Pose, information: &Matrix6<f64>) -> f64 {
        let xi = se3_log(correction);
        let covariance = self
            .graph
            .chain_covariance(j, id)
            .zip(information.try_inverse())
            .and_then(|(chain, own)| (chain + own).try_inverse());
        covariance.map_or(0.0, |inverse| (xi.transpose() * inverse * xi)[(0, 0)])
    }

    /// Verifies candidates for the new keyframe `id` and adds their edges; optimises when any was found.
    fn close_loops(&mut self, id: usize, parent: usize) -> Result<usize, SlamError> {
        if !self.config.loops.enabled {
            return Ok(0);
        }
        let config = self.config.loops.clone();
        let here = self.graph.nodes[id];
        let mut nearby: Vec<(usize, f64)> = (0..id)
            .filter(|&j| j != parent)
            .filter_map(|j| {
                let relative = self.graph.nodes[j].inverse() * here;
                let distance = relative.translation.vector.norm();
                let angle = rotation_angle(&relative).to_degrees();
                (distance <= config.max_distance_m && angle <= config.max_angle_deg).then_some((j, distance))
            })
            .collect();
        nearby.sort_by(|a, b| a.1.total_cmp(&b.1));
        let mut candidates: Vec<usize> = nearby.iter().take(config.max_nearby).map(|c| c.0).collect();
        if let (Some(bow), true) = (&self.keyframes[id].bow, id > config.min_keyframe_gap) {
            let reference_score = self.keyframes[parent].bow.as_ref().map_or(0.0, |b| b.score(bow));
            let mut scored: Vec<(usize, f32)> = self.keyframes[..id - config.min_keyframe_gap]
                .iter()
                .filter_map(|k| Some((k.id, k.bow.as_ref()?.score(bow))))
                .filter(|&(_, s)| s >= config.min_relative_score * reference_score)
                .collect();
            scored.sort_by(|a, b| b.1.total_cmp(&a.1));
            candidates.extend(scored.iter().take(config.appearance_candidates).map(|c| c.0));
        }
        candidates.sort_unstable();
        candidates.dedup();

        let current_pyramid = self.pyramids.get(&self.keyframes[id], &self.config.pyramid);
        let mut loops = 0;
        for j in candidates {
            let candidate = &self.keyframes[j];
            let current = &self.keyframes[id];
            let Some(fit) = self.feature_pose(candidate, &current.features, &current.points, None, config.min_inliers)
            else {
                continue;
            };
            let pyramid = self.pyramids.get(candidate, &self.config.pyramid);
            let icp = align(&pyramid, &current_pyramid, &fit.target_from_source, &self.config.icp);
            if !icp.success || icp.overlap < config.min_overlap {
                continue;
            }
            // Dense and feature estimates must agree: a wrong closure rarely passes both the same way.
            let disagreement = fit.target_from_source.inverse() * icp.reference_from_current;
            if disagreement.translation.vector.norm() > 0.05 || rotation_angle(&disagreement).to_degrees() > 3.0 {
                continue;
            }
            // … and the closure must be within the drift the chain between them can have accumulated.
            let motion = (self.keyframes[id].motion - self.keyframes[j].motion).abs();
            let estimated = self.graph.nodes[j].inverse() * self.graph.nodes[id];
            let correction = estimated.inverse() * icp.reference_from_current;
            if correction.translation.vector.norm() > config.gate_m + config.gate_m_per_motion * motion
                || rotation_angle(&correction).to_degrees() > config.gate_deg + config.gate_deg_per_motion * motion
            {
                continue;
            }
            let information = self.information(&icp);
            if self.chain_distance(j, id, &correction, &information) > config.gate_chi2 {
                continue;
            }
            self.graph.add_edge(Edge {
                from: j,
                to: id,
                measurement: icp.reference_from_current,
                information,
                huber: Some(config.huber),
            })?;
            if id - j >= config.min_keyframe_gap {
                self.stats.loop_closures += 1;
                loops += 1;
            } else {
                self.stats.local_edges += 1;
            }
        }
        if loops > 0 {
            self.optimise()?;
        }
        Ok(loops)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cameras_too_small_or_invalid_for_tracking_are_configuration_errors() {
        let camera = |w, h| PinholeCamera::new(w, h, 50.0, 50.0, w as f64 / 2.0, h as f64 / 2.0);
        assert!(Slam::new(SlamConfig::default(), camera(64, 48)).is_ok());
        for (w, h) in [(1, 1), (8, 480), (640, 12)] {
            let err = Slam::new(SlamConfig::default(), camera(w, h)).err().map(|e| e.to_string()).unwrap_or_default();
            assert!(err.contains("too small to track"), "{w}×{h}: {err}");
        }
        let err = Slam::new(SlamConfig::default(), camera(640, 480_000)).err().map(|e| e.to_string());
        assert!(err.is_some_and(|e| e.contains("larger than")));
    }
}
