//! Pose-graph optimisation on SE(3): sparse Levenberg–Marquardt with analytic Jacobians, robust (Huber) edges and a
//! faer sparse Cholesky whose symbolic factorisation is cached while the graph's structure stays the same.
//!
//! Node `i` holds `world_from_node`; an edge `(i, j)` measures `i_from_j`. Its error is
//! `e = log(Z⁻¹ Tᵢ⁻¹ Tⱼ)` with right perturbations `T ← T exp(δ)`, so `∂e/∂δⱼ = Jr⁻¹(e)` and
//! `∂e/∂δᵢ = −Jr⁻¹(e) Ad(Tⱼ⁻¹ Tᵢ)`. The first node is fixed (the gauge).

use std::collections::BTreeSet;
use std::time::Instant;

use faer::linalg::solvers::Solve;
use faer::sparse::linalg::solvers::{Llt, SymbolicLlt};
use faer::sparse::{SparseColMatRef, SymbolicSparseColMat};
use faer::Side;
use matfusion_core::se3::{hat, se3_exp, se3_log};
use matfusion_core::Pose;
use nalgebra::{Matrix3, Matrix6, Vector6};
use serde::{Deserialize, Serialize};

use crate::error::SlamError;

/// One relative-pose measurement.
#[derive(Debug, Clone)]
pub struct Edge {
    /// First node.
    pub from: usize,
    /// Second node.
    pub to: usize,
    /// Measured `from_from_to`.
    pub measurement: Pose,
    /// Information (inverse covariance) of the measurement, in the tangent order `[ρ; ω]`.
    pub information: Matrix6<f64>,
    /// Huber threshold on the Mahalanobis distance `√(eᵀ Ω e)`; `None` for a plain quadratic edge.
    pub huber: Option<f64>,
}

/// Settings of the optimiser.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PoseGraphConfig {
    /// Most Levenberg–Marquardt iterations.
    pub max_iterations: usize,
    /// Stop when the relative cost decrease of an accepted step falls below this.
    pub relative_tolerance: f64,
    /// Initial damping, relative to the mean diagonal of the system.
    pub initial_lambda: f64,
    /// Stop when an accepted step moves no coordinate more than this (metres / radians).
    pub min_step: f64,
}

impl Default for PoseGraphConfig {
    fn default() -> Self {
        PoseGraphConfig { max_iterations: 30, relative_tolerance: 1e-9, initial_lambda: 1e-5, min_step: 1e-9 }
    }
}

/// What an optimisation did.
#[derive(Debug, Clone, PartialEq)]
pub struct Summary {
    /// Robust cost before.
    pub initial_cost: f64,
    /// Robust cost after.
    pub final_cost: f64,
    /// Iterations run (accepted and rejected steps).
    pub iterations: usize,
    /// Whether the symbolic factorisation was reused from an earlier solve.
    pub reused_symbolic: bool,
    /// Wall time, seconds.
    pub seconds: f64,
}

/// The symbolic part of the normal equations: which 6×6 blocks are non-zero, and where each lands in the CSC arrays.
struct Structure {
    edges: Vec<(usize, usize)>,
    nodes: usize,
    matrix: SymbolicSparseColMat<usize>,
    /// `block_start[col_node][k]` = offset of the `k`-th block (sorted rows) of that block column.
    column_blocks: Vec<Vec<usize>>,
    column_offsets: Vec<usize>,
    llt: SymbolicLlt<usize>,
}

impl Structure {
    /// Free variable block of node `n` (node 0 is fixed).
    fn block(n: usize) -> Option<usize> {
        n.checked_sub(1)
    }

