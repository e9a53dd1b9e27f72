//! Recordings (ROS 2 MCAP, ROS 1 bag): real TUM frames written out and read back unchanged; broken files fail with
//! one error naming the file; topic selection.

mod common;

use std::path::Path;

use matfusion_io::bag::messages::{Header, ImageMessage};
use matfusion_io::bag::{McapWriter, RecordingWriter, Wire};
use matfusion_io::{open_dataset, open_recording, write_recording, Dataset, DatasetConfig, RecordingConfig};

const FRAMES: usize = 12;

fn assert_same_frames(folder: &dyn Dataset, recording: &dyn Dataset) {
    assert_eq!(recording.len(), FRAMES);
    assert_eq!(recording.camera(), folder.camera());
    for i in 0..FRAMES {
        let (a, b) = (folder.frame(i).unwrap(), recording.frame(i).unwrap());
        assert!((a.timestamp - b.timestamp).abs() < 1e-6, "frame {i}: {} vs {}", a.timestamp, b.timestamp);
        assert_eq!(a.colour, b.colour, "frame {i}");
        // 32FC1 metres at 1/5000 m convert back to the same raw units.
        assert_eq!((a.depth.raw.data(), a.depth.scale), (b.depth.raw.data(), b.depth.scale), "frame {i}");
        let (pa, pb) = (a.ground_truth.unwrap(), b.ground_truth.expect("ground truth from /tf"));
        assert!((pa.translation.vector - pb.translation.vector).norm() < 1e-6, "frame {i}");
        assert!(pa.rotation.angle_to(&pb.rotation) < 1e-6, "frame {i}");
    }
}

#[test]
fn real_tum_frames_survive_mcap_and_ros1_bag() {
    let Some(dir) = common::shared_data("tum_fr1_rpy_head") else { return };
    let folder = open_dataset(&dir, &DatasetConfig::default()).unwrap();
    let out = tempfile::tempdir().unwrap();
    for (done, name) in ["head.mcap", "head.bag"].into_iter().enumerate() {
        let path = out.path().join(name);
        let mut written = Vec::new();
        assert_eq!(write_recording(folder.as_ref(), &path, FRAMES, |i| written.push(i)).unwrap(), FRAMES);
        assert_eq!(written, (0..FRAMES).collect::<Vec<_>>());
        let recording = open_dataset(&path, &DatasetConfig::default()).unwrap();
        // Intrinsics come from the recording's CameraInfo (distortion included), not from a preset.
        assert!(recording.intrinsics_source().to_string().contains("CameraInfo"), "{}", recording.intrinsics_source());
        assert_same_frames(folder.as_ref(), recording.as_ref());
        // No temporary file is left beside it.
        assert_eq!(std::fs::read_dir(out.path()).unwrap().count(), done + 1);
    }
}

fn assert_fails_naming(path: &Path) {
    let name = path.file_name().unwrap().to_string_lossy().into_owned();
    let result = open_dataset(path, &DatasetConfig::default()).and_then(|d| {
        (0..d.len()).try_for_each(|i| d.frame(i).map(drop))?;
        Ok(d.len())
    });
    match result {
        Err(e) => {
            let message = e.to_string();
            assert!(message.contains(&name) && !message.contains('\n'), "{message}");
        }
        // A cut that only removes frames at the end may still read; it must then read fewer frames.
        Ok(len) => assert!(len < FRAMES, "{name}: a broken file read as complete"),
    }
}

