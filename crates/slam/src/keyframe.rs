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
    /// … or once fewer than this fraction of the frame's points overlap the keyframe.
    pub min_overlap: f32,
}

impl Default for KeyframeConfig {
    fn default() -> Self {
        KeyframeConfig { max_translation_m: 0.15, max_rotation_deg: 12.0, min_overlap: 0.55 }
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