    fn new(nodes: usize, edges: &[Edge]) -> Result<Self, SlamError> {
        let free = nodes - 1;
        let mut neighbours: Vec<BTreeSet<usize>> = (0..free).map(|j| BTreeSet::from([j])).collect();
        for e in edges {
            if let (Some(a), Some(b)) = (Self::block(e.from), Self::block(e.to)) {
                let (lo, hi) = (a.min(b), a.max(b));
                neighbours[hi].insert(lo);
            }
        }
        let mut col_ptr = vec![0usize];
        let mut row_idx = Vec::new();
        let mut column_offsets = Vec::with_capacity(6 * free);
        let column_blocks: Vec<Vec<usize>> = neighbours.iter().map(|s| s.iter().copied().collect()).collect();
        for (j, rows) in column_blocks.iter().enumerate() {
            for c in 0..6 {
                column_offsets.push(row_idx.len());
                for &i in rows {
                    let height = if i == j { c + 1 } else { 6 };
                    row_idx.extend((0..height).map(|r| 6 * i + r));
                }
                col_ptr.push(row_idx.len());
            }
        }
        let n = 6 * free;
        let matrix = SymbolicSparseColMat::new_checked(n, n, col_ptr, None, row_idx);
        let llt = SymbolicLlt::try_new(matrix.as_ref(), Side::Upper)
            .map_err(|e| SlamError::PoseGraph(format!("symbolic factorisation: {e:?}")))?;
        let edges = edges.iter().map(|e| (e.from, e.to)).collect();
        Ok(Structure { edges, nodes, matrix, column_blocks, column_offsets, llt })
    }

    fn matches(&self, nodes: usize, edges: &[Edge]) -> bool {
        self.nodes == nodes
            && self.edges.len() == edges.len()
            && self.edges.iter().zip(edges).all(|(a, e)| *a == (e.from, e.to))
    }

    /// Adds the 6×6 block `m` at block row `i`, block column `j` (`i ≤ j`), upper triangle only on the diagonal.
    /// The structure is built from the same edges, so a missing block is an internal error, reported as one.
    fn add_block(&self, values: &mut [f64], i: usize, j: usize, m: &Matrix6<f64>) -> Result<(), SlamError> {
        let k = self.column_blocks[j]
            .binary_search(&i)
            .map_err(|_| SlamError::PoseGraph(format!("block ({i}, {j}) is not in the sparse structure")))?;
        for c in 0..6 {
            let start = self.column_offsets[6 * j + c] + 6 * k;
            let height = if i == j { c + 1 } else { 6 };
            for r in 0..height {
                values[start + r] += m[(r, c)];
            }
        }
        Ok(())
    }
}

/// `Ad(T)` for tangent vectors `[ρ; ω]`: `T exp(ξ) T⁻¹ = exp(Ad(T) ξ)`.
pub fn adjoint(pose: &Pose) -> Matrix6<f64> {
    let r = pose.rotation.to_rotation_matrix().into_inner();
    let mut ad = Matrix6::zeros();
    ad.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
    ad.fixed_view_mut::<3, 3>(3, 3).copy_from(&r);
    ad.fixed_view_mut::<3, 3>(0, 3).copy_from(&(hat(&pose.translation.vector) * r));
    ad
}

/// First-order inverse right Jacobian of SE(3), `I + ½ ad(e)`.
fn right_jacobian_inverse(e: &Vector6<f64>) -> Matrix6<f64> {
    let rho_hat: Matrix3<f64> = hat(&e.fixed_rows::<3>(0).into_owned());
    let omega_hat: Matrix3<f64> = hat(&e.fixed_rows::<3>(3).into_owned());
    let mut ad = Matrix6::zeros();
    ad.fixed_view_mut::<3, 3>(0, 0).copy_from(&omega_hat);
    ad.fixed_view_mut::<3, 3>(3, 3).copy_from(&omega_hat);
    ad.fixed_view_mut::<3, 3>(0, 3).copy_from(&rho_hat);
    Matrix6::identity() + ad * 0.5
}

/// The error of an edge under poses `ti`, `tj`.
pub fn edge_error(edge: &Edge, ti: &Pose, tj: &Pose) -> Vector6<f64> {
    se3_log(&(edge.measurement.inverse() * ti.inverse() * tj))
}

/// Robust weight and cost of a squared Mahalanobis distance.
fn robust(chi2: f64, huber: Option<f64>) -> (f64, f64) {
    match huber {
        Some(k) if chi2 > k * k => {
            let d = chi2.sqrt();
            (k / d, 2.0 * k * d - k * k)
        }
        _ => (1.0, chi2),
    }
}

