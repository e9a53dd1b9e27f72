//! Why loop closure helps or hurts on a synthetic loop: renders a `corridor` (or `office`) loop, runs the tracker with
//! and without loop closure, prints the ATE of all frames and of the keyframes, then every non-odometry edge of the
//! graph (odometry: edges between consecutive keyframes) with its measurement error against ground truth, the relative error after optimisation and the range of
//! its information's eigenvalues. Run: `cargo run --release -p matfusion-slam --example loop_edges [SEED [office]]`.
use matfusion_core::se3::rotation_angle;
use matfusion_core::{Pose, RgbdFrame, StampedPose, Trajectory};
use matfusion_eval::absolute_trajectory_error;
use matfusion_slam::{run_sequence, Slam, SlamConfig};
use matfusion_synth::{PathKind, Preset, Sequence, SynthConfig, TextureLibrary, TextureSearch};
use std::error::Error;

fn ate_mm(pairs: &[(StampedPose, StampedPose)]) -> Result<f64, Box<dyn Error>> {
    let estimate = Trajectory::new(pairs.iter().map(|p| p.0).collect());
    let truth = Trajectory::new(pairs.iter().map(|p| p.1).collect());
    Ok(absolute_trajectory_error(&truth, &estimate, 0.02, false)?.translation.rmse * 1e3)
}

fn main() -> Result<(), Box<dyn Error>> {
    let seed: u64 = std::env::args().nth(1).map(|s| s.parse()).transpose()?.unwrap_or(31);
    let preset = if std::env::args().nth(2).as_deref() == Some("office") { Preset::Office } else { Preset::Corridor };
    let library = TextureLibrary::load(&TextureSearch::default());
    let mut config = SynthConfig { preset, seed, frames: 600, ..Default::default() };
    config.path.kind = PathKind::Loop;
    let sequence = Sequence::new(&config, &library)?;
    let rendered: Vec<RgbdFrame> = (0..600).map(|i| sequence.rgbd_frame(i)).collect::<Result<_, _>>()?;
    let ground_truth: Vec<Pose> = rendered
        .iter()
        .enumerate()
        .map(|(i, f)| f.ground_truth.ok_or_else(|| format!("synthetic frame {i} has no ground truth")))
        .collect::<Result<_, _>>()?;
    // Keyframes are found by their timestamp (they keep the frame, not its index).
    let truth_at = |t: f64| -> Result<Pose, String> {
        let i = rendered.iter().position(|f| f.timestamp == t).ok_or(format!("no frame at {t}"))?;
        Ok(ground_truth[i])
    };
    let mut last = None;
    for loops in [false, true] {
        let mut slam_config = SlamConfig::default();
        slam_config.loops.enabled = loops;
        let mut slam = Slam::new(slam_config, *sequence.camera())?;
        let report = run_sequence(&mut slam, 600, |i| Ok::<_, String>(rendered[i].clone()), |_| {})?;
        let stamped = |timestamp, world_from_camera| StampedPose { timestamp, world_from_camera };
        let all: Vec<_> =
            report.trajectory.iter().map(|&(i, t, p)| (stamped(t, p), stamped(t, ground_truth[i]))).collect();
        let keyframes: Vec<_> = slam
            .keyframes()
            .iter()
            .map(|k| {
                let t = k.frame.timestamp;
                Ok((stamped(t, slam.keyframe_pose(k.id)), stamped(t, truth_at(t)?)))
            })
            .collect::<Result<_, String>>()?;
        println!("loops {loops}: ATE all frames {:.2} mm, keyframes {:.2} mm", ate_mm(&all)?, ate_mm(&keyframes)?);
        last = Some(slam);
    }
    let slam = last.ok_or("no run")?;
    let (keyframes, graph) = (slam.keyframes(), slam.pose_graph());
    let keyframe_truth: Vec<Pose> = keyframes.iter().map(|k| truth_at(k.frame.timestamp)).collect::<Result<_, _>>()?;
    let truth = |k: usize| keyframe_truth[k];
    let mut odometry = Vec::new();
    // Squared Mahalanobis distance of each edge at the true poses (6 on average for a well-weighted edge).
    let chi2 = |e: &matfusion_slam::Edge| {
        let r = matfusion_core::se3::se3_log(&(e.measurement.inverse() * truth(e.from).inverse() * truth(e.to)));
        (r.transpose() * e.information * r)[(0, 0)]
    };
    let (mut odometry_chi2, mut other_chi2) = (Vec::new(), Vec::new());
    for e in &graph.edges {
        if e.to == e.from + 1 {
            odometry_chi2.push(chi2(e));
            if std::env::var("ODOMETRY").is_ok() {
                let error = (truth(e.from).inverse() * truth(e.to)).inverse() * e.measurement;
                let (mm, deg) = (error.translation.vector.norm() * 1e3, rotation_angle(&error).to_degrees());
                println!("odometry {:>3}: chi2 {:6.1} error {mm:.2} mm {deg:.3}°", e.from, chi2(e));
            }
        } else {
            other_chi2.push(chi2(e))
        }
    }
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
    // The true poses aligned on the first node (the graph's gauge).
    let gauge = graph.nodes[0] * truth(0).inverse();
    let true_nodes: Vec<_> = (0..graph.nodes.len()).map(|k| gauge * truth(k)).collect();
    println!("graph cost: optimised {:.1}, at the true poses {:.1}", graph.cost(), graph.cost_at(&true_nodes));
    println!("mean χ² at the true poses: odometry {:.1}, other edges {:.1}", mean(&odometry_chi2), mean(&other_chi2));
    for e in &graph.edges {
        let true_relative = truth(e.from).inverse() * truth(e.to);
        let error = true_relative.inverse() * e.measurement;
        if e.to == e.from + 1 {
            odometry.push(error.translation.vector.norm_squared());
            continue;
        }
        let optimised = true_relative.inverse() * (graph.nodes[e.from].inverse() * graph.nodes[e.to]);
        let eigen = e.information.symmetric_eigen().eigenvalues;
        println!(
            "edge {:>3} -> {:>3}: measurement error {:.2} mm {:.3}°, after optimisation {:.2} mm, information eigenvalues {:.1e}..{:.1e}",
            e.from,
            e.to,
            error.translation.vector.norm() * 1e3,
            rotation_angle(&error).to_degrees(),
            optimised.translation.vector.norm() * 1e3,
            eigen.min(),
            eigen.max()
        );
    }
    let rms = (odometry.iter().sum::<f64>() / odometry.len().max(1) as f64).sqrt();
    println!("odometry edges: {}, measurement error rms {:.2} mm", odometry.len(), rms * 1e3);
    Ok(())
}
