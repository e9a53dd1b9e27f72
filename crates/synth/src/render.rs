//! Ray-cast rendering of a scene into colour, clean depth and material labels, and the Kinect-like depth model.

use nalgebra::{Point3, Vector3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use matfusion_core::{Image, Material, PinholeCamera, Pose, UNKNOWN_LABEL};

use crate::library::TextureLibrary;
use crate::rng::Rng;
use crate::scene::{Bvh, Finish, Hit, Scene};

/// The ground truth of one rendered view.
#[derive(Debug, Clone, PartialEq)]
pub struct RenderedView {
    /// Colour, 8-bit RGB.
    pub colour: Image<u8>,
    /// Depth along the optical axis, metres, of the first surface (0 where the ray leaves the scene).
    pub depth: Image<f32>,
    /// Material of the first surface (glass is glass), [`UNKNOWN_LABEL`] where nothing is hit.
    pub labels: Image<u8>,
    /// |cos| of the angle between the ray and the surface normal (for grazing-angle depth loss).
    pub incidence: Image<f32>,
}

/// Kinect v1-like depth degradation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct DepthNoiseConfig {
    /// Add the degradation at all (false = clean depth).
    pub enabled: bool,
    /// Axial noise σ(z) = a + b (z − 0.4)², metres (Nguyen, Izadi & Lovell 2012).
    pub sigma_a: f64,
    /// See `sigma_a`.
    pub sigma_b: f64,
    /// Depth is lost beyond a range drawn per frame in `[min_range, max_range]` metres.
    pub min_range: f64,
    /// See `min_range`.
    pub max_range: f64,
    /// Depth is lost where |cos(incidence)| is below this.
    pub min_incidence: f32,
    /// A pixel whose 4-neighbour is nearer by more than this fraction of its depth loses its depth (the Kinect's
    /// shadow behind foreground edges).
    pub edge_jump: f32,
}

impl Default for DepthNoiseConfig {
    fn default() -> Self {
        DepthNoiseConfig {
            enabled: true,
            sigma_a: 0.0012,
            sigma_b: 0.0019,
            min_range: 4.0,
            max_range: 5.0,
            min_incidence: 0.12,
            edge_jump: 0.05,
        }
    }
}

/// Renders views of a scene.
pub struct Renderer<'a> {
    scene: &'a Scene,
    library: &'a TextureLibrary,
}

/// Colour, depth, label and incidence of one ray.
type RaySample = ([f32; 3], f32, u8, f32);

impl<'a> Renderer<'a> {
    /// A renderer of `scene` with textures from `library`.
    pub fn new(scene: &'a Scene, library: &'a TextureLibrary) -> Self {
        Renderer { scene, library }
    }

    /// Renders the view of `camera` (its distortion is ignored: the image is an ideal pinhole) at
    /// `world_from_camera`. `exposure` scales the colour (auto-exposure jitter).
    pub fn render(&self, camera: &PinholeCamera, world_from_camera: &Pose, exposure: f32) -> RenderedView {
        let w = camera.width as usize;
        let visible = self.scene.subset(|b| in_frustum(b, camera, world_from_camera));
        let (iw, ih) = (camera.width, camera.height);
        let mut view = RenderedView {
            colour: Image::filled(iw, ih, 3, 0u8),
            depth: Image::filled(iw, ih, 1, 0f32),
            labels: Image::filled(iw, ih, 1, UNKNOWN_LABEL),
            incidence: Image::filled(iw, ih, 1, 0f32),
        };
        // Each row writes straight into the four images.
        view.colour
            .data_mut()
            .par_chunks_mut(w * 3)
            .zip(view.depth.data_mut().par_chunks_mut(w))
            .zip(view.labels.data_mut().par_chunks_mut(w))
            .zip(view.incidence.data_mut().par_chunks_mut(w))
            .enumerate()
            .for_each(|(y, (((colour, depth), labels), incidence))| {
                let mut hint = None;
                for x in 0..w {
                    let d_camera =
                        Vector3::new((x as f64 - camera.cx) / camera.fx, (y as f64 - camera.cy) / camera.fy, 1.0);
                    let norm = d_camera.norm();
                    let direction = world_from_camera.rotation * (d_camera / norm);
                    let origin = Point3::from(world_from_camera.translation.vector);
                    let (c, z, l, i) = self.primary(&visible, &origin, &direction, 1.0 / norm, &mut hint);
                    for (out, v) in colour[x * 3..x * 3 + 3].iter_mut().zip(c) {
                        *out = (v * exposure * 255.0).round().clamp(0.0, 255.0) as u8;
                    }
                    (depth[x], labels[x], incidence[x]) = (z, l, i);
                }
            });
        view
    }

