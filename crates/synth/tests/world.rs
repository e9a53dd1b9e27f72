//! The synthetic world against geometry it must agree with, and its determinism.

use std::path::Path;

use matfusion_core::{Material, PinholeCamera, UNKNOWN_LABEL};
use matfusion_io::{Dataset, DatasetConfig, TumDataset};
use matfusion_synth::path::look;
use matfusion_synth::render::sensor_depth;
use matfusion_synth::scene::{Object, Scene, Shape, Surface};
use matfusion_synth::sequence::{count_classes, write_tum_folder};
use matfusion_synth::{
    generate, DepthNoiseConfig, Preset, Renderer, Sequence, SynthConfig, TextureLibrary, TextureSearch,
};
use nalgebra::{Isometry3, Point3, Vector3};

fn object(name: &str, shape: Shape, at: [f64; 3], material: Material, inward: bool) -> Object {
    Object {
        name: name.into(),
        shape,
        world_from_object: Isometry3::translation(at[0], at[1], at[2]),
        surfaces: vec![Surface::plain(material)],
        inward,
    }
}

/// A 10 × 10 × 4 m room with a 1 m cube and a glass pane, seen by a 64 × 48 camera at (5, 2, 1.5) looking along +y.
fn test_room() -> (Scene, PinholeCamera, nalgebra::Isometry3<f64>) {
    let scene = Scene::new(
        vec![
            object("room", Shape::Box { half: [5.0, 5.0, 2.0] }, [5.0, 5.0, 2.0], Material::Painted, true),
            object("cube", Shape::Box { half: [0.5, 0.5, 0.5] }, [5.0, 5.0, 1.5], Material::Wood, false),
            object("pane", Shape::Box { half: [0.5, 0.01, 0.5] }, [5.8 + 0.5, 4.0, 1.5], Material::Glass, false),
        ],
        vec![],
        0.5,
    );
    let camera = PinholeCamera::new(64, 48, 50.0, 50.0, 31.5, 23.5);
    let pose = look(Vector3::new(5.0, 2.0, 1.5), std::f64::consts::FRAC_PI_2, 0.0, 0.0);
    (scene, camera, pose)
}

#[test]
fn rendered_depth_matches_analytic_distances() {
    let (scene, camera, pose) = test_room();
    let library = TextureLibrary::load(&TextureSearch::none());
    let view = Renderer::new(&scene, &library).render(&camera, &pose, 1.0);
    let depth = |x: u32, y: u32| view.depth.pixel(x, y)[0] as f64;
    let label = |x: u32, y: u32| view.labels.pixel(x, y)[0];
    // The cube's near face is the plane y = 4.5, 2.5 m ahead: every pixel on it has depth 2.5 (fronto-parallel).
    // It spans ±0.5 m at 2.5 m, i.e. ±10 pixels around the principal point.
    for (x, y) in [(31, 23), (25, 18), (40, 30)] {
        assert_eq!(label(x, y), Material::Wood.label(), "({x},{y})");
        assert!((depth(x, y) - 2.5).abs() < 1e-5, "({x},{y}): {}", depth(x, y));
    }
    // The far wall y = 10 is 8 m ahead, seen above the cube (row 10: 2.18 m high at the cube, 3.66 m at the wall).
    assert_eq!(label(31, 10), Material::Painted.label());
    assert!((depth(31, 10) - 8.0).abs() < 1e-5);
    // The floor z = 0 is 1.5 m below: at image row v its depth is 1.5 fy / (v − cy).
    let v = 47.0;
    assert!((depth(5, 47) - 1.5 * 50.0 / (v - 23.5)).abs() < 1e-4, "floor depth {}", depth(5, 47));
    // The glass pane (x from 5.8 to 6.8, front face 1.99 m ahead) is labelled glass at its own depth. Its point
    // 1 m right of the axis projects to u = cx + fx · 1 / 1.99.
    let px = (31.5 + 50.0 * 1.0 / 1.99f64).round() as u32;
    assert_eq!(label(px, 23), Material::Glass.label());
    assert!((depth(px, 23) - 1.99).abs() < 1e-5);
    // The Kinect model loses depth on glass and keeps it on the cube.
    let raw = sensor_depth(&view, &DepthNoiseConfig::default(), 5000.0, 1);
    assert_eq!(raw.pixel(px, 23)[0], 0);
    assert!(raw.pixel(31, 23)[0].abs_diff(12500) < 100);
}

