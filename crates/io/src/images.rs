//! Decoding colour and depth images, encoding PNGs.

use std::path::Path;

use image::{DynamicImage, ImageEncoder, ImageReader};
use matfusion_core::{Error, Image, Result, RgbImage};

use crate::atomic::write_atomic;

fn decode(path: &Path) -> Result<DynamicImage> {
    let reader = ImageReader::open(path).map_err(|e| Error::io(path, e))?;
    let reader = reader.with_guessed_format().map_err(|e| Error::io(path, e))?;
    reader.decode().map_err(|e| Error::format(path, format!("cannot decode image: {e}")))
}

/// Reads a colour image (PNG or JPEG, any bit depth) as 8-bit RGB.
pub fn read_colour(path: &Path) -> Result<RgbImage> {
    let rgb = decode(path)?.into_rgb8();
    let (w, h) = rgb.dimensions();
    Image::from_vec(w, h, 3, rgb.into_raw())
}

/// Reads a depth PNG; it must be 16-bit single-channel (TUM, ICL-NUIM, Redwood, ROS `16UC1`).
pub fn read_depth_png(path: &Path) -> Result<Image<u16>> {
    match decode(path)? {
        DynamicImage::ImageLuma16(buf) => {
            let (w, h) = buf.dimensions();
            Image::from_vec(w, h, 1, buf.into_raw())
        }
        other => {
            Err(Error::format(path, format!("depth must be a 16-bit single-channel PNG, found {:?}", other.color())))
        }
    }
}

/// Reads an 8-bit single-channel PNG (label images).
pub fn read_gray8_png(path: &Path) -> Result<Image<u8>> {
    match decode(path)? {
        DynamicImage::ImageLuma8(buf) => {
            let (w, h) = buf.dimensions();
            Image::from_vec(w, h, 1, buf.into_raw())
        }
        other => Err(Error::format(
            path,
            format!("label image must be an 8-bit single-channel PNG, found {:?}", other.color()),
        )),
    }
}

/// Writes an 8-bit image with 1 (gray) or 3 (RGB) channels as PNG, atomically.
pub fn write_png_u8(path: &Path, image: &Image<u8>) -> Result<()> {
    let colour = match image.channels() {
        1 => image::ExtendedColorType::L8,
        3 => image::ExtendedColorType::Rgb8,
        4 => image::ExtendedColorType::Rgba8,
        c => return Err(Error::Invalid(format!("{}: cannot write a {c}-channel PNG", path.display()))),
    };
    write_atomic(path, |w| {
        image::codecs::png::PngEncoder::new(w)
            .write_image(image.data(), image.width(), image.height(), colour)
            .map_err(std::io::Error::other)
    })
}

/// Writes a 16-bit single-channel PNG (depth), atomically.
pub fn write_png_u16(path: &Path, image: &Image<u16>) -> Result<()> {
    if image.channels() != 1 {
        return Err(Error::Invalid(format!("{}: 16-bit PNGs are written with one channel", path.display())));
    }
    // The encoder takes samples in native byte order and writes them big-endian as PNG requires.
    let bytes: Vec<u8> = image.data().iter().flat_map(|v| v.to_ne_bytes()).collect();
    write_atomic(path, |w| {
        image::codecs::png::PngEncoder::new(w)
            .write_image(&bytes, image.width(), image.height(), image::ExtendedColorType::L16)
            .map_err(std::io::Error::other)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn depth_png_round_trip_and_wrong_depth_rejected() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("d.png");
        let depth = Image::from_vec(3, 2, 1, vec![0u16, 1, 256, 5000, 65535, 42]).unwrap();
        write_png_u16(&path, &depth).unwrap();
        assert_eq!(read_depth_png(&path).unwrap(), depth);
        let gray8 = Image::from_vec(3, 2, 1, vec![0u8; 6]).unwrap();
        write_png_u8(&path, &gray8).unwrap();
        let err = read_depth_png(&path).unwrap_err().to_string();
        assert!(err.contains("d.png") && err.contains("16-bit"), "{err}");
        std::fs::write(&path, b"not a png").unwrap();
        assert!(read_depth_png(&path).unwrap_err().to_string().contains("d.png"));
    }
}
