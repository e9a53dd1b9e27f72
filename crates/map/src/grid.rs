//! Voxel hashing (Nießner et al. 2013): blocks of 8³ voxels, allocated only where a surface was observed, found
//! through a hash map keyed by block coordinates.

use std::collections::HashMap;
use std::hash::{BuildHasherDefault, Hasher};

use crate::semantics::BlockSemantics;

/// Voxels along a block edge.
pub const BLOCK_SIDE: i32 = 8;
/// Voxels in a block.
pub const BLOCK_VOXELS: usize = 512;
/// Fixed-point unit of the stored weight: a weight of 1 is stored as 256 (`u16` holds up to 255.99).
pub const WEIGHT_ONE: f32 = 256.0;
/// Fixed-point scale of the stored normalised signed distance (±1 ↔ ±32767).
pub const TSDF_ONE: f32 = 32767.0;

/// Integer coordinates of a block (voxel coordinates divided by [`BLOCK_SIDE`], rounded down).
pub type BlockCoord = [i32; 3];
/// Integer coordinates of a voxel: the voxel spans `[v, v + 1) × voxel_size` on each axis.
pub type VoxelCoord = [i32; 3];

/// One block. Geometry is 7 bytes per voxel (Open3D stores 20): the truncated signed distance as i16 normalised by
/// the truncation distance, the weight as u16 fixed point, colour as 8-bit RGB.
#[derive(Debug, Clone)]
pub struct Block {
    /// Normalised TSDF × [`TSDF_ONE`], voxel index `x + 8 (y + 8 z)`.
    pub tsdf: [i16; BLOCK_VOXELS],
    /// Accumulated weight × [`WEIGHT_ONE`]; 0 = never observed.
    pub weight: [u16; BLOCK_VOXELS],
    /// Weighted mean colour.
    pub colour: [[u8; 3]; BLOCK_VOXELS],
    /// Class distributions of the voxels that received material observations.
    pub semantics: Option<Box<BlockSemantics>>,
}

impl Default for Block {
    fn default() -> Self {
        Block {
            tsdf: [TSDF_ONE as i16; BLOCK_VOXELS],
            weight: [0; BLOCK_VOXELS],
            colour: [[0; 3]; BLOCK_VOXELS],
            semantics: None,
        }
    }
}

impl Block {
    /// Signed distance of voxel `i` in units of the truncation distance, when observed.
    #[inline]
    pub fn sdf(&self, i: usize) -> Option<f32> {
        (self.weight[i] > 0).then(|| self.tsdf[i] as f32 / TSDF_ONE)
    }

    /// Bytes of geometry and semantics held by this block (for memory figures).
    pub fn heap_bytes(&self) -> usize {
        std::mem::size_of::<Block>() + self.semantics.as_ref().map_or(0, |s| s.heap_bytes())
    }
}

/// Index of voxel (`x`, `y`, `z`) inside its block.
#[inline]
pub fn local_index(x: i32, y: i32, z: i32) -> usize {
    (x + BLOCK_SIDE * (y + BLOCK_SIDE * z)) as usize
}

/// Local coordinates of voxel index `i`.
#[inline]
pub fn local_coords(i: usize) -> [i32; 3] {
    let i = i as i32;
    [i % BLOCK_SIDE, (i / BLOCK_SIDE) % BLOCK_SIDE, i / (BLOCK_SIDE * BLOCK_SIDE)]
}

/// The block holding voxel `v` and the voxel's index in it.
#[inline]
pub fn split_voxel(v: VoxelCoord) -> (BlockCoord, usize) {
    let b = v.map(|c| c.div_euclid(BLOCK_SIDE));
    let l = v.map(|c| c.rem_euclid(BLOCK_SIDE));
    (b, local_index(l[0], l[1], l[2]))
}

/// Voxel coordinates of local voxel `i` in block `b`.
#[inline]
pub fn voxel_of(b: BlockCoord, i: usize) -> VoxelCoord {
    let l = local_coords(i);
    [b[0] * BLOCK_SIDE + l[0], b[1] * BLOCK_SIDE + l[1], b[2] * BLOCK_SIDE + l[2]]
}

/// FxHash-style hasher: block coordinates are small integers, and SipHash would dominate allocation.
#[derive(Default, Clone, Copy)]
pub struct CoordHasher(u64);

