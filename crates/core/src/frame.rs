//! RGB-D frames: colour, depth with its scale, camera, timestamp.

use nalgebra::{Point2, Vector2};
use rayon::prelude::*;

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
        self.undistorted_with(&UndistortMap::new(&self.camera))
    }

    /// [`Self::undistorted`] with a map built once for the camera (building it costs more than applying it).
    pub fn undistorted_with(&self, map: &UndistortMap) -> RgbdFrame {
        RgbdFrame {
            colour: map.remap_colour(&self.colour),
            depth: DepthImage { raw: map.remap_depth(&self.depth.raw), scale: self.depth.scale },
            camera: self.camera.undistorted(),
            ..self.clone()
        }
    }
}

/// For every pixel of the undistorted image, where to sample the distorted source image. Build it once per
/// camera and reuse it for every frame: the sampling positions, neighbour indices and bilinear weights are all
/// precomputed, so remapping a frame is a gather (a few milliseconds at 640×480).
#[derive(Debug, Clone)]
pub struct UndistortMap {
    width: u32,
    height: u32,
    source: Vec<[f32; 2]>,
    /// Per destination pixel: index of the top-left source pixel and the four bilinear weights in 1/256 (summing to
    /// 256); `u32::MAX` where the source lies outside the image.
    bilinear: Vec<(u32, [u16; 4])>,
    /// Per destination pixel: the nearest source pixel's index, `u32::MAX` outside.
    nearest: Vec<u32>,
}

const OUTSIDE: u32 = u32::MAX;

impl UndistortMap {
    /// The map from `camera`'s ideal pinhole image into its distorted image.
    pub fn new(camera: &PinholeCamera) -> Self {
        let (w, h) = (camera.width, camera.height);
        let n = w as usize * h as usize;
        let (mut source, mut bilinear, mut nearest) =
            (Vec::with_capacity(n), Vec::with_capacity(n), Vec::with_capacity(n));
        for y in 0..h {
            for x in 0..w {
                let ray = Vector2::new((x as f64 - camera.cx) / camera.fx, (y as f64 - camera.cy) / camera.fy);
                let d = camera.distortion.distort(ray);
                let (u, v) = (camera.fx * d.x + camera.cx, camera.fy * d.y + camera.cy);
                source.push([u as f32, v as f32]);
                let inside = u >= 0.0 && v >= 0.0 && u <= (w - 1) as f64 && v <= (h - 1) as f64;
                if !inside {
                    bilinear.push((OUTSIDE, [0; 4]));
                    nearest.push(OUTSIDE);
                    continue;
                }
                // The right/bottom neighbour is clamped to the image, so the top-left pixel is at most (w-2, h-2).
                let (x0, y0) =
                    ((u.floor() as u32).min(w.saturating_sub(2)), (v.floor() as u32).min(h.saturating_sub(2)));
                let (fx, fy) = (u - x0 as f64, v - y0 as f64);
                // Quantise the fractions first, then split: the four weights are non-negative and sum to 256 exactly
                // (rounding the four products independently can overshoot).
                let (a, b) = ((fx * 256.0).round() as u16, (fy * 256.0).round() as u16);
                let w11 = ((a as u32 * b as u32 + 128) >> 8) as u16;
                let (w10, w01) = (a - w11, b - w11);
                let w00 = 256 + w11 - a - b;
                bilinear.push((y0 * w + x0, [w00, w10, w01, w11]));
                nearest.push((v + 0.5) as u32 * w + (u + 0.5) as u32);
            }
        }
        UndistortMap { width: w, height: h, source, bilinear, nearest }
    }

    /// Source pixel of destination pixel (`x`, `y`).
    pub fn source(&self, x: u32, y: u32) -> Point2<f32> {
        let [u, v] = self.source[(y * self.width + x) as usize];
        Point2::new(u, v)
    }

    fn check_size(&self, width: u32, height: u32) -> bool {
        (width, height) == (self.width, self.height)
    }

    /// Calls `sample(destination pixel's channels, top-left source pixel, bilinear weights)` for every destination
    /// pixel whose source lies inside, rows in parallel (a tracker undistorts every frame before anything else can
    /// start on it). `out` holds `channels` values per pixel of the map's size.
    fn for_each_inside<T: Send>(
        &self,
        out: &mut [T],
        channels: usize,
        sample: impl Fn(&mut [T], usize, [u16; 4]) + Sync,
    ) {
        let width = self.width as usize;
        out.par_chunks_mut(channels * width).zip(self.bilinear.par_chunks(width)).for_each(|(out_row, map_row)| {
            for (dst, &(i, wt)) in out_row.chunks_exact_mut(channels).zip(map_row) {
                if i != OUTSIDE {
                    sample(dst, i as usize, wt);
                }
            }
        });
    }

