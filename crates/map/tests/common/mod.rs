//! Analytic scenes for the map tests: depth images of planes and boxes rendered by ray intersection.
#![allow(dead_code)]

use std::sync::Arc;

use nalgebra::{Point2, Point3, Translation3, UnitQuaternion, Vector3};

use matfusion_core::{DepthImage, Image, PinholeCamera, Pose};

/// A 160×120 camera (fast tests) with a 60° horizontal field of view.
pub fn camera() -> PinholeCamera {
    PinholeCamera::new(160, 120, 138.0, 138.0, 79.5, 59.5)
}

/// An axis-aligned box.
#[derive(Clone, Copy)]
pub struct Aabb {
    pub min: Vector3<f64>,
    pub max: Vector3<f64>,
}

/// Ray–box intersection (slab method): the entry distance along `direction`, when the ray enters from outside.
fn hit_box(b: &Aabb, origin: &Vector3<f64>, direction: &Vector3<f64>) -> Option<f64> {
    let (mut t0, mut t1) = (f64::NEG_INFINITY, f64::INFINITY);
    for k in 0..3 {
        let inv = 1.0 / direction[k];
        let (a, c) = ((b.min[k] - origin[k]) * inv, (b.max[k] - origin[k]) * inv);
        t0 = t0.max(a.min(c));
        t1 = t1.min(a.max(c));
    }
    (t1 >= t0 && t0 > 0.0).then_some(t0)
}

/// A scene of boxes (walls are thin boxes).
pub struct Scene {
    pub boxes: Vec<Aabb>,
}

impl Scene {
    /// A wall at z = `wall_z` (3 m × 3 m).
    pub fn wall(wall_z: f64) -> Scene {
        Scene { boxes: vec![Aabb { min: Vector3::new(-1.5, -1.5, wall_z), max: Vector3::new(1.5, 1.5, wall_z + 0.1) }] }
    }

    /// The wall with a 0.4 m cube standing 0.5 m in front of it.
    pub fn wall_and_box(wall_z: f64) -> Scene {
        let mut s = Scene::wall(wall_z);
        s.boxes.push(Aabb { min: Vector3::new(-0.2, -0.2, wall_z - 0.9), max: Vector3::new(0.2, 0.2, wall_z - 0.5) });
        s
    }

    /// Depth along the optical axis (0 = nothing hit) as a sensor gives it (5000 units per metre) and a colour that
    /// encodes which box was hit.
    pub fn render(&self, camera: &PinholeCamera, world_from_camera: &Pose) -> (DepthImage, Image<u8>) {
        let (metres, colour) = self.render_metres(camera, world_from_camera);
        let raw = metres.map(|d| [(d[0] * 5000.0).round() as u16]);
        (DepthImage::new(raw, 5000.0).expect("one channel"), colour)
    }

    /// Depth in metres and the colour.
    pub fn render_metres(&self, camera: &PinholeCamera, world_from_camera: &Pose) -> (Image<f32>, Image<u8>) {
        let (w, h) = (camera.width, camera.height);
        let mut depth = Image::filled(w, h, 1, 0.0f32);
        let mut colour = Image::filled(w, h, 3, 0u8);
        let origin = world_from_camera.translation.vector;
        for y in 0..h {
            for x in 0..w {
                let ray = camera.unproject(&Point2::new(x as f64, y as f64), 1.0);
                let direction = world_from_camera.rotation * ray.coords;
                let best = self
                    .boxes
                    .iter()
                    .enumerate()
                    .filter_map(|(k, b)| hit_box(b, &origin, &direction).map(|t| (t, k)))
                    .min_by(|a, b| a.0.total_cmp(&b.0));
                if let Some((t, k)) = best {
                    depth.data_mut()[(y * w + x) as usize] = t as f32; // t along a ray with unit z is the depth
                    colour.pixel_mut(x, y).copy_from_slice(&[40 + 100 * k as u8, 80, 160]);
                }
            }
        }
        (depth, colour)
    }

    /// Which box each pixel sees (255 = none), as a label image.
    pub fn labels(&self, camera: &PinholeCamera, world_from_camera: &Pose) -> Image<u8> {
        let (_, colour) = self.render(camera, world_from_camera);
        colour.map(|c| [if c[1] == 0 { 255 } else { (c[0] as u32 - 40) as u8 / 100 }])
    }
}

/// A camera at `position` looking along +z, turned by small `yaw`/`pitch` angles (radians).
pub fn looking_forward(position: [f64; 3], yaw: f64, pitch: f64) -> Pose {
    Pose::from_parts(
        Translation3::new(position[0], position[1], position[2]),
        UnitQuaternion::from_euler_angles(pitch, yaw, 0.0),
    )
}

/// Five views of the scene from around the origin.
pub fn views() -> Vec<Pose> {
    vec![
        looking_forward([0.0, 0.0, 0.0], 0.0, 0.0),
        looking_forward([0.15, 0.0, 0.05], -0.08, 0.0),
        looking_forward([-0.15, 0.05, 0.0], 0.08, 0.03),
        looking_forward([0.0, -0.12, -0.05], 0.0, -0.06),
        looking_forward([0.1, 0.1, 0.1], -0.05, 0.05),
    ]
}

/// Images behind `Arc`s, as keyframes keep them.
pub fn shared(images: (DepthImage, Image<u8>)) -> (Arc<DepthImage>, Arc<Image<u8>>) {
    (Arc::new(images.0), Arc::new(images.1))
}

/// A point at `p` in world coordinates.
pub fn point(p: [f32; 3]) -> Point3<f64> {
    Point3::new(p[0] as f64, p[1] as f64, p[2] as f64)
}
