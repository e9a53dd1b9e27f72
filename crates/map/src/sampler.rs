//! Point queries on the voxel grid with a one-block cache (ray casting and meshing query neighbouring voxels in
//! runs, so most lookups hit the block of the previous one).

use std::cell::Cell;

use crate::grid::{split_voxel, Block, BlockCoord, VoxelCoord, VoxelGrid};

/// Cached lookups; one per thread.
pub struct Sampler<'a> {
    grid: &'a VoxelGrid,
    last: Cell<(BlockCoord, Option<u32>)>,
}

impl<'a> Sampler<'a> {
    /// A sampler of `grid`.
    pub fn new(grid: &'a VoxelGrid) -> Self {
        Sampler { grid, last: Cell::new(([i32::MIN; 3], None)) }
    }

    /// The block of `b`, when allocated.
    #[inline]
    pub fn block(&self, b: BlockCoord) -> Option<&'a Block> {
        let (last, index) = self.last.get();
        let index = if last == b {
            index
        } else {
            let found = self.grid.find(&b);
            self.last.set((b, found));
            found
        };
        index.map(|i| self.grid.at(i))
    }

    /// Whether the block of voxel `v` is allocated.
    #[inline]
    pub fn allocated(&self, v: VoxelCoord) -> bool {
        self.block(split_voxel(v).0).is_some()
    }

    /// Normalised signed distance of voxel `v`, when observed.
    #[inline]
    pub fn sdf(&self, v: VoxelCoord) -> Option<f32> {
        let (b, i) = split_voxel(v);
        self.block(b).and_then(|block| block.sdf(i))
    }

    /// Block and index of voxel `v`, when its block is allocated.
    #[inline]
    pub fn voxel(&self, v: VoxelCoord) -> Option<(&'a Block, usize)> {
        let (b, i) = split_voxel(v);
        self.block(b).map(|block| (block, i))
    }

    /// Trilinear interpolation of the normalised signed distance at `g` in voxel-centre units (voxel `v`'s centre
    /// is at `g = v`); `None` unless all eight neighbours are observed.
    pub fn sdf_trilinear(&self, g: [f32; 3]) -> Option<f32> {
        let base = g.map(|c| c.floor());
        let f = [g[0] - base[0], g[1] - base[1], g[2] - base[2]];
        let b = base.map(|c| c as i32);
        let mut value = 0.0;
        for corner in 0..8 {
            let o = [corner & 1, (corner >> 1) & 1, (corner >> 2) & 1];
            let s = self.sdf([b[0] + o[0], b[1] + o[1], b[2] + o[2]])?;
            let weight = (0..3).map(|k| if o[k] == 1 { f[k] } else { 1.0 - f[k] }).product::<f32>();
            value += weight * s;
        }
        Some(value)
    }

    /// Most probable class and its probability at the observed voxel with a distribution nearest to `g`
    /// (voxel-centre units) among its 3×3×3 neighbourhood: the zero crossing lies between voxels, and only the
    /// voxel the back-projected points fell in holds the distribution.
    pub fn label_near(&self, g: [f32; 3]) -> Option<(u8, f32)> {
        let centre = g.map(|c| c.round() as i32);
        // The nearest voxel first, then its distribution's maximum: `best` costs an exponential per class, and
        // meshing asks this for every vertex.
        let mut nearest: Option<(f32, &Block, usize)> = None;
        for dz in -1..=1 {
            for dy in -1..=1 {
                for dx in -1..=1 {
                    let v = [centre[0] + dx, centre[1] + dy, centre[2] + dz];
                    let Some((block, i)) = self.voxel(v) else { continue };
                    if !block.semantics.as_ref().is_some_and(|s| s.has(i)) {
                        continue;
                    }
                    let d2 = (0..3).map(|k| (v[k] as f32 - g[k]).powi(2)).sum::<f32>();
                    if nearest.is_none_or(|(bd, _, _)| d2 < bd) {
                        nearest = Some((d2, block, i));
                    }
                }
            }
        }
        nearest.and_then(|(_, block, i)| block.semantics.as_ref()?.best(i))
    }

    /// Colour of the observed voxel nearest to `g`.
    pub fn colour_near(&self, g: [f32; 3]) -> Option<[u8; 3]> {
        let v = g.map(|c| c.round() as i32);
        self.voxel(v).filter(|(block, i)| block.weight[*i] > 0).map(|(block, i)| block.colour[i])
    }
}
