//! RGB-D frames: colour, depth with its scale, camera, timestamp.

use nalgebra::{Point2, Vector2};

use crate::{Error, Image, PinholeCamera, Pose, Result, RgbImage};

/// A depth image as the sensor stores it: `u16` units with `scale` units per metre (TUM: 5000, ICL-NUIM: 1000);
/// 0 means no measurement.
#[derive(Debug, Clone, PartialEq)]
pub struct DepthImage {
    /// Raw values, row-major.
    pub raw: Image<u16>,
    /// Raw units per metre.
    pub scale: f32,
}

impl DepthImage {
    /// Wraps a single-channel raw depth image.
    pub fn new(raw: Image<u16>, scale: f32) -> Result<Self> {
        if raw.channels() != 1 {
            return Err(Error::Invalid(format!("depth image must have 1 channel, has {}", raw.channels())));
        }
        if !(scale.is_finite() && scale > 0.0) {
            return Err(Error::Invalid(format!("depth scale must be positive, is {scale}")));
        }
        Ok(DepthImage { raw, scale })
    }

    /// Width in pixels.
    pub fn width(&self) -> u32 {
        self.raw.width()
    }

    /// Height in pixels.
    pub fn height(&self) -> u32 {
        self.raw.height()
    }

    /// Depth at (`x`, `y`) in metres, `None` where there is no measurement.
    pub fn metres_at(&self, x: u32, y: u32) -> Option<f32> {
        let v = self.raw.pixel(x, y)[0];
        (v != 0).then(|| v as f32 / self.scale)
    }

    /// The whole image in metres, 0.0 where there is no measurement.
    pub fn to_metres(&self) -> Image<f32> {
        let inv = 1.0 / self.scale;
        self.raw.map(|v| [v[0] as f32 * inv])
    }

    /// Fraction of pixels with a measurement.
    pub fn valid_fraction(&self) -> f64 {
        let n = self.raw.data().len().max(1);
        self.raw.data().iter().filter(|&&v| v != 0).count() as f64 / n as f64
    }

    /// Median of the valid raw values, `None` when there is none.
    pub fn median_raw(&self) -> Option<u16> {
        let mut valid: Vec<u16> = self.raw.data().iter().copied().filter(|&v| v != 0).collect();
        if valid.is_empty() {
            return None;
        }
        let mid = valid.len() / 2;
        Some(*valid.select_nth_unstable(mid).1)
    }
}

/// One registered colour + depth frame.
#[derive(Debug, Clone)]
pub struct RgbdFrame {
    /// Position in the sequence (0-based), for error messages and bookkeeping.
    pub index: usize,
    /// Seconds; the colour image's timestamp.
    pub timestamp: f64,
    /// 8-bit RGB colour.
    pub colour: RgbImage,
    /// Depth registered to the colour image.
    pub depth: DepthImage,
    /// The camera of both images.
    pub camera: PinholeCamera,
    /// Ground-truth `world_from_camera`, when the dataset has it for this time.
    pub ground_truth: Option<Pose>,
    /// Ground-truth material label per pixel (MINC class index, 255 = unknown), when the dataset has it.
    pub labels: Option<Image<u8>>,
}

impl RgbdFrame {
    /// Builds a frame, checking that colour, depth and camera agree in size.
    pub fn new(
        index: usize,
        timestamp: f64,
        colour: RgbImage,
        depth: DepthImage,
        camera: PinholeCamera,
    ) -> Result<Self> {
        if colour.channels() != 3 {
            return Err(Error::Invalid(format!("frame {index}: colour must have 3 channels")));
        }
        let sizes = [(colour.width(), colour.height()), (depth.width(), depth.height()), (camera.width, camera.height)];
        if sizes[0] != sizes[1] || sizes[0] != sizes[2] {
            return Err(Error::Invalid(format!(
                "frame {index}: colour {}x{}, depth {}x{} and camera {}x{} differ in size",
                sizes[0].0, sizes[0].1, sizes[1].0, sizes[1].1, sizes[2].0, sizes[2].1
            )));
        }
        Ok(RgbdFrame { index, timestamp, colour, depth, camera, ground_truth: None, labels: None })
    }

    /// The frame resampled to an ideal pinhole camera with the same intrinsics: colour bilinearly, depth by nearest
    /// neighbour (interpolating depth across an object boundary would invent points in mid-air). A frame without
    /// distortion is returned unchanged.
    pub fn undistorted(&self) -> RgbdFrame {
        if self.camera.distortion.is_zero() {
            return self.clone();
        }
        let map = UndistortMap::new(&self.camera);
        RgbdFrame {
            colour: map.remap_colour(&self.colour),
            depth: DepthImage { raw: map.remap_depth(&self.depth.raw), scale: self.depth.scale },
            camera: self.camera.undistorted(),
            ..self.clone()
        }
    }
}

/// For every pixel of the undistorted image, where to sample the distorted source image. Build it once per
/// camera and reuse it for every frame.
#[derive(Debug, Clone)]
pub struct UndistortMap {
    width: u32,
    height: u32,
    source: Vec<[f32; 2]>,
}

impl UndistortMap {
    /// The map from `camera`'s ideal pinhole image into its distorted image.
    pub fn new(camera: &PinholeCamera) -> Self {
        let mut source = Vec::with_capacity(camera.width as usize * camera.height as usize);
        for y in 0..camera.height {
            for x in 0..camera.width {
                let n = Vector2::new((x as f64 - camera.cx) / camera.fx, (y as f64 - camera.cy) / camera.fy);
                let d = camera.distortion.distort(n);
                source.push([(camera.fx * d.x + camera.cx) as f32, (camera.fy * d.y + camera.cy) as f32]);
            }
        }
        UndistortMap { width: camera.width, height: camera.height, source }
    }