    /// `z_per_t` converts distance along the ray to depth along the optical axis.
    fn primary(
        &self,
        visible: &Bvh,
        origin: &Point3<f64>,
        direction: &Vector3<f64>,
        z_per_t: f64,
        hint: &mut Option<usize>,
    ) -> RaySample {
        match self.scene.trace_in(visible, origin, direction, None, *hint) {
            None => ([0.0; 3], 0.0, UNKNOWN_LABEL, 0.0),
            Some(hit) => {
                *hint = Some(hit.object);
                let surface = self.scene.objects[hit.object].surface(hit.surface);
                let colour = self.shade(origin, direction, &hit, 0);
                let incidence = hit.normal.dot(direction).abs() as f32;
                (colour, (hit.t * z_per_t) as f32, surface.material.label(), incidence)
            }
        }
    }

    fn shade(&self, origin: &Point3<f64>, direction: &Vector3<f64>, hit: &Hit, bounce: u32) -> [f32; 3] {
        let object = &self.scene.objects[hit.object];
        let surface = object.surface(hit.surface);
        let textures = self.library.textures(surface.material);
        let texture = &textures[surface.texture % textures.len()];
        let tile = (texture.tile_metres * surface.uv_scale) as f64;
        let (s, c) = (surface.uv_rotation as f64).sin_cos();
        let [a, b] = hit.uv_metres;
        let u = ((c * a - s * b) / tile) as f32 + surface.uv_offset[0];
        let v = ((s * a + c * b) / tile) as f32 + surface.uv_offset[1];
        let texel = texture.sample(u, v);
        let base = [texel[0] * surface.gain[0], texel[1] * surface.gain[1], texel[2] * surface.gain[2]];
        let point = origin + direction * hit.t;
        let lit = self.light(&point, &hit.normal, direction, base, surface.finish);
        if bounce >= 2 {
            return lit;
        }
        match surface.finish {
            Finish::Mirror => {
                let reflected = direction - hit.normal * (2.0 * direction.dot(&hit.normal));
                let seen = self.secondary(&point, &reflected, hit.object, bounce + 1);
                blend(&[(lit, 0.12), (seen, 0.88)])
            }
            Finish::Glass => {
                let reflected = direction - hit.normal * (2.0 * direction.dot(&hit.normal));
                let behind = self.secondary(&point, direction, hit.object, bounce + 1);
                let mirrored = self.secondary(&point, &reflected, hit.object, 2);
                let tinted = [behind[0] * base[0], behind[1] * base[1], behind[2] * base[2]];
                blend(&[(lit, 0.08), (mirrored, 0.12), (tinted, 0.85)])
            }
            _ => lit,
        }
    }

    fn secondary(&self, origin: &Point3<f64>, direction: &Vector3<f64>, skip: usize, bounce: u32) -> [f32; 3] {
        match self.scene.trace(origin, direction, Some(skip)) {
            Some(hit) => self.shade(origin, direction, &hit, bounce),
            None => [0.0; 3],
        }
    }

    fn light(
        &self,
        point: &Point3<f64>,
        normal: &Vector3<f64>,
        view: &Vector3<f64>,
        base: [f32; 3],
        finish: Finish,
    ) -> [f32; 3] {
        let mut diffuse = [self.scene.ambient; 3];
        let mut highlight = [0.0f32; 3];
        for light in &self.scene.lights {
            let to_light = Point3::from(light.position) - point;
            let d2 = to_light.norm_squared();
            let l = to_light / d2.sqrt();
            let lambert = normal.dot(&l).max(0.0) as f32;
            let falloff = 1.0 / (1.0 + 0.08 * d2 as f32);
            for (d, i) in diffuse.iter_mut().zip(light.intensity) {
                *d += i * lambert * falloff;
            }
            if let Finish::Glossy { specular, exponent } = finish {
                let half = (l - view).normalize();
                let spec = specular * (normal.dot(&half).max(0.0) as f32).powf(exponent) * falloff;
                for (h, i) in highlight.iter_mut().zip(light.intensity) {
                    *h += i * spec;
                }
            }
        }
        [0, 1, 2].map(|k| (base[k] * diffuse[k] + highlight[k]).min(1.0))
    }
}

