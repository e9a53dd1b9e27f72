//! Recorded robot data: ROS 2 bags in MCAP and ROS 1 `.bag` files, read as RGB-D datasets and written from any
//! dataset (so that a synthetic or TUM folder can be replayed through the same path as a robot's recording).

pub mod definitions;
pub mod log;
pub mod mcap_file;
pub mod messages;
pub mod recording;
pub mod ros1_file;
mod tf;
pub mod wire;

use std::path::Path;

use matfusion_core::{Error, Result};

pub use log::{MessageLog, RecordingWriter};
pub use mcap_file::{McapLog, McapWriter};
pub use recording::{RecordingConfig, RecordingDataset};
pub use ros1_file::{Ros1BagWriter, Ros1Log};
pub use wire::Wire;

use crate::dataset::{Dataset, DatasetConfig};
use messages::{encode_tf, CameraInfoMessage, Header, ImageMessage, TransformMessage};

/// The containers, told apart by file extension.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RecordingFormat {
    /// `.mcap` (ROS 2, CDR messages).
    Mcap,
    /// `.bag` (ROS 1, format 2.0).
    Ros1Bag,
}

impl RecordingFormat {
    /// The format a file name's extension names.
    pub fn from_path(path: &Path) -> Option<Self> {
        match path.extension()?.to_str()?.to_ascii_lowercase().as_str() {
            "mcap" => Some(RecordingFormat::Mcap),
            "bag" => Some(RecordingFormat::Ros1Bag),
            _ => None,
        }
    }

    fn type_name(self, ros1: &'static str, ros2: &'static str) -> &'static str {
        match self {
            RecordingFormat::Mcap => ros2,
            RecordingFormat::Ros1Bag => ros1,
        }
    }
}

/// Opens the recording `path` as a dataset.
pub fn open_recording(path: &Path, config: &DatasetConfig) -> Result<RecordingDataset> {
    let log: Box<dyn MessageLog> = match RecordingFormat::from_path(path) {
        Some(RecordingFormat::Mcap) => Box::new(McapLog::open(path)?),
        Some(RecordingFormat::Ros1Bag) => Box::new(Ros1Log::open(path)?),
        None => return Err(Error::format(path, "not a recording: expected a .mcap or .bag file")),
    };
    RecordingDataset::open(log, config)
}

/// Topic of the colour images we write (TUM's name).
pub const COLOUR_TOPIC: &str = "/camera/rgb/image_color";
/// Topic of the depth images we write (TUM's name; 32FC1 metres, as TUM's bags).
pub const DEPTH_TOPIC: &str = "/camera/depth/image";
/// Topic of the colour camera's info.
pub const CAMERA_INFO_TOPIC: &str = "/camera/rgb/camera_info";
/// Topic of ground-truth transforms.
pub const TF_TOPIC: &str = "/tf";
/// `frame_id` of the images; the child frame of the ground-truth transform.
pub const CAMERA_FRAME: &str = "camera_rgb_optical_frame";
/// Parent frame of the ground-truth transform.
pub const WORLD_FRAME: &str = "world";

/// Writes the first `max_frames` frames of `dataset` to the recording `path` (format by extension): colour as rgb8,
/// depth as 32FC1 metres (no depth as NaN), the camera's info with each frame, ground truth as `world → camera` on
/// `/tf`. `progress` is called with each written frame's index. Returns the number of frames written. On any error
/// (an unreadable frame) nothing is left at `path`.
pub fn write_recording(
    dataset: &dyn Dataset,
    path: &Path,
    max_frames: usize,
    mut progress: impl FnMut(usize),
) -> Result<usize> {
    let frames = dataset.len().min(max_frames);
    let format = RecordingFormat::from_path(path)
        .ok_or_else(|| Error::format(path, "unknown recording format: name it .mcap or .bag"))?;
    let mut writer: Box<dyn RecordingWriter> = match format {
        RecordingFormat::Mcap => Box::new(McapWriter::create(path)?),
        RecordingFormat::Ros1Bag => Box::new(Ros1BagWriter::create(path)?),
    };
    let wire = match format {
        RecordingFormat::Mcap => Wire::Cdr,
        RecordingFormat::Ros1Bag => Wire::Ros1,
    };
    let image_type = format.type_name("sensor_msgs/Image", "sensor_msgs/msg/Image");
    let colour_topic = writer.add_topic(COLOUR_TOPIC, image_type)?;
    let depth_topic = writer.add_topic(DEPTH_TOPIC, image_type)?;
    let info_topic = writer
        .add_topic(CAMERA_INFO_TOPIC, format.type_name("sensor_msgs/CameraInfo", "sensor_msgs/msg/CameraInfo"))?;
    let tf_topic = writer.add_topic(TF_TOPIC, format.type_name("tf2_msgs/TFMessage", "tf2_msgs/msg/TFMessage"))?;
    for index in 0..frames {
        let frame = dataset.frame(index)?;
        let header = Header { stamp: frame.timestamp, frame_id: CAMERA_FRAME.into() };
        let time_ns = (frame.timestamp.max(0.0) * 1e9).round() as u64;
        let (width, height) = (frame.colour.width(), frame.colour.height());
        let colour = ImageMessage {
            header: header.clone(),
            height,
            width,
            encoding: "rgb8".into(),
            is_bigendian: false,
            step: 3 * width,
            data: frame.colour.data(),
        };
        writer.write(colour_topic, time_ns, &colour.encode(wire))?;
        let metres: Vec<u8> = frame
            .depth
            .raw
            .data()
            .iter()
            .flat_map(|&raw| (if raw == 0 { f32::NAN } else { raw as f32 / frame.depth.scale }).to_le_bytes())
            .collect();
        let depth = ImageMessage { encoding: "32FC1".into(), step: 4 * width, data: &metres, ..colour };
        writer.write(depth_topic, time_ns, &depth.encode(wire))?;
        writer.write(
            info_topic,
            time_ns,
            &CameraInfoMessage::from_camera(&frame.camera, header.clone()).encode(wire),
        )?;
        if let Some(pose) = frame.ground_truth {
            let transform = TransformMessage {
                header: Header { stamp: frame.timestamp, frame_id: WORLD_FRAME.into() },
                child_frame: CAMERA_FRAME.into(),
                parent_from_child: pose,
            };
            writer.write(tf_topic, time_ns, &encode_tf(&[transform], wire))?;
        }
        progress(index);
    }
    writer.finish()?;
    Ok(frames)
}
