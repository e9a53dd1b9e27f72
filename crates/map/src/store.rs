//! The map's own file format (`map.mfmap`): everything needed to ray-cast, mesh or evaluate the map later.
//!
//! Little-endian: magic `MFMAP\0v1`, the effective config as TOML (u32 length + bytes), classes (u32), blocks
//! (u64), then per block its coordinates (3 × i32), TSDF (512 × i16), weights (512 × u16), colours (512 × 3 u8),
//! the number of voxels with a distribution (u32) and, for each, voxel index (u16), observations (u16) and
//! `classes` log-likelihoods (f32).

use std::io::{Read, Write};
use std::path::Path;

use matfusion_core::{Error, Result};

use crate::config::MapConfig;
use crate::grid::{Block, VoxelGrid, BLOCK_VOXELS};
use crate::map::SemanticMap;
use crate::semantics::BlockSemantics;

const MAGIC: &[u8; 8] = b"MFMAP\0v1";

/// Writes the map (keyframe images are not stored), atomically.
pub fn write_map(path: &Path, map: &SemanticMap) -> Result<()> {
    let config = toml::to_string(map.config()).map_err(|e| Error::Invalid(format!("map config: {e}")))?;
    let classes = map.classes();
    matfusion_io::atomic::write_atomic(path, |w| {
        w.write_all(MAGIC)?;
        w.write_all(&(config.len() as u32).to_le_bytes())?;
        w.write_all(config.as_bytes())?;
        w.write_all(&(classes as u32).to_le_bytes())?;
        w.write_all(&(map.grid().len() as u64).to_le_bytes())?;
        for (b, block) in map.grid().iter() {
            for c in b {
                w.write_all(&c.to_le_bytes())?;
            }
            for t in block.tsdf {
                w.write_all(&t.to_le_bytes())?;
            }
            for t in block.weight {
                w.write_all(&t.to_le_bytes())?;
            }
            for c in block.colour {
                w.write_all(&c)?;
            }
            let slots: Vec<_> = block.semantics.as_ref().map_or(Vec::new(), |s| s.raw_slots().collect());
            w.write_all(&(slots.len() as u32).to_le_bytes())?;
            for (voxel, observations, values) in slots {
                w.write_all(&voxel.to_le_bytes())?;
                w.write_all(&observations.to_le_bytes())?;
                for v in values {
                    w.write_all(&v.to_le_bytes())?;
                }
            }
        }
        Ok(())
    })
}

/// A reader that names the file and what it was reading when the data ends early.
struct Reader<'a, R> {
    inner: R,
    path: &'a Path,
}

impl<R: Read> Reader<'_, R> {
    fn bytes<const N: usize>(&mut self, what: &str) -> Result<[u8; N]> {
        let mut buf = [0u8; N];
        self.inner.read_exact(&mut buf).map_err(|e| Error::format(self.path, format!("truncated at {what}: {e}")))?;
        Ok(buf)
    }
    fn u16(&mut self, what: &str) -> Result<u16> {
        Ok(u16::from_le_bytes(self.bytes(what)?))
    }
    fn u32(&mut self, what: &str) -> Result<u32> {
        Ok(u32::from_le_bytes(self.bytes(what)?))
    }
    fn vec(&mut self, n: usize, what: &str) -> Result<Vec<u8>> {
        let mut buf = vec![0u8; n];
        self.inner.read_exact(&mut buf).map_err(|e| Error::format(self.path, format!("truncated at {what}: {e}")))?;
        Ok(buf)
    }
}

/// Reads a map written by [`write_map`]; every inconsistency is an error naming the file.
pub fn read_map(path: &Path) -> Result<SemanticMap> {
    let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let mut r = Reader { inner: std::io::BufReader::new(file), path };
    if &r.bytes::<8>("magic")? != MAGIC {
        return Err(Error::format(path, "not a matfusion map (bad magic)"));
    }
    let config_len = r.u32("config length")? as usize;
    if config_len > 1 << 20 {
        return Err(Error::format(path, format!("config of {config_len} bytes")));
    }
    let config_text =
        String::from_utf8(r.vec(config_len, "config")?).map_err(|_| Error::format(path, "config is not UTF-8"))?;
    let config: MapConfig =
        toml::from_str(&config_text).map_err(|e| Error::format(path, format!("config: {}", e.message())))?;
    config.validate().map_err(|e| Error::format(path, e.to_string()))?;
    let classes = r.u32("classes")? as usize;
    if classes == 0 || classes > 255 {
        return Err(Error::format(path, format!("{classes} classes")));
    }
    let blocks = u64::from_le_bytes(r.bytes("block count")?);
    let mut grid = VoxelGrid::default();
    for n in 0..blocks {
        let what = format!("block {n}");
        let mut coord = [0i32; 3];
        for c in coord.iter_mut() {
            *c = i32::from_le_bytes(r.bytes(&what)?);
        }
        let mut block = Block::default();
        let raw = r.vec(BLOCK_VOXELS * 7, &what)?;
        for i in 0..BLOCK_VOXELS {
            block.tsdf[i] = i16::from_le_bytes([raw[2 * i], raw[2 * i + 1]]);
            let o = BLOCK_VOXELS * 2;
            block.weight[i] = u16::from_le_bytes([raw[o + 2 * i], raw[o + 2 * i + 1]]);
            let o = BLOCK_VOXELS * 4;
            block.colour[i] = [raw[o + 3 * i], raw[o + 3 * i + 1], raw[o + 3 * i + 2]];
        }
        let slots = r.u32(&what)? as usize;
        if slots > BLOCK_VOXELS {
            return Err(Error::format(path, format!("{what}: {slots} distributions in a block of {BLOCK_VOXELS}")));
        }
        if slots > 0 {
            let mut semantics = BlockSemantics::new(classes, config.fusion.storage);
            let mut values = vec![0.0f32; classes];
            for _ in 0..slots {
                let voxel = r.u16(&what)? as usize;
                let observations = r.u16(&what)?;
                for v in values.iter_mut() {
                    *v = f32::from_le_bytes(r.bytes(&what)?);
                }
                if voxel >= BLOCK_VOXELS || semantics.has_slot(voxel) || values.iter().any(|v| !v.is_finite()) {
                    return Err(Error::format(path, format!("{what}: bad distribution of voxel {voxel}")));
                }
                semantics.restore_slot(voxel, observations, &values);
            }
            block.semantics = Some(Box::new(semantics));
        }
        if !grid.insert_block(coord, block) {
            return Err(Error::format(path, format!("{what}: block {coord:?} appears twice")));
        }
    }
    let mut rest = [0u8; 1];
    if r.inner.read(&mut rest).map_err(|e| Error::io(path, e))? != 0 {
        return Err(Error::format(path, "data after the last block"));
    }
    Ok(SemanticMap::from_parts(config, classes, grid))
}