/// A pose graph with its cached symbolic factorisation.
#[derive(Default)]
pub struct PoseGraph {
    /// `world_from_node` of every node.
    pub nodes: Vec<Pose>,
    /// The measurements.
    pub edges: Vec<Edge>,
    /// Per node, the first edge that reached it from an earlier node (a keyframe's edge from the keyframe it was
    /// tracked against): these form a spanning tree, the chain along which the tracker's poses were composed.
    tree_edge: Vec<Option<usize>>,
    structure: Option<Structure>,
}

impl PoseGraph {
    /// An empty graph.
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds a node, returning its index.
    pub fn add_node(&mut self, world_from_node: Pose) -> usize {
        self.nodes.push(world_from_node);
        self.tree_edge.push(None);
        self.nodes.len() - 1
    }

    /// Adds an edge (nodes must exist).
    pub fn add_edge(&mut self, edge: Edge) -> Result<(), SlamError> {
        if edge.from >= self.nodes.len() || edge.to >= self.nodes.len() || edge.from == edge.to {
            return Err(SlamError::PoseGraph(format!("edge {}→{} between missing or equal nodes", edge.from, edge.to)));
        }
        if !edge.information.iter().all(|v| v.is_finite()) || edge.information.cholesky().is_none() {
            return Err(SlamError::PoseGraph(format!(
                "edge {}→{}: information is not positive definite",
                edge.from, edge.to
            )));
        }
        if edge.from < edge.to && self.tree_edge[edge.to].is_none() {
            self.tree_edge[edge.to] = Some(self.edges.len());
        }
        self.edges.push(edge);
        Ok(())
    }

    /// First-order covariance of `node(from)⁻¹ node(to)` (in its right tangent space, as edge errors are) when it
    /// is composed along the spanning tree of tracking edges, each with its own measurement covariance: how far the
    /// chain between two keyframes can have drifted, by its own edges' certainty. `None` when the two are not
    /// connected by the tree.
    pub fn chain_covariance(&self, from: usize, to: usize) -> Option<Matrix6<f64>> {
        // Walk both ends up to their common ancestor c, composing T(c→a) = Z T(p→a)… from the end: with
        // Z = Ẑ exp(ε), Ẑ exp(ε) T̂ = Ẑ T̂ exp(Ad(T̂⁻¹) ε), so Σ ← Ad(T̂⁻¹) Σ_Z Ad(T̂⁻¹)ᵀ + Σ.
        let up = |node: usize, relative: &Pose, sigma: &Matrix6<f64>| -> Option<(usize, Pose, Matrix6<f64>)> {
            let edge = &self.edges[self.tree_edge.get(node).copied().flatten()?];
            let parent_from_node = self.nodes[edge.from].inverse() * self.nodes[node];
            let ad = adjoint(&relative.inverse());
            let edge_sigma = edge.information.try_inverse()?;
            Some((edge.from, parent_from_node * relative, ad * edge_sigma * ad.transpose() + sigma))
        };
        let (mut a, mut ta, mut sa) = (from, Pose::identity(), Matrix6::zeros());
        let (mut b, mut tb, mut sb) = (to, Pose::identity(), Matrix6::zeros());
        while a != b {
            if a > b {
                (a, ta, sa) = up(a, &ta, &sa)?;
            } else {
                (b, tb, sb) = up(b, &tb, &sb)?;
            }
        }
        // T(from→to) = T(c→from)⁻¹ T(c→to) = T̂ exp(b − Ad(T̂⁻¹) a).
        let ad = adjoint(&(ta.inverse() * tb).inverse());
        Some(sb + ad * sa * ad.transpose())
    }

    /// Total robust cost at the given poses.
    pub fn cost_at(&self, poses: &[Pose]) -> f64 {
        self.edges
            .iter()
            .map(|e| {
                let r = edge_error(e, &poses[e.from], &poses[e.to]);
                robust((r.transpose() * e.information * r)[(0, 0)], e.huber).1
            })
            .sum()
    }

