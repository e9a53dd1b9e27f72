//! Procedural textures, one family per material class, for classes without a photograph and for machines without
//! the texture packages. All are tileable (their noise is periodic over the tile) and deterministic in the variant.

use matfusion_core::Material;

use crate::rng::{lattice_hash, Rng};
use crate::texture::Texture;

/// Texels per side of a procedural texture.
const SIZE: usize = 128;

/// Periodic value noise in `[0, 1)` at `(x, y)` in tile units, `cells` lattice cells per tile.
fn noise(x: f32, y: f32, cells: i64, seed: u64) -> f32 {
    let (fx, fy) = (x * cells as f32, y * cells as f32);
    let (x0, y0) = (fx.floor(), fy.floor());
    let (tx, ty) = (fx - x0, fy - y0);
    let (sx, sy) = (tx * tx * (3.0 - 2.0 * tx), ty * ty * (3.0 - 2.0 * ty));
    let at = |i: f32, j: f32| lattice_hash((i as i64).rem_euclid(cells), (j as i64).rem_euclid(cells), seed);
    let top = at(x0, y0) + (at(x0 + 1.0, y0) - at(x0, y0)) * sx;
    let bottom = at(x0, y0 + 1.0) + (at(x0 + 1.0, y0 + 1.0) - at(x0, y0 + 1.0)) * sx;
    top + (bottom - top) * sy
}

/// Fractal sum of `octaves` periodic noises, normalised to `[0, 1)`.
fn fbm(x: f32, y: f32, cells: i64, octaves: u32, seed: u64) -> f32 {
    let (mut sum, mut amplitude, mut total) = (0.0, 1.0, 0.0);
    for o in 0..octaves {
        sum += amplitude * noise(x, y, cells << o, seed.wrapping_add(o as u64));
        total += amplitude;
        amplitude *= 0.5;
    }
    sum / total
}

fn mix(a: [f32; 3], b: [f32; 3], t: f32) -> [f32; 3] {
    [a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t, a[2] + (b[2] - a[2]) * t]
}

fn scale(c: [f32; 3], s: f32) -> [f32; 3] {
    [(c[0] * s).clamp(0.0, 1.0), (c[1] * s).clamp(0.0, 1.0), (c[2] * s).clamp(0.0, 1.0)]
}

fn build(kind: &str, tile_metres: f32, f: impl Fn(f32, f32) -> [f32; 3]) -> Texture {
    let mut texels = Vec::with_capacity(SIZE * SIZE);
    for y in 0..SIZE {
        for x in 0..SIZE {
            texels.push(f((x as f32 + 0.5) / SIZE as f32, (y as f32 + 0.5) / SIZE as f32));
        }
    }
    Texture { width: SIZE, height: SIZE, texels, tile_metres, source: format!("procedural:{kind}") }
}

/// A random colour from a palette, slightly varied.
fn palette_colour(rng: &mut Rng, palette: &[[f32; 3]]) -> [f32; 3] {
    scale(*rng.pick(palette), rng.range(0.85, 1.15) as f32)
}