#[test]
fn kinect_noise_grows_as_the_model_says() {
    // A wall 2 m ahead filling the view: the depth noise σ must be a + b (z − 0.4)² = 0.006064 m.
    let scene = Scene::new(
        vec![object("room", Shape::Box { half: [5.0, 2.0, 5.0] }, [0.0, 0.0, 0.0], Material::Painted, true)],
        vec![],
        0.5,
    );
    let camera = PinholeCamera::new(160, 120, 500.0, 500.0, 79.5, 59.5);
    let pose = look(Vector3::new(0.0, 0.0, 0.0), std::f64::consts::FRAC_PI_2, 0.0, 0.0);
    let library = TextureLibrary::load(&TextureSearch::none());
    let view = Renderer::new(&scene, &library).render(&camera, &pose, 1.0);
    let config = DepthNoiseConfig::default();
    let raw = sensor_depth(&view, &config, 5000.0, 42);
    let errors: Vec<f64> = raw
        .data()
        .iter()
        .zip(view.depth.data())
        .filter(|(&r, _)| r > 0)
        .map(|(&r, &z)| r as f64 / 5000.0 - z as f64)
        .collect();
    assert!(errors.len() > 18000, "{} valid pixels", errors.len());
    let mean = errors.iter().sum::<f64>() / errors.len() as f64;
    let sigma = (errors.iter().map(|e| (e - mean).powi(2)).sum::<f64>() / errors.len() as f64).sqrt();
    let expected = config.sigma_a + config.sigma_b * (2.0f64 - 0.4).powi(2);
    assert!((sigma - expected).abs() < 0.05 * expected, "σ {sigma} vs model {expected}");
    assert!(mean.abs() < 3e-4, "bias {mean}");
    let clean = sensor_depth(&view, &DepthNoiseConfig { enabled: false, ..config }, 5000.0, 42);
    assert!(clean.data().iter().all(|&v| v == 10000), "clean depth is exact at 2 m");
}

#[test]
fn labels_agree_with_geometry() {
    let library = TextureLibrary::load(&TextureSearch::none());
    for seed in [1u64, 2, 3] {
        let generated = generate(Preset::Office, seed);
        let scene = &generated.scene;
        let (index, top) =
            scene.objects.iter().enumerate().find(|(_, o)| o.name == "table top").expect("the office has a table");
        let Shape::Box { half } = top.shape else { panic!("table top is a box") };
        let centre = top.world_from_object * Point3::new(0.0, 0.0, half[2]);
        // Look at the top's centre from 1 m above and 0.3 m to the side, steeply down.
        let eye = Vector3::new(centre.x - 0.3, centre.y, centre.z + 1.0);
        let pose = look(eye, 0.0, (1.0f64).atan2(0.3), 0.0);
        let camera = PinholeCamera::new(80, 60, 60.0, 60.0, 39.5, 29.5);
        let view = Renderer::new(scene, &library).render(&camera, &pose, 1.0);
        let pixel = camera.project(&(pose.inverse() * centre)).unwrap();
        let (u, v) = (pixel.x.round() as u32, pixel.y.round() as u32);
        let hit = scene.trace(&Point3::from(eye), &(centre - Point3::from(eye)).normalize(), None).unwrap();
        // Whatever is on the table may cover its centre; the label must be that of the surface the ray meets.
        let expected = scene.objects[hit.object].surface(hit.surface).material.label();
        assert_eq!(view.labels.pixel(u, v)[0], expected, "seed {seed}");
        if hit.object == index {
            assert_eq!(expected, top.surfaces[0].material.label());
        }
    }
}

#[test]
fn frustum_culling_does_not_change_any_pixel() {
    let library = TextureLibrary::load(&TextureSearch::none());
    let config =
        SynthConfig { preset: Preset::Kitchen, seed: 5, frames: 4, width: 96, height: 72, ..SynthConfig::default() };
    let sequence = Sequence::new(&config, &library).unwrap();
    let scene = &sequence.scene().scene;
    let camera = sequence.camera();
    for index in 0..4 {
        let pose = sequence.pose(index);
        let view = Renderer::new(scene, &library).render(camera, &pose, 1.0);
        for y in 0..camera.height {
            for x in 0..camera.width {
                let d = Vector3::new((x as f64 - camera.cx) / camera.fx, (y as f64 - camera.cy) / camera.fy, 1.0);
                let direction = pose.rotation * d.normalize();
                let full = scene.trace(&Point3::from(pose.translation.vector), &direction, None);
                let label = full.map_or(UNKNOWN_LABEL, |h| scene.objects[h.object].surface(h.surface).material.label());
                assert_eq!(view.labels.pixel(x, y)[0], label, "frame {index} pixel ({x},{y})");
            }
        }
    }
}