    /// Total robust cost now.
    pub fn cost(&self) -> f64 {
        self.cost_at(&self.nodes)
    }

    /// Minimises the robust cost over all nodes but the first.
    pub fn optimise(&mut self, config: &PoseGraphConfig) -> Result<Summary, SlamError> {
        let start = Instant::now();
        let initial_cost = self.cost();
        let mut summary =
            Summary { initial_cost, final_cost: initial_cost, iterations: 0, reused_symbolic: false, seconds: 0.0 };
        if self.nodes.len() < 2 || self.edges.is_empty() {
            return Ok(summary);
        }
        let owned = match self.structure.take() {
            Some(s) if s.matches(self.nodes.len(), &self.edges) => {
                summary.reused_symbolic = true;
                s
            }
            _ => Structure::new(self.nodes.len(), &self.edges)?,
        };
        // Owned during the solve (the nodes change under it), put back for the next call.
        let structure = &owned;
        let n = 6 * (self.nodes.len() - 1);
        let mut cost = initial_cost;
        let mut lambda = None;
        let mut nu = 2.0;
        while summary.iterations < config.max_iterations {
            summary.iterations += 1;
            let (mut values, gradient) = self.normal_equations(structure)?;
            let mean_diagonal =
                (0..n).map(|c| values[structure.column_offsets[c] + diagonal_row(structure, c)]).sum::<f64>()
                    / n as f64;
            let lambda_now = *lambda.get_or_insert(config.initial_lambda * mean_diagonal.max(1e-12));
            for c in 0..n {
                values[structure.column_offsets[c] + diagonal_row(structure, c)] += lambda_now;
            }
            let matrix = SparseColMatRef::new(structure.matrix.as_ref(), &values);
            let step = match Llt::try_new_with_symbolic(structure.llt.clone(), matrix, Side::Upper) {
                Ok(llt) => {
                    let mut rhs = faer::Col::<f64>::from_fn(n, |i| -gradient[i]);
                    llt.solve_in_place(&mut rhs);
                    Some(rhs)
                }
                Err(_) => None,
            };
            let candidate = step.as_ref().map(|s| {
                let mut poses = self.nodes.clone();
                for (k, pose) in poses.iter_mut().enumerate().skip(1) {
                    let d = Vector6::from_fn(|r, _| s[6 * (k - 1) + r]);
                    *pose *= se3_exp(&d);
                }
                poses
            });
            let step_size = step.as_ref().map_or(f64::INFINITY, |s| s.iter().fold(0.0f64, |m, v| m.max(v.abs())));
            let improved = candidate.map(|p| (self.cost_at(&p), p)).filter(|(c, _)| c.is_finite() && *c < cost);
            if let Some((new_cost, poses)) = improved {
                let decrease = (cost - new_cost) / cost.max(f64::MIN_POSITIVE);
                self.nodes = poses;
                cost = new_cost;
                lambda = Some(lambda_now / 3.0);
                nu = 2.0;
                if decrease < config.relative_tolerance || step_size < config.min_step {
                    break;
                }
            } else {
                lambda = Some(lambda_now * nu);
                nu *= 2.0;
                if lambda_now > 1e12 * mean_diagonal.max(1e-12) {
                    break;
                }
            }
        }
        self.structure = Some(owned);
        summary.final_cost = cost;
        summary.seconds = start.elapsed().as_secs_f64();
        Ok(summary)
    }

