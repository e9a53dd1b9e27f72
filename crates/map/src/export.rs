//! What the map writes for users: the labelled surface point cloud, the labelled mesh, the legend, and the area
//! of each material.

use std::path::Path;

use matfusion_core::material::label_colour;
use matfusion_core::material::NUM_MATERIALS;
use matfusion_core::{Error, Material, Result, UNKNOWN_LABEL};
use matfusion_io::ply::{write_mesh, write_point_cloud, LabelledPoints};

use crate::glyphs::{draw_text, ADVANCE, GLYPH_HEIGHT};
use crate::grid::{voxel_of, VoxelGrid, BLOCK_VOXELS};
use crate::mesh::Mesh;
use crate::sampler::Sampler;

/// How mesh vertices are coloured in the PLY's `red green blue`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MeshColouring {
    /// The fused camera colour.
    Appearance,
    /// The material's palette colour (black where unknown).
    Material,
}

/// One point per surface voxel (|distance| ≤ half a voxel), moved onto the zero level set along the distance
/// gradient, with colour, label and confidence.
pub fn surface_points(grid: &VoxelGrid, voxel_size: f32, truncation: f32) -> LabelledPoints {
    let sampler = Sampler::new(grid);
    let half = 0.5 * voxel_size / truncation;
    let mut points = LabelledPoints::default();
    for (b, block) in grid.iter() {
        for i in 0..BLOCK_VOXELS {
            let Some(sdf) = block.sdf(i) else { continue };
            if sdf.abs() > half {
                continue;
            }
            let v = voxel_of(b, i);
            // Central differences; one-sided where a neighbour is unobserved.
            let gradient: [f32; 3] = std::array::from_fn(|k| {
                let mut plus = v;
                let mut minus = v;
                plus[k] += 1;
                minus[k] -= 1;
                match (sampler.sdf(plus), sampler.sdf(minus)) {
                    (Some(p), Some(m)) => 0.5 * (p - m),
                    (Some(p), None) => p - sdf,
                    (None, Some(m)) => sdf - m,
                    (None, None) => 0.0,
                }
            });
            let norm2: f32 = gradient.iter().map(|g| g * g).sum();
            let g = v.map(|c| c as f32);
            // Distance in voxel units is sdf × truncation / voxel_size along the unit gradient.
            let shift = if norm2 > 1e-12 { sdf / norm2 } else { 0.0 };
            let on_surface: [f32; 3] = std::array::from_fn(|k| g[k] - shift * gradient[k]);
            let (label, confidence) = sampler.label_near(on_surface).unwrap_or((UNKNOWN_LABEL, 0.0));
            points.push(on_surface.map(|c| (c + 0.5) * voxel_size), block.colour[i], label, confidence);
        }
    }
    points
}

/// Writes the surface points as PLY.
pub fn write_points(path: &Path, points: &LabelledPoints) -> Result<()> {
    write_point_cloud(path, points)
}

/// Writes the mesh as PLY, coloured by `colouring`.
pub fn write_labelled_mesh(path: &Path, mesh: &Mesh, colouring: MeshColouring) -> Result<()> {
    let vertices = match colouring {
        MeshColouring::Appearance => mesh.vertices.clone(),
        MeshColouring::Material => LabelledPoints {
            colours: mesh.vertices.labels.iter().map(|&l| label_colour(l)).collect(),
            ..mesh.vertices.clone()
        },
    };
    write_mesh(path, &vertices, &mesh.triangles)
}

/// Surface area per material, m², index 23 = unknown: each triangle's area is shared equally by its three
/// vertices' labels, so the areas sum to the mesh's area.
pub fn material_areas(mesh: &Mesh) -> [f64; NUM_MATERIALS + 1] {
    let mut areas = [0.0; NUM_MATERIALS + 1];
    for (t, tri) in mesh.triangles.iter().enumerate() {
        let third = mesh.triangle_area(t) / 3.0;
        for &v in tri {
            areas[(mesh.vertices.labels[v as usize] as usize).min(NUM_MATERIALS)] += third;
        }
    }
    areas
}

/// Writes `material,label,area_m2,fraction` rows (every class, then `unknown`).
pub fn write_areas_csv(path: &Path, areas: &[f64; NUM_MATERIALS + 1]) -> Result<()> {
    let total: f64 = areas.iter().sum();
    let mut text = String::from("material,label,area_m2,fraction\n");
    for (k, area) in areas.iter().enumerate() {
        let (name, label) = match Material::from_label(k as u8) {
            Some(m) => (m.minc_name().to_string(), k as u8),
            None => ("unknown".to_string(), UNKNOWN_LABEL),
        };
        let fraction = if total > 0.0 { area / total } else { 0.0 };
        text.push_str(&format!("{name},{label},{area:.6},{fraction:.6}\n"));
    }
    matfusion_io::atomic::write_atomic(path, |w| std::io::Write::write_all(w, text.as_bytes()))
}

