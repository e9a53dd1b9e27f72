//! Marching cubes (Lorensen & Cline 1987) over the TSDF's voxel centres. The case table is derived, not typed in:
//! for each of the 256 sign patterns, every cube face contributes the segments that join its edge crossings
//! (an ambiguous face — diagonal corners inside — always separates the inside corners, a rule that depends on the
//! face alone, so the two cubes sharing a face agree and the mesh is watertight), the segments are chained into
//! closed polygons, and each polygon is fanned into triangles. Triangles are oriented afterwards so their normals
//! point along the distance gradient (out of the surface, towards free space).

use std::sync::OnceLock;

use matfusion_core::UNKNOWN_LABEL;
use matfusion_io::ply::LabelledPoints;

use crate::grid::{voxel_of, CoordMap, VoxelCoord, VoxelGrid, BLOCK_VOXELS};
use crate::sampler::Sampler;

/// Corner `i` of a cube sits at offset `(i & 1, (i >> 1) & 1, (i >> 2) & 1)`.
const CORNERS: usize = 8;

/// The 12 edges as corner pairs (corners differing in one bit).
fn edges() -> [(usize, usize); 12] {
    let mut edges = [(0, 0); 12];
    let mut n = 0;
    for a in 0..CORNERS {
        for bit in [1, 2, 4] {
            if a & bit == 0 {
                edges[n] = (a, a | bit);
                n += 1;
            }
        }
    }
    edges
}

fn edge_index(a: usize, b: usize) -> usize {
    let (a, b) = (a.min(b), a.max(b));
    edges().iter().position(|&e| e == (a, b)).unwrap_or(usize::MAX)
}

/// The six faces, each as its four corners in cyclic order.
fn faces() -> [[usize; 4]; 6] {
    let mut faces = [[0; 4]; 6];
    for axis in 0..3 {
        let (u, v) = ([1, 2, 4][(axis + 1) % 3], [1, 2, 4][(axis + 2) % 3]);
        for side in 0..2 {
            let base = side * [1, 2, 4][axis];
            faces[axis * 2 + side] = [base, base | u, base | u | v, base | v];
        }
    }
    faces
}

/// Triangles (as edge triples) of every sign pattern; bit `i` set = corner `i` inside (negative distance).
fn case_table() -> &'static Vec<Vec<[usize; 3]>> {
    static TABLE: OnceLock<Vec<Vec<[usize; 3]>>> = OnceLock::new();
    TABLE.get_or_init(|| (0..256).map(triangulate_case).collect())
}

fn triangulate_case(case: usize) -> Vec<[usize; 3]> {
    let inside = |c: usize| case >> c & 1 == 1;
    let mut segments: Vec<(usize, usize)> = Vec::new();
    for face in faces() {
        let crossing: Vec<usize> = (0..4)
            .filter(|&k| inside(face[k]) != inside(face[(k + 1) % 4]))
            .map(|k| edge_index(face[k], face[(k + 1) % 4]))
            .collect();
        match crossing.len() {
            2 => segments.push((crossing[0], crossing[1])),
            4 => {
                // Face edge k joins corners k and k+1; cut off each inside corner with the two edges beside it.
                for k in 0..4 {
                    if inside(face[k]) {
                        let before = edge_index(face[(k + 3) % 4], face[k]);
                        let after = edge_index(face[k], face[(k + 1) % 4]);
                        segments.push((before, after));
                    }
                }
            }
            _ => {}
        }
    }
    // Chain segments into closed loops: every crossing edge lies on exactly two faces, so on two segments.
    let mut triangles = Vec::new();
    while let Some((start, mut next)) = segments.pop() {
        let mut polygon = vec![start];
        while next != start {
            polygon.push(next);
            let Some(k) = segments.iter().position(|&(a, b)| a == next || b == next) else { break };
            let (a, b) = segments.swap_remove(k);
            next = if a == next { b } else { a };
        }
        for k in 1..polygon.len().saturating_sub(1) {
            triangles.push([polygon[0], polygon[k], polygon[k + 1]]);
        }
    }
    triangles
}

/// A triangle mesh whose vertices carry colour, label ([`UNKNOWN_LABEL`] where no distribution is near) and
/// confidence (world frame, metres).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Mesh {
    /// The vertices.
    pub vertices: LabelledPoints,
    /// Triangles as vertex indices, counter-clockwise seen from free space.
    pub triangles: Vec<[u32; 3]>,
}

impl Mesh {
    /// Area of triangle `t`, m².
    pub fn triangle_area(&self, t: usize) -> f64 {
        let [a, b, c] =
            self.triangles[t].map(|i| nalgebra::Vector3::from(self.vertices.positions[i as usize]).cast::<f64>());
        0.5 * (b - a).cross(&(c - a)).norm()
    }

    /// Total area, m².
    pub fn area(&self) -> f64 {
        (0..self.triangles.len()).map(|t| self.triangle_area(t)).sum()
    }
}