    /// Bilinear resampling of an RGB image of the map's size; pixels whose source lies outside become black.
    /// An image of another size is returned unchanged.
    pub fn remap_colour(&self, image: &RgbImage) -> RgbImage {
        if !self.check_size(image.width(), image.height()) || image.channels() != 3 {
            return image.clone();
        }
        let (src, row) = (image.data(), 3 * self.width as usize);
        let mut out = vec![0u8; src.len()];
        self.for_each_inside(&mut out, 3, |dst, i, wt| {
            let taps = [3 * i, 3 * i + 3, 3 * i + row, 3 * i + row + 3];
            for (c, value) in dst.iter_mut().enumerate() {
                let sum: u32 = taps.iter().zip(wt).map(|(&t, w)| src[t + c] as u32 * w as u32).sum();
                *value = ((sum + 128) >> 8) as u8;
            }
        });
        Image::from_vec(self.width, self.height, 3, out).unwrap_or_else(|_| image.clone())
    }

    /// Bilinear resampling of a single-channel f32 image of the map's size (row-major, `width × height` values)
    /// with the weights [`Self::remap_colour`] uses, unquantised; pixels whose source lies outside become 0. Values
    /// of another count are returned unchanged. A tracker that needs only intensity undistorts one channel instead
    /// of three.
    pub fn remap_intensity(&self, values: &[f32]) -> Vec<f32> {
        let width = self.width as usize;
        if values.len() != width * self.height as usize {
            return values.to_vec();
        }
        let mut out = vec![0f32; values.len()];
        self.for_each_inside(&mut out, 1, |dst, i, wt| {
            let taps = [values[i], values[i + 1], values[i + width], values[i + width + 1]];
            dst[0] = taps.iter().zip(wt).map(|(&v, w)| v * w as f32).sum::<f32>() * (1.0 / 256.0);
        });
        out
    }

    /// Nearest-neighbour resampling of a raw depth image of the map's size; pixels whose source lies outside become
    /// 0 (no depth). An image of another size is returned unchanged.
    pub fn remap_depth(&self, depth: &Image<u16>) -> Image<u16> {
        if !self.check_size(depth.width(), depth.height()) || depth.channels() != 1 {
            return depth.clone();
        }
        let src = depth.data();
        let out: Vec<u16> = self.nearest.iter().map(|&i| if i == OUTSIDE { 0 } else { src[i as usize] }).collect();
        Image::from_vec(self.width, self.height, 1, out).unwrap_or_else(|_| depth.clone())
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
    fn remapping_keeps_flat_images_flat_and_samples_every_weight_within_range() {
        // TUM freiburg1's lens: strong enough that every fractional position occurs.
        let cam = PinholeCamera::new(640, 480, 517.3, 516.5, 318.6, 255.3).with_distortion(Distortion {
            k1: 0.2624,
            k2: -0.9531,
            p1: -0.0054,
            p2: 0.0026,
            k3: 1.1633,
        });
        let map = UndistortMap::new(&cam);
        let flat = map.remap_colour(&Image::filled(640, 480, 3, 200u8));
        let inside: Vec<_> = map.bilinear.iter().zip(flat.data().chunks(3)).filter(|(b, _)| b.0 != OUTSIDE).collect();
        assert!(inside.len() > 640 * 480 * 9 / 10, "{} pixels inside", inside.len());
        for ((_, weights), pixel) in inside {
            assert_eq!(weights.iter().map(|&w| w as u32).sum::<u32>(), 256);
            assert_eq!(pixel, &[200, 200, 200]);
        }
        let depth = map.remap_depth(&Image::filled(640, 480, 1, 5000u16));
        assert!(depth.data().iter().all(|&d| d == 0 || d == 5000));
        // One channel in f32 samples as the colour does, without the rounding to bytes.
        let grey: Vec<u8> = (0..640 * 480).map(|i: usize| ((i * 7919) % 251) as u8).collect();
        let rgb: Vec<u8> = grey.iter().flat_map(|&g| [g, g, g]).collect();
        let colour = map.remap_colour(&Image::from_vec(640, 480, 3, rgb).unwrap());
        let intensity = map.remap_intensity(&grey.iter().map(|&g| g as f32).collect::<Vec<_>>());
        for ((c, v), b) in colour.data().chunks(3).zip(&intensity).zip(&map.bilinear) {
            assert!((c[0] as f32 - v).abs() <= 0.5 + 1e-3, "colour {} vs intensity {v}", c[0]);
            assert!(b.0 != OUTSIDE || *v == 0.0);
        }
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
