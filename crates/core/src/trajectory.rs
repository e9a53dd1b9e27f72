//! Timestamped camera poses and lookup of a pose at any time.

use crate::se3::{interpolate, Pose};

/// A camera pose at a time: `world_from_camera` maps camera coordinates into the world (TUM's convention).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StampedPose {
    /// Seconds (TUM: Unix time).
    pub timestamp: f64,
    /// Camera-to-world transform.
    pub world_from_camera: Pose,
}

/// A sequence of poses sorted by timestamp.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Trajectory {
    poses: Vec<StampedPose>,
}

impl Trajectory {
    /// Builds a trajectory, sorting the poses by timestamp (stable, so equal stamps keep file order).
    pub fn new(mut poses: Vec<StampedPose>) -> Self {
        poses.sort_by(|a, b| a.timestamp.total_cmp(&b.timestamp));
        Trajectory { poses }
    }

    /// The poses in time order.
    pub fn poses(&self) -> &[StampedPose] {
        &self.poses
    }

    /// Number of poses.
    pub fn len(&self) -> usize {
        self.poses.len()
    }

    /// Whether there are no poses.
    pub fn is_empty(&self) -> bool {
        self.poses.is_empty()
    }

    /// First and last timestamp.
    pub fn time_span(&self) -> Option<(f64, f64)> {
        Some((self.poses.first()?.timestamp, self.poses.last()?.timestamp))
    }

    /// Index of the pose nearest in time to `t`, if within `max_diff` seconds.
    pub fn nearest_index(&self, t: f64, max_diff: f64) -> Option<usize> {
        let i = self.poses.partition_point(|p| p.timestamp < t);
        let candidates = [i.checked_sub(1), (i < self.poses.len()).then_some(i)];
        candidates
            .into_iter()
            .flatten()
            .min_by(|&a, &b| (self.poses[a].timestamp - t).abs().total_cmp(&(self.poses[b].timestamp - t).abs()))
            .filter(|&j| (self.poses[j].timestamp - t).abs() <= max_diff)
    }

    /// The pose at time `t`, interpolated between the two samples around it when they are at most `max_gap`
    /// seconds apart; `None` outside the trajectory or across a gap (motion capture drop-outs).
    pub fn pose_at(&self, t: f64, max_gap: f64) -> Option<Pose> {
        let i = self.poses.partition_point(|p| p.timestamp < t);
        if i < self.poses.len() && self.poses[i].timestamp == t {
            return Some(self.poses[i].world_from_camera);
        }
        let (before, after) = (self.poses.get(i.checked_sub(1)?)?, self.poses.get(i)?);
        let gap = after.timestamp - before.timestamp;
        if gap > max_gap {
            return None;
        }
        let s = (t - before.timestamp) / gap;
        Some(interpolate(&before.world_from_camera, &after.world_from_camera, s))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion};

    fn at(t: f64, x: f64) -> StampedPose {
        StampedPose {
            timestamp: t,
            world_from_camera: Pose::from_parts(Translation3::new(x, 0.0, 0.0), UnitQuaternion::identity()),
        }
    }

    #[test]
    fn lookup_interpolates_and_respects_gaps() {
        let traj = Trajectory::new(vec![at(2.0, 2.0), at(1.0, 1.0), at(5.0, 5.0)]);
        assert_eq!(traj.poses()[0].timestamp, 1.0);
        let p = traj.pose_at(1.25, 1.5).unwrap();
        assert!((p.translation.x - 1.25).abs() < 1e-12);
        assert!(traj.pose_at(3.0, 1.5).is_none(), "gap of 3 s must not be bridged");
        assert!(traj.pose_at(0.5, 10.0).is_none());
        assert_eq!(traj.pose_at(5.0, 0.0).unwrap().translation.x, 5.0);
        assert_eq!(traj.nearest_index(2.4, 0.5), Some(1));
        assert_eq!(traj.nearest_index(3.4, 0.5), None);
    }
}
