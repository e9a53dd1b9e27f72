//! Which front end wins: per consecutive frame pair of a TUM folder (default: the fr1/rpy head), the error of RANSAC
//! alone, and of dense alignment variants started from RANSAC and from the ground truth, against motion capture.
//! Run: `cargo run --release -p matfusion-slam --example icp_variants [DIR [FRAME_GAP]]`.
use matfusion_core::se3::rotation_angle;
use matfusion_core::Pose;
use matfusion_slam::features::{grey_of, FeatureExtractor, OrbConfig, OrbExtractor};
use matfusion_slam::icp::{align, IcpConfig};
use matfusion_slam::keyframe::lift_features;
use matfusion_slam::matching::{match_mutual, MatchConfig};
use matfusion_slam::pyramid::{intensity_of, FramePyramid, PyramidConfig};
use matfusion_slam::ransac::{ransac_rigid, RansacConfig};
use std::error::Error;

fn main() -> Result<(), Box<dyn Error>> {
    let args: Vec<String> = std::env::args().collect();
    let dir = args.get(1).map(String::as_str).unwrap_or("../shared/data/tum_fr1_rpy_head");
    let gap: usize = args.get(2).map(|s| s.parse()).transpose()?.unwrap_or(1);
    let ds = matfusion_io::open_dataset(std::path::Path::new(dir), &Default::default())?;
    let map = matfusion_core::frame::UndistortMap::new(&ds.header().camera);
    let cam = ds.header().camera.undistorted();
    let pc = PyramidConfig::default();
    let orb = OrbExtractor::new(&OrbConfig::default());
    let load = |i: usize| -> Result<_, Box<dyn Error>> {
        let f = ds.frame(i)?;
        let truth = f.ground_truth.ok_or_else(|| format!("{dir}: frame {i} has no ground truth"))?;
        let f = matfusion_core::RgbdFrame {
            colour: map.remap_colour(&f.colour),
            depth: matfusion_core::DepthImage { raw: map.remap_depth(&f.depth.raw), scale: f.depth.scale },
            camera: cam,
            ..f
        };
        let feats = orb.extract(&grey_of(&intensity_of(&f.colour)), f.colour.width(), f.colour.height())?;
        let pts = lift_features(&feats, &f, &cam, &pc);
        let pyr = FramePyramid::new(&f, &pc);
        Ok((truth, feats, pts, pyr))
    };
    let err = |a: &Pose, b: &Pose| {
        let e = a.inverse() * b;
        (e.translation.vector.norm() * 1000.0, rotation_angle(&e).to_degrees())
    };
    // Explicit settings (not the defaults, which are the winner): full finest level, 1 cm Huber unless named.
    let base = IcpConfig { photometric_weight: 0.0, huber_m: 0.01, finest_stride: 1, ..IcpConfig::default() };
    let variants: Vec<(&str, IcpConfig)> = vec![
        ("icp", base.clone()),
        ("icp+photometric 0.1", IcpConfig { photometric_weight: 0.1, ..base.clone() }),
        ("icp+photometric 0.3", IcpConfig { photometric_weight: 0.3, ..base.clone() }),
        ("icp+photometric 0.1, huber 2mm", IcpConfig { photometric_weight: 0.1, huber_m: 0.002, ..base.clone() }),
        ("default (the above, stride 2)", IcpConfig::default()),
    ];
    let mut sums = vec![(0.0, 0.0); 2 + 2 * variants.len()];
    let mut n = 0;
    let mut prev = load(0)?;
    let mut i = gap;
    while i < ds.len() {
        let cur = load(i)?;
        let gt = prev.0.inverse() * cur.0; // prev_from_cur
        let m = match_mutual(&prev.1, &cur.1, &MatchConfig::default());
        let (s, t): (Vec<_>, Vec<_>) = m.iter().filter_map(|m| Some((cur.2[m.train]?, prev.2[m.query]?))).unzip();
        let fit = ransac_rigid(&s, &t, &RansacConfig::default());
        let r = fit.as_ref().map(|f| f.target_from_source).unwrap_or(Pose::identity());
        let mut row = vec![err(&gt, &r), err(&gt, &Pose::identity())];
        for (_, c) in &variants {
            row.push(err(&gt, &align(&prev.3, &cur.3, &r, c).reference_from_current));
            row.push(err(&gt, &align(&prev.3, &cur.3, &gt, c).reference_from_current));
        }
        for (a, b) in sums.iter_mut().zip(&row) {
            a.0 += b.0 * b.0;
            a.1 += b.1 * b.1;
        }
        n += 1;
        prev = cur;
        i += gap;
    }
    let names: Vec<String> = ["ransac".to_string(), "identity".to_string()]
        .into_iter()
        .chain(variants.iter().flat_map(|(v, _)| [format!("{v} from ransac"), format!("{v} from gt")]))
        .collect();
    for (name, (t, r)) in names.iter().zip(&sums) {
        println!("{name:28} rms {:.2} mm {:.3} deg", (t / n as f64).sqrt(), (r / n as f64).sqrt());
    }
    Ok(())
}