    /// Source pixel of destination pixel (`x`, `y`).
    pub fn source(&self, x: u32, y: u32) -> Point2<f32> {
        let [u, v] = self.source[(y * self.width + x) as usize];
        Point2::new(u, v)
    }

    /// Bilinear resampling of an RGB image; pixels whose source lies outside become black.
    pub fn remap_colour(&self, image: &RgbImage) -> RgbImage {
        let mut out = Image::filled(self.width, self.height, 3, 0u8);
        let (w, h) = (image.width() as f32, image.height() as f32);
        for y in 0..self.height {
            for x in 0..self.width {
                let s = self.source(x, y);
                if s.x < 0.0 || s.y < 0.0 || s.x > w - 1.0 || s.y > h - 1.0 {
                    continue;
                }
                let (x0, y0) = (s.x.floor() as u32, s.y.floor() as u32);
                let (x1, y1) = ((x0 + 1).min(image.width() - 1), (y0 + 1).min(image.height() - 1));
                let (fx, fy) = (s.x - x0 as f32, s.y - y0 as f32);
                let dst = out.pixel_mut(x, y);
                for (c, value) in dst.iter_mut().enumerate() {
                    let top = image.pixel(x0, y0)[c] as f32 * (1.0 - fx) + image.pixel(x1, y0)[c] as f32 * fx;
                    let bottom = image.pixel(x0, y1)[c] as f32 * (1.0 - fx) + image.pixel(x1, y1)[c] as f32 * fx;
                    *value = (top * (1.0 - fy) + bottom * fy).round() as u8;
                }
            }
        }
        out
    }

    /// Nearest-neighbour resampling of a raw depth image; pixels whose source lies outside become 0 (no depth).
    pub fn remap_depth(&self, depth: &Image<u16>) -> Image<u16> {
        let mut out = Image::filled(self.width, self.height, 1, 0u16);
        for y in 0..self.height {
            for x in 0..self.width {
                let s = self.source(x, y);
                let (u, v) = (s.x.round(), s.y.round());
                if u >= 0.0 && v >= 0.0 && (u as u32) < depth.width() && (v as u32) < depth.height() {
                    out.pixel_mut(x, y)[0] = depth.pixel(u as u32, v as u32)[0];
                }
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Distortion;
    use nalgebra::Point3;

    #[test]
    fn undistortion_moves_a_3d_point_to_its_pinhole_projection() {
        let cam = PinholeCamera::new(64, 48, 50.0, 50.0, 31.5, 23.5).with_distortion(Distortion {
            k1: 0.26,
            k2: -0.95,
            p1: -0.005,
            p2: 0.003,
            k3: 1.16,
        });
        // One bright pixel where a 3D point projects in the distorted image.
        let p_camera = Point3::new(0.3, -0.2, 1.0);
        let seen = cam.project(&p_camera).unwrap();
        let mut colour = Image::filled(64, 48, 3, 0u8);
        let mut raw = Image::filled(64, 48, 1, 0u16);
        colour.pixel_mut(seen.x.round() as u32, seen.y.round() as u32).copy_from_slice(&[255, 255, 255]);
        raw.pixel_mut(seen.x.round() as u32, seen.y.round() as u32)[0] = 5000;
        let frame = RgbdFrame::new(0, 0.0, colour, DepthImage::new(raw, 5000.0).unwrap(), cam).unwrap();
        let undistorted = frame.undistorted();
        let ideal = undistorted.camera.project(&p_camera).unwrap();
        let (ix, iy) = (ideal.x.round() as u32, ideal.y.round() as u32);
        assert_ne!((ix, iy), (seen.x.round() as u32, seen.y.round() as u32), "distortion must move the point");
        let found: Vec<(u32, u32)> = (0..48)
            .flat_map(|y| (0..64).map(move |x| (x, y)))
            .filter(|&(x, y)| undistorted.depth.raw.pixel(x, y)[0] == 5000)
            .collect();
        assert!(!found.is_empty());
        for (x, y) in found {
            assert!(x.abs_diff(ix) <= 1 && y.abs_diff(iy) <= 1, "depth landed at {x},{y}, expected {ix},{iy}");
        }
        assert!(undistorted.colour.pixel(ix, iy)[0] > 0 || undistorted.colour.data().iter().any(|&v| v > 0));
    }

    #[test]
    fn frame_rejects_mismatched_sizes() {
        let cam = PinholeCamera::new(4, 3, 1.0, 1.0, 1.5, 1.0);
        let colour = Image::filled(4, 3, 3, 0u8);
        let depth = DepthImage::new(Image::filled(4, 2, 1, 0u16), 1000.0).unwrap();
        let err = RgbdFrame::new(7, 0.0, colour, depth, cam).unwrap_err().to_string();
        assert!(err.contains("frame 7") && err.contains("4x2"), "{err}");
    }

    #[test]
    fn depth_conversions() {
        let raw = Image::from_vec(3, 1, 1, vec![0u16, 5000, 2500]).unwrap();
        let d = DepthImage::new(raw, 5000.0).unwrap();
        assert_eq!(d.metres_at(0, 0), None);
        assert_eq!(d.metres_at(1, 0), Some(1.0));
        assert_eq!(d.to_metres().data(), &[0.0, 1.0, 0.5]);
        assert!((d.valid_fraction() - 2.0 / 3.0).abs() < 1e-12);
        assert_eq!(d.median_raw(), Some(5000));
    }
}
