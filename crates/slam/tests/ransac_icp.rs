//! RANSAC and dense ICP on data with a known answer.

use matfusion_core::se3::{rotation_angle, se3_exp};
use matfusion_core::{DepthImage, Image, PinholeCamera, Pose, RgbdFrame};
use matfusion_slam::icp::{align, IcpConfig};
use matfusion_slam::pyramid::{FramePyramid, PyramidConfig};
use matfusion_slam::ransac::{ransac_rigid, RansacConfig};
use matfusion_synth::{Preset, Sequence, SynthConfig, TextureLibrary, TextureSearch};
use nalgebra::{Point3, Vector3, Vector6};

struct Lcg(u64);
impl Lcg {
    fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        lo + (hi - lo) * ((self.0 >> 11) as f64 / (1u64 << 53) as f64)
    }
}

fn errors(truth: &Pose, found: &Pose) -> (f64, f64) {
    let e = truth.inverse() * found;
    (e.translation.vector.norm(), rotation_angle(&e).to_degrees())
}

#[test]
fn ransac_recovers_a_known_transform_with_half_outliers() {
    let truth = se3_exp(&Vector6::new(0.12, -0.05, 0.3, 0.08, -0.15, 0.2));
    let mut rng = Lcg(11);
    let (mut source, mut target) = (Vec::new(), Vec::new());
    for i in 0..200 {
        let p = Point3::new(rng.uniform(-1.5, 1.5), rng.uniform(-1.0, 1.0), rng.uniform(0.8, 4.0));
        source.push(p);
        if i % 2 == 0 {
            // Inliers: the true motion plus 3 mm of noise.
            let noise = Vector3::new(rng.uniform(-1.0, 1.0), rng.uniform(-1.0, 1.0), rng.uniform(-1.0, 1.0)) * 0.003;
            target.push(truth * p + noise);
        } else {
            // Outliers: anywhere in the same volume.
            target.push(Point3::new(rng.uniform(-1.5, 1.5), rng.uniform(-1.0, 1.0), rng.uniform(0.8, 4.0)));
        }
    }
    let fit = ransac_rigid(&source, &target, &RansacConfig::default()).expect("a fit");
    let (t, r) = errors(&truth, &fit.target_from_source);
    assert!(t < 0.003 && r < 0.2, "translation {t} m, rotation {r}°");
    let inliers = fit.inliers.iter().filter(|&&i| i % 2 == 0).count();
    assert!(inliers >= 95 && fit.inliers.len() - inliers <= 3, "{} inliers, {inliers} true", fit.inliers.len());
    // Pure outliers find nothing.
    let shuffled: Vec<_> = (0..200).map(|i| target[(i * 7 + 3) % 200]).collect();
    let noise_only: Vec<_> =
        (0..200).map(|_| Point3::new(rng.uniform(-1.5, 1.5), rng.uniform(-1.0, 1.0), rng.uniform(0.8, 4.0))).collect();
    assert!(ransac_rigid(
        &shuffled[..100],
        &noise_only[..100],
        &RansacConfig { min_inliers: 20, ..Default::default() }
    )
    .is_none());
}

#[test]
fn icp_converges_on_a_synthetic_pair_with_a_known_offset() {
    let library = TextureLibrary::load(&TextureSearch::default());
    let mut config = SynthConfig { preset: Preset::Office, seed: 21, frames: 30, ..Default::default() };
    config.depth_noise.enabled = false;
    let sequence = Sequence::new(&config, &library).unwrap();
    let (a, b) = (sequence.rgbd_frame(0).unwrap(), sequence.rgbd_frame(8).unwrap());
    let truth = a.ground_truth.unwrap().inverse() * b.ground_truth.unwrap(); // a_from_b
    let pyramid = PyramidConfig { finest_level: 0, ..Default::default() };
    let (pa, pb) = (FramePyramid::new(&a, &pyramid), FramePyramid::new(&b, &pyramid));
    let (t0, r0) = errors(&truth, &Pose::identity());
    assert!(t0 > 0.02 || r0 > 2.0, "the pair must be offset: {t0} m {r0}°");
    for photometric_weight in [0.0, 0.1] {
        let icp =
            IcpConfig { photometric_weight, finest_stride: 1, iterations: vec![10, 10, 10, 10], ..Default::default() };
        let result = align(&pa, &pb, &Pose::identity(), &icp);
        let (t, r) = errors(&truth, &result.reference_from_current);
        assert!(result.success, "photometric {photometric_weight}: {result:?}");
        assert!(
            t < 0.001 && r < 0.05,
            "photometric {photometric_weight}: {:.2} mm, {r:.3}° (from {t0:.3} m, {r0:.2}°)",
            t * 1e3
        );
    }
}

/// A textured fronto-parallel plane `depth_m` in front of a 160×120 camera.
fn plane(depth_m: f64) -> RgbdFrame {
    let (w, h) = (160u32, 120u32);
    let depth = vec![(depth_m * 5000.0) as u16; (w * h) as usize];
    let colour: Vec<u8> = (0..w * h * 3).map(|i| ((i / 3 % w) * 7 + (i / 3 / w) * 13) as u8).collect();
    RgbdFrame {
        index: 0,
        timestamp: 0.0,
        colour: Image::from_vec(w, h, 3, colour).unwrap(),
        depth: DepthImage::new(Image::from_vec(w, h, 1, depth).unwrap(), 5000.0).unwrap(),
        camera: PinholeCamera::new(w, h, 130.0, 130.0, 80.0, 60.0),
        ground_truth: None,
        labels: None,
    }
}

#[test]
fn residuals_beyond_the_noise_depth_weigh_as_the_inverse_axial_noise_variance() {
    // A point-to-plane residual on a plane with normal z has the Jacobian's translation part (0, 0, 1) wherever the
    // point is, so the Hessian's t_z t_z entry is the sum of the residuals' weights: the count of correspondences
    // when all weigh alike, (noise_depth / z)⁴ of it beyond the noise depth (axial noise σ ∝ z²).
    let pyramid = PyramidConfig { finest_level: 0, ..Default::default() };
    for (depth_m, expected) in [(0.8, 1.0), (2.0, 1.0 / 16.0), (3.0, 1.0 / 81.0)] {
        let frame = plane(depth_m);
        let levels = FramePyramid::new(&frame, &pyramid);
        let weight = |noise_depth_m: f32| {
            let icp = IcpConfig { noise_depth_m, finest_stride: 1, iterations: vec![1], ..Default::default() };
            let result = align(&levels, &levels, &Pose::identity(), &icp);
            assert!(result.correspondences > 10_000, "{depth_m} m: {} correspondences", result.correspondences);
            result.hessian[(2, 2)]
        };
        let ratio = weight(1.0) / weight(0.0);
        assert!((ratio - expected).abs() < 1e-3 * expected, "{depth_m} m: weight ratio {ratio}, expected {expected}");
    }
}
