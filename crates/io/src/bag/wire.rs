//! The two serialisations of ROS messages: ROS 1's (packed little-endian, strings prefixed by their length) and
//! ROS 2's CDR (little-endian after a 4-byte encapsulation header, primitives aligned to their size, strings
//! NUL-terminated). One reader and one writer cover both, so each message type is written down once.
//!
//! We decode the three message types we need by hand instead of through serde (`cdr-encoding`): the image payload
//! stays a borrowed slice (serde would decode `uint8[]` element by element), and ROS 1 needs the same code anyway.

/// Which serialisation a container uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Wire {
    /// ROS 1 (`.bag`).
    Ros1,
    /// ROS 2 CDR, little-endian (MCAP `cdr` message encoding).
    Cdr,
}

/// CDR encapsulation identifier for little-endian plain CDR.
const CDR_LE: [u8; 4] = [0, 1, 0, 0];
/// Bytes before the first field of a CDR message; alignment is counted from after them.
const CDR_HEADER_LEN: usize = 4;

/// Reads fields in order; every read fails with a message naming the byte offset instead of panicking.
pub(crate) struct WireReader<'a> {
    data: &'a [u8],
    pos: usize,
    wire: Wire,
}

impl<'a> WireReader<'a> {
    pub(crate) fn new(data: &'a [u8], wire: Wire) -> Result<Self, String> {
        let pos = match wire {
            Wire::Ros1 => 0,
            Wire::Cdr => {
                let header = data.get(..CDR_HEADER_LEN).ok_or("message shorter than its CDR header")?;
                match header[1] {
                    1 | 3 => CDR_HEADER_LEN,
                    0 | 2 => return Err("big-endian CDR is not supported".into()),
                    other => return Err(format!("unknown CDR encapsulation {other}")),
                }
            }
        };
        Ok(WireReader { data, pos, wire })
    }

    fn align(&mut self, size: usize) {
        if self.wire == Wire::Cdr {
            let offset = self.pos - CDR_HEADER_LEN;
            self.pos += (size - offset % size) % size;
        }
    }

    pub(crate) fn bytes(&mut self, n: usize) -> Result<&'a [u8], String> {
        let end = self.pos.checked_add(n).filter(|&e| e <= self.data.len()).ok_or_else(|| {
            format!("message truncated: {n} bytes wanted at offset {} of {}", self.pos, self.data.len())
        })?;
        let slice = &self.data[self.pos..end];
        self.pos = end;
        Ok(slice)
    }

    fn array<const N: usize>(&mut self) -> Result<[u8; N], String> {
        self.align(N);
        let mut out = [0; N];
        out.copy_from_slice(self.bytes(N)?);
        Ok(out)
    }

    pub(crate) fn u8(&mut self) -> Result<u8, String> {
        Ok(self.bytes(1)?[0])
    }

    pub(crate) fn u32(&mut self) -> Result<u32, String> {
        Ok(u32::from_le_bytes(self.array()?))
    }

    pub(crate) fn i32(&mut self) -> Result<i32, String> {
        Ok(i32::from_le_bytes(self.array()?))
    }

    pub(crate) fn f64(&mut self) -> Result<f64, String> {
        Ok(f64::from_le_bytes(self.array()?))
    }

    /// A length prefix, refused when it claims more elements of `element_size` bytes than remain.
    pub(crate) fn length(&mut self, element_size: usize) -> Result<usize, String> {
        let n = self.u32()? as usize;
        if n.saturating_mul(element_size) > self.data.len() - self.pos {
            return Err(format!("sequence of {n} elements at offset {} runs past the message end", self.pos));
        }
        Ok(n)
    }

    pub(crate) fn string(&mut self) -> Result<String, String> {
        let n = self.length(1)?;
        let mut raw = self.bytes(n)?;
        if self.wire == Wire::Cdr {
            // CDR counts the terminating NUL in the length.
            raw = raw.strip_suffix(&[0]).unwrap_or(raw);
        }
        String::from_utf8(raw.to_vec()).map_err(|_| "string is not UTF-8".to_string())
    }

    /// A `uint8[]` payload, borrowed.
    pub(crate) fn byte_sequence(&mut self) -> Result<&'a [u8], String> {
        let n = self.length(1)?;
        self.bytes(n)
    }

    pub(crate) fn f64_array<const N: usize>(&mut self) -> Result<[f64; N], String> {
        let mut out = [0.0; N];
        for v in &mut out {
            *v = self.f64()?;
        }
        Ok(out)
    }

    pub(crate) fn f64_sequence(&mut self) -> Result<Vec<f64>, String> {
        let n = self.length(8)?;
        (0..n).map(|_| self.f64()).collect()
    }

    pub(crate) fn wire(&self) -> Wire {
        self.wire
    }
}