fn files(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            out.extend(
                files(&path)
                    .into_iter()
                    .map(|(n, b)| (format!("{}/{n}", path.file_name().unwrap().to_string_lossy()), b)),
            );
        } else {
            out.push((path.file_name().unwrap().to_string_lossy().into_owned(), std::fs::read(&path).unwrap()));
        }
    }
    out.sort();
    out
}

fn small(seed: u64) -> SynthConfig {
    SynthConfig { preset: Preset::Lab, seed, frames: 6, width: 64, height: 48, ..SynthConfig::default() }
}

#[test]
fn same_seed_gives_byte_identical_folders_and_the_tum_reader_reads_them() {
    let library = TextureLibrary::load(&TextureSearch::default());
    let dir = tempfile::tempdir().unwrap();
    let (a, b, c) = (dir.path().join("a"), dir.path().join("b"), dir.path().join("c"));
    let sequence = Sequence::new(&small(11), &library).unwrap();
    write_tum_folder(&sequence, &a, |_| {}).unwrap();
    write_tum_folder(&Sequence::new(&small(11), &library).unwrap(), &b, |_| {}).unwrap();
    write_tum_folder(&Sequence::new(&small(12), &library).unwrap(), &c, |_| {}).unwrap();
    let (fa, fb, fc) = (files(&a), files(&b), files(&c));
    assert_eq!(fa.len(), 3 * 6 + 6);
    assert!(fa == fb, "same seed must give byte-identical output");
    assert_ne!(fa, fc);

    // Writing into a non-empty folder is refused and leaves it alone.
    let err = write_tum_folder(&sequence, &a, |_| {}).unwrap_err().to_string();
    assert!(err.contains("not empty"), "{err}");
    assert_eq!(files(&a), fa);

    let dataset = TumDataset::open(&a, &DatasetConfig::default()).unwrap();
    assert_eq!(dataset.len(), 6);
    assert_eq!(dataset.camera(), sequence.camera());
    assert!(dataset.has_labels());
    let gt = dataset.ground_truth().unwrap();
    let ate = matfusion_eval::absolute_trajectory_error(gt, gt, 0.02, false).unwrap();
    assert_eq!(ate.pairs, 6);
    assert!(ate.translation.rmse < 1e-9, "{}", ate.translation.rmse);
    for i in 0..6 {
        let frame = dataset.frame(i).unwrap();
        let rendered = sequence.render(i);
        assert_eq!(frame.depth.raw, rendered.depth);
        assert_eq!(frame.labels.as_ref().unwrap(), &rendered.labels);
        assert_eq!(frame.colour, rendered.colour);
        let pose = frame.ground_truth.unwrap();
        assert!((pose.to_homogeneous() - rendered.world_from_camera.to_homogeneous()).norm() < 1e-6);
        // Rendering the same pose twice is identical.
        assert_eq!(sequence.render(i).colour, rendered.colour);
    }
}

#[test]
fn every_class_appears_in_a_300_frame_render_of_all_presets() {
    let library = TextureLibrary::load(&TextureSearch::none());
    let mut histogram = [0u64; 24];
    for preset in Preset::ALL {
        // 60 frames over 30 s each: the hand-held path looks all around the room.
        let config =
            SynthConfig { preset, seed: 21, frames: 60, fps: 2.0, width: 160, height: 120, ..SynthConfig::default() };
        let sequence = Sequence::new(&config, &library).unwrap();
        for i in 0..60 {
            count_classes(&mut histogram, &sequence.render(i).labels);
        }
    }
    let total: u64 = histogram.iter().sum();
    for (class, count) in Material::ALL.iter().zip(histogram) {
        eprintln!("{:>14}: {:.5}", class.minc_name(), count as f64 / total as f64);
    }
    for (class, count) in Material::ALL.iter().zip(histogram) {
        assert!(count > 0, "{class} never seen");
    }
}

#[test]
fn motion_blur_changes_colour_only() {
    let library = TextureLibrary::load(&TextureSearch::none());
    let mut config =
        SynthConfig { preset: Preset::Office, seed: 2, frames: 3, width: 96, height: 72, ..SynthConfig::default() };
    config.path.rotation_dps = 90.0;
    let sharp = Sequence::new(&config, &library).unwrap().render(1);
    config.motion_blur = true;
    let blurred = Sequence::new(&config, &library).unwrap().render(1);
    assert_eq!(sharp.labels, blurred.labels);
    assert_eq!(sharp.depth, blurred.depth);
    let changed = sharp.colour.data().iter().zip(blurred.colour.data()).filter(|(a, b)| a != b).count();
    assert!(changed > sharp.colour.data().len() / 20, "blur changed only {changed} values");
}