impl Hasher for CoordHasher {
    fn finish(&self) -> u64 {
        self.0
    }
    fn write(&mut self, bytes: &[u8]) {
        // Integer arrays hash as their raw bytes: take them four at a time.
        let mut chunks = bytes.chunks_exact(4);
        for c in &mut chunks {
            self.write_u64(u32::from_le_bytes([c[0], c[1], c[2], c[3]]) as u64);
        }
        for &b in chunks.remainder() {
            self.write_u64(b as u64);
        }
    }
    fn write_i32(&mut self, v: i32) {
        self.write_u64(v as u32 as u64);
    }
    fn write_u64(&mut self, v: u64) {
        self.0 = (self.0.rotate_left(5) ^ v).wrapping_mul(0x51_7c_c1_b7_27_22_0a_95);
    }
    fn write_usize(&mut self, v: usize) {
        self.write_u64(v as u64);
    }
}

/// Hash map keyed by coordinates, with [`CoordHasher`].
pub type CoordMap<K, V> = HashMap<K, V, BuildHasherDefault<CoordHasher>>;

/// The blocks of a map: an arena (so integration can update disjoint blocks in parallel) and the hash index. Blocks
/// are boxed so that growing the arena moves pointers, not the map (a doubling copy of a 40 MB arena stalled
/// integration for tens of milliseconds).
#[derive(Debug, Clone, Default)]
pub struct VoxelGrid {
    // Boxed on purpose (see above): clippy's vec_box assumes small elements.
    #[allow(clippy::vec_box)]
    blocks: Vec<Box<Block>>,
    coords: Vec<BlockCoord>,
    index: CoordMap<BlockCoord, u32>,
}

impl VoxelGrid {
    /// Number of allocated blocks.
    pub fn len(&self) -> usize {
        self.blocks.len()
    }

    /// Whether no block is allocated.
    pub fn is_empty(&self) -> bool {
        self.blocks.is_empty()
    }

    /// Arena index of block `b`, allocating it when absent.
    pub fn get_or_insert(&mut self, b: BlockCoord) -> u32 {
        if let Some(&i) = self.index.get(&b) {
            return i;
        }
        let i = self.blocks.len() as u32;
        self.blocks.push(Box::default());
        self.coords.push(b);
        self.index.insert(b, i);
        i
    }

    /// Arena index of block `b`.
    #[inline]
    pub fn find(&self, b: &BlockCoord) -> Option<u32> {
        self.index.get(b).copied()
    }

    /// Block `b`.
    #[inline]
    pub fn block(&self, b: &BlockCoord) -> Option<&Block> {
        self.find(b).map(|i| &*self.blocks[i as usize])
    }

    /// The block at arena index `i`.
    #[inline]
    pub fn at(&self, i: u32) -> &Block {
        &self.blocks[i as usize]
    }

    /// Coordinates of the block at arena index `i`.
    #[inline]
    pub fn coord(&self, i: u32) -> BlockCoord {
        self.coords[i as usize]
    }

    /// All blocks with their coordinates.
    pub fn iter(&self) -> impl Iterator<Item = (BlockCoord, &Block)> + '_ {
        self.coords.iter().copied().zip(self.blocks.iter().map(|b| &**b))
    }

    /// The arena, mutable, with coordinates (for parallel updates of disjoint blocks).
    pub fn arena_mut(&mut self) -> (&mut [Box<Block>], &[BlockCoord]) {
        (&mut self.blocks, &self.coords)
    }

    /// Voxel `v`'s normalised signed distance, when observed.
    #[inline]
    pub fn sdf(&self, v: VoxelCoord) -> Option<f32> {
        let (b, i) = split_voxel(v);
        self.block(&b).and_then(|block| block.sdf(i))
    }

    /// Bytes held by blocks and index (for memory figures).
    pub fn heap_bytes(&self) -> usize {
        let blocks: usize = self.blocks.iter().map(|b| b.heap_bytes()).sum::<usize>() + self.blocks.capacity() * 8;
        let index = self.index.capacity() * (std::mem::size_of::<(BlockCoord, u32)>() + 1);
        blocks + self.coords.capacity() * std::mem::size_of::<BlockCoord>() + index
    }

    /// Adds a block read from a file; `false` when `b` is already present.
    pub(crate) fn insert_block(&mut self, b: BlockCoord, block: Block) -> bool {
        if self.index.contains_key(&b) {
            return false;
        }
        self.index.insert(b, self.blocks.len() as u32);
        self.blocks.push(Box::new(block));
        self.coords.push(b);
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn voxel_block_round_trip() {
        for v in [[0, 0, 0], [-1, -8, -9], [7, 8, 15], [-100, 33, 2]] {
            let (b, i) = split_voxel(v);
            assert_eq!(voxel_of(b, i), v);
        }
        assert_eq!(split_voxel([-1, 0, 0]).0, [-1, 0, 0]);
    }
}
