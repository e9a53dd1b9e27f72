//! Camera paths: hand-held wandering, orbits around a target, and a loop that returns to its start.

use nalgebra::{Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use matfusion_core::Pose;

use crate::rng::Rng;

/// The kind of camera motion.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum PathKind {
    /// Smooth random translation and rotation, like a person carrying the camera around and looking about.
    #[default]
    Handheld,
    /// A circle around the room centre, looking at it.
    Orbit,
    /// A closed loop looking outwards at the walls; the last pose equals the first (for loop closure).
    Loop,
}

/// Camera path parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct PathConfig {
    /// Kind of motion.
    pub kind: PathKind,
    /// Peak translation speed, m/s (TUM hand-held sequences: 0.2–0.5).
    pub speed_mps: f64,
    /// Peak rotation rate of the looking-around motion, degrees/s (TUM fr1/rpy reaches about 90).
    pub rotation_dps: f64,
    /// Camera height above the floor, metres.
    pub height_m: f64,
}

impl Default for PathConfig {
    fn default() -> Self {
        PathConfig { kind: PathKind::Handheld, speed_mps: 0.3, rotation_dps: 30.0, height_m: 1.45 }
    }
}

/// A sum of sinusoids: smooth, deterministic, with a known bound on its rate of change.
#[derive(Debug, Clone)]
struct Wobble {
    terms: Vec<(f64, f64, f64)>, // amplitude, angular frequency, phase
}

impl Wobble {
    /// Random frequencies in `[0.1, 0.6]` Hz, amplitudes scaled so that the peak rate is at most `max_rate` and the
    /// peak value at most `max_value`.
    fn new(rng: &mut Rng, max_rate: f64, max_value: f64) -> Self {
        let raw: Vec<(f64, f64, f64)> = (0..3)
            .map(|_| {
                (
                    rng.range(0.5, 1.0),
                    rng.range(0.1, 0.6) * std::f64::consts::TAU,
                    rng.range(0.0, std::f64::consts::TAU),
                )
            })
            .collect();
        let rate: f64 = raw.iter().map(|(a, w, _)| a * w).sum();
        let value: f64 = raw.iter().map(|(a, _, _)| a).sum();
        let k = (max_rate / rate).min(max_value / value);
        Wobble { terms: raw.into_iter().map(|(a, w, p)| (a * k, w, p)).collect() }
    }

    fn at(&self, t: f64) -> f64 {
        self.terms.iter().map(|(a, w, p)| a * (w * t + p).sin()).sum()
    }
}

/// A camera path through a room: poses by time.
#[derive(Debug, Clone)]
pub struct CameraPath {
    config: PathConfig,
    duration_s: f64,
    centre: Vector3<f64>,
    /// Half extents of the free region the camera stays in.
    free: Vector3<f64>,
    position: [Wobble; 3],
    yaw: Wobble,
    pitch: Wobble,
    roll: Wobble,
    yaw0: f64,
    yaw_drift: f64,
}

impl CameraPath {
    /// A path of `duration_s` seconds inside the free box `centre ± free_half` (world frame, z up).
    pub fn new(config: &PathConfig, duration_s: f64, centre: Vector3<f64>, free_half: Vector3<f64>, seed: u64) -> Self {
        let mut rng = Rng::derive(seed, 0xCA3E);
        let rate = config.rotation_dps.to_radians();
        let position = [
            Wobble::new(&mut rng, config.speed_mps * 0.7, free_half.x),
            Wobble::new(&mut rng, config.speed_mps * 0.7, free_half.y),
            Wobble::new(&mut rng, config.speed_mps * 0.2, 0.1),
        ];
        CameraPath {
            config: config.clone(),
            duration_s: duration_s.max(1e-3),
            centre,
            free: free_half,
            position,
            yaw: Wobble::new(&mut rng, rate * 0.7, 1.2),
            pitch: Wobble::new(&mut rng, rate * 0.4, 0.25),
            roll: Wobble::new(&mut rng, rate * 0.3, 0.12),
            yaw0: rng.range(0.0, std::f64::consts::TAU),
            yaw_drift: rate * 0.3 * if rng.chance(0.5) { 1.0 } else { -1.0 },
        }
    }

