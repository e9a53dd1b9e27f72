//! The TUM reader on real data (`../shared/data/tum_fr1_rpy_head`) and on broken copies of it.

mod common;

use std::path::Path;

use matfusion_io::camera_file::Preset;
use matfusion_io::dataset::frames;
use matfusion_io::{open_dataset, Dataset, DatasetConfig, TumDataset};

/// TUM's association, written out from its definition in `associate.py` without any of the reader's code: all
/// pairs with |Δt| < 0.02 s, closest first, each stamp used once.
fn reference_association(dir: &Path) -> usize {
    let stamps = |name: &str| -> Vec<f64> {
        std::fs::read_to_string(dir.join(name))
            .unwrap()
            .lines()
            .filter(|l| !l.trim().is_empty() && !l.starts_with('#'))
            .map(|l| l.split_whitespace().next().unwrap().parse().unwrap())
            .collect()
    };
    let (a, b) = (stamps("rgb.txt"), stamps("depth.txt"));
    let mut all: Vec<(f64, usize, usize)> = Vec::new();
    for (i, x) in a.iter().enumerate() {
        for (j, y) in b.iter().enumerate() {
            if (x - y).abs() < 0.02 {
                all.push(((x - y).abs(), i, j));
            }
        }
    }
    all.sort_by(|p, q| p.partial_cmp(q).unwrap());
    let (mut used_a, mut used_b) = (vec![false; a.len()], vec![false; b.len()]);
    let mut pairs = 0;
    for (_, i, j) in all {
        if !used_a[i] && !used_b[j] {
            used_a[i] = true;
            used_b[j] = true;
            pairs += 1;
        }
    }
    pairs
}

#[test]
fn fr1_rpy_head_pairs_intrinsics_depth_and_ground_truth() {
    let Some(dir) = common::shared_data("tum_fr1_rpy_head") else { return };
    let dataset = TumDataset::open(&dir, &DatasetConfig::default()).unwrap();
    let expected_pairs = reference_association(&dir);
    assert!(expected_pairs > 200);
    assert_eq!(dataset.len(), expected_pairs);
    assert_eq!(*dataset.camera(), Preset::TumFreiburg1.camera());
    assert_eq!(dataset.camera().fx, 517.3);
    assert_eq!(dataset.camera().distortion.k3, 1.1633);
    assert_eq!(dataset.depth_scale(), 5000.0);

    let first = dataset.frame(0).unwrap();
    assert_eq!((first.colour.width(), first.colour.height()), (640, 480));
    // Measured with Pillow + NumPy, independently of our decoder:
    //   python -c "import numpy as np; from PIL import Image; a=np.array(Image.open(
    //     'depth/1305031229.528784.png')); v=a[a>0]; print(np.median(v), len(v)/a.size)"
    //   -> 6102.0 0.70951171875
    assert_eq!(first.depth.median_raw(), Some(6102));
    assert!((first.depth.valid_fraction() - 0.70951171875).abs() < 1e-12);
    assert!((first.depth.metres_at(320, 240).unwrap_or(0.0) - 1.2).abs() < 1.0);

    // Ground truth exists for every frame (motion capture covers the head) and is interpolated, not snapped.
    let gt = dataset.ground_truth().unwrap();
    let pose = first.ground_truth.expect("ground truth for frame 0");
    let nearest = gt.poses()[gt.nearest_index(first.timestamp, 0.02).unwrap()].world_from_camera;
    assert!((pose.translation.vector - nearest.translation.vector).norm() < 0.01);
    let with_gt = frames(&dataset).take(30).filter(|f| f.as_ref().unwrap().ground_truth.is_some()).count();
    assert_eq!(with_gt, 30);
}

#[test]
fn open_dataset_detects_tum_and_icl_layouts() {
    let Some(tum) = common::shared_data("tum_fr1_xyz_pair") else { return };
    let d = open_dataset(&tum, &DatasetConfig::default()).unwrap();
    assert_eq!(d.len(), 2);
    assert_eq!(d.camera().fx, 517.3);
    let Some(icl) = common::shared_data("icl_nuim_livingroom1_5frames") else { return };
    let d = open_dataset(&icl, &DatasetConfig::default()).unwrap();
    assert_eq!(d.len(), 5);
    // camera_primesense.json beside RGBD/ wins over the ICL preset.
    assert_eq!((d.camera().fx, d.camera().cx), (525.0, 319.5));
    assert_eq!(d.depth_scale(), 1000.0);
    let frame = d.frame(0).unwrap();
    // Measured with Pillow + NumPy: median of valid RGBD/depth/00000.png = 1861 mm, valid fraction 0.869560546875.
    assert_eq!(frame.depth.median_raw(), Some(1861));
    let gt = frame.ground_truth.unwrap();
    assert!(
        (gt.translation.vector - nalgebra::Vector3::new(-0.31057997014702826, 0.5730122438481298, 2.1264800183565487))
            .norm()
            < 1e-12
    );
    assert_eq!(d.ground_truth().unwrap().len(), 5);
}

