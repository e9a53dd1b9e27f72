//! Keyframes: the frames the map is built from, with everything tracking, loop closure and the mapper need.

use std::sync::Arc;

use matfusion_core::{PinholeCamera, RgbdFrame};
use nalgebra::{Point2, Point3};
use serde::{Deserialize, Serialize};

use crate::features::Features;
use crate::place::BowVector;
use crate::pyramid::{FramePyramid, PyramidConfig};

/// When the tracker starts a new keyframe.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct KeyframeConfig {
    /// A new keyframe once the camera has moved this far from the current one, metres.
    pub max_translation_m: f64,
    /// … or turned this far, degrees.
    pub max_rotation_deg: f64,
    /// … or once the keyframe sees less than this fraction of the frame ([`crate::icp::IcpResult::visible`]).
    pub min_overlap: f32,
    /// … or once the dense alignment's correspondences ([`crate::icp::IcpResult::overlap`]) fall below this
    /// fraction: tracking against a keyframe fails at `IcpConfig::min_overlap`, and a new keyframe must come first.
    pub min_correspondences: f32,
    /// Before a new keyframe is made, an existing one whose pose is within this fraction of the thresholds above
    /// (both translation and rotation) is tried as the new tracking reference; 0 turns reuse off. A camera that
    /// sweeps back and forth over the same views (a robot's pan, TUM fr1/rpy) then revisits its keyframes instead
    /// of piling up new ones of the same views, each of which would be segmented, fused and searched for loops.
    pub reuse_within: f64,
    /// A reused keyframe's dense alignment must overlap at least this fraction (above `min_overlap`, so that the
    /// next frames do not fall straight back to the keyframe decision) …
    pub reuse_min_overlap: f32,
    /// … and land within this distance of the pose the tracking chain predicts, metres (the drift between the two
    /// keyframes; a larger gap is a loop for loop closure to correct, not a reference switch) …
    pub reuse_gate_m: f64,
    /// … and this angle, degrees.
    pub reuse_gate_deg: f64,
}

impl Default for KeyframeConfig {
    fn default() -> Self {
        KeyframeConfig {
            max_translation_m: 0.15,
            max_rotation_deg: 10.0,
            min_overlap: 0.55,
            min_correspondences: 0.4,
            reuse_within: 0.5,
            reuse_min_overlap: 0.7,
            reuse_gate_m: 0.015,
            reuse_gate_deg: 1.0,
        }
    }
}

/// A keyframe. Its pose lives in the pose graph (node `id`).
#[derive(Debug, Clone)]
pub struct Keyframe {
    /// Index of its node in the pose graph and of the keyframe in the map.
    pub id: usize,
    /// The frame it was made from (undistorted when the tracker undistorts), for the mapper.
    pub frame: Arc<RgbdFrame>,
    /// Its features.
    pub features: Features,
    /// Each feature back-projected with the depth image, in the keyframe's camera frame (`None`: no reliable depth).
    pub points: Vec<Option<Point3<f64>>>,
    /// Appearance vector, once a vocabulary exists.
    pub bow: Option<BowVector>,
    /// How much motion lies between the first keyframe and this one along the tracking chain, as metres travelled
    /// plus 1 m per 100° turned (drift grows with both); loop-closure gates open with it.
    pub motion: f64,
}

impl Keyframe {
    /// Dense data for alignment against this keyframe (rebuilt on demand: keeping it for every keyframe would cost
    /// several MB each).
    pub fn pyramid(&self, config: &PyramidConfig) -> FramePyramid {
        FramePyramid::new(&self.frame, config)
    }
}

/// Back-projects keypoints with the depth image: the nearest pixel's depth, kept only where its 3×3 neighbourhood is
/// complete and on one surface (keypoints sit on edges, where depth is least reliable).
pub fn lift_features(
    features: &Features,
    frame: &RgbdFrame,
    camera: &PinholeCamera,
    pyramid: &PyramidConfig,
) -> Vec<Option<Point3<f64>>> {
    let depth = &frame.depth;
    let (w, h) = (depth.width() as i64, depth.height() as i64);
    let scale = 1.0 / depth.scale as f64;
    features
        .keypoints
        .iter()
        .map(|k| {
            let (x, y) = (k.x.round() as i64, k.y.round() as i64);
            if x < 1 || y < 1 || x + 1 >= w || y + 1 >= h {
                return None;
            }
            let centre = depth.raw.pixel(x as u32, y as u32)[0] as f64 * scale;
            if centre < pyramid.min_depth_m as f64 || centre > pyramid.max_depth_m as f64 {
                return None;
            }
            for dy in -1..=1 {
                for dx in -1..=1 {
                    let z = depth.raw.pixel((x + dx) as u32, (y + dy) as u32)[0] as f64 * scale;
                    if (z - centre).abs() > pyramid.edge_depth_ratio as f64 * centre {
                        return None;
                    }
                }
            }
            Some(camera.unproject(&Point2::new(k.x as f64, k.y as f64), centre))
        })
        .collect()
}

/// The dense pyramids of the most recently used keyframes (rebuilding one costs a few milliseconds; keeping all
/// would cost several MB per keyframe).
#[derive(Debug, Default)]
pub struct PyramidCache {
    capacity: usize,
    entries: std::collections::VecDeque<(usize, Arc<FramePyramid>)>,
}

impl PyramidCache {
    /// A cache of at most `capacity` pyramids (at least one: the tracking reference).
    pub fn new(capacity: usize) -> Self {
        PyramidCache { capacity: capacity.max(1), entries: Default::default() }
    }

    /// Stores the pyramid of keyframe `id` as the most recent.
    pub fn insert(&mut self, id: usize, pyramid: Arc<FramePyramid>) {
        self.entries.retain(|e| e.0 != id);
        self.entries.push_front((id, pyramid));
        self.entries.truncate(self.capacity);
    }

    /// The pyramid of a keyframe, from the cache or rebuilt (and then cached).
    pub fn get(&mut self, keyframe: &Keyframe, config: &PyramidConfig) -> Arc<FramePyramid> {
        let found = self.entries.iter().find(|e| e.0 == keyframe.id).map(|e| e.1.clone());
        let pyramid = found.unwrap_or_else(|| Arc::new(keyframe.pyramid(config)));
        self.insert(keyframe.id, pyramid.clone());
        pyramid
    }
}
