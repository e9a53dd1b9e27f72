//! GIMP pattern files (`.pat`): a big-endian header (header size, version 1, width, height, bytes per pixel,
//! magic `GPAT`), a NUL-terminated name, then raw pixels (1 = gray, 2 = gray + alpha, 3 = RGB, 4 = RGBA).

use std::path::Path;

use matfusion_core::{Error, Result};

/// A decoded pattern as 8-bit RGB.
#[derive(Debug, Clone, PartialEq)]
pub struct Pattern {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// RGB values, row-major.
    pub rgb: Vec<u8>,
    /// The name stored in the file.
    pub name: String,
}

/// Decodes the bytes of a `.pat` file; `path` names it in errors.
pub fn decode_pattern(bytes: &[u8], path: &Path) -> Result<Pattern> {
    let word = |i: usize| -> Result<u32> {
        bytes
            .get(i * 4..i * 4 + 4)
            .map(|b| u32::from_be_bytes([b[0], b[1], b[2], b[3]]))
            .ok_or_else(|| Error::format(path, "truncated GIMP pattern header"))
    };
    let (header_size, version, width, height, depth) = (word(0)?, word(1)?, word(2)?, word(3)?, word(4)?);
    if bytes.get(20..24) != Some(b"GPAT") || version != 1 {
        return Err(Error::format(path, "not a GIMP pattern (magic GPAT, version 1)"));
    }
    if !(1..=4).contains(&depth) || width == 0 || height == 0 || width > 8192 || height > 8192 {
        return Err(Error::format(path, format!("unsupported pattern {width}x{height}x{depth}")));
    }
    let header_size = header_size as usize;
    let name_bytes = bytes.get(24..header_size).ok_or_else(|| Error::format(path, "truncated pattern name"))?;
    let name = String::from_utf8_lossy(name_bytes.split(|&b| b == 0).next().unwrap_or_default()).into_owned();
    let (w, h, d) = (width as usize, height as usize, depth as usize);
    let pixels = bytes
        .get(header_size..header_size + w * h * d)
        .ok_or_else(|| Error::format(path, format!("truncated pixel data: expected {} bytes", w * h * d)))?;
    let rgb = pixels
        .chunks_exact(d)
        .flat_map(|p| match d {
            1 | 2 => [p[0], p[0], p[0]],
            _ => [p[0], p[1], p[2]],
        })
        .collect();
    Ok(Pattern { width: w, height: h, rgb, name })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn encode(width: u32, height: u32, depth: u32, name: &str, pixels: &[u8]) -> Vec<u8> {
        let header = 24 + name.len() as u32 + 1;
        let mut bytes = Vec::new();
        for v in [header, 1, width, height, depth] {
            bytes.extend_from_slice(&v.to_be_bytes());
        }
        bytes.extend_from_slice(b"GPAT");
        bytes.extend_from_slice(name.as_bytes());
        bytes.push(0);
        bytes.extend_from_slice(pixels);
        bytes
    }

    #[test]
    fn decodes_rgb_and_gray_and_rejects_truncation() {
        let p = Path::new("x.pat");
        let rgb = decode_pattern(&encode(2, 1, 3, "Wood", &[1, 2, 3, 4, 5, 6]), p).unwrap();
        assert_eq!((rgb.width, rgb.height, rgb.name.as_str()), (2, 1, "Wood"));
        assert_eq!(rgb.rgb, vec![1, 2, 3, 4, 5, 6]);
        let gray = decode_pattern(&encode(1, 2, 2, "g", &[9, 255, 7, 255]), p).unwrap();
        assert_eq!(gray.rgb, vec![9, 9, 9, 7, 7, 7]);
        let short = encode(2, 2, 3, "s", &[0; 5]);
        assert!(decode_pattern(&short, p).unwrap_err().to_string().contains("x.pat"));
        assert!(decode_pattern(b"junk", p).is_err());
    }
}