    /// `JᵀWJ` (upper triangle, in the structure's CSC order) and `JᵀWe`, with robust weights.
    fn normal_equations(&self, structure: &Structure) -> Result<(Vec<f64>, Vec<f64>), SlamError> {
        let n = 6 * (self.nodes.len() - 1);
        let mut values = vec![0.0; structure.matrix.row_idx().len()];
        let mut gradient = vec![0.0; n];
        for e in &self.edges {
            let (ti, tj) = (&self.nodes[e.from], &self.nodes[e.to]);
            let r = edge_error(e, ti, tj);
            let (w, _) = robust((r.transpose() * e.information * r)[(0, 0)], e.huber);
            let jr_inv = right_jacobian_inverse(&r);
            let jj = jr_inv;
            let ji = -jr_inv * adjoint(&(tj.inverse() * ti));
            let omega = e.information * w;
            let blocks = [(Structure::block(e.from), ji), (Structure::block(e.to), jj)];
            for &(a, ja) in &blocks {
                let Some(a) = a else { continue };
                let g = ja.transpose() * omega * r;
                for k in 0..6 {
                    gradient[6 * a + k] += g[k];
                }
                for &(b, jb) in &blocks {
                    let Some(b) = b else { continue };
                    if a <= b {
                        structure.add_block(&mut values, a, b, &(ja.transpose() * omega * jb))?;
                    }
                }
            }
        }
        Ok((values, gradient))
    }
}

