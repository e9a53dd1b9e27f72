//! The ROS messages an RGB-D recording is made of: `sensor_msgs/Image`, `sensor_msgs/CameraInfo` and
//! `tf2_msgs/TFMessage`, decoded from and encoded to either serialisation, and converted to matfusion's images.

use matfusion_core::{Image, PinholeCamera, Pose, RgbImage};
use nalgebra::{Quaternion, Translation3, UnitQuaternion};

use super::wire::{Wire, WireReader, WireWriter};

/// Message type names as ROS 1 and ROS 2 spell them.
pub(crate) const IMAGE_TYPES: [&str; 2] = ["sensor_msgs/Image", "sensor_msgs/msg/Image"];
/// See [`IMAGE_TYPES`].
pub(crate) const CAMERA_INFO_TYPES: [&str; 2] = ["sensor_msgs/CameraInfo", "sensor_msgs/msg/CameraInfo"];
/// See [`IMAGE_TYPES`]; `tf/tfMessage` is ROS 1's older name of the same layout.
pub(crate) const TF_TYPES: [&str; 3] = ["tf2_msgs/TFMessage", "tf2_msgs/msg/TFMessage", "tf/tfMessage"];

/// `std_msgs/Header` (ROS 1's `seq` is read and dropped).
#[derive(Debug, Clone, PartialEq)]
pub struct Header {
    /// Acquisition time, seconds.
    pub stamp: f64,
    /// Coordinate frame of the data, without ROS 1's leading `/`.
    pub frame_id: String,
}

impl Header {
    fn read(r: &mut WireReader) -> Result<Self, String> {
        if r.wire() == Wire::Ros1 {
            r.u32()?; // seq
        }
        let (sec, nsec) = match r.wire() {
            Wire::Ros1 => (r.u32()? as f64, r.u32()?),
            Wire::Cdr => (r.i32()? as f64, r.u32()?),
        };
        let frame_id = normalise_frame(&r.string()?);
        Ok(Header { stamp: sec + nsec as f64 * 1e-9, frame_id })
    }

    fn write(&self, w: &mut WireWriter) {
        let sec = self.stamp.floor();
        // Rounding can carry into the next second.
        let nsec = (((self.stamp - sec) * 1e9).round() as u32).min(999_999_999);
        if w.wire() == Wire::Ros1 {
            w.u32(0);
            w.u32(sec as u32);
        } else {
            w.i32(sec as i32);
        }
        w.u32(nsec);
        w.string(&self.frame_id);
    }
}

/// ROS 1 frame ids often carry a leading `/` (`/openni_rgb_optical_frame`); tf2 dropped it.
pub(crate) fn normalise_frame(frame: &str) -> String {
    frame.trim_start_matches('/').to_string()
}

/// `sensor_msgs/Image`, its pixels borrowed from the message buffer.
#[derive(Debug, Clone, PartialEq)]
pub struct ImageMessage<'a> {
    /// Header.
    pub header: Header,
    /// Rows.
    pub height: u32,
    /// Columns.
    pub width: u32,
    /// Pixel encoding (`rgb8`, `bgr8`, `16UC1`, `32FC1`, …).
    pub encoding: String,
    /// Whether multi-byte pixels are big-endian.
    pub is_bigendian: bool,
    /// Bytes per row.
    pub step: u32,
    /// Pixels.
    pub data: &'a [u8],
}

impl<'a> ImageMessage<'a> {
    /// Decodes a serialised image.
    pub fn decode(bytes: &'a [u8], wire: Wire) -> Result<Self, String> {
        let mut r = WireReader::new(bytes, wire)?;
        Ok(ImageMessage {
            header: Header::read(&mut r)?,
            height: r.u32()?,
            width: r.u32()?,
            encoding: r.string()?,
            is_bigendian: r.u8()? != 0,
            step: r.u32()?,
            data: r.byte_sequence()?,
        })
    }

    /// Serialises the image.
    pub fn encode(&self, wire: Wire) -> Vec<u8> {
        let mut w = WireWriter::new(wire);
        self.header.write(&mut w);
        w.u32(self.height);
        w.u32(self.width);
        w.string(&self.encoding);
        w.u8(self.is_bigendian as u8);
        w.u32(self.step);
        w.byte_sequence(self.data);
        w.finish()
    }

