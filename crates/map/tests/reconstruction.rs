//! Geometry of the map on analytic scenes: planes and boxes within half a voxel, re-integration, outputs.

mod common;

use common::{camera, looking_forward, shared, views, Scene};
use matfusion_core::{ClassProbabilities, Image};
use matfusion_map::{
    material_areas, read_map, surface_points, write_areas_csv, write_labelled_mesh, write_legend_png, write_map,
    DepthView, MapConfig, MeshColouring, SemanticCloud, SemanticMap,
};

fn map_of(scene: &Scene, voxel: f32) -> SemanticMap {
    let config = MapConfig { voxel_size: voxel, ..MapConfig::default() };
    let mut map = SemanticMap::new(config, 23).unwrap();
    let cam = camera();
    for pose in views() {
        let (depth, colour) = scene.render(&cam, &pose);
        let view = DepthView { depth: &depth, colour: &colour, camera: &cam, world_from_camera: &pose };
        map.integrate_frame(&view, "test view").unwrap();
    }
    map
}

#[test]
fn a_plane_is_reconstructed_within_half_a_voxel() {
    for voxel in [0.01f32, 0.02, 0.04] {
        let map = map_of(&Scene::wall(1.5), voxel);
        let mesh = map.mesh();
        assert!(mesh.triangles.len() > 100, "{voxel}: {} triangles", mesh.triangles.len());
        let worst = mesh.vertices.positions.iter().map(|p| (p[2] - 1.5).abs()).fold(0.0f32, f32::max);
        assert!(worst < 0.5 * voxel, "voxel {voxel}: a mesh vertex is {worst} m off the plane");
        let points = surface_points(map.grid(), voxel, map.config().truncation());
        let worst = points.positions.iter().map(|p| (p[2] - 1.5).abs()).fold(0.0f32, f32::max);
        assert!(worst < 0.5 * voxel, "voxel {voxel}: a surface point is {worst} m off the plane");
        // Normals face the cameras (−z).
        let [a, b, c] = mesh.triangles[0].map(|i| nalgebra::Vector3::from(mesh.vertices.positions[i as usize]));
        assert!((b - a).cross(&(c - a)).z < 0.0);
    }
}

#[test]
fn a_box_is_reconstructed_within_half_a_voxel() {
    let scene = Scene::wall_and_box(2.0);
    let voxel = 0.01;
    let map = map_of(&scene, voxel);
    let cam = camera();
    let pose = views()[2];
    let (truth, _) = scene.render_metres(&cam, &pose);
    let rendered = map.raycast(&cam, &pose);
    let (mut errors, mut missing) = (Vec::new(), 0);
    for y in 2..cam.height - 2 {
        for x in 2..cam.width - 2 {
            // Pixels beside a depth discontinuity are ambiguous at any resolution: skip them.
            let d =
                |dx: i32, dy: i32| truth.data()[((y as i32 + dy) as u32 * cam.width + (x as i32 + dx) as u32) as usize];
            let near_edge =
                [(-2, 0), (2, 0), (0, -2), (0, 2)].iter().any(|&(dx, dy)| (d(dx, dy) - d(0, 0)).abs() > 0.05);
            let (t, r) = (d(0, 0), rendered.depth.data()[(y * cam.width + x) as usize]);
            if t > 0.0 && !near_edge {
                match r > 0.0 {
                    true => errors.push((r - t).abs()),
                    false => missing += 1,
                }
            }
        }
    }
    assert!(missing * 100 < errors.len(), "{missing} pixels without a surface, {} with", errors.len());
    errors.sort_by(f32::total_cmp);
    let p99 = errors[errors.len() * 99 / 100];
    assert!(p99 < 0.5 * voxel, "99th percentile depth error {p99} m");
}

#[test]
fn re_integration_follows_a_pose_correction() {
    let scene = Scene::wall(1.5);
    let cam = camera();
    let truth = looking_forward([0.0, 0.0, 0.0], 0.0, 0.0);
    let wrong = looking_forward([0.0, 0.0, 0.06], 0.0, 0.0);
    let mut map = SemanticMap::new(MapConfig::default(), 23).unwrap();
    let (depth, colour) = shared(scene.render(&cam, &truth));
    map.integrate_keyframe(7, depth.clone(), colour.clone(), cam, wrong, None).unwrap();
    let before = map.raycast(&cam, &truth);
    let centre = (cam.height / 2 * cam.width + cam.width / 2) as usize;
    assert!((before.depth.data()[centre] - 1.56).abs() < 0.005, "{}", before.depth.data()[centre]);
    let stats = map.update_poses(|id| (id == 7).then_some(truth)).unwrap();
    assert_eq!(stats.reintegrated, 1);
    let after = map.raycast(&cam, &truth);
    assert!((after.depth.data()[centre] - 1.5).abs() < 0.005, "{}", after.depth.data()[centre]);
    // The corrected map equals the map integrated with the right pose from the start, up to fixed-point rounding.
    let mut direct = SemanticMap::new(MapConfig::default(), 23).unwrap();
    direct.integrate_keyframe(7, depth, colour, cam, truth, None).unwrap();
    let mesh = map.mesh();
    assert!(mesh.vertices.positions.iter().all(|p| (p[2] - 1.5).abs() < 0.005));
    assert!((mesh.area() - direct.mesh().area()).abs() < 0.01 * direct.mesh().area());
    // A small correction below the thresholds leaves the keyframe alone.
    let nudged = looking_forward([0.0, 0.0, 0.002], 0.0, 0.0);
    assert_eq!(map.update_poses(|_| Some(nudged)).unwrap().reintegrated, 0);
}