/// Writes fields in order, with the same layout rules as [`WireReader`].
pub(crate) struct WireWriter {
    buf: Vec<u8>,
    wire: Wire,
}

impl WireWriter {
    pub(crate) fn new(wire: Wire) -> Self {
        let buf = match wire {
            Wire::Ros1 => Vec::new(),
            Wire::Cdr => CDR_LE.to_vec(),
        };
        WireWriter { buf, wire }
    }

    fn align(&mut self, size: usize) {
        if self.wire == Wire::Cdr {
            let offset = self.buf.len() - CDR_HEADER_LEN;
            self.buf.resize(self.buf.len() + (size - offset % size) % size, 0);
        }
    }

    pub(crate) fn u8(&mut self, v: u8) {
        self.buf.push(v);
    }

    pub(crate) fn u32(&mut self, v: u32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }

    pub(crate) fn i32(&mut self, v: i32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }

    pub(crate) fn f64(&mut self, v: f64) {
        self.align(8);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }

    fn length(&mut self, n: usize) {
        // Every message we write is far below 4 GiB (one image), so the length fits.
        self.u32(n as u32);
    }

    pub(crate) fn string(&mut self, s: &str) {
        match self.wire {
            Wire::Ros1 => {
                self.length(s.len());
                self.buf.extend_from_slice(s.as_bytes());
            }
            Wire::Cdr => {
                self.length(s.len() + 1);
                self.buf.extend_from_slice(s.as_bytes());
                self.buf.push(0);
            }
        }
    }

    pub(crate) fn byte_sequence(&mut self, bytes: &[u8]) {
        self.length(bytes.len());
        self.buf.extend_from_slice(bytes);
    }

    pub(crate) fn f64_array(&mut self, values: &[f64]) {
        for &v in values {
            self.f64(v);
        }
    }

    pub(crate) fn f64_sequence(&mut self, values: &[f64]) {
        self.length(values.len());
        self.f64_array(values);
    }

    pub(crate) fn wire(&self) -> Wire {
        self.wire
    }

    pub(crate) fn finish(self) -> Vec<u8> {
        self.buf
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cdr_aligns_from_after_the_encapsulation_header() {
        let mut w = WireWriter::new(Wire::Cdr);
        w.u8(7);
        w.f64(1.5);
        w.string("ab");
        let bytes = w.finish();
        // header 4, u8 at 4, padding to offset 8 (relative), f64 at 12..20, length at 20, "ab\0".
        assert_eq!(bytes.len(), 4 + 8 + 8 + 4 + 3);
        let mut r = WireReader::new(&bytes, Wire::Cdr).unwrap();
        assert_eq!(r.u8().unwrap(), 7);
        assert_eq!(r.f64().unwrap(), 1.5);
        assert_eq!(r.string().unwrap(), "ab");
        assert!(r.u8().is_err());
    }

    #[test]
    fn ros1_is_packed_and_lengths_are_checked() {
        let mut w = WireWriter::new(Wire::Ros1);
        w.u8(7);
        w.f64(1.5);
        w.string("ab");
        let bytes = w.finish();
        assert_eq!(bytes.len(), 1 + 8 + 4 + 2);
        let mut r = WireReader::new(&bytes, Wire::Ros1).unwrap();
        assert_eq!((r.u8().unwrap(), r.f64().unwrap(), r.string().unwrap()), (7, 1.5, "ab".to_string()));
        let mut lying = WireWriter::new(Wire::Ros1);
        lying.u32(1_000_000);
        let bytes = lying.finish();
        let err = WireReader::new(&bytes, Wire::Ros1).unwrap().byte_sequence().unwrap_err();
        assert!(err.contains("runs past"), "{err}");
    }
}
