//! Tunables of the map, with documented defaults (TOML-loadable).

use matfusion_core::{Error, Result};
use serde::{Deserialize, Serialize};

/// Geometry and fusion settings of a [`crate::SemanticMap`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MapConfig {
    /// Edge of a voxel, metres (1–4 cm is the useful range for a handheld RGB-D camera).
    pub voxel_size: f32,
    /// Half-width of the truncation band in voxels: the signed distance is only stored within
    /// ±`truncation_voxels × voxel_size` of the measured surface.
    pub truncation_voxels: f32,
    /// Depths nearer than this are ignored, metres (below the sensor's minimum range).
    pub min_depth: f32,
    /// Depths farther than this are ignored, metres (Kinect-class noise grows with z²).
    pub max_depth: f32,
    /// Cap of a voxel's accumulated weight (≤ 255): beyond it the voxel averages over a sliding window, so old
    /// observations fade. Removing an observation (re-integration) is exact only while the cap is not reached.
    pub max_weight: f32,
    /// Weight each observation by the inverse variance of Kinect-like depth noise relative to 1 m
    /// (σ(z) = 1.2 mm + 1.9 mm (z − 0.4)², Nguyen et al. 2012); `false` weighs all observations 1.
    pub depth_weighting: bool,
    /// Pixel stride of block allocation (0 = chosen from the voxel size so that neighbouring samples are less than
    /// half a block apart at `max_depth`).
    pub allocation_stride: u32,
    /// Material fusion.
    pub fusion: FusionConfig,
    /// When a keyframe's corrected pose differs from the pose it was integrated with by more than this, it is
    /// re-integrated.
    pub reintegration: ReintegrationConfig,
}

impl Default for MapConfig {
    fn default() -> Self {
        MapConfig {
            voxel_size: 0.01,
            truncation_voxels: 4.0,
            min_depth: 0.1,
            max_depth: 3.0,
            max_weight: 255.0,
            depth_weighting: true,
            allocation_stride: 0,
            fusion: FusionConfig::default(),
            reintegration: ReintegrationConfig::default(),
        }
    }
}

/// How per-frame class probabilities combine in a voxel.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum FusionRule {
    /// The seed's eq. 4: P(l | I₁..k) ∝ P(l | I₁..k₋₁) · P(l | Iₖ), one factor per keyframe and voxel (the mean
    /// of the keyframe's pixel probabilities in that voxel). Over-confident: views of a voxel are not independent.
    Plain,
    /// Each keyframe's factor floored and tempered, (max(P(l | Iₖ), `floor`) / Σ)^α: the floor keeps one confident
    /// mistake from vetoing a class; α < 1 keeps repeated correlated views from saturating the distribution.
    Calibrated,
}

/// How each voxel's class distribution is stored.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SemanticStorage {
    /// 23 f32 log-likelihood sums per voxel (92 B): exact, and observations can be removed exactly.
    Full,
    /// 23 u8 per voxel (23 B): negative log-probability relative to the most probable class in steps of
    /// 1/8 nat, clamped at 31.9 nats; re-normalised after every update, so removal is approximate.
    Quantised,
}

/// Material fusion settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FusionConfig {
    /// Update rule.
    pub rule: FusionRule,
    /// α of [`FusionRule::Calibrated`], in (0, 1]. Default 1 (floor only): on unseen synthetic rooms with
    /// view-independent errors the plain product was already slightly under-confident (mean confidence 0.91 at
    /// accuracy 0.94) and α = 0.5 made it more so (0.76) at equal accuracy; lower α only where a segmenter's
    /// mistakes repeat across views.
    pub exponent: f32,
    /// Probability floor of [`FusionRule::Calibrated`], in [0, 1 / classes).
    pub floor: f32,
    /// Storage of the distributions.
    pub storage: SemanticStorage,
}

impl Default for FusionConfig {
    fn default() -> Self {
        FusionConfig { rule: FusionRule::Calibrated, exponent: 1.0, floor: 0.01, storage: SemanticStorage::Full }
    }
}

/// Thresholds that decide which keyframes follow a pose-graph correction.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ReintegrationConfig {
    /// Translation change, metres.
    pub translation_m: f64,
    /// Rotation change, degrees.
    pub rotation_deg: f64,
}

impl Default for ReintegrationConfig {
    fn default() -> Self {
        ReintegrationConfig { translation_m: 0.01, rotation_deg: 0.5 }
    }
}

impl MapConfig {
    /// Checks every value's range; the message names the offending key.
    pub fn validate(&self) -> Result<()> {
        let bad = |key: &str, why: &str| Err(Error::Invalid(format!("map config: {key} {why}")));
        if !(0.001..=0.5).contains(&self.voxel_size) {
            return bad("voxel_size", "must be within 0.001–0.5 m");
        }
        if !(1.0..=32.0).contains(&self.truncation_voxels) {
            return bad("truncation_voxels", "must be within 1–32");
        }
        if !(self.min_depth >= 0.0 && self.max_depth > self.min_depth && self.max_depth.is_finite()) {
            return bad("min_depth/max_depth", "must satisfy 0 ≤ min_depth < max_depth");
        }
        if !(1.0..=255.0).contains(&self.max_weight) {
            return bad("max_weight", "must be within 1–255");
        }
        if !(self.fusion.exponent > 0.0 && self.fusion.exponent <= 1.0) {
            return bad("fusion.exponent", "must be within (0, 1]");
        }
        if !(0.0..1.0 / 23.0).contains(&self.fusion.floor) {
            return bad("fusion.floor", "must be within [0, 1/23)");
        }
        if !(self.reintegration.translation_m >= 0.0 && self.reintegration.rotation_deg >= 0.0) {
            return bad("reintegration", "thresholds must be ≥ 0");
        }
        Ok(())
    }

    /// Truncation distance, metres.
    pub fn truncation(&self) -> f32 {
        self.truncation_voxels * self.voxel_size
    }

    /// Reads and validates a TOML file; a parse error names the file and line.
    pub fn from_toml_file(path: &std::path::Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        let config: MapConfig =
            toml::from_str(&text).map_err(|e| Error::parse_at(path, &text, e.span().map(|s| s.start), e.message()))?;
        config.validate()?;
        Ok(config)
    }
}