#[test]
fn re_integration_moves_a_keyframes_materials_exactly() {
    // A labelled keyframe integrated with a wrong pose, then corrected: every voxel's distribution equals the one
    // of a map built with the right pose from the start, and none is left where the wrong pose put the surface.
    let scene = Scene::wall_and_box(1.5);
    let cam = camera();
    let truth = looking_forward([0.0, 0.0, 0.0], 0.0, 0.0);
    let wrong = looking_forward([0.03, -0.02, 0.06], 0.02, 0.0);
    let (depth, colour) = shared(scene.render(&cam, &truth));
    let (w, h, classes) = (cam.width / 2, cam.height / 2, 23usize);
    let logits: Vec<f32> = (0..classes * (w * h) as usize).map(|i| ((i * 7919) % 97) as f32 / 20.0).collect();
    let probabilities = ClassProbabilities::from_logits(w, h, classes, &logits).unwrap();
    let mut moved = SemanticMap::new(MapConfig::default(), classes).unwrap();
    moved.integrate_keyframe(3, depth.clone(), colour.clone(), cam, wrong, Some(&probabilities)).unwrap();
    assert_eq!(moved.update_poses(|_| Some(truth)).unwrap().reintegrated, 1);
    let mut direct = SemanticMap::new(MapConfig::default(), classes).unwrap();
    direct.integrate_keyframe(3, depth, colour, cam, truth, Some(&probabilities)).unwrap();
    let distributions = |map: &SemanticMap| {
        let mut all = Vec::new();
        for (b, block) in map.grid().iter() {
            if let Some(s) = &block.semantics {
                all.extend(s.voxels().map(|i| (b, i, s.log_probabilities(i).unwrap())));
            }
        }
        all.sort_by_key(|(b, i, _)| (*b, *i));
        all
    };
    let (got, expected) = (distributions(&moved), distributions(&direct));
    assert!(expected.len() > 1000, "{} voxels with materials", expected.len());
    assert_eq!(got.len(), expected.len());
    for ((b, i, a), (b2, i2, e)) in got.iter().zip(&expected) {
        assert_eq!((b, i), (b2, i2));
        for (x, y) in a.iter().zip(e) {
            assert!((x - y).abs() < 1e-4, "block {b:?} voxel {i}: {x} vs {y}");
        }
    }
}