/// The legend: a swatch and the name of every material, one per row, as a PNG.
pub fn write_legend_png(path: &Path) -> Result<()> {
    let scale = 2;
    let row = GLYPH_HEIGHT * scale + 8;
    let width = 24 + 16 * ADVANCE * scale;
    let height = row * NUM_MATERIALS as u32 + 8;
    let mut rgb = vec![255u8; (width * height * 3) as usize];
    for (k, material) in Material::ALL.iter().enumerate() {
        let top = 4 + k as u32 * row;
        let colour = material.colour();
        for y in top..top + row - 4 {
            for x in 4..20 {
                let i = ((y * width + x) * 3) as usize;
                rgb[i..i + 3].copy_from_slice(&colour);
            }
        }
        draw_text(&mut rgb, width, 26, top + 2, scale, material.display_name(), [0, 0, 0]);
    }
    let image =
        image::RgbImage::from_raw(width, height, rgb).ok_or_else(|| Error::Invalid("legend: buffer size".into()))?;
    matfusion_io::atomic::write_atomic(path, |w| {
        image.write_to(w, image::ImageFormat::Png).map_err(std::io::Error::other)
    })
}

/// What [`write_map_folder`] wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct MapFolderSummary {
    /// Surface points in `map.ply`.
    pub points: usize,
    /// Triangles in the meshes.
    pub triangles: usize,
    /// Mesh area, m².
    pub surface_area_m2: f64,
    /// Area per material (index 23 = unknown), m².
    pub material_areas_m2: [f64; NUM_MATERIALS + 1],
}

/// Writes a map's user outputs into `dir`: `map.mfmap`, `map.ply` (surface points), `mesh.ply` (appearance colours),
/// `mesh_materials.ply` (material colours), `materials.csv`, `legend.png`.
pub fn write_map_folder(dir: &Path, map: &crate::SemanticMap) -> Result<MapFolderSummary> {
    let mesh = map.mesh();
    let points = surface_points(map.grid(), map.config().voxel_size, map.config().truncation());
    let areas = material_areas(&mesh);
    crate::store::write_map(&dir.join("map.mfmap"), map)?;
    write_points(&dir.join("map.ply"), &points)?;
    write_labelled_mesh(&dir.join("mesh.ply"), &mesh, MeshColouring::Appearance)?;
    write_labelled_mesh(&dir.join("mesh_materials.ply"), &mesh, MeshColouring::Material)?;
    write_areas_csv(&dir.join("materials.csv"), &areas)?;
    write_legend_png(&dir.join("legend.png"))?;
    Ok(MapFolderSummary {
        points: points.len(),
        triangles: mesh.triangles.len(),
        surface_area_m2: mesh.area(),
        material_areas_m2: areas,
    })
}

/// One keyframe as `keyframes.txt` lists it: frame index, timestamp and, when it was labelled, its single-frame
/// prediction (argmax labels), which `eval-map` scores beside the map.
#[derive(Debug, Clone)]
pub struct KeyframeRecord {
    /// Frame index in the dataset.
    pub index: usize,
    /// Timestamp, seconds.
    pub timestamp: f64,
    /// Predicted labels, when the keyframe was segmented.
    pub prediction: Option<matfusion_core::Image<u8>>,
}

/// Writes `keyframes.txt` (`index timestamp file`, `-` for an unlabelled keyframe) and `predictions/NNNNNN.png`.
pub fn write_keyframes(dir: &Path, keyframes: &[KeyframeRecord]) -> Result<()> {
    let predictions = dir.join("predictions");
    std::fs::create_dir_all(&predictions).map_err(|e| Error::io(&predictions, e))?;
    let mut list =
        String::from("# keyframe frame index, timestamp, predicted labels (u8 class, 255 = unknown; - = none)\n");
    for k in keyframes {
        let name = match &k.prediction {
            Some(labels) => {
                let name = format!("predictions/{:06}.png", k.index);
                matfusion_io::labels::write_label_png(&dir.join(&name), labels)?;
                name
            }
            None => "-".to_string(),
        };
        list.push_str(&format!("{} {:.6} {name}\n", k.index, k.timestamp));
    }
    matfusion_io::atomic::write_atomic(&dir.join("keyframes.txt"), |w| std::io::Write::write_all(w, list.as_bytes()))
}
