//! Pinhole camera with the 5-parameter radial-tangential ("plumb bob", OpenCV) distortion model.

use nalgebra::{Matrix2, Point2, Point3, Vector2};
use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// Radial-tangential distortion in OpenCV's order `k1, k2, p1, p2, k3` (TUM publishes d0..d4 in this order).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Distortion {
    /// Radial coefficient of r².
    pub k1: f64,
    /// Radial coefficient of r⁴.
    pub k2: f64,
    /// First tangential coefficient.
    pub p1: f64,
    /// Second tangential coefficient.
    pub p2: f64,
    /// Radial coefficient of r⁶.
    pub k3: f64,
}

impl Distortion {
    /// Whether all coefficients are zero (a pure pinhole).
    pub fn is_zero(&self) -> bool {
        [self.k1, self.k2, self.p1, self.p2, self.k3].iter().all(|&c| c == 0.0)
    }

    /// Maps ideal normalised coordinates (x/z, y/z) to distorted normalised coordinates.
    pub fn distort(&self, n: Vector2<f64>) -> Vector2<f64> {
        let (x, y) = (n.x, n.y);
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3));
        Vector2::new(
            x * radial + 2.0 * self.p1 * x * y + self.p2 * (r2 + 2.0 * x * x),
            y * radial + self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * x * y,
        )
    }

    /// Jacobian of [`Distortion::distort`] with respect to the ideal coordinates.
    fn jacobian(&self, n: Vector2<f64>) -> Matrix2<f64> {
        let (x, y) = (n.x, n.y);
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3));
        // d(radial)/d(r2)
        let dradial = self.k1 + r2 * (2.0 * self.k2 + 3.0 * r2 * self.k3);
        let dxx = radial + 2.0 * x * x * dradial + 2.0 * self.p1 * y + 6.0 * self.p2 * x;
        let dxy = 2.0 * x * y * dradial + 2.0 * self.p1 * x + 2.0 * self.p2 * y;
        let dyx = 2.0 * x * y * dradial + 2.0 * self.p1 * x + 2.0 * self.p2 * y;
        let dyy = radial + 2.0 * y * y * dradial + 6.0 * self.p1 * y + 2.0 * self.p2 * x;
        Matrix2::new(dxx, dxy, dyx, dyy)
    }

    /// Inverts [`Distortion::distort`] by Newton's method (the model has no closed-form inverse). Converges in a
    /// few iterations inside the image; returns the best estimate after 20 iterations otherwise.
    pub fn undistort(&self, d: Vector2<f64>) -> Vector2<f64> {
        if self.is_zero() {
            return d;
        }
        let mut n = d;
        for _ in 0..20 {
            let residual = self.distort(n) - d;
            if residual.norm_squared() < 1e-24 {
                break;
            }
            match self.jacobian(n).try_inverse() {
                Some(inv) => n -= inv * residual,
                None => break,
            }
        }
        n
    }
}

/// The largest image side a camera may have, pixels (16384: past any RGB-D sensor).
pub const MAX_IMAGE_SIDE: u32 = 16384;

/// A pinhole camera: image size, focal lengths and principal point in pixels, and lens distortion.
///
/// Pixel coordinates put (0, 0) at the centre of the top-left pixel, as TUM, OpenCV and ROS do.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PinholeCamera {
    /// Image width in pixels.
    pub width: u32,
    /// Image height in pixels.
    pub height: u32,
    /// Focal length along x, pixels.
    pub fx: f64,
    /// Focal length along y, pixels.
    pub fy: f64,
    /// Principal point x, pixels.
    pub cx: f64,
    /// Principal point y, pixels.
    pub cy: f64,
    /// Lens distortion (zero for an ideal pinhole).
    #[serde(default)]
    pub distortion: Distortion,
}

impl PinholeCamera {
    /// An ideal pinhole camera.
    pub fn new(width: u32, height: u32, fx: f64, fy: f64, cx: f64, cy: f64) -> Self {
        PinholeCamera { width, height, fx, fy, cx, cy, distortion: Distortion::default() }
    }

    /// The same camera with `distortion`.
    pub fn with_distortion(mut self, distortion: Distortion) -> Self {
        self.distortion = distortion;
        self
    }

    /// The camera after undistortion: same intrinsics, no distortion.
    pub fn undistorted(&self) -> Self {
        PinholeCamera { distortion: Distortion::default(), ..*self }
    }

    /// Checks that the parameters describe a usable camera: finite intrinsics and distortion, positive focal
    /// lengths, and an image of 1 to [`MAX_IMAGE_SIDE`] pixels a side (a typo such as `height = 480000` would
    /// otherwise allocate gigabytes per image before any frame is read).
    pub fn validate(&self) -> Result<()> {
        let d = &self.distortion;
        let finite = [self.fx, self.fy, self.cx, self.cy, d.k1, d.k2, d.p1, d.p2, d.k3].iter().all(|v| v.is_finite());
        if self.width == 0 || self.height == 0 || !finite || self.fx <= 0.0 || self.fy <= 0.0 {
            return Err(Error::Invalid(format!("invalid camera intrinsics {self:?}")));
        }
        if self.width > MAX_IMAGE_SIDE || self.height > MAX_IMAGE_SIDE {
            return Err(Error::Invalid(format!(
                "camera image {}×{} is larger than {MAX_IMAGE_SIDE} pixels a side",
                self.width, self.height
            )));
        }
        Ok(())
    }

