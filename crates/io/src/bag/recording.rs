//! An RGB-D sequence inside a recording (MCAP or ROS 1 bag): image topics chosen, colour and depth associated by
//! their header stamps, intrinsics from `CameraInfo`, ground truth from `/tf`; frames decoded on demand.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use matfusion_core::{DepthImage, Error, Result, RgbdFrame};
use serde::{Deserialize, Serialize};

use super::log::{MessageLocation, MessageLog, Topic};
use super::messages::{
    decode_tf, is_colour_encoding, is_depth_encoding, CameraInfoMessage, ImageMessage, CAMERA_INFO_TYPES,
    FLOAT_DEPTH_SCALE, IMAGE_TYPES, MILLIMETRES, TF_TYPES,
};
use super::tf::TransformTree;
use crate::associate::associate;
use crate::camera_file::{read_camera_file, IntrinsicsSource, Preset, CAMERA_FILE};
use crate::dataset::{Dataset, DatasetConfig, DatasetHeader};

/// Which topics and frames of a recording make the sequence. Unset topics are found by message type and
/// image encoding.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct RecordingConfig {
    /// `sensor_msgs/Image` topic of colour images (rgb8, bgr8, rgba8, bgra8, mono8).
    pub colour_topic: Option<String>,
    /// `sensor_msgs/Image` topic of depth registered to the colour camera (16UC1 millimetres or 32FC1 metres).
    pub depth_topic: Option<String>,
    /// `sensor_msgs/CameraInfo` topic of the colour camera.
    pub camera_info_topic: Option<String>,
    /// The `/tf` frame of the ground-truth world (default `world`, as TUM's motion capture).
    pub world_frame: Option<String>,
    /// The `/tf` frame of the camera (default: the colour images' `frame_id`).
    pub camera_frame: Option<String>,
}

/// What a scan learns of one image topic.
#[derive(Debug, Default)]
struct ImageTopic {
    /// (header stamp, location) of every message, in file order.
    messages: Vec<(f64, MessageLocation)>,
    /// Encoding and frame of the first message.
    encoding: String,
    frame_id: String,
}

impl ImageTopic {
    fn sorted_stamps(&mut self) -> Vec<f64> {
        self.messages.sort_by(|a, b| a.0.total_cmp(&b.0));
        self.messages.iter().map(|m| m.0).collect()
    }
}

/// A recording opened as a [`Dataset`].
pub struct RecordingDataset {
    log: Box<dyn MessageLog>,
    header: DatasetHeader,
    colour_topic: usize,
    depth_topic: usize,
    pairs: Vec<((f64, MessageLocation), (f64, MessageLocation))>,
    listed: (usize, usize),
    max_ground_truth_gap_s: f64,
}

impl std::fmt::Debug for RecordingDataset {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RecordingDataset").field("header", &self.header).field("pairs", &self.pairs.len()).finish()
    }
}

impl RecordingDataset {
    /// Opens a recording read through `log`: one scan over all messages (image headers only, not pixels).
    pub fn open(log: Box<dyn MessageLog>, config: &DatasetConfig) -> Result<Self> {
        let path = log.path().to_path_buf();
        let wire = log.wire();
        let topics = log.topics().to_vec();
        let is = |types: &[&str], topic: usize| types.contains(&topics[topic].type_name.as_str());
        let mut images: HashMap<usize, ImageTopic> = HashMap::new();
        let mut camera_infos: HashMap<usize, CameraInfoMessage> = HashMap::new();
        let mut tree = TransformTree::default();
        log.scan(&mut |m| {
            let bad = |what: &str, e: String| {
                Error::format(&path, format!("{what} message on {} ({} ns): {e}", topics[m.topic].name, m.log_time_ns))
            };
            if is(&IMAGE_TYPES, m.topic) {
                let image = ImageMessage::decode(m.data, wire).map_err(|e| bad("image", e))?;
                let entry = images.entry(m.topic).or_default();
                if entry.messages.is_empty() {
                    entry.encoding = image.encoding.clone();
                    entry.frame_id = image.header.frame_id.clone();
                }
                let stamp = if image.header.stamp > 0.0 { image.header.stamp } else { m.log_time_ns as f64 * 1e-9 };
                entry.messages.push((stamp, m.location));
            } else if is(&CAMERA_INFO_TYPES, m.topic) && !camera_infos.contains_key(&m.topic) {
                let info = CameraInfoMessage::decode(m.data, wire).map_err(|e| bad("camera info", e))?;
                camera_infos.insert(m.topic, info);
            } else if is(&TF_TYPES, m.topic) {
                for t in decode_tf(m.data, wire).map_err(|e| bad("tf", e))? {
                    tree.add(t);
                }
            }
            Ok(())
        })?;
        let r = &config.recording;
        let colour_topic = choose_image_topic(&path, &topics, &images, r.colour_topic.as_deref(), Kind::Colour)?;
        let depth_topic = choose_image_topic(&path, &topics, &images, r.depth_topic.as_deref(), Kind::Depth)?;
        let mut colour = images.remove(&colour_topic).unwrap_or_default();
        let mut depth = images.remove(&depth_topic).unwrap_or_default();
        let colour_stamps = colour.sorted_stamps();
        let depth_stamps = depth.sorted_stamps();
        let pairs: Vec<_> = associate(&colour_stamps, &depth_stamps, config.max_association_diff_s)
            .into_iter()
            .map(|(i, j)| (colour.messages[i], depth.messages[j]))
            .collect();
        let info = choose_camera_info(
            &path,
            &topics,
            &camera_infos,
            r.camera_info_topic.as_deref(),
            &topics[colour_topic],
            &colour.frame_id,
        )?;
        let (camera, intrinsics_source) = resolve_intrinsics(&path, info)?;
        let camera_frame = r.camera_frame.clone().unwrap_or_else(|| colour.frame_id.clone());
        let world_frame = r.world_frame.clone().unwrap_or_else(|| "world".to_string());
        let ground_truth = tree.trajectory(&world_frame, &camera_frame, config.max_ground_truth_gap_s);
        let depth_scale = match depth.encoding.as_str() {
            "32FC1" => FLOAT_DEPTH_SCALE,
            _ => MILLIMETRES,
        };
        Ok(RecordingDataset {
            log,
            header: DatasetHeader { root: path, camera, intrinsics_source, depth_scale, ground_truth },
            colour_topic,
            depth_topic,
            pairs,
            listed: (colour.messages.len(), depth.messages.len()),
            max_ground_truth_gap_s: config.max_ground_truth_gap_s,
        })
    }