/// Whether world bounds `b` may be seen by `camera`: not entirely outside one of the four side planes or behind the
/// image plane of its viewing frustum (the conservative box-against-plane test).
fn in_frustum(b: &[f32; 6], camera: &PinholeCamera, world_from_camera: &Pose) -> bool {
    let corner = |u: f64, v: f64| {
        world_from_camera.rotation * Vector3::new((u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, 1.0)
    };
    let (w, h) = (camera.width as f64 - 0.5, camera.height as f64 - 0.5);
    let (tl, tr, br, bl) = (corner(-0.5, -0.5), corner(w, -0.5), corner(w, h), corner(-0.5, h));
    let forward = world_from_camera.rotation * Vector3::z();
    // Inward normals of the planes through the camera centre.
    let normals = [tl.cross(&tr), tr.cross(&br), br.cross(&bl), bl.cross(&tl), forward];
    let c = world_from_camera.translation.vector;
    normals.iter().all(|n| {
        // The box corner farthest along the normal.
        let p = Vector3::new(
            if n.x >= 0.0 { b[3] } else { b[0] } as f64,
            if n.y >= 0.0 { b[4] } else { b[1] } as f64,
            if n.z >= 0.0 { b[5] } else { b[2] } as f64,
        );
        n.dot(&(p - c)) >= -1e-6
    })
}

fn blend(parts: &[([f32; 3], f32)]) -> [f32; 3] {
    let mut out = [0.0f32; 3];
    for (c, w) in parts {
        for k in 0..3 {
            out[k] += c[k] * w;
        }
    }
    out.map(|v| v.min(1.0))
}

/// The sensor's depth image (u16 at `scale` units per metre) from a rendered view: clean quantisation when
/// `config.enabled` is false, else Kinect-like loss and noise, deterministic in `seed`.
pub fn sensor_depth(view: &RenderedView, config: &DepthNoiseConfig, scale: f32, seed: u64) -> Image<u16> {
    let (w, h) = (view.depth.width() as usize, view.depth.height() as usize);
    let z = view.depth.data();
    let quantise = |metres: f64| -> u16 {
        let raw = (metres * scale as f64).round();
        if (1.0..65535.0).contains(&raw) {
            raw as u16
        } else {
            0
        }
    };
    if !config.enabled {
        return view.depth.map(|d| [if d[0] > 0.0 { quantise(d[0] as f64) } else { 0 }]);
    }
    let mut frame_rng = Rng::derive(seed, u64::MAX);
    let range = frame_rng.range(config.min_range, config.max_range);
    let labels = view.labels.data();
    let incidence = view.incidence.data();
    let mut out = Image::filled(w as u32, h as u32, 1, 0u16);
    out.data_mut().par_chunks_mut(w).enumerate().for_each(|(y, row)| {
        let mut rng = Rng::derive(seed, y as u64);
        for (x, value) in row.iter_mut().enumerate() {
            let i = y * w + x;
            let d = z[i];
            let no_return = matches!(
                Material::from_label(labels[i]),
                Some(Material::Glass | Material::Mirror | Material::Sky) | None
            );
            if d <= 0.0 || no_return || d as f64 > range || incidence[i] < config.min_incidence {
                continue;
            }
            let nearer_neighbour = [(x.wrapping_sub(1), y), (x + 1, y), (x, y.wrapping_sub(1)), (x, y + 1)]
                .into_iter()
                .filter(|&(nx, ny)| nx < w && ny < h)
                .any(|(nx, ny)| {
                    let n = z[ny * w + nx];
                    n > 0.0 && d - n > config.edge_jump * d
                });
            if nearer_neighbour && rng.chance(0.85) {
                continue;
            }
            let zm = d as f64;
            let sigma = config.sigma_a + config.sigma_b * (zm - 0.4).powi(2);
            *value = quantise(zm + sigma * rng.normal());
        }
    });
    out
}