    /// Rows of `bytes_per_pixel × width` bytes each, checked against `step` and the payload size.
    fn rows(&self, bytes_per_pixel: usize) -> Result<impl Iterator<Item = &'a [u8]>, String> {
        let row = bytes_per_pixel * self.width as usize;
        let step = self.step as usize;
        if step < row || self.data.len() < step * self.height as usize {
            return Err(format!(
                "{}x{} {} image with step {} has {} bytes",
                self.width,
                self.height,
                self.encoding,
                self.step,
                self.data.len()
            ));
        }
        let data = self.data;
        Ok((0..self.height as usize).map(move |y| &data[y * step..y * step + row]))
    }

    /// The image as 8-bit RGB.
    pub fn to_colour(&self) -> Result<RgbImage, String> {
        let (size, order): (usize, [usize; 3]) = match self.encoding.as_str() {
            "rgb8" => (3, [0, 1, 2]),
            "bgr8" => (3, [2, 1, 0]),
            "rgba8" => (4, [0, 1, 2]),
            "bgra8" => (4, [2, 1, 0]),
            "mono8" => (1, [0, 0, 0]),
            other => {
                return Err(format!("colour encoding `{other}` is not supported (rgb8, bgr8, rgba8, bgra8, mono8)"))
            }
        };
        // rows() first: it checks the sizes against the data, so the capacity is bounded by the message.
        let rows = self.rows(size)?;
        let mut pixels = Vec::with_capacity(3 * self.width as usize * self.height as usize);
        for row in rows {
            for px in row.chunks_exact(size) {
                pixels.extend(order.iter().map(|&c| px[c]));
            }
        }
        Image::from_vec(self.width, self.height, 3, pixels).map_err(|e| e.to_string())
    }

    /// The depth image as raw units and the units per metre: `16UC1`/`mono16` are millimetres (REP 118); `32FC1`
    /// metres are stored at TUM's 1/5000 m (NaN and non-positive become 0, i.e. no depth).
    pub fn to_depth(&self) -> Result<(Image<u16>, f32), String> {
        // Sized like the data's rows, checked by rows() before anything is pushed (the product in usize: no
        // u32 overflow for a bogus header).
        let mut raw = Vec::with_capacity((self.width as usize * self.height as usize).min(self.data.len()));
        let scale = match self.encoding.as_str() {
            "16UC1" | "mono16" => {
                for row in self.rows(2)? {
                    raw.extend(row.chunks_exact(2).map(|b| {
                        let b = [b[0], b[1]];
                        if self.is_bigendian {
                            u16::from_be_bytes(b)
                        } else {
                            u16::from_le_bytes(b)
                        }
                    }));
                }
                MILLIMETRES
            }
            "32FC1" => {
                for row in self.rows(4)? {
                    raw.extend(row.chunks_exact(4).map(|b| {
                        let b = [b[0], b[1], b[2], b[3]];
                        let metres = if self.is_bigendian { f32::from_be_bytes(b) } else { f32::from_le_bytes(b) };
                        let units = metres * FLOAT_DEPTH_SCALE;
                        // NaN fails the comparison and maps to 0 with the non-positive depths.
                        if units > 0.0 {
                            units.round().min(u16::MAX as f32) as u16
                        } else {
                            0
                        }
                    }));
                }
                FLOAT_DEPTH_SCALE
            }
            other => return Err(format!("depth encoding `{other}` is not supported (16UC1, mono16, 32FC1)")),
        };
        Ok((Image::from_vec(self.width, self.height, 1, raw).map_err(|e| e.to_string())?, scale))
    }
}

/// Whether [`ImageMessage::to_colour`] reads this encoding.
pub fn is_colour_encoding(encoding: &str) -> bool {
    matches!(encoding, "rgb8" | "bgr8" | "rgba8" | "bgra8" | "mono8")
}

/// Whether [`ImageMessage::to_depth`] reads this encoding.
pub fn is_depth_encoding(encoding: &str) -> bool {
    matches!(encoding, "16UC1" | "mono16" | "32FC1")
}

/// Units per metre of `16UC1` depth.
pub const MILLIMETRES: f32 = 1000.0;
/// Units per metre that `32FC1` depth is converted to (TUM's: 0.2 mm steps up to 13 m).
pub const FLOAT_DEPTH_SCALE: f32 = 5000.0;

/// The parts of `sensor_msgs/CameraInfo` a pinhole camera needs.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraInfoMessage {
    /// Header.
    pub header: Header,
    /// Rows.
    pub height: u32,
    /// Columns.
    pub width: u32,
    /// `plumb_bob`, `rational_polynomial`, … (empty when uncalibrated).
    pub distortion_model: String,
    /// Distortion coefficients, in the model's order (plumb_bob: k1 k2 p1 p2 k3).
    pub d: Vec<f64>,
    /// Row-major 3×3 intrinsic matrix.
    pub k: [f64; 9],
}

