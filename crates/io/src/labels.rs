//! Label images: one `u8` class index per pixel (255 = unknown), plain or colour-coded.

use std::path::Path;

use matfusion_core::material::label_colour;
use matfusion_core::{Error, Image, Result};

use crate::images::{read_gray8_png, write_png_u8};

/// Writes a label image (class index per pixel) as an 8-bit gray PNG.
pub fn write_label_png(path: &Path, labels: &Image<u8>) -> Result<()> {
    if labels.channels() != 1 {
        return Err(Error::Invalid(format!("{}: a label image has one channel", path.display())));
    }
    write_png_u8(path, labels)
}

/// Reads a label PNG written by [`write_label_png`] (or MINC/OpenSurfaces-style index PNGs).
pub fn read_label_png(path: &Path) -> Result<Image<u8>> {
    read_gray8_png(path)
}

/// Colours a label image with each material's display colour (unknown: black).
pub fn colourise(labels: &Image<u8>) -> Image<u8> {
    labels.map(|l| label_colour(l[0]))
}

/// Writes the colour-coded version of a label image as an RGB PNG.
pub fn write_colour_label_png(path: &Path, labels: &Image<u8>) -> Result<()> {
    write_png_u8(path, &colourise(labels))
}

#[cfg(test)]
mod tests {
    use super::*;
    use matfusion_core::Material;

    #[test]
    fn label_png_round_trip_and_colours() {
        let dir = tempfile::tempdir().unwrap();
        let labels = Image::from_vec(2, 2, 1, vec![0u8, 22, 255, Material::Sky.label()]).unwrap();
        let path = dir.path().join("l.png");
        write_label_png(&path, &labels).unwrap();
        assert_eq!(read_label_png(&path).unwrap(), labels);
        let coloured = dir.path().join("c.png");
        write_colour_label_png(&coloured, &labels).unwrap();
        let back = crate::images::read_colour(&coloured).unwrap();
        assert_eq!(back.pixel(1, 1), Material::Sky.colour());
        assert_eq!(back.pixel(0, 1), [0, 0, 0]);
    }
}