#[test]
fn outputs_parse_with_an_independent_reader() {
    use ply_rs_bw::parser::Parser;
    use ply_rs_bw::ply::{DefaultElement, Property};
    let scene = Scene::wall_and_box(2.0);
    let cam = camera();
    let mut map = SemanticMap::new(MapConfig::default(), 23).unwrap();
    for (id, pose) in views().into_iter().enumerate() {
        let (depth, colour) = shared(scene.render(&cam, &pose));
        // Class 0 everywhere with probability 0.9.
        let mut p = vec![0.1 / 22.0; 23 * 80 * 60];
        p[..80 * 60].iter_mut().for_each(|v| *v = 0.9);
        let probabilities = ClassProbabilities::new(80, 60, 23, p).unwrap();
        map.integrate_keyframe(id, depth, colour, cam, pose, Some(&probabilities)).unwrap();
    }
    let dir = tempfile::tempdir().unwrap();
    let mesh = map.mesh();
    write_labelled_mesh(&dir.path().join("mesh.ply"), &mesh, MeshColouring::Material).unwrap();
    let points = surface_points(map.grid(), 0.01, map.config().truncation());
    matfusion_map::export::write_points(&dir.path().join("map.ply"), &points).unwrap();
    for (name, expected) in [("mesh.ply", mesh.vertices.positions.len()), ("map.ply", points.len())] {
        let mut file = std::fs::File::open(dir.path().join(name)).unwrap();
        let ply = Parser::<DefaultElement>::new().read_ply(&mut file).unwrap();
        let vertices = &ply.payload["vertex"];
        assert_eq!(vertices.len(), expected, "{name}");
        let labelled = vertices.iter().filter(|v| matches!(v["label"], Property::UChar(0))).count();
        assert!(labelled as f64 > 0.95 * expected as f64, "{name}: {labelled} of {expected} labelled as class 0");
        // Above the uniform 1/23 even where one tempered view is all the evidence.
        let confident = |v: &DefaultElement| matches!(v["confidence"], Property::Float(c) if c > 0.2);
        assert!(vertices.iter().filter(|v| matches!(v["label"], Property::UChar(0))).all(confident), "{name}");
    }
    let areas = material_areas(&mesh);
    assert!((areas.iter().sum::<f64>() - mesh.area()).abs() < 1e-6);
    assert!(areas[0] > 0.95 * mesh.area());
    write_areas_csv(&dir.path().join("materials.csv"), &areas).unwrap();
    let csv = std::fs::read_to_string(dir.path().join("materials.csv")).unwrap();
    assert_eq!(csv.lines().count(), 25);
    assert!(csv.lines().nth(1).unwrap().starts_with("brick,0,"));
    write_legend_png(&dir.path().join("legend.png")).unwrap();
    let legend = image::open(dir.path().join("legend.png")).unwrap().to_rgb8();
    assert!(legend.height() > 23 * 10);
    // Text is drawn: the label column holds black pixels on every row.
    let dark = legend.pixels().filter(|p| p.0 == [0, 0, 0]).count();
    assert!(dark > 23 * 20, "{dark}");

    // The map file round-trips and ray-casts the same images.
    let path = dir.path().join("map.mfmap");
    write_map(&path, &map).unwrap();
    let back = read_map(&path).unwrap();
    let pose = views()[2];
    assert_eq!(back.raycast(&cam, &pose), map.raycast(&cam, &pose));
    // Truncated and foreign files are errors naming the file.
    let bytes = std::fs::read(&path).unwrap();
    std::fs::write(&path, &bytes[..bytes.len() - 100]).unwrap();
    let err = read_map(&path).unwrap_err().to_string();
    assert!(err.contains("map.mfmap") && err.contains("truncated"), "{err}");
    std::fs::write(&path, b"not a map at all").unwrap();
    assert!(read_map(&path).unwrap_err().to_string().contains("bad magic"));
}

#[test]
fn bad_input_is_an_error_not_a_panic() {
    let cam = camera();
    let mut map = SemanticMap::new(MapConfig::default(), 23).unwrap();
    let (depth, colour) = Scene::wall(1.5).render(&cam, &views()[0]);
    let small = matfusion_core::DepthImage::new(Image::filled(10, 10, 1, 5000u16), 5000.0).unwrap();
    let view = DepthView { depth: &small, colour: &colour, camera: &cam, world_from_camera: &views()[0] };
    assert!(map.integrate_frame(&view, "frame 12").unwrap_err().to_string().contains("frame 12"));
    let (d, c) = shared((depth, colour));
    let wrong_classes = ClassProbabilities::new(4, 4, 3, vec![1.0 / 3.0; 48]).unwrap();
    let err = map.integrate_keyframe(3, d.clone(), c.clone(), cam, views()[0], Some(&wrong_classes)).unwrap_err();
    assert!(err.to_string().contains("keyframe 3"), "{err}");
    assert!(map.grid().is_empty(), "a failed call left blocks behind");
    // Empty depth integrates nothing; a NaN pose is an error.
    let empty = matfusion_core::DepthImage::new(Image::filled(cam.width, cam.height, 1, 0u16), 5000.0).unwrap();
    let view = DepthView { depth: &empty, colour: &c, camera: &cam, world_from_camera: &views()[0] };
    assert_eq!(map.integrate_frame(&view, "empty").unwrap().voxels_updated, 0);
    let mut nan_pose = views()[0];
    nan_pose.translation.vector.x = f64::NAN;
    let view = DepthView { depth: &d, colour: &c, camera: &cam, world_from_camera: &nan_pose };
    assert!(map.integrate_frame(&view, "frame 5").unwrap_err().to_string().contains("frame 5: pose"));
    assert!(MapConfig { voxel_size: 0.0, ..MapConfig::default() }.validate().is_err());
    assert!(SemanticMap::new(MapConfig::default(), 0).is_err());
    // The semantic cloud of a distorted camera (the map takes undistorted images only) is an error.
    let mut distorted = cam;
    distorted.distortion.k1 = 0.1;
    let view = DepthView { depth: &d, colour: &c, camera: &distorted, world_from_camera: &views()[0] };
    let p = ClassProbabilities::new(4, 4, 3, vec![1.0 / 3.0; 48]).unwrap();
    let err = SemanticCloud::from_view(&view, &p, 0.1, 3.0, 1).unwrap_err();
    assert!(err.to_string().contains("undistorted"), "{err}");
}
