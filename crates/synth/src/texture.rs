//! Textures: RGB images in linear 0–1 values with a physical tile size, sampled with wrap-around.

/// A tileable texture.
#[derive(Debug, Clone)]
pub struct Texture {
    /// Width in texels.
    pub width: usize,
    /// Height in texels.
    pub height: usize,
    /// Texels, row-major, sRGB values scaled to 0–1.
    pub texels: Vec<[f32; 3]>,
    /// Size of one tile in the world, metres (a brick texture covers more than a carpet's).
    pub tile_metres: f32,
    /// Where the texture came from (file or `procedural:<kind>`), for the documentation table and `scene.toml`.
    pub source: String,
}

impl Texture {
    /// A texture from 8-bit RGB data.
    pub fn from_rgb8(width: usize, height: usize, rgb: &[u8], tile_metres: f32, source: String) -> Self {
        let texels =
            rgb.chunks_exact(3).map(|c| [c[0] as f32 / 255.0, c[1] as f32 / 255.0, c[2] as f32 / 255.0]).collect();
        Texture { width, height, texels, tile_metres, source }
    }

    /// Bilinear sample at texture coordinates in tiles (1.0 = one whole tile), wrapping around.
    pub fn sample(&self, u: f32, v: f32) -> [f32; 3] {
        // floor-based wrapping: `rem_euclid` (fmod and integer division) was a tenth of the render time.
        let x = (u - u.floor()) * self.width as f32 - 0.5;
        let y = (v - v.floor()) * self.height as f32 - 0.5;
        let (x0, y0) = (x.floor(), y.floor());
        let (fx, fy) = (x - x0, y - y0);
        let wrap = |i: f32, n: usize| {
            if i < 0.0 {
                n - 1
            } else if i as usize >= n {
                i as usize - n
            } else {
                i as usize
            }
        };
        let (xa, xb) = (wrap(x0, self.width), wrap(x0 + 1.0, self.width));
        let (ya, yb) = (wrap(y0, self.height), wrap(y0 + 1.0, self.height));
        let t = |x: usize, y: usize| self.texels[y * self.width + x];
        let (a, b, c, d) = (t(xa, ya), t(xb, ya), t(xa, yb), t(xb, yb));
        let mut out = [0.0; 3];
        for k in 0..3 {
            let top = a[k] + (b[k] - a[k]) * fx;
            let bottom = c[k] + (d[k] - c[k]) * fx;
            out[k] = top + (bottom - top) * fy;
        }
        out
    }

    /// Mean colour, used for a texture's tint in reflections and in tests.
    pub fn mean(&self) -> [f32; 3] {
        let n = self.texels.len().max(1) as f32;
        let sum = self.texels.iter().fold([0.0f32; 3], |a, t| [a[0] + t[0], a[1] + t[1], a[2] + t[2]]);
        [sum[0] / n, sum[1] / n, sum[2] / n]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sampling_wraps_and_interpolates() {
        let t = Texture::from_rgb8(2, 1, &[0, 0, 0, 255, 255, 255], 1.0, "test".into());
        // Texel centres at u = 0.25 and 0.75.
        assert_eq!(t.sample(0.25, 0.5), [0.0; 3]);
        assert_eq!(t.sample(0.75, 0.5), [1.0; 3]);
        assert!((t.sample(0.5, 0.5)[0] - 0.5).abs() < 1e-6);
        assert_eq!(t.sample(1.25, 3.5), t.sample(0.25, 0.5));
        assert!((t.sample(0.0, 0.5)[0] - 0.5).abs() < 1e-6, "wraps between last and first texel");
    }
}