#[test]
fn truncated_and_corrupt_recordings_fail_with_the_file_named() {
    let Some(dir) = common::shared_data("tum_fr1_rpy_head") else { return };
    let folder = open_dataset(&dir, &DatasetConfig::default()).unwrap();
    let out = tempfile::tempdir().unwrap();
    for name in ["seq.mcap", "seq.bag"] {
        let good = out.path().join(name);
        write_recording(folder.as_ref(), &good, FRAMES, |_| {}).unwrap();
        let bytes = std::fs::read(&good).unwrap();
        let n = bytes.len();
        for (label, broken) in [
            ("cut-header", bytes[..10].to_vec()),
            ("cut-middle", bytes[..n / 2].to_vec()),
            ("cut-end", bytes[..n - 10].to_vec()),
            ("zeroed-middle", {
                let mut b = bytes.clone();
                b[n / 3..n / 3 + 4096].fill(0);
                b
            }),
            ("garbage", vec![0x5a; 5000]),
        ] {
            let path = out.path().join(format!("{label}-{name}"));
            std::fs::write(&path, broken).unwrap();
            assert_fails_naming(&path);
        }
    }
    // A bag header whose index position lies inside the header itself (rosbag would slice backwards).
    let bag = std::fs::read(out.path().join("seq.bag")).unwrap();
    let at = bag.windows(10).position(|w| w == b"index_pos=").expect("the bag header has index_pos") + 10;
    let mut broken = bag.clone();
    broken[at..at + 8].copy_from_slice(&100u64.to_le_bytes());
    let path = out.path().join("index-in-header.bag");
    std::fs::write(&path, broken).unwrap();
    assert_fails_naming(&path);
    // MCAP chunk indexes that point outside the file or are shorter than a record (mcap would slice with them).
    let good = std::fs::read(out.path().join("seq.mcap")).unwrap();
    let summary = mcap::Summary::read(&good).unwrap().unwrap();
    let first = &summary.chunk_indexes[0];
    let pattern = [first.chunk_start_offset.to_le_bytes(), first.chunk_length.to_le_bytes()].concat();
    let at = good.windows(16).position(|w| w == pattern).expect("the summary indexes the first chunk") + 8;
    for (label, length) in [("short-chunk-index", 5u64), ("chunk-index-past-the-end", 1 << 40)] {
        let mut broken = good.clone();
        broken[at..at + 8].copy_from_slice(&length.to_le_bytes());
        let path = out.path().join(format!("{label}.mcap"));
        std::fs::write(&path, broken).unwrap();
        assert_fails_naming(&path);
    }
}

fn image(stamp: f64, encoding: &str, data: &[u8]) -> Vec<u8> {
    let bytes_per_pixel = data.len() / 4;
    let header = Header { stamp, frame_id: "cam".into() };
    let step = 2 * bytes_per_pixel as u32;
    ImageMessage { header, height: 2, width: 2, encoding: encoding.into(), is_bigendian: false, step, data }
        .encode(Wire::Cdr)
}

#[test]
fn topics_are_found_by_encoding_and_ambiguity_names_the_flag() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("two_cameras.mcap");
    let mut writer = Box::new(McapWriter::create(&path).unwrap());
    let topics: Vec<u32> = ["/left/image", "/right/image", "/depth"]
        .iter()
        .map(|t| writer.add_topic(t, "sensor_msgs/msg/Image").unwrap())
        .collect();
    for k in 0..3 {
        let t = k as f64 * 0.1;
        writer.write(topics[0], k, &image(t, "rgb8", &[9; 12])).unwrap();
        writer.write(topics[1], k, &image(t, "bgr8", &[7; 12])).unwrap();
        writer.write(topics[2], k, &image(t + 0.001, "16UC1", &[1, 0, 2, 0, 3, 0, 4, 0])).unwrap();
    }
    writer.finish().unwrap();
    std::fs::write(dir.path().join("camera.toml"), "width = 2\nheight = 2\nfx = 2\nfy = 2\ncx = 1\ncy = 1\n").unwrap();

    let err = open_recording(&path, &DatasetConfig::default()).unwrap_err().to_string();
    assert!(err.contains("--colour-topic") && err.contains("/left/image") && err.contains("/right/image"), "{err}");
    let recording = RecordingConfig { colour_topic: Some("/right/image".into()), ..Default::default() };
    let mut config = DatasetConfig { recording, ..Default::default() };
    let dataset = open_dataset(&path, &config).unwrap();
    assert_eq!(dataset.len(), 3);
    let frame = dataset.frame(2).unwrap();
    assert_eq!(frame.colour.data(), &[7; 12]);
    assert_eq!(frame.depth.raw.data(), &[1, 2, 3, 4]);
    assert_eq!(frame.depth.scale, 1000.0);
    assert!(dataset.ground_truth().is_none());
    config.recording.depth_topic = Some("/left/image".into());
    let err = open_recording(&path, &config).unwrap_err().to_string();
    assert!(err.contains("not a depth image"), "{err}");
    config.recording.depth_topic = Some("/nope".into());
    let err = open_recording(&path, &config).unwrap_err().to_string();
    assert!(err.contains("no image topic /nope") && err.contains("/depth (16UC1, 3 messages)"), "{err}");
}