/// Extracts the zero level set of the observed TSDF. Cubes with an unobserved corner are skipped (no surface is
/// invented where nothing was seen), as are cubes whose crossing joins two truncated values of opposite sign (the
/// back of a truncation band, not a surface).
pub fn extract_mesh(grid: &VoxelGrid, voxel_size: f32) -> Mesh {
    let table = case_table();
    let edges = edges();
    let sampler = Sampler::new(grid);
    let mut mesh = Mesh::default();
    let mut vertex_of_edge: CoordMap<(VoxelCoord, u8), u32> = CoordMap::default();
    for (b, block) in grid.iter() {
        for i in 0..BLOCK_VOXELS {
            if block.weight[i] == 0 {
                continue;
            }
            let v = voxel_of(b, i);
            let mut values = [0.0f32; CORNERS];
            let mut case = 0;
            let mut observed = true;
            for (c, value) in values.iter_mut().enumerate() {
                match sampler.sdf([v[0] + (c & 1) as i32, v[1] + (c >> 1 & 1) as i32, v[2] + (c >> 2 & 1) as i32]) {
                    Some(s) => *value = s,
                    None => {
                        observed = false;
                        break;
                    }
                }
                if *value < 0.0 {
                    case |= 1 << c;
                }
            }
            if !observed || case == 0 || case == 255 {
                continue;
            }
            for tri in &table[case] {
                if tri.iter().any(|&e| (values[edges[e].0] - values[edges[e].1]).abs() > 1.5) {
                    continue;
                }
                let mut ids = [0u32; 3];
                for (k, &e) in tri.iter().enumerate() {
                    let (a, c) = edges[e];
                    let key = (
                        [v[0] + (a & 1) as i32, v[1] + (a >> 1 & 1) as i32, v[2] + (a >> 2 & 1) as i32],
                        (c - a).trailing_zeros() as u8,
                    );
                    ids[k] = *vertex_of_edge.entry(key).or_insert_with(|| {
                        let t = values[a] / (values[a] - values[c]);
                        let g = std::array::from_fn(|k| {
                            let offset = |corner: usize| (corner >> k & 1) as f32;
                            v[k] as f32 + offset(a) + t * (offset(c) - offset(a))
                        });
                        push_vertex(&mut mesh, &sampler, g, voxel_size)
                    });
                }
                orient(&mut ids, &mesh, &values);
                if ids[0] != ids[1] && ids[1] != ids[2] && ids[0] != ids[2] {
                    mesh.triangles.push(ids);
                }
            }
        }
    }
    mesh
}

/// Adds a vertex at grid position `g` (voxel-centre units) with the nearest colour and label.
fn push_vertex(mesh: &mut Mesh, sampler: &Sampler, g: [f32; 3], voxel_size: f32) -> u32 {
    let (label, confidence) = sampler.label_near(g).unwrap_or((UNKNOWN_LABEL, 0.0));
    let colour = sampler.colour_near(g).unwrap_or([0; 3]);
    mesh.vertices.push(g.map(|c| (c + 0.5) * voxel_size), colour, label, confidence);
    (mesh.vertices.len() - 1) as u32
}

/// Flips the triangle when its normal opposes the cube's distance gradient.
fn orient(ids: &mut [u32; 3], mesh: &Mesh, values: &[f32; CORNERS]) {
    let gradient: [f32; 3] = std::array::from_fn(|k| {
        let bit = 1 << k;
        (0..CORNERS).filter(|c| c & bit != 0).map(|c| values[c] - values[c ^ bit]).sum::<f32>()
    });
    let [a, b, c] = ids.map(|i| nalgebra::Vector3::from(mesh.vertices.positions[i as usize]));
    let normal = (b - a).cross(&(c - a));
    if normal.dot(&nalgebra::Vector3::from(gradient)) < 0.0 {
        ids.swap(1, 2);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_case_closes_its_polygons() {
        let table = case_table();
        assert!(table[0].is_empty() && table[255].is_empty());
        for (case, triangles) in table.iter().enumerate() {
            let crossings = edges().iter().filter(|&&(a, b)| (case >> a & 1) != (case >> b & 1)).count();
            assert!(crossings == 0 || !triangles.is_empty(), "case {case}");
            // A fan over a polygon of n crossings has n − 2 triangles; each crossing edge is used.
            for e in 0..12 {
                let (a, b) = edges()[e];
                let crossing = (case >> a & 1) != (case >> b & 1);
                let used = triangles.iter().any(|t| t.contains(&e));
                assert_eq!(crossing, used, "case {case} edge {e}");
            }
        }
        // The classic table's maximum is 5 triangles per cube.
        assert!(table.iter().all(|t| t.len() <= 5), "{}", table.iter().map(Vec::len).max().unwrap_or(0));
    }
}
