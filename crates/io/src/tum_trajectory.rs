//! TUM trajectory files: one pose per line, `timestamp tx ty tz qx qy qz qw`, camera-to-world; `#` comments.

use std::io::Write;
use std::path::Path;

use matfusion_core::{Error, Pose, Result, StampedPose, Trajectory};
use nalgebra::{Quaternion, Translation3, UnitQuaternion};

use crate::atomic::write_atomic;

/// Reads a TUM trajectory. Lines that are empty or start with `#` are skipped; any other line must hold 8 finite
/// numbers and a non-zero quaternion (normalised here, as TUM's tools do). An empty list is an error.
pub fn read_tum_trajectory(path: &Path) -> Result<Trajectory> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    let mut poses = Vec::new();
    for (n, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        poses.push(parse_pose_line(line).map_err(|m| Error::parse(path, n + 1, m))?);
    }
    if poses.is_empty() {
        return Err(Error::format(path, "no poses (empty or only comments)"));
    }
    Ok(Trajectory::new(poses))
}

fn parse_pose_line(line: &str) -> std::result::Result<StampedPose, String> {
    // TUM files are space separated; some tools write commas.
    let fields: Vec<&str> = line.split(|c: char| c.is_whitespace() || c == ',').filter(|s| !s.is_empty()).collect();
    if fields.len() != 8 {
        return Err(format!("expected 8 values `timestamp tx ty tz qx qy qz qw`, found {}", fields.len()));
    }
    let mut v = [0.0f64; 8];
    for (slot, field) in v.iter_mut().zip(&fields) {
        *slot =
            field.parse::<f64>().ok().filter(|x| x.is_finite()).ok_or_else(|| format!("`{field}` is not a number"))?;
    }
    let q = Quaternion::new(v[7], v[4], v[5], v[6]);
    if q.norm() < 1e-9 {
        return Err("quaternion is zero".into());
    }
    Ok(StampedPose {
        timestamp: v[0],
        world_from_camera: Pose::from_parts(Translation3::new(v[1], v[2], v[3]), UnitQuaternion::from_quaternion(q)),
    })
}

/// Writes poses in TUM format, atomically.
pub fn write_tum_trajectory(path: &Path, poses: &[StampedPose]) -> Result<()> {
    if let Some(p) = poses
        .iter()
        .find(|p| !p.timestamp.is_finite() || !p.world_from_camera.translation.vector.iter().all(|v| v.is_finite()))
    {
        return Err(Error::Invalid(format!("{}: pose at {} is not finite", path.display(), p.timestamp)));
    }
    write_atomic(path, |w| {
        writeln!(w, "# timestamp tx ty tz qx qy qz qw (camera-to-world, metres)")?;
        for p in poses {
            let t = p.world_from_camera.translation.vector;
            let q = p.world_from_camera.rotation;
            writeln!(
                w,
                "{:.6} {:.9} {:.9} {:.9} {:.9} {:.9} {:.9} {:.9}",
                p.timestamp, t.x, t.y, t.z, q.i, q.j, q.k, q.w
            )?;
        }
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    #[test]
    fn round_trip_and_line_errors() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("t.txt");
        let poses: Vec<StampedPose> = (0..5)
            .map(|i| StampedPose {
                timestamp: 1305031229.5 + i as f64 * 0.033,
                world_from_camera: Pose::from_parts(
                    Translation3::new(i as f64, -0.5, 2.0),
                    UnitQuaternion::from_scaled_axis(Vector3::new(0.1 * i as f64, 0.2, -0.3)),
                ),
            })
            .collect();
        write_tum_trajectory(&path, &poses).unwrap();
        let back = read_tum_trajectory(&path).unwrap();
        assert_eq!(back.len(), 5);
        for (a, b) in poses.iter().zip(back.poses()) {
            assert!((a.timestamp - b.timestamp).abs() < 1e-6);
            assert!((a.world_from_camera.to_homogeneous() - b.world_from_camera.to_homogeneous()).norm() < 1e-8);
        }
        std::fs::write(&path, "# c\n\n1 0 0 0 0 0 0 1\n2 0 0 x 0 0 0 1\n").unwrap();
        let err = read_tum_trajectory(&path).unwrap_err().to_string();
        assert!(err.contains("t.txt:4") && err.contains("`x`"), "{err}");
        std::fs::write(&path, "# only a comment\n").unwrap();
        assert!(read_tum_trajectory(&path).unwrap_err().to_string().contains("no poses"));
        std::fs::write(&path, "1 0 0 0 0 0 1\n").unwrap();
        assert!(read_tum_trajectory(&path).unwrap_err().to_string().contains("t.txt:1"));
    }
}
