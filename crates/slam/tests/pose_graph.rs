//! The sparse pose-graph optimiser against a dense Gauss–Newton baseline with numerical Jacobians.

use matfusion_core::se3::{se3_exp, se3_log};
use matfusion_core::Pose;
use matfusion_slam::pose_graph::{edge_error, Edge, PoseGraph, PoseGraphConfig};
use nalgebra::{DMatrix, DVector, Matrix6, Vector6};

struct Lcg(u64);
impl Lcg {
    fn normal(&mut self) -> f64 {
        let mut u = || {
            self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((self.0 >> 11) as f64 + 0.5) / (1u64 << 53) as f64
        };
        let (a, b) = (u(), u());
        (-2.0 * a.ln()).sqrt() * (std::f64::consts::TAU * b).cos()
    }
    fn noise(&mut self, sigma_t: f64, sigma_r: f64) -> Pose {
        let v = Vector6::from_fn(|i, _| if i < 3 { sigma_t } else { sigma_r } * self.normal());
        se3_exp(&v)
    }
}

fn information(sigma_t: f64, sigma_r: f64) -> Matrix6<f64> {
    let (t, r) = (1.0 / (sigma_t * sigma_t), 1.0 / (sigma_r * sigma_r));
    Matrix6::from_diagonal(&Vector6::new(t, t, t, r, r, r))
}

/// Two laps around a square room: odometry with noise, loop edges between the laps with noise.
fn noisy_graph(seed: u64) -> (Vec<Pose>, PoseGraph) {
    let n = 40;
    let truth: Vec<Pose> = (0..n)
        .map(|k| {
            let a = (k % 20) as f64 / 20.0 * std::f64::consts::TAU;
            se3_exp(&Vector6::new(
                1.5 * a.cos(),
                1.5 * a.sin(),
                0.05 * (k as f64 / 7.0).sin(),
                0.0,
                0.03 * a.sin(),
                a + 1.57,
            ))
        })
        .collect();
    let mut rng = Lcg(seed);
    let (odo_t, odo_r, loop_t, loop_r) = (0.02, 0.01, 0.01, 0.005);
    let mut graph = PoseGraph::new();
    let mut chained = truth[0];
    graph.add_node(chained);
    let mut edges = Vec::new();
    for k in 1..n {
        let measured = truth[k - 1].inverse() * truth[k] * rng.noise(odo_t, odo_r);
        chained *= measured;
        graph.add_node(chained);
        edges.push(Edge {
            from: k - 1,
            to: k,
            measurement: measured,
            information: information(odo_t, odo_r),
            huber: None,
        });
    }
    for k in (0..20).step_by(3) {
        let measured = truth[k].inverse() * truth[k + 20] * rng.noise(loop_t, loop_r);
        edges.push(Edge {
            from: k,
            to: k + 20,
            measurement: measured,
            information: information(loop_t, loop_r),
            huber: None,
        });
    }
    for e in edges {
        graph.add_edge(e).unwrap();
    }
    (truth, graph)
}

/// Dense Gauss–Newton on the same cost, with central-difference Jacobians: slow and simple, the reference.
fn dense_baseline(graph: &PoseGraph) -> Vec<Pose> {
    let mut poses = graph.nodes.clone();
    let free = poses.len() - 1;
    for _ in 0..20 {
        let mut h = DMatrix::<f64>::zeros(6 * free, 6 * free);
        let mut g = DVector::<f64>::zeros(6 * free);
        for e in &graph.edges {
            let r = edge_error(e, &poses[e.from], &poses[e.to]);
            let mut jacobians = Vec::new();
            for (node, is_from) in [(e.from, true), (e.to, false)] {
                if node == 0 {
                    continue;
                }
                let mut j = nalgebra::Matrix6::<f64>::zeros();
                for k in 0..6 {
                    let mut d = Vector6::zeros();
                    d[k] = 1e-7;
                    let shifted = |s: f64| {
                        let p = poses[node] * se3_exp(&(d * s));
                        if is_from {
                            edge_error(e, &p, &poses[e.to])
                        } else {
                            edge_error(e, &poses[e.from], &p)
                        }
                    };
                    j.set_column(k, &((shifted(1.0) - shifted(-1.0)) / 2e-7));
                }
                jacobians.push((node - 1, j));
            }
            for &(a, ja) in &jacobians {
                let ga = ja.transpose() * e.information * r;
                for k in 0..6 {
                    g[6 * a + k] += ga[k];
                }
                for &(b, jb) in &jacobians {
                    let block = ja.transpose() * e.information * jb;
                    for r in 0..6 {
                        for c in 0..6 {
                            h[(6 * a + r, 6 * b + c)] += block[(r, c)];
                        }
                    }
                }
            }
        }
        let step = h.cholesky().expect("positive definite").solve(&(-g));
        for k in 1..poses.len() {
            let d = Vector6::from_fn(|r, _| step[6 * (k - 1) + r]);
            poses[k] *= se3_exp(&d);
        }
        if step.amax() < 1e-12 {
            break;
        }
    }
    poses
}