/// A copy of the first `n` frames of fr1/rpy in a temporary folder named like a TUM fr1 sequence.
fn small_copy(n: usize) -> Option<tempfile::TempDir> {
    let src = common::shared_data("tum_fr1_rpy_head")?;
    let dir = tempfile::Builder::new().prefix("rgbd_dataset_freiburg1_copy").tempdir().unwrap();
    for list in ["rgb.txt", "depth.txt"] {
        let text = std::fs::read_to_string(src.join(list)).unwrap();
        let kept: Vec<&str> = text.lines().filter(|l| !l.starts_with('#')).take(n).collect();
        for line in &kept {
            let file = line.split_whitespace().nth(1).unwrap();
            let target = dir.path().join(file);
            std::fs::create_dir_all(target.parent().unwrap()).unwrap();
            std::fs::copy(src.join(file), target).unwrap();
        }
        std::fs::write(dir.path().join(list), format!("# header\n\n{}\n", kept.join("\n"))).unwrap();
    }
    Some(dir)
}

fn open_err(dir: &Path) -> String {
    let err = TumDataset::open(dir, &DatasetConfig::default()).expect_err("open must fail").to_string();
    assert!(!err.contains('\n'), "error must be one line: {err}");
    err
}

#[test]
fn bad_lists_are_reported_with_file_and_line() {
    let Some(dir) = small_copy(3) else { return };
    let p = dir.path();
    assert_eq!(TumDataset::open(p, &DatasetConfig::default()).unwrap().len(), 3);

    let rgb = std::fs::read_to_string(p.join("rgb.txt")).unwrap();
    std::fs::write(p.join("rgb.txt"), rgb.replacen("1305031229.564425", "13050x1229.564425", 1)).unwrap();
    let err = open_err(p);
    assert!(err.contains("rgb.txt:4") && err.contains("13050x1229.564425"), "{err}");

    std::fs::write(p.join("rgb.txt"), "# only comments\n\n# here\n").unwrap();
    let err = open_err(p);
    assert!(err.contains("rgb.txt") && err.contains("no images"), "{err}");

    std::fs::write(p.join("rgb.txt"), &rgb).unwrap();
    let missing = rgb.lines().nth(3).unwrap().split_whitespace().nth(1).unwrap().to_string();
    std::fs::remove_file(p.join(&missing)).unwrap();
    let err = open_err(p);
    assert!(err.contains("rgb.txt:4") && err.contains(&missing) && err.contains("does not exist"), "{err}");
}

#[test]
fn bad_images_are_reported_with_the_file() {
    let Some(dir) = small_copy(3) else { return };
    let p = dir.path();
    let dataset = TumDataset::open(p, &DatasetConfig::default()).unwrap();
    let (colour0, depth0) = dataset.image_paths(0);
    let (_, depth1) = dataset.image_paths(1);
    let (_, depth2) = dataset.image_paths(2);

    // An 8-bit depth image.
    let colour = image::open(&colour0).unwrap();
    colour.to_luma8().save(&depth0).unwrap();
    let err = dataset.frame(0).unwrap_err().to_string();
    assert!(err.contains(depth0.file_name().unwrap().to_str().unwrap()) && err.contains("16-bit"), "{err}");

    // A depth image of another size than its colour image.
    image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::new(320, 240).save(&depth1).unwrap();
    let err = dataset.frame(1).unwrap_err().to_string();
    assert!(err.contains(depth1.file_name().unwrap().to_str().unwrap()) && err.contains("320x240"), "{err}");

    // A truncated PNG.
    let bytes = std::fs::read(&depth2).unwrap();
    std::fs::write(&depth2, &bytes[..bytes.len() / 3]).unwrap();
    let err = dataset.frame(2).unwrap_err().to_string();
    assert!(err.contains(depth2.file_name().unwrap().to_str().unwrap()), "{err}");
}