    /// Projects a point in camera coordinates to a pixel (with distortion). `None` when behind the camera.
    pub fn project(&self, p_camera: &Point3<f64>) -> Option<Point2<f64>> {
        if p_camera.z <= 0.0 {
            return None;
        }
        let n = self.distortion.distort(Vector2::new(p_camera.x / p_camera.z, p_camera.y / p_camera.z));
        Some(Point2::new(self.fx * n.x + self.cx, self.fy * n.y + self.cy))
    }

    /// Whether `pixel` lies inside the image (pixel centres span `0..width-1`).
    pub fn contains(&self, pixel: &Point2<f64>) -> bool {
        pixel.x >= -0.5 && pixel.y >= -0.5 && pixel.x < self.width as f64 - 0.5 && pixel.y < self.height as f64 - 0.5
    }

    /// The 3D point in camera coordinates seen at `pixel` with depth `depth` (metres along the optical axis).
    pub fn unproject(&self, pixel: &Point2<f64>, depth: f64) -> Point3<f64> {
        let n = self.normalised_ray(pixel);
        Point3::new(n.x * depth, n.y * depth, depth)
    }

    /// Ideal normalised coordinates (x/z, y/z) of the ray through `pixel`, distortion removed.
    pub fn normalised_ray(&self, pixel: &Point2<f64>) -> Vector2<f64> {
        let d = Vector2::new((pixel.x - self.cx) / self.fx, (pixel.y - self.cy) / self.fy);
        self.distortion.undistort(d)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn tum_fr1() -> PinholeCamera {
        PinholeCamera::new(640, 480, 517.3, 516.5, 318.6, 255.3).with_distortion(Distortion {
            k1: 0.2624,
            k2: -0.9531,
            p1: -0.0054,
            p2: 0.0026,
            k3: 1.1633,
        })
    }

    #[test]
    fn validation_rejects_unusable_cameras_and_accepts_a_real_one() {
        assert!(tum_fr1().validate().is_ok());
        let huge = PinholeCamera::new(640, 480_000, 517.3, 516.5, 318.6, 255.3);
        assert!(huge.validate().unwrap_err().to_string().contains("larger than 16384"));
        let nan_lens = tum_fr1().with_distortion(Distortion { k1: f64::NAN, ..Distortion::default() });
        assert!(nan_lens.validate().is_err());
        assert!(PinholeCamera::new(0, 480, 517.3, 516.5, 318.6, 255.3).validate().is_err());
        assert!(PinholeCamera::new(640, 480, 0.0, 516.5, 318.6, 255.3).validate().is_err());
    }

    proptest! {
        #[test]
        fn project_unproject_round_trip(u in 0.0f64..639.0, v in 0.0f64..479.0, depth in 0.2f64..8.0) {
            let cam = tum_fr1();
            let p = cam.unproject(&Point2::new(u, v), depth);
            prop_assert!((p.z - depth).abs() < 1e-12);
            let back = cam.project(&p).unwrap();
            prop_assert!((back.x - u).abs() < 1e-6 && (back.y - v).abs() < 1e-6, "{u},{v} -> {back}");
        }

        #[test]
        fn distort_undistort_round_trip(x in -0.6f64..0.6, y in -0.45f64..0.45) {
            let d = tum_fr1().distortion;
            let n = Vector2::new(x, y);
            let back = d.undistort(d.distort(n));
            prop_assert!((back - n).norm() < 1e-9);
        }
    }

    #[test]
    fn analytic_jacobian_matches_finite_differences() {
        let d = tum_fr1().distortion;
        let n = Vector2::new(0.31, -0.22);
        let j = d.jacobian(n);
        let h = 1e-7;
        for k in 0..2 {
            let mut e = Vector2::zeros();
            e[k] = h;
            let numeric = (d.distort(n + e) - d.distort(n - e)) / (2.0 * h);
            assert!((numeric - j.column(k)).norm() < 1e-6, "column {k}: {numeric} vs {}", j.column(k));
        }
    }

    #[test]
    fn distortion_moves_corner_pixels_as_tum_fr1_does() {
        // fr1's positive k1 pushes off-axis rays outwards: the undistorted ray of an image corner is closer to the
        // axis than its pinhole ray.
        let cam = tum_fr1();
        let corner = Point2::new(0.0, 0.0);
        let ideal = cam.normalised_ray(&corner);
        let pinhole = cam.undistorted().normalised_ray(&corner);
        assert!(ideal.norm() < pinhole.norm());
        let centre = Point2::new(cam.cx, cam.cy);
        assert!(cam.normalised_ray(&centre).norm() < 1e-12);
    }
}