/// Position, within its column's entries, of the diagonal element of column `c`.
fn diagonal_row(structure: &Structure, c: usize) -> usize {
    let j = c / 6;
    let k = structure.column_blocks[j].len() - 1; // the diagonal block is the last (rows sorted, i ≤ j)
    6 * k + c % 6
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector6;

    fn pose(v: [f64; 6]) -> Pose {
        se3_exp(&Vector6::from_row_slice(&v))
    }

    #[test]
    fn analytic_jacobians_match_central_differences() {
        let (ti, tj) = (pose([0.3, -0.2, 0.5, 0.2, -0.4, 0.1]), pose([-0.1, 0.4, 0.2, -0.3, 0.2, 0.5]));
        let edge = Edge {
            from: 0,
            to: 1,
            measurement: pose([0.2, 0.1, -0.3, 0.1, 0.3, -0.2]),
            information: Matrix6::identity(),
            huber: None,
        };
        let r = edge_error(&edge, &ti, &tj);
        let jj = right_jacobian_inverse(&r);
        let ji = -jj * adjoint(&(tj.inverse() * ti));
        let h = 1e-6;
        for k in 0..6 {
            let mut d = Vector6::zeros();
            d[k] = h;
            let num_i = (edge_error(&edge, &(ti * se3_exp(&d)), &tj) - edge_error(&edge, &(ti * se3_exp(&-d)), &tj))
                / (2.0 * h);
            let num_j = (edge_error(&edge, &ti, &(tj * se3_exp(&d))) - edge_error(&edge, &ti, &(tj * se3_exp(&-d))))
                / (2.0 * h);
            // The first-order Jr⁻¹ is exact only to O(|e|²); |e| here is about 0.5, so allow a few percent.
            assert!(
                (num_i - ji.column(k)).norm() < 0.05 * (1.0 + num_i.norm()),
                "d/dδi[{k}]: {num_i} vs {}",
                ji.column(k)
            );
            assert!(
                (num_j - jj.column(k)).norm() < 0.05 * (1.0 + num_j.norm()),
                "d/dδj[{k}]: {num_j} vs {}",
                jj.column(k)
            );
        }
    }

    /// A ring of `n` poses with exact odometry and loop measurements, and the same ring with drifted estimates.
    fn ring(n: usize) -> (Vec<Pose>, PoseGraph) {
        let truth: Vec<Pose> = (0..n)
            .map(|k| {
                let a = k as f64 / n as f64 * std::f64::consts::TAU;
                pose([2.0 * a.cos(), 2.0 * a.sin(), 0.1 * (3.0 * a).sin(), 0.05 * a.sin(), 0.1 * a.cos(), a])
            })
            .collect();
        let mut graph = PoseGraph::new();
        for (k, t) in truth.iter().enumerate() {
            // Drift grows along the ring.
            let drift = pose([
                0.01 * k as f64,
                -0.02 * k as f64,
                0.005 * k as f64,
                0.002 * k as f64,
                -0.003 * k as f64,
                0.01 * k as f64,
            ]);
            graph.add_node(if k == 0 { *t } else { t * drift });
        }
        let edge = |a: usize, b: usize| Edge {
            from: a,
            to: b,
            measurement: truth[a].inverse() * truth[b],
            information: Matrix6::identity() * 100.0,
            huber: None,
        };
        let edges: Vec<Edge> = (1..n).map(|k| edge(k - 1, k)).chain([edge(0, n - 1), edge(2, n - 3)]).collect();
        for e in edges {
            graph.add_edge(e).unwrap();
        }
        (truth, graph)
    }

    #[test]
    fn consistent_ring_converges_to_the_truth() {
        let (truth, mut graph) = ring(30);
        let summary = graph.optimise(&PoseGraphConfig::default()).unwrap();
        assert!(summary.final_cost < 1e-12 * summary.initial_cost.max(1.0), "{summary:?}");
        assert!(summary.iterations < 15, "{summary:?}");
        for (t, p) in truth.iter().zip(&graph.nodes) {
            assert!((t.inverse() * p).translation.vector.norm() < 1e-6);
        }
    }

    #[test]
    fn chain_covariance_matches_sampled_compositions_along_the_tree() {
        // A tree 0 → 1 → {2, 3 → 4} with one extra edge 2 → 4 outside it: the chain from 2 to 4 runs 2 ← 1 → 3 → 4.
        let mut state = 0x2545_f491_4f6c_dd1d_u64;
        let mut uniform = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 11) as f64 / (1u64 << 53) as f64
        };
        let mut normal = move || {
            let (u, v) = (uniform().max(1e-300), uniform());
            (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
        };
        let means = [
            pose([0.4, 0.1, -0.2, 0.1, 0.3, 0.2]),
            pose([0.3, -0.2, 0.1, -0.2, 0.1, 0.4]),
            pose([-0.1, 0.5, 0.2, 0.3, -0.2, -0.1]),
            pose([0.2, 0.2, 0.3, 0.1, 0.2, -0.3]),
        ];
        let parents = [0, 1, 1, 3];
        let factors: Vec<Matrix6<f64>> = (0..4)
            .map(|_| {
                let mut l = Matrix6::zeros();
                for r in 0..6 {
                    for c in 0..=r {
                        l[(r, c)] = 0.01 * normal() + if r == c { 0.02 } else { 0.0 };
                    }
                }
                l
            })
            .collect();
        let mut graph = PoseGraph::new();
        graph.add_node(Pose::identity());
        for (k, (mean, &parent)) in means.iter().zip(&parents).enumerate() {
            let world = graph.nodes[parent] * mean;
            graph.add_node(world);
            let information = (factors[k] * factors[k].transpose()).try_inverse().unwrap();
            graph.add_edge(Edge { from: parent, to: k + 1, measurement: *mean, information, huber: None }).unwrap();
        }
        let extra = Edge {
            from: 2,
            to: 4,
            measurement: graph.nodes[2].inverse() * graph.nodes[4],
            information: Matrix6::identity(),
            huber: None,
        };
        graph.add_edge(extra).unwrap();
        let predicted = graph.chain_covariance(2, 4).unwrap();

        let expected = graph.nodes[2].inverse() * graph.nodes[4];
        let samples = 40_000;
        let mut sampled = Matrix6::zeros();
        for _ in 0..samples {
            let z: Vec<Pose> =
                (0..4).map(|k| means[k] * se3_exp(&(factors[k] * Vector6::from_fn(|_, _| normal())))).collect();
            // 2 → 4 = (1 → 2)⁻¹ (1 → 3) (3 → 4).
            let xi = se3_log(&(expected.inverse() * z[1].inverse() * z[2] * z[3]));
            sampled += xi * xi.transpose() / samples as f64;
        }
        let scale = predicted.diagonal().max();
        assert!(
            (sampled - predicted).abs().max() < 0.05 * scale,
            "sampled {sampled:.6}, predicted {predicted:.6} (largest variance {scale:.3e})"
        );
        assert!(graph.chain_covariance(4, 2).is_some());
        assert_eq!(graph.chain_covariance(3, 3), Some(Matrix6::zeros()));
    }
}
