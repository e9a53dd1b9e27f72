//! Feature detection behind our own trait, so the extractor can be swapped (the default wraps kornia-imgproc's ORB).

use kornia_image::{Image as KorniaImage, ImageSize};
use kornia_imgproc::features::OrbDetector;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::SlamError;

/// A 256-bit binary descriptor (ORB's rotated BRIEF).
pub type Descriptor = [u8; 32];

/// One detected keypoint.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Keypoint {
    /// Column, pixels of the full-resolution image.
    pub x: f32,
    /// Row, pixels of the full-resolution image.
    pub y: f32,
    /// Pyramid octave it was detected at (0 = full resolution).
    pub octave: u8,
    /// Orientation, radians.
    pub angle: f32,
}

/// The keypoints of one image with their descriptors (same length, same order).
#[derive(Debug, Clone, Default)]
pub struct Features {
    /// Keypoints.
    pub keypoints: Vec<Keypoint>,
    /// One descriptor per keypoint.
    pub descriptors: Vec<Descriptor>,
}

impl Features {
    /// Number of features.
    pub fn len(&self) -> usize {
        self.keypoints.len()
    }

    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.keypoints.is_empty()
    }
}

/// Something that finds keypoints with binary descriptors in a grey image. Implementations must be thread-safe: the
/// tracker extracts features of one frame while it aligns the previous one.
pub trait FeatureExtractor: Send + Sync {
    /// Features of a grey image (`width × height` bytes, row-major).
    fn extract(&self, grey: &[u8], width: u32, height: u32) -> Result<Features, SlamError>;
}

/// Settings of the ORB extractor.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OrbConfig {
    /// Largest number of keypoints kept per image (spread over the image by ORB-SLAM's quadtree).
    pub max_features: usize,
    /// Scale step between pyramid levels.
    pub scale_factor: f32,
    /// Number of pyramid levels.
    pub levels: usize,
    /// FAST threshold tried first, as a fraction of the intensity range.
    pub fast_threshold: f32,
    /// FAST threshold used where the first finds too few corners.
    pub min_fast_threshold: f32,
}

impl Default for OrbConfig {
    fn default() -> Self {
        OrbConfig {
            max_features: 1000,
            scale_factor: 1.2,
            levels: 8,
            fast_threshold: 20.0 / 255.0,
            min_fast_threshold: 7.0 / 255.0,
        }
    }
}

/// ORB (oriented FAST + rotated BRIEF), kornia-imgproc's implementation of ORB-SLAM's extractor.
pub struct OrbExtractor {
    detector: OrbDetector,
}

impl OrbExtractor {
    /// An extractor with these settings.
    pub fn new(config: &OrbConfig) -> Self {
        let detector = OrbDetector {
            n_keypoints: config.max_features,
            downscale: config.scale_factor,
            n_scales: config.levels,
            ini_fast_threshold: config.fast_threshold,
            min_fast_threshold: config.min_fast_threshold,
            ..OrbDetector::default()
        };
        OrbExtractor { detector }
    }
}

impl FeatureExtractor for OrbExtractor {
    fn extract(&self, grey: &[u8], width: u32, height: u32) -> Result<Features, SlamError> {
        let size = ImageSize { width: width as usize, height: height as usize };
        let image = KorniaImage::<u8, 1>::new(size, grey.to_vec())
            .map_err(|e| SlamError::Features(format!("{width}×{height} grey image: {e}")))?;
        let found = self.detector.detect_and_extract_u8(&image).map_err(|e| SlamError::Features(e.to_string()))?;
        let keypoints = found
            .keypoints_xy
            .iter()
            .zip(&found.orientations)
            .zip(&found.octaves)
            .map(|((&[x, y], &angle), &octave)| Keypoint { x, y, octave, angle })
            .collect();
        Ok(Features { keypoints, descriptors: found.descriptors })
    }
}

/// The 8-bit grey image features are found in: an intensity image in `[0, 1]`
/// ([`crate::pyramid::intensity_of`] the colour, the tracker's undistorted intensity) rounded to bytes.
pub fn grey_of(intensity: &[f32]) -> Vec<u8> {
    // In parallel: it is on the path of the feature extraction, the longer branch of a frame's preparation.
    intensity.par_iter().map(|&v| (v * 255.0 + 0.5) as u8).collect()
}