impl CameraInfoMessage {
    /// From a camera (plumb_bob distortion).
    pub fn from_camera(camera: &PinholeCamera, header: Header) -> Self {
        let d = &camera.distortion;
        CameraInfoMessage {
            header,
            height: camera.height,
            width: camera.width,
            distortion_model: "plumb_bob".into(),
            d: vec![d.k1, d.k2, d.p1, d.p2, d.k3],
            k: [camera.fx, 0.0, camera.cx, 0.0, camera.fy, camera.cy, 0.0, 0.0, 1.0],
        }
    }

    /// Decodes a serialised camera info (fields after `k` are not needed and not read).
    pub fn decode(bytes: &[u8], wire: Wire) -> Result<Self, String> {
        let mut r = WireReader::new(bytes, wire)?;
        Ok(CameraInfoMessage {
            header: Header::read(&mut r)?,
            height: r.u32()?,
            width: r.u32()?,
            distortion_model: r.string()?,
            d: r.f64_sequence()?,
            k: r.f64_array()?,
        })
    }

    /// Serialises the full message (R identity, P from K, no binning, no region of interest).
    pub fn encode(&self, wire: Wire) -> Vec<u8> {
        let mut w = WireWriter::new(wire);
        self.header.write(&mut w);
        w.u32(self.height);
        w.u32(self.width);
        w.string(&self.distortion_model);
        w.f64_sequence(&self.d);
        w.f64_array(&self.k);
        w.f64_array(&[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]);
        let k = &self.k;
        w.f64_array(&[k[0], k[1], k[2], 0.0, k[3], k[4], k[5], 0.0, k[6], k[7], k[8], 0.0]);
        w.u32(0); // binning_x
        w.u32(0); // binning_y
        for _ in 0..4 {
            w.u32(0); // roi x_offset, y_offset, height, width
        }
        w.u8(0); // roi do_rectify
        w.finish()
    }

    /// The pinhole camera, with plumb_bob distortion when the message has it.
    pub fn to_camera(&self) -> Result<PinholeCamera, String> {
        let k = &self.k;
        let mut camera = PinholeCamera::new(self.width, self.height, k[0], k[4], k[2], k[5]);
        let coefficients = self.d.iter().any(|&c| c != 0.0);
        if coefficients {
            if !matches!(self.distortion_model.as_str(), "plumb_bob" | "rational_polynomial") || self.d.len() < 5 {
                return Err(format!(
                    "distortion model `{}` with {} coefficients is not supported (plumb_bob: k1 k2 p1 p2 k3)",
                    self.distortion_model,
                    self.d.len()
                ));
            }
            if self.distortion_model == "rational_polynomial" && self.d[5..].iter().any(|&c| c != 0.0) {
                return Err("rational_polynomial distortion with k4..k6 is not supported".into());
            }
            let d = &self.d;
            camera =
                camera.with_distortion(matfusion_core::Distortion { k1: d[0], k2: d[1], p1: d[2], p2: d[3], k3: d[4] });
        }
        camera.validate().map_err(|e| e.to_string())?;
        Ok(camera)
    }
}

/// One `geometry_msgs/TransformStamped`: the pose of `child_frame` in `header.frame_id` (`parent_from_child`).
#[derive(Debug, Clone, PartialEq)]
pub struct TransformMessage {
    /// Time and parent frame.
    pub header: Header,
    /// Child frame, without a leading `/`.
    pub child_frame: String,
    /// Maps child coordinates into the parent frame.
    pub parent_from_child: Pose,
}

/// Decodes a `tf2_msgs/TFMessage` (a sequence of transforms).
pub fn decode_tf(bytes: &[u8], wire: Wire) -> Result<Vec<TransformMessage>, String> {
    let mut r = WireReader::new(bytes, wire)?;
    // A transform is at least 56 bytes of doubles.
    let n = r.length(56)?;
    (0..n)
        .map(|_| {
            let header = Header::read(&mut r)?;
            let child_frame = normalise_frame(&r.string()?);
            let [tx, ty, tz] = r.f64_array()?;
            let [qx, qy, qz, qw] = r.f64_array()?;
            let q = Quaternion::new(qw, qx, qy, qz);
            let finite = tx.is_finite() && ty.is_finite() && tz.is_finite() && q.norm().is_finite();
            if !finite || q.norm() < 1e-6 {
                return Err(format!(
                    "transform {} -> {child_frame} is not finite or has a zero quaternion",
                    header.frame_id
                ));
            }
            let parent_from_child = Pose::from_parts(Translation3::new(tx, ty, tz), UnitQuaternion::from_quaternion(q));
            Ok(TransformMessage { header, child_frame, parent_from_child })
        })
        .collect()
}

