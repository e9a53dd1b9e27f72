//! PLY files written by matfusion, read back by an independent parser (ply-rs-bw).

use matfusion_io::ply::{write_mesh, write_point_cloud, LabelledPoints};
use ply_rs_bw::parser::Parser;
use ply_rs_bw::ply::{DefaultElement, Property};

fn sample() -> LabelledPoints {
    let mut points = LabelledPoints::default();
    for i in 0..7u8 {
        let f = i as f32;
        points.push([f * 0.5, -f, 1.0 + f * 0.25], [i * 30, 255 - i, 7], if i == 6 { 255 } else { i * 3 }, f / 7.0);
    }
    points
}

fn read(path: &std::path::Path) -> ply_rs_bw::ply::Ply<DefaultElement> {
    let mut file = std::io::BufReader::new(std::fs::File::open(path).unwrap());
    Parser::<DefaultElement>::new().read_ply(&mut file).unwrap()
}

fn check_vertices(ply: &ply_rs_bw::ply::Ply<DefaultElement>, points: &LabelledPoints) {
    let vertices = &ply.payload["vertex"];
    assert_eq!(vertices.len(), points.len());
    for (i, v) in vertices.iter().enumerate() {
        let float = |k: &str| match v[k] {
            Property::Float(x) => x,
            ref other => panic!("{k} is {other:?}"),
        };
        let uchar = |k: &str| match v[k] {
            Property::UChar(x) => x,
            ref other => panic!("{k} is {other:?}"),
        };
        assert_eq!([float("x"), float("y"), float("z")], points.positions[i]);
        assert_eq!([uchar("red"), uchar("green"), uchar("blue")], points.colours[i]);
        assert_eq!(uchar("label"), points.labels[i]);
        assert_eq!(float("confidence"), points.confidences[i]);
    }
}

#[test]
fn point_cloud_reads_back() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("map.ply");
    let points = sample();
    write_point_cloud(&path, &points).unwrap();
    let ply = read(&path);
    assert_eq!(ply.header.encoding, ply_rs_bw::ply::Encoding::BinaryLittleEndian);
    check_vertices(&ply, &points);
    assert!(!ply.payload.contains_key("face"));
}

#[test]
fn mesh_reads_back() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("mesh.ply");
    let points = sample();
    let triangles = [[0u32, 1, 2], [2, 3, 4], [4, 5, 6]];
    write_mesh(&path, &points, &triangles).unwrap();
    let ply = read(&path);
    check_vertices(&ply, &points);
    let faces = &ply.payload["face"];
    assert_eq!(faces.len(), 3);
    for (face, t) in faces.iter().zip(triangles) {
        match &face["vertex_indices"] {
            Property::ListInt(v) => assert_eq!(v.iter().map(|&i| i as u32).collect::<Vec<_>>(), t),
            other => panic!("vertex_indices is {other:?}"),
        }
    }
}

#[test]
fn invalid_geometry_writes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("bad.ply");
    let mut points = sample();
    points.positions[3][1] = f32::NAN;
    let err = write_point_cloud(&path, &points).unwrap_err().to_string();
    assert!(err.contains("bad.ply") && err.contains("vertex 3"), "{err}");
    let err = write_mesh(&path, &sample(), &[[0, 1, 99]]).unwrap_err().to_string();
    assert!(err.contains("triangle 0"), "{err}");
    points.labels.pop();
    assert!(write_point_cloud(&path, &points).is_err());
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
}