/// The procedural texture of `class`, variant `variant` (different colours, scales and patterns).
pub fn procedural_texture(class: Material, variant: u64) -> Texture {
    let mut rng = Rng::derive(0x7E57_u64 ^ variant, class as u64);
    let seed = rng.next_u32() as u64;
    match class {
        Material::Brick => {
            let brick = palette_colour(&mut rng, &[[0.62, 0.25, 0.18], [0.7, 0.35, 0.22], [0.55, 0.3, 0.25]]);
            let mortar = [0.75, 0.72, 0.68];
            build("brick", 0.5, move |u, v| {
                let row = (v * 8.0).floor();
                let shifted = u * 4.0 + if row as i64 % 2 == 1 { 0.5 } else { 0.0 };
                let (bu, bv) = (shifted.fract(), (v * 8.0).fract());
                if bu < 0.04 || bv < 0.08 {
                    scale(mortar, 0.9 + 0.2 * noise(u, v, 32, seed))
                } else {
                    let per_brick = lattice_hash(shifted.floor() as i64, row as i64, seed);
                    scale(brick, 0.8 + 0.3 * per_brick + 0.15 * fbm(u, v, 16, 3, seed))
                }
            })
        }
        Material::Carpet => {
            let base =
                palette_colour(&mut rng, &[[0.55, 0.2, 0.2], [0.3, 0.35, 0.5], [0.6, 0.55, 0.45], [0.35, 0.4, 0.3]]);
            build("carpet-fibres", 0.3, move |u, v| {
                scale(base, 0.7 + 0.5 * noise(u, v, 64, seed) * fbm(u, v, 8, 2, seed + 9))
            })
        }
        Material::Ceramic => {
            let base = palette_colour(&mut rng, &[[0.93, 0.92, 0.88], [0.85, 0.9, 0.95], [0.75, 0.55, 0.4]]);
            build("ceramic-glaze", 0.5, move |u, v| scale(base, 0.97 + 0.06 * fbm(u, v, 4, 2, seed)))
        }
        Material::Fabric => {
            let base =
                palette_colour(&mut rng, &[[0.2, 0.3, 0.6], [0.6, 0.2, 0.25], [0.4, 0.45, 0.4], [0.7, 0.6, 0.4]]);
            build("fabric-weave", 0.1, move |u, v| {
                let warp = (u * 48.0 * std::f32::consts::TAU).sin();
                let weft = (v * 48.0 * std::f32::consts::TAU).sin();
                let over = if (warp > 0.0) ^ (weft > 0.0) { 1.0 } else { 0.82 };
                scale(base, over * (0.85 + 0.2 * noise(u, v, 16, seed)))
            })
        }
        Material::Foliage => build("foliage-leaves", 0.3, move |u, v| {
            let leaf = fbm(u, v, 8, 3, seed);
            mix([0.08, 0.25, 0.06], [0.35, 0.6, 0.2], (leaf * 1.6 - 0.3).clamp(0.0, 1.0))
        }),
        Material::Food => build("food-blobs", 0.15, move |u, v| {
            let blob = noise(u, v, 6, seed);
            let tone = noise(u, v, 3, seed + 1);
            let colour = if tone < 0.33 {
                [0.85, 0.45, 0.1]
            } else if tone < 0.66 {
                [0.75, 0.15, 0.12]
            } else {
                [0.85, 0.7, 0.3]
            };
            scale(colour, 0.6 + 0.6 * blob)
        }),
        Material::Glass => build("glass-tint", 1.0, |_, _| [0.82, 0.9, 0.92]),
        Material::Hair => {
            let base = palette_colour(&mut rng, &[[0.12, 0.08, 0.05], [0.35, 0.22, 0.12], [0.75, 0.6, 0.35]]);
            build("hair-strands", 0.1, move |u, v| scale(base, 0.6 + 0.8 * noise(u * 0.125, v * 4.0, 32, seed)))
        }
        Material::Leather => {
            let base = palette_colour(&mut rng, &[[0.35, 0.2, 0.1], [0.12, 0.1, 0.09], [0.5, 0.3, 0.15]]);
            build("leather-grain", 0.2, move |u, v| {
                let cell = noise(u, v, 40, seed);
                let crease = (1.0 - (cell - 0.5).abs() * 2.0).powi(6);
                scale(base, 1.0 - 0.35 * crease + 0.1 * fbm(u, v, 4, 2, seed + 3))
            })
        }
        Material::Metal => {
            let base = palette_colour(&mut rng, &[[0.62, 0.63, 0.65], [0.7, 0.68, 0.62], [0.5, 0.52, 0.55]]);
            // Brushed: noise stretched along u.
            build("metal-brushed", 0.4, move |u, v| scale(base, 0.85 + 0.3 * noise(u * 0.25, v * 8.0, 32, seed)))
        }
        Material::Mirror => build("mirror-silver", 1.0, |_, _| [0.85, 0.86, 0.88]),
        Material::Other => {
            let (a, b) = (
                palette_colour(&mut rng, &[[0.8, 0.7, 0.1], [0.2, 0.6, 0.6]]),
                palette_colour(&mut rng, &[[0.3, 0.2, 0.5], [0.8, 0.4, 0.4]]),
            );
            build("other-checker", 0.2, move |u, v| if ((u * 6.0) as i32 + (v * 6.0) as i32) % 2 == 0 { a } else { b })
        }
        Material::Painted => {
            let base = palette_colour(
                &mut rng,
                &[[0.9, 0.88, 0.82], [0.7, 0.8, 0.85], [0.85, 0.75, 0.55], [0.6, 0.7, 0.55], [0.8, 0.8, 0.8]],
            );
            build("painted-roller", 1.0, move |u, v| scale(base, 0.95 + 0.08 * fbm(u, v * 0.5, 12, 3, seed)))
        }
        Material::Paper => build("paper-fibre", 0.2, move |u, v| {
            let line = if (v * 20.0).fract() < 0.04 { 0.88 } else { 1.0 };
            scale([0.95, 0.95, 0.92], line * (0.93 + 0.07 * noise(u, v, 64, seed)))
        }),
        Material::Plastic => {
            let base = palette_colour(
                &mut rng,
                &[
                    [0.85, 0.15, 0.15],
                    [0.15, 0.4, 0.85],
                    [0.95, 0.8, 0.1],
                    [0.15, 0.7, 0.3],
                    [0.1, 0.1, 0.1],
                    [0.95, 0.95, 0.95],
                ],
            );
            build("plastic-glossy", 0.5, move |u, v| scale(base, 0.98 + 0.04 * noise(u, v, 4, seed)))
        }
        Material::PolishedStone => {
            let (base, vein) = if rng.chance(0.5) {
                ([0.9, 0.88, 0.86], [0.45, 0.45, 0.5])
            } else {
                ([0.2, 0.2, 0.22], [0.8, 0.8, 0.8])
            };
            build("marble-veins", 0.6, move |u, v| {
                let turbulence = fbm(u, v, 4, 4, seed);
                let s = ((u + v) * 3.0 * std::f32::consts::TAU + turbulence * 12.0).sin();
                mix(base, vein, (1.0 - s.abs()).powi(8))
            })
        }
        Material::Skin => {
            let base = palette_colour(&mut rng, &[[0.9, 0.72, 0.6], [0.7, 0.5, 0.38], [0.45, 0.3, 0.22]]);
            build("skin-tone", 0.2, move |u, v| scale(base, 0.92 + 0.12 * fbm(u, v, 4, 3, seed)))
        }
        Material::Sky => build("sky-clouds", 3.0, move |u, v| {
            let cloud = (fbm(u, v, 4, 4, seed) * 2.0 - 0.9).clamp(0.0, 1.0);
            mix(mix([0.35, 0.55, 0.9], [0.6, 0.75, 0.95], v), [0.97, 0.97, 0.98], cloud)
        }),
        Material::Stone => {
            let base = palette_colour(&mut rng, &[[0.5, 0.5, 0.48], [0.6, 0.57, 0.5], [0.4, 0.42, 0.45]]);
            build("stone-concrete", 0.6, move |u, v| {
                let pit = if noise(u, v, 64, seed + 5) > 0.93 { 0.6 } else { 1.0 };
                scale(base, pit * (0.7 + 0.5 * fbm(u, v, 8, 4, seed)))
            })
        }
        Material::Tile => {
            let base =
                palette_colour(&mut rng, &[[0.9, 0.9, 0.88], [0.55, 0.7, 0.8], [0.7, 0.3, 0.25], [0.3, 0.3, 0.32]]);
            let grout = [0.6, 0.6, 0.58];
            build("tile-grid", 0.6, move |u, v| {
                let (tu, tv) = ((u * 2.0).fract(), (v * 2.0).fract());
                if tu < 0.03 || tv < 0.03 {
                    grout
                } else {
                    scale(base, 0.95 + 0.1 * lattice_hash((u * 2.0) as i64, (v * 2.0) as i64, seed))
                }
            })
        }
        Material::Wallpaper => {
            let base = palette_colour(&mut rng, &[[0.9, 0.85, 0.7], [0.75, 0.85, 0.8], [0.85, 0.75, 0.8]]);
            let ink = palette_colour(&mut rng, &[[0.5, 0.3, 0.3], [0.3, 0.4, 0.55], [0.4, 0.5, 0.3]]);
            let motif = rng.below(3);
            build("wallpaper-motif", 0.4, move |u, v| {
                let (cu, cv) = ((u * 4.0).fract() - 0.5, (v * 4.0).fract() - 0.5);
                let on = match motif {
                    0 => cu * cu + cv * cv < 0.06,                               // dots
                    1 => (u * 16.0).fract() < 0.3,                               // stripes
                    _ => cu.abs() + cv.abs() < 0.3 && cu.abs() + cv.abs() > 0.2, // diamonds
                };
                if on {
                    ink
                } else {
                    base
                }
            })
        }
        Material::Water => build("water-ripple", 0.8, move |u, v| {
            let ripple = (fbm(u, v, 4, 3, seed) * 20.0).sin() * 0.5 + 0.5;
            mix([0.1, 0.3, 0.45], [0.3, 0.55, 0.7], ripple)
        }),
        Material::Wood => {
            let (light, dark) = *rng.pick(&[
                ([0.75, 0.55, 0.35], [0.5, 0.32, 0.18]),
                ([0.55, 0.35, 0.2], [0.32, 0.18, 0.1]),
                ([0.85, 0.7, 0.5], [0.65, 0.48, 0.3]),
            ]);
            build("wood-grain", 0.5, move |u, v| {
                let rings = ((v * 6.0 + fbm(u, v, 2, 3, seed) * 2.0) * std::f32::consts::TAU).sin() * 0.5 + 0.5;
                let grain = noise(u * 0.25, v * 4.0, 32, seed + 1);
                scale(mix(light, dark, rings * 0.7 + grain * 0.3), 1.0)
            })
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_class_has_a_tileable_deterministic_texture() {
        for class in Material::ALL {
            let t = procedural_texture(class, 3);
            assert_eq!(t.texels.len(), SIZE * SIZE);
            assert!(t.texels.iter().all(|c| c.iter().all(|v| (0.0..=1.0).contains(v))), "{class}");
            assert_eq!(t.texels, procedural_texture(class, 3).texels, "{class} not deterministic");
        }
        // Periodic noise: the value at u = 0 equals the value at u = 1.
        assert!((noise(0.0, 0.3, 8, 1) - noise(1.0, 0.3, 8, 1)).abs() < 1e-6);
    }
}