    /// `world_from_camera` at time `t` (camera frame: x right, y down, z forward).
    pub fn pose_at(&self, t: f64) -> Pose {
        let c = self.centre;
        let z = self.config.height_m;
        match self.config.kind {
            PathKind::Handheld => {
                let p = Vector3::new(
                    c.x + self.position[0].at(t),
                    c.y + self.position[1].at(t),
                    z + self.position[2].at(t),
                );
                let yaw = self.yaw0 + self.yaw_drift * t + self.yaw.at(t);
                look(p, yaw, 0.25 + self.pitch.at(t), self.roll.at(t))
            }
            PathKind::Orbit => {
                let angle = self.yaw0 + std::f64::consts::TAU * t / self.duration_s;
                let radius = self.free.x.min(self.free.y);
                let p = Vector3::new(c.x + radius * angle.cos(), c.y + radius * angle.sin(), z);
                let target = Vector3::new(c.x, c.y, 0.75);
                let d = target - p;
                let yaw = d.y.atan2(d.x);
                let pitch = (-d.z).atan2((d.x * d.x + d.y * d.y).sqrt());
                look(p, yaw, pitch, 0.0)
            }
            PathKind::Loop => {
                // One revolution on an ellipse with a wobble that also closes (whole cycles over the duration).
                let s = std::f64::consts::TAU * t / self.duration_s;
                let p =
                    Vector3::new(c.x + self.free.x * s.cos(), c.y + self.free.y * s.sin(), z + 0.05 * (2.0 * s).sin());
                let yaw = self.yaw0 + s + 0.3 * (3.0 * s).sin();
                look(p, yaw, 0.25 + 0.1 * (2.0 * s).sin(), 0.05 * s.sin())
            }
        }
    }
}

/// The camera at `p` looking along heading `yaw` (from +x towards +y), tilted down by `pitch`, rolled by `roll`.
pub fn look(p: Vector3<f64>, yaw: f64, pitch: f64, roll: f64) -> Pose {
    let forward = Vector3::new(pitch.cos() * yaw.cos(), pitch.cos() * yaw.sin(), -pitch.sin());
    let right = forward.cross(&Vector3::z()).normalize();
    let down = forward.cross(&right);
    let (s, c) = roll.sin_cos();
    let (right, down) = (right * c + down * s, down * c - right * s);
    let rotation = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[right, down, forward]));
    Pose::from_parts(Translation3::from(p), UnitQuaternion::from_rotation_matrix(&rotation))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn path(kind: PathKind, rotation_dps: f64) -> CameraPath {
        let config = PathConfig { kind, rotation_dps, ..PathConfig::default() };
        CameraPath::new(&config, 10.0, Vector3::new(2.0, 2.0, 0.0), Vector3::new(0.6, 0.5, 0.0), 11)
    }

    #[test]
    fn rates_stay_within_the_configured_limits() {
        for (kind, dps) in [(PathKind::Handheld, 30.0), (PathKind::Handheld, 90.0)] {
            let p = path(kind, dps);
            let dt = 1.0 / 30.0;
            let mut peak_rate = 0.0f64;
            let mut peak_speed = 0.0f64;
            for i in 0..300 {
                let (a, b) = (p.pose_at(i as f64 * dt), p.pose_at((i + 1) as f64 * dt));
                peak_rate = peak_rate.max((a.inverse() * b).rotation.angle().to_degrees() / dt);
                peak_speed = peak_speed.max((b.translation.vector - a.translation.vector).norm() / dt);
                let pos = a.translation.vector;
                assert!((pos.x - 2.0).abs() <= 0.6 + 1e-9 && (pos.y - 2.0).abs() <= 0.5 + 1e-9);
            }
            // The three rotation wobbles and the drift add up to at most (0.7 + 0.4 + 0.3 + 0.3)·rate in the worst
            // case; in practice the peak is near the configured rate.
            assert!(peak_rate < dps * 1.7 && peak_rate > dps * 0.3, "{peak_rate} deg/s for {dps}");
            assert!(peak_speed < 0.3 * 1.2, "{peak_speed} m/s");
        }
    }

    #[test]
    fn loop_returns_to_start_and_camera_axes_are_right_handed() {
        let p = path(PathKind::Loop, 30.0);
        let (start, end) = (p.pose_at(0.0), p.pose_at(10.0));
        assert!((start.to_homogeneous() - end.to_homogeneous()).norm() < 1e-9);
        let pose = look(Vector3::zeros(), 0.0, 0.0, 0.0);
        // Looking along +x with z up: camera z = world x, camera y (down) = world −z.
        assert!((pose.rotation * Vector3::z() - Vector3::x()).norm() < 1e-12);
        assert!((pose.rotation * Vector3::y() + Vector3::z()).norm() < 1e-12);
    }
}