fn rms_position_error(a: &[Pose], b: &[Pose]) -> f64 {
    (a.iter().zip(b).map(|(p, q)| (p.translation.vector - q.translation.vector).norm_squared()).sum::<f64>()
        / a.len() as f64)
        .sqrt()
}

#[test]
fn sparse_lm_reaches_the_dense_optimum_and_beats_odometry() {
    for seed in [1, 2, 3] {
        let (truth, mut graph) = noisy_graph(seed);
        let odometry = graph.nodes.clone();
        let optimum = dense_baseline(&graph);
        let summary = graph.optimise(&PoseGraphConfig::default()).unwrap();
        assert!(summary.final_cost < summary.initial_cost);
        for (k, (p, q)) in graph.nodes.iter().zip(&optimum).enumerate() {
            let d = se3_log(&(p.inverse() * q)).norm();
            assert!(d < 1e-6, "seed {seed} node {k}: {d} from the dense optimum");
        }
        let (before, after) = (rms_position_error(&odometry, &truth), rms_position_error(&graph.nodes, &truth));
        assert!(after < 0.75 * before, "seed {seed}: odometry {before:.3} m, optimised {after:.3} m");
        // The same structure again: the symbolic factorisation is reused.
        let again = graph.optimise(&PoseGraphConfig::default()).unwrap();
        assert!(again.reused_symbolic && again.final_cost <= summary.final_cost * (1.0 + 1e-9));
    }
}

#[test]
fn a_wrong_loop_edge_is_down_weighted_by_huber() {
    let (truth, mut graph) = noisy_graph(4);
    let mut robust = PoseGraph::new();
    for p in &graph.nodes {
        robust.add_node(*p);
    }
    for e in &graph.edges {
        robust.add_edge(Edge { huber: Some(3.0), ..e.clone() }).unwrap();
    }
    // A closure 1 m and 30° off, as a false place-recognition match would give.
    let wrong = truth[5].inverse() * truth[30] * se3_exp(&Vector6::new(1.0, 0.0, 0.0, 0.0, 0.0, 0.5));
    let bad = Edge { from: 5, to: 30, measurement: wrong, information: information(0.01, 0.005), huber: None };
    graph.add_edge(bad.clone()).unwrap();
    robust.add_edge(Edge { huber: Some(3.0), ..bad }).unwrap();
    graph.optimise(&PoseGraphConfig::default()).unwrap();
    robust.optimise(&PoseGraphConfig { max_iterations: 100, ..Default::default() }).unwrap();
    let (plain, huber) = (rms_position_error(&graph.nodes, &truth), rms_position_error(&robust.nodes, &truth));
    assert!(huber < 0.5 * plain, "plain {plain:.3} m, Huber {huber:.3} m");
}

#[test]
fn bad_edges_are_refused() {
    let mut graph = PoseGraph::new();
    graph.add_node(Pose::identity());
    graph.add_node(Pose::identity());
    let edge = |from, to, information| Edge { from, to, measurement: Pose::identity(), information, huber: None };
    assert!(graph.add_edge(edge(0, 2, Matrix6::identity())).is_err());
    assert!(graph.add_edge(edge(1, 1, Matrix6::identity())).is_err());
    assert!(graph.add_edge(edge(0, 1, Matrix6::zeros())).is_err());
    assert!(graph.add_edge(edge(0, 1, Matrix6::identity() * f64::NAN)).is_err());
    assert!(graph.add_edge(edge(0, 1, Matrix6::identity())).is_ok());
}
