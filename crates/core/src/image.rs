//! A minimal owned image: row-major, `width × height`, channels last.

use crate::{Error, Result};

/// An owned image with `channels` interleaved values per pixel, stored row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Image<T> {
    width: u32,
    height: u32,
    channels: u32,
    data: Vec<T>,
}

/// 8-bit sRGB colour image (3 channels).
pub type RgbImage = Image<u8>;

impl<T: Copy> Image<T> {
    /// Wraps `data`; fails when its length is not `width × height × channels`.
    pub fn from_vec(width: u32, height: u32, channels: u32, data: Vec<T>) -> Result<Self> {
        let expected = width as usize * height as usize * channels as usize;
        if data.len() != expected || channels == 0 {
            return Err(Error::Invalid(format!(
                "image buffer of {} values does not fit {width}x{height}x{channels}",
                data.len()
            )));
        }
        Ok(Image { width, height, channels, data })
    }

    /// An image filled with `value`.
    pub fn filled(width: u32, height: u32, channels: u32, value: T) -> Self {
        // Zero channels would make every pixel empty; one is the smallest image of this size.
        let n = width as usize * height as usize * channels as usize;
        Image { width, height, channels: channels.max(1), data: vec![value; n] }
    }

    /// Width in pixels.
    pub fn width(&self) -> u32 {
        self.width
    }

    /// Height in pixels.
    pub fn height(&self) -> u32 {
        self.height
    }

    /// Values per pixel.
    pub fn channels(&self) -> u32 {
        self.channels
    }

    /// All values, row-major, channels last.
    pub fn data(&self) -> &[T] {
        &self.data
    }

    /// All values, mutable.
    pub fn data_mut(&mut self) -> &mut [T] {
        &mut self.data
    }

    /// Gives the buffer back.
    pub fn into_vec(self) -> Vec<T> {
        self.data
    }

    /// A new image with `C` channels whose every pixel is `f` of this image's pixel (infallible: the size is
    /// derived from this image).
    pub fn map<U: Copy, const C: usize>(&self, f: impl Fn(&[T]) -> [U; C]) -> Image<U> {
        let data = self.data.chunks_exact(self.channels as usize).flat_map(f).collect();
        Image { width: self.width, height: self.height, channels: C as u32, data }
    }

    /// The values of pixel (`x`, `y`); panics when out of bounds, like slice indexing.
    pub fn pixel(&self, x: u32, y: u32) -> &[T] {
        let c = self.channels as usize;
        let i = (y as usize * self.width as usize + x as usize) * c;
        &self.data[i..i + c]
    }

    /// Mutable values of pixel (`x`, `y`).
    pub fn pixel_mut(&mut self, x: u32, y: u32) -> &mut [T] {
        let c = self.channels as usize;
        let i = (y as usize * self.width as usize + x as usize) * c;
        &mut self.data[i..i + c]
    }
}
