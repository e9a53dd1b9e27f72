//! PLY (binary little-endian) point clouds and triangle meshes whose vertices carry colour, a material `label`
//! (u8, 255 = unknown) and a `confidence` (f32, the probability of that label).

use std::io::Write;
use std::path::Path;

use matfusion_core::{Error, Result};

use crate::atomic::write_atomic;

/// Vertices with position (metres, world frame), colour, material label and confidence; all vectors equally long.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LabelledPoints {
    /// Positions.
    pub positions: Vec<[f32; 3]>,
    /// sRGB colours.
    pub colours: Vec<[u8; 3]>,
    /// Material class index, 255 = unknown.
    pub labels: Vec<u8>,
    /// Probability of the label, 0–1.
    pub confidences: Vec<f32>,
}

impl LabelledPoints {
    /// Number of vertices.
    pub fn len(&self) -> usize {
        self.positions.len()
    }

    /// Whether there are no vertices.
    pub fn is_empty(&self) -> bool {
        self.positions.is_empty()
    }

    /// Appends one vertex.
    pub fn push(&mut self, position: [f32; 3], colour: [u8; 3], label: u8, confidence: f32) {
        self.positions.push(position);
        self.colours.push(colour);
        self.labels.push(label);
        self.confidences.push(confidence);
    }

    fn validate(&self, path: &Path) -> Result<()> {
        let n = self.positions.len();
        if self.colours.len() != n || self.labels.len() != n || self.confidences.len() != n {
            return Err(Error::Invalid(format!(
                "{}: {} positions but {} colours, {} labels, {} confidences",
                path.display(),
                n,
                self.colours.len(),
                self.labels.len(),
                self.confidences.len()
            )));
        }
        if let Some(i) = self.positions.iter().position(|p| p.iter().any(|v| !v.is_finite())) {
            return Err(Error::Invalid(format!("{}: vertex {i} has a non-finite position", path.display())));
        }
        Ok(())
    }
}

const VERTEX_PROPERTIES: &str = "property float x\nproperty float y\nproperty float z\n\
property uchar red\nproperty uchar green\nproperty uchar blue\nproperty uchar label\nproperty float confidence\n";

fn write_header(w: &mut impl Write, vertices: usize, faces: Option<usize>) -> std::io::Result<()> {
    write!(w, "ply\nformat binary_little_endian 1.0\ncomment matfusion: label = MINC class index, 255 = unknown\n")?;
    write!(w, "element vertex {vertices}\n{VERTEX_PROPERTIES}")?;
    if let Some(f) = faces {
        write!(w, "element face {f}\nproperty list uchar int vertex_indices\n")?;
    }
    writeln!(w, "end_header")
}

fn write_vertices(w: &mut impl Write, points: &LabelledPoints) -> std::io::Result<()> {
    for i in 0..points.len() {
        for v in points.positions[i] {
            w.write_all(&v.to_le_bytes())?;
        }
        w.write_all(&points.colours[i])?;
        w.write_all(&[points.labels[i]])?;
        w.write_all(&points.confidences[i].to_le_bytes())?;
    }
    Ok(())
}

/// Writes a point cloud, atomically.
pub fn write_point_cloud(path: &Path, points: &LabelledPoints) -> Result<()> {
    points.validate(path)?;
    write_atomic(path, |w| {
        write_header(w, points.len(), None)?;
        write_vertices(w, points)
    })
}

/// Writes a triangle mesh (vertex indices into `vertices`), atomically.
pub fn write_mesh(path: &Path, vertices: &LabelledPoints, triangles: &[[u32; 3]]) -> Result<()> {
    vertices.validate(path)?;
    if let Some(t) = triangles.iter().position(|t| t.iter().any(|&i| i as usize >= vertices.len())) {
        return Err(Error::Invalid(format!(
            "{}: triangle {t} refers to a vertex beyond the {} vertices",
            path.display(),
            vertices.len()
        )));
    }
    write_atomic(path, |w| {
        write_header(w, vertices.len(), Some(triangles.len()))?;
        write_vertices(w, vertices)?;
        for t in triangles {
            w.write_all(&[3u8])?;
            for &i in t {
                w.write_all(&(i as i32).to_le_bytes())?;
            }
        }
        Ok(())
    })
}
