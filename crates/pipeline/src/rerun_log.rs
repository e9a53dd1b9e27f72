//! A finished run written to a Rerun recording (`.rrd`): the camera moving along the estimated trajectory (and the
//! ground truth), each keyframe's colour image with its material labels under the camera's pinhole, and the map's
//! surface points coloured by material. Built only with the `rerun` feature.

use std::path::Path;

use matfusion_core::{Error, Material, Pose, Result, NUM_MATERIALS, UNKNOWN_LABEL};
use matfusion_io::Dataset;
use matfusion_map::export::surface_points;

use crate::RunResult;

fn fail(path: &Path, e: impl std::fmt::Display) -> Error {
    Error::format(path, format!("rerun: {e}"))
}

fn transform(pose: &Pose) -> rerun::Transform3D {
    let t = pose.translation.vector.cast::<f32>();
    let q = pose.rotation.coords.cast::<f32>(); // x, y, z, w
    rerun::Transform3D::from_translation_rotation([t.x, t.y, t.z], rerun::Quaternion::from_xyzw([q.x, q.y, q.z, q.w]))
}

/// Writes `path`. Keyframe images are read again from `dataset`.
pub fn write_rerun(path: &Path, result: &RunResult, dataset: &dyn Dataset) -> Result<()> {
    let rec = rerun::RecordingStreamBuilder::new("matfusion").save(path).map_err(|e| fail(path, e))?;
    let log = |entity: &str, data: &dyn rerun::AsComponents| rec.log(entity, data).map_err(|e| fail(path, e));
    let log_static =
        |entity: &str, data: &dyn rerun::AsComponents| rec.log_static(entity, data).map_err(|e| fail(path, e));

    // Material classes, so that label images and points show names and the palette colours.
    let classes = Material::ALL.iter().enumerate().map(|(i, m)| {
        let [r, g, b] = m.colour();
        (i as u16, m.display_name(), rerun::Rgba32::from_rgb(r, g, b))
    });
    log_static(
        "/",
        &rerun::AnnotationContext::new(classes.chain([(
            UNKNOWN_LABEL as u16,
            "unknown",
            rerun::Rgba32::from_rgb(0, 0, 0),
        )])),
    )?;
    // TUM's world has no up axis of its own; cameras look along +z with y down.
    log_static("world/camera", &rerun::ViewCoordinates::RDF())?;

    let strip = |poses: &mut dyn Iterator<Item = Pose>| -> Vec<[f32; 3]> {
        poses.map(|p| p.translation.vector.cast::<f32>().into()).collect()
    };
    let estimated = strip(&mut result.trajectory.iter().map(|t| t.2));
    log_static(
        "world/trajectory",
        &rerun::LineStrips3D::new([estimated]).with_colors([rerun::Rgba32::from_rgb(214, 39, 40)]),
    )?;
    if let Some(gt) = dataset.ground_truth() {
        let truth = strip(&mut gt.poses().iter().map(|p| p.world_from_camera));
        log_static(
            "world/ground_truth",
            &rerun::LineStrips3D::new([truth]).with_colors([rerun::Rgba32::from_rgb(80, 80, 80)]),
        )?;
    }

    let t0 = result.trajectory.first().map_or(0.0, |t| t.1);
    let keyframes: std::collections::HashMap<usize, &matfusion_map::export::KeyframeRecord> =
        result.keyframes.iter().map(|k| (k.index, k)).collect();
    let camera = dataset.camera().undistorted();
    let pinhole = rerun::Pinhole::from_focal_length_and_resolution(
        [camera.fx as f32, camera.fy as f32],
        [camera.width as f32, camera.height as f32],
    )
    .with_principal_point([camera.cx as f32, camera.cy as f32]);
    for &(index, timestamp, pose) in &result.trajectory {
        rec.set_time_sequence("frame", index as i64);
        rec.set_duration_secs("time", timestamp - t0);
        log("world/camera", &transform(&pose))?;
        let Some(keyframe) = keyframes.get(&index) else { continue };
        let frame = dataset.frame(index)?.undistorted();
        log("world/camera/image", &pinhole)?;
        log(
            "world/camera/image/colour",
            &rerun::Image::from_rgb24(frame.colour.data().to_vec(), [camera.width, camera.height]),
        )?;
        if let Some(labels) = &keyframe.prediction {
            let format = rerun::datatypes::ImageFormat::segmentation(
                [labels.width(), labels.height()],
                rerun::ChannelDatatype::U8,
            );
            log(
                "world/camera/image/materials",
                &rerun::SegmentationImage::new(labels.data().to_vec(), format).with_opacity(0.5),
            )?;
        }
    }

    let config = result.map.config();
    let points = surface_points(result.map.grid(), config.voxel_size, config.truncation());
    let colours = points.labels.iter().map(|&l| {
        let [r, g, b] = if (l as usize) < NUM_MATERIALS { Material::ALL[l as usize].colour() } else { [0, 0, 0] };
        rerun::Rgba32::from_rgb(r, g, b)
    });
    log_static(
        "world/map",
        &rerun::Points3D::new(points.positions.iter().copied())
            .with_colors(colours)
            .with_class_ids(points.labels.iter().map(|&l| l as u16))
            .with_radii([config.voxel_size * 0.5]),
    )?;
    rec.flush_blocking().map_err(|e| fail(path, e))
}
