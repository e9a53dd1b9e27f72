//! Ground truth from `/tf`: the camera's pose in the world frame, composed along the transform tree.

use std::collections::HashMap;

use matfusion_core::{Pose, StampedPose, Trajectory};

use super::messages::TransformMessage;

/// Every transform seen, per child frame (tf allows one parent per child).
#[derive(Debug, Default)]
pub(crate) struct TransformTree {
    /// child → (parent, samples of parent_from_child sorted by time).
    edges: HashMap<String, (String, Vec<StampedPose>)>,
}

impl TransformTree {
    pub(crate) fn add(&mut self, t: TransformMessage) {
        let entry = self.edges.entry(t.child_frame).or_insert_with(|| (t.header.frame_id.clone(), Vec::new()));
        // A child re-parented mid-recording keeps its first parent; tf would reject the second anyway.
        if entry.0 == t.header.frame_id {
            // `world_from_camera` here holds parent_from_child: the same algebra, one edge of the tree.
            entry.1.push(StampedPose { timestamp: t.header.stamp, world_from_camera: t.parent_from_child });
        }
    }

    /// The edges from `camera` up to `world`, bottom first, or `None` when `camera` does not hang below `world`.
    fn chain(&self, world: &str, camera: &str) -> Option<Vec<Trajectory>> {
        let mut chain = Vec::new();
        let mut frame = camera;
        while frame != world {
            // A cycle cannot be longer than the number of edges.
            if chain.len() > self.edges.len() {
                return None;
            }
            let (parent, samples) = self.edges.get(frame)?;
            chain.push(Trajectory::new(samples.clone()));
            frame = parent;
        }
        Some(chain)
    }

    /// `world_from_camera` at the times of the edge that hangs from `world` (the motion-capture transform in TUM's
    /// bags), composed with every edge below it, each interpolated to that time (an edge with one sample is static).
    /// Times at which an edge has a gap longer than `max_gap_s` are left out.
    pub(crate) fn trajectory(&self, world: &str, camera: &str, max_gap_s: f64) -> Option<Trajectory> {
        let chain = self.chain(world, camera)?;
        let top = chain.last()?;
        let at = |edge: &Trajectory, t: f64| match edge.poses() {
            [only] => Some(only.world_from_camera),
            _ => edge.pose_at(t, max_gap_s),
        };
        let poses: Vec<StampedPose> = top
            .poses()
            .iter()
            .filter_map(|sample| {
                let t = sample.timestamp;
                let mut pose = Pose::identity();
                for edge in chain.iter().rev() {
                    pose *= at(edge, t)?;
                }
                Some(StampedPose { timestamp: t, world_from_camera: pose })
            })
            .collect();
        (!poses.is_empty()).then(|| Trajectory::new(poses))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bag::messages::Header;
    use nalgebra::{Translation3, UnitQuaternion};

    fn edge(parent: &str, child: &str, t: f64, x: f64) -> TransformMessage {
        TransformMessage {
            header: Header { stamp: t, frame_id: parent.into() },
            child_frame: child.into(),
            parent_from_child: Pose::from_parts(
                Translation3::new(x, 0.0, 0.0),
                UnitQuaternion::from_euler_angles(0.0, 0.0, x),
            ),
        }
    }

    #[test]
    fn composes_a_moving_edge_with_a_static_one() {
        let mut tree = TransformTree::default();
        tree.add(edge("kinect", "optical", 0.0, 0.1));
        for i in 0..11 {
            tree.add(edge("world", "kinect", i as f64 * 0.01, i as f64 * 0.01));
        }
        let trajectory = tree.trajectory("world", "optical", 0.1).unwrap();
        assert_eq!(trajectory.len(), 11);
        let p = trajectory.poses()[5].world_from_camera;
        let expected = edge("", "", 0.0, 0.05).parent_from_child * edge("", "", 0.0, 0.1).parent_from_child;
        assert!((p.translation.vector - expected.translation.vector).norm() < 1e-12);
        assert!(tree.trajectory("world", "nowhere", 0.1).is_none());
        assert!(tree.trajectory("map", "optical", 0.1).is_none());
    }
}