    /// The colour and depth topics in use.
    pub fn topics(&self) -> (&str, &str) {
        let topics = self.log.topics();
        (&topics[self.colour_topic].name, &topics[self.depth_topic].name)
    }

    fn read_image<T>(
        &self,
        index: usize,
        (stamp, location): (f64, MessageLocation),
        topic: usize,
        convert: impl FnOnce(&ImageMessage) -> std::result::Result<T, String>,
    ) -> Result<T> {
        let name = &self.log.topics()[topic].name;
        let fail = |e: String| Error::format(self.root(), format!("frame {index} ({name} at {stamp:.6}): {e}"));
        let bytes = self.log.read(location, topic)?;
        let image = ImageMessage::decode(&bytes, self.log.wire()).map_err(fail)?;
        let camera = &self.header.camera;
        if (image.width, image.height) != (camera.width, camera.height) {
            return Err(fail(format!(
                "image is {}x{} but the camera is {}x{}",
                image.width, image.height, camera.width, camera.height
            )));
        }
        convert(&image).map_err(fail)
    }
}

#[derive(Clone, Copy, PartialEq)]
enum Kind {
    Colour,
    Depth,
}

impl Kind {
    fn name(self) -> &'static str {
        match self {
            Kind::Colour => "colour",
            Kind::Depth => "depth",
        }
    }

    fn accepts(self, encoding: &str) -> bool {
        match self {
            Kind::Colour => is_colour_encoding(encoding),
            Kind::Depth => is_depth_encoding(encoding),
        }
    }

    /// Name fragments that make a topic the likelier one when several qualify.
    fn preferred(self, name: &str) -> bool {
        let name = name.to_ascii_lowercase();
        match self {
            Kind::Colour => ["rgb", "color", "colour"].iter().any(|w| name.contains(w)),
            // Depth must be registered to the colour camera.
            Kind::Depth => ["aligned", "registered"].iter().any(|w| name.contains(w)),
        }
    }
}

fn describe(topics: &[Topic], images: &HashMap<usize, ImageTopic>) -> String {
    let mut list: Vec<String> = images
        .iter()
        .map(|(&t, i)| format!("{} ({}, {} messages)", topics[t].name, i.encoding, i.messages.len()))
        .collect();
    list.sort();
    if list.is_empty() {
        "none".into()
    } else {
        list.join(", ")
    }
}