/// Serialises a `tf2_msgs/TFMessage`.
pub fn encode_tf(transforms: &[TransformMessage], wire: Wire) -> Vec<u8> {
    let mut w = WireWriter::new(wire);
    w.u32(transforms.len() as u32);
    for t in transforms {
        t.header.write(&mut w);
        w.string(&t.child_frame);
        let p = t.parent_from_child.translation.vector;
        w.f64_array(&[p.x, p.y, p.z]);
        let q = t.parent_from_child.rotation.coords; // x, y, z, w
        w.f64_array(&[q.x, q.y, q.z, q.w]);
    }
    w.finish()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn header() -> Header {
        Header { stamp: 1305031102.175304, frame_id: "openni_rgb_optical_frame".into() }
    }

    #[test]
    fn images_round_trip_in_both_serialisations() {
        let pixels: Vec<u8> = (0..2 * 3 * 3).map(|v| v as u8).collect();
        let msg = ImageMessage {
            header: header(),
            height: 2,
            width: 3,
            encoding: "bgr8".into(),
            is_bigendian: false,
            step: 9,
            data: &pixels,
        };
        for wire in [Wire::Ros1, Wire::Cdr] {
            let bytes = msg.encode(wire);
            let back = ImageMessage::decode(&bytes, wire).unwrap();
            assert_eq!(back.header.frame_id, msg.header.frame_id);
            assert!((back.header.stamp - msg.header.stamp).abs() < 1e-6);
            assert_eq!((back.width, back.height, back.data), (3, 2, &pixels[..]));
            let rgb = back.to_colour().unwrap();
            assert_eq!(rgb.pixel(0, 0), &[2, 1, 0]);
            for cut in [3, 10, bytes.len() - 1] {
                assert!(ImageMessage::decode(&bytes[..cut], wire).is_err(), "cut at {cut}");
            }
        }
    }

    #[test]
    fn depth_encodings_convert_to_raw_units() {
        let metres = [0.5f32, f32::NAN, -1.0, 2.0];
        let bytes: Vec<u8> = metres.iter().flat_map(|m| m.to_le_bytes()).collect();
        let msg = ImageMessage {
            header: header(),
            height: 2,
            width: 2,
            encoding: "32FC1".into(),
            is_bigendian: false,
            step: 8,
            data: &bytes,
        };
        let (raw, scale) = msg.to_depth().unwrap();
        assert_eq!((raw.data(), scale), (&[2500, 0, 0, 10000][..], 5000.0));
        let mm: Vec<u8> = [1000u16, 0, 1500, 65535].iter().flat_map(|v| v.to_le_bytes()).collect();
        let msg = ImageMessage { encoding: "16UC1".into(), step: 4, data: &mm, ..msg };
        assert_eq!(msg.to_depth().unwrap(), (Image::from_vec(2, 2, 1, vec![1000, 0, 1500, 65535]).unwrap(), 1000.0));
        let short = ImageMessage { step: 5, ..msg };
        assert!(short.to_depth().unwrap_err().contains("bytes"));
    }

    #[test]
    fn camera_info_and_tf_round_trip() {
        let camera = crate::camera_file::Preset::TumFreiburg1.camera();
        let info = CameraInfoMessage::from_camera(&camera, header());
        let pose =
            Pose::from_parts(Translation3::new(1.0, -2.0, 0.5), UnitQuaternion::from_euler_angles(0.1, 0.2, 0.3));
        let tf = vec![TransformMessage { header: header(), child_frame: "camera".into(), parent_from_child: pose }];
        for wire in [Wire::Ros1, Wire::Cdr] {
            let back = CameraInfoMessage::decode(&info.encode(wire), wire).unwrap();
            assert_eq!(back.to_camera().unwrap(), camera);
            let back = decode_tf(&encode_tf(&tf, wire), wire).unwrap();
            assert_eq!(back.len(), 1);
            assert!((back[0].parent_from_child.translation.vector - pose.translation.vector).norm() < 1e-12);
            assert!(back[0].parent_from_child.rotation.angle_to(&pose.rotation) < 1e-12);
        }
    }
}
