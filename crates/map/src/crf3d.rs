//! A dense CRF over the map's labelled voxels (as SemanticFusion and PanopticFusion regularise their maps): unaries
//! are the fused distributions, pairwise terms a smoothness kernel over position and an appearance kernel over
//! position and colour, filtered on the permutohedral lattice of `matfusion-crf`.

use serde::{Deserialize, Serialize};

use matfusion_core::{Error, Result};
use matfusion_crf::{ClassMatrix, DenseCrf, Kernel, Normalization, PairwiseTerm};

use crate::grid::{voxel_of, VoxelGrid};
use crate::map::SemanticMap;

/// Parameters of the map CRF.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MapCrfConfig {
    /// Mean-field iterations.
    pub iterations: usize,
    /// Smoothness kernel θ, metres.
    pub smooth_sigma_m: f32,
    /// Smoothness kernel weight.
    pub smooth_weight: f32,
    /// Appearance kernel position θ, metres.
    pub appearance_sigma_m: f32,
    /// Appearance kernel colour θ, 8-bit units.
    pub appearance_sigma_rgb: f32,
    /// Appearance kernel weight.
    pub appearance_weight: f32,
}

impl Default for MapCrfConfig {
    fn default() -> Self {
        MapCrfConfig {
            iterations: 5,
            smooth_sigma_m: 0.02,
            smooth_weight: 3.0,
            appearance_sigma_m: 0.10,
            appearance_sigma_rgb: 13.0,
            appearance_weight: 5.0,
        }
    }
}

/// Voxels with a distribution, in grid order: (block index, voxel index).
fn labelled_voxels(grid: &VoxelGrid) -> Vec<(u32, usize)> {
    let mut out = Vec::new();
    for (n, (_, block)) in grid.iter().enumerate() {
        if let Some(s) = &block.semantics {
            out.extend(s.voxels().map(|i| (n as u32, i)));
        }
    }
    out
}

/// Runs mean-field inference over all labelled voxels and replaces each voxel's distribution by its marginal.
/// A final step before export: later fusion would treat the marginals as evidence. Returns the number of voxels.
pub fn regularise(map: &mut SemanticMap, config: &MapCrfConfig) -> Result<usize> {
    let sigmas = [config.smooth_sigma_m, config.appearance_sigma_m, config.appearance_sigma_rgb];
    if sigmas.iter().any(|s| !(s.is_finite() && *s > 0.0)) || config.iterations == 0 {
        return Err(Error::Invalid("map crf: standard deviations must be positive and iterations ≥ 1".into()));
    }
    let classes = map.classes();
    let voxel_size = map.config().voxel_size;
    let voxels = labelled_voxels(map.grid());
    if voxels.len() < 2 {
        return Ok(voxels.len());
    }
    let mut smooth = Vec::with_capacity(voxels.len() * 3);
    let mut appearance = Vec::with_capacity(voxels.len() * 6);
    let mut unary = Vec::with_capacity(voxels.len() * classes);
    for &(b, i) in &voxels {
        let grid = map.grid();
        let block = grid.at(b);
        let v = voxel_of(grid.coord(b), i);
        let p = v.map(|c| (c as f32 + 0.5) * voxel_size);
        smooth.extend(p.map(|c| c / config.smooth_sigma_m));
        appearance.extend(p.map(|c| c / config.appearance_sigma_m));
        appearance.extend(block.colour[i].map(|c| c as f32 / config.appearance_sigma_rgb));
        // Invariant: `labelled_voxels` lists only voxels with a distribution.
        let logs = block.semantics.as_ref().and_then(|s| s.log_probabilities(i)).unwrap_or_else(|| vec![0.0; classes]);
        unary.extend(logs.iter().map(|&l| -l));
    }
    let crf_error = |e: matfusion_crf::CrfError| Error::Invalid(format!("map crf: {e}"));
    let terms = vec![
        PairwiseTerm {
            kernel: Kernel::new(&smooth, 3, Normalization::Symmetric, true).map_err(crf_error)?,
            weight: ClassMatrix::scaled_identity(classes, config.smooth_weight as f64),
        },
        PairwiseTerm {
            kernel: Kernel::new(&appearance, 6, Normalization::Symmetric, true).map_err(crf_error)?,
            weight: ClassMatrix::scaled_identity(classes, config.appearance_weight as f64),
        },
    ];
    let crf = DenseCrf::new(classes, terms, ClassMatrix::potts(classes, 1.0)).map_err(crf_error)?;
    let q = crf.marginals(&unary, config.iterations).map_err(crf_error)?;
    let (blocks, _) = map.grid_mut().arena_mut();
    for (n, &(b, i)) in voxels.iter().enumerate() {
        let logs: Vec<f32> = q[n * classes..(n + 1) * classes].iter().map(|&p| p.max(1e-12).ln()).collect();
        if let Some(s) = blocks[b as usize].semantics.as_mut() {
            s.set_log_probabilities(i, &logs);
        }
    }
    Ok(voxels.len())
}