fn choose_image_topic(
    path: &Path,
    topics: &[Topic],
    images: &HashMap<usize, ImageTopic>,
    wanted: Option<&str>,
    kind: Kind,
) -> Result<usize> {
    let flag = format!("--{}-topic", kind.name());
    if let Some(wanted) = wanted {
        let found = images.keys().copied().find(|&t| topics[t].name == wanted);
        let topic = found.ok_or_else(|| {
            Error::format(path, format!("no image topic {wanted}; image topics: {}", describe(topics, images)))
        })?;
        if !kind.accepts(&images[&topic].encoding) {
            return Err(Error::format(
                path,
                format!("{wanted} has encoding {}, not a {} image", images[&topic].encoding, kind.name()),
            ));
        }
        return Ok(topic);
    }
    let mut candidates: Vec<usize> =
        images.iter().filter(|(_, i)| kind.accepts(&i.encoding)).map(|(&t, _)| t).collect();
    if candidates.len() > 1 {
        let preferred: Vec<usize> = candidates.iter().copied().filter(|&t| kind.preferred(&topics[t].name)).collect();
        if !preferred.is_empty() {
            candidates = preferred;
        }
    }
    match candidates[..] {
        [one] => Ok(one),
        [] => Err(Error::format(
            path,
            format!("no {} image topic; image topics: {}", kind.name(), describe(topics, images)),
        )),
        _ => Err(Error::format(
            path,
            format!("several {} image topics, choose one with {flag}: {}", kind.name(), describe(topics, images)),
        )),
    }
}

fn choose_camera_info(
    path: &Path,
    topics: &[Topic],
    infos: &HashMap<usize, CameraInfoMessage>,
    wanted: Option<&str>,
    colour_topic: &Topic,
    colour_frame: &str,
) -> Result<Option<(String, CameraInfoMessage)>> {
    let named = |t: usize| (topics[t].name.clone(), infos[&t].clone());
    if let Some(wanted) = wanted {
        let found = infos.keys().copied().find(|&t| topics[t].name == wanted);
        return found
            .map(|t| Some(named(t)))
            .ok_or_else(|| Error::format(path, format!("no CameraInfo message on {wanted}")));
    }
    // The colour camera's own info: same namespace (`…/image_color` → `…/camera_info`), else same frame.
    let namespace = colour_topic.name.rsplit_once('/').map_or("", |(ns, _)| ns);
    let sibling = format!("{namespace}/camera_info");
    let mut keys: Vec<usize> = infos.keys().copied().collect();
    keys.sort_unstable();
    let by_name = keys.iter().copied().find(|&t| topics[t].name == sibling);
    let by_frame = || keys.iter().copied().find(|&t| infos[&t].header.frame_id == colour_frame);
    Ok(by_name.or_else(by_frame).map(named))
}

/// A `camera.toml` beside the recording wins; then a TUM preset named by the file (TUM's bags carry the driver's
/// default intrinsics, TUM publishes calibrated ones); then the recording's `CameraInfo`.
fn resolve_intrinsics(
    path: &Path,
    info: Option<(String, CameraInfoMessage)>,
) -> Result<(matfusion_core::PinholeCamera, IntrinsicsSource)> {
    let beside = path.with_file_name(CAMERA_FILE);
    if beside.is_file() {
        return Ok((read_camera_file(&beside)?.camera, IntrinsicsSource::CameraFile(beside)));
    }
    let stem = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
    if let Some(preset) = Preset::from_folder_name(&stem).filter(|p| *p != Preset::IclNuim) {
        return Ok((preset.camera(), IntrinsicsSource::Preset(preset)));
    }
    let (topic, info) = info.ok_or_else(|| {
        Error::format(
            path,
            format!("no CameraInfo for the colour camera: pass --camera-info-topic or put a {CAMERA_FILE} beside it"),
        )
    })?;
    let camera = info.to_camera().map_err(|e| Error::format(path, format!("{topic}: {e}")))?;
    Ok((camera, IntrinsicsSource::CameraInfo(topic)))
}

impl Dataset for RecordingDataset {
    fn header(&self) -> &DatasetHeader {
        &self.header
    }

    fn len(&self) -> usize {
        self.pairs.len()
    }

    fn timestamp(&self, index: usize) -> f64 {
        self.pairs[index].0 .0
    }

    fn frame(&self, index: usize) -> Result<RgbdFrame> {
        let &(colour, depth) = self.pairs.get(index).ok_or_else(|| self.header.out_of_range(index, self.len()))?;
        let rgb = self.read_image(index, colour, self.colour_topic, |m| m.to_colour())?;
        let (raw, scale) = self.read_image(index, depth, self.depth_topic, |m| m.to_depth())?;
        let depth = DepthImage::new(raw, scale)?;
        let mut frame = RgbdFrame::new(index, colour.0, rgb, depth, self.header.camera)?;
        frame.ground_truth =
            self.header.ground_truth.as_ref().and_then(|t| t.pose_at(colour.0, self.max_ground_truth_gap_s));
        Ok(frame)
    }

    fn listed_images(&self) -> (usize, usize) {
        self.listed
    }

    fn image_paths(&self, _index: usize) -> (PathBuf, PathBuf) {
        (self.header.root.clone(), self.header.root.clone())
    }
}
