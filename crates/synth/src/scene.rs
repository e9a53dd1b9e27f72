//! Scene description: primitives (boxes, cylinders, spheres) with surfaces, lights, and ray intersection.

use nalgebra::{Isometry3, Point3, Vector3};
use serde::{Deserialize, Serialize};

use matfusion_core::Material;

/// How a surface reflects light.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum Finish {
    /// Diffuse only.
    Matte,
    /// Diffuse plus a Blinn–Phong highlight.
    Glossy {
        /// Highlight strength, 0–1.
        specular: f32,
        /// Blinn–Phong exponent.
        exponent: f32,
    },
    /// Reflects the scene (one bounce).
    Mirror,
    /// Transmits the scene behind it, tinted, with a weak reflection.
    Glass,
}

impl Finish {
    /// The finish a class usually has.
    pub fn typical(material: Material) -> Finish {
        use Material::*;
        match material {
            Metal => Finish::Glossy { specular: 0.6, exponent: 40.0 },
            Ceramic => Finish::Glossy { specular: 0.5, exponent: 60.0 },
            Plastic => Finish::Glossy { specular: 0.35, exponent: 30.0 },
            PolishedStone => Finish::Glossy { specular: 0.5, exponent: 80.0 },
            Tile => Finish::Glossy { specular: 0.3, exponent: 50.0 },
            Water => Finish::Glossy { specular: 0.7, exponent: 120.0 },
            Leather => Finish::Glossy { specular: 0.15, exponent: 12.0 },
            Mirror => Finish::Mirror,
            Glass => Finish::Glass,
            _ => Finish::Matte,
        }
    }
}

/// The look of one surface: its material class, which texture of that class, and per-surface jitter.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Surface {
    /// Ground-truth material.
    pub material: Material,
    /// Index into the library's textures of `material` (taken modulo their number).
    pub texture: usize,
    /// Multiplier on the texture's tile size.
    pub uv_scale: f32,
    /// Rotation of the texture on the surface, radians.
    pub uv_rotation: f32,
    /// Offset in tiles.
    pub uv_offset: [f32; 2],
    /// Per-channel colour gain (hue and brightness jitter).
    pub gain: [f32; 3],
    /// Reflectance model.
    pub finish: Finish,
}

impl Surface {
    /// The material's first texture, unjittered, with its typical finish.
    pub fn plain(material: Material) -> Surface {
        Surface {
            material,
            texture: 0,
            uv_scale: 1.0,
            uv_rotation: 0.0,
            uv_offset: [0.0; 2],
            gain: [1.0; 3],
            finish: Finish::typical(material),
        }
    }
}

/// A primitive in its own frame: boxes and spheres centred on the origin, cylinders along z centred on the origin.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum Shape {
    /// Axis-aligned box with half extents.
    Box {
        /// Half extents, metres.
        half: [f64; 3],
    },
    /// Cylinder along z.
    Cylinder {
        /// Radius, metres.
        radius: f64,
        /// Half height, metres.
        half_height: f64,
    },
    /// Sphere.
    Sphere {
        /// Radius, metres.
        radius: f64,
    },
}

/// An object: a shape placed in the world with its surfaces.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Object {
    /// What it is (`table top`, `wall`), for debugging and `scene.toml`.
    pub name: String,
    /// Geometry.
    pub shape: Shape,
    /// Placement.
    pub world_from_object: Isometry3<f64>,
    /// One surface, or six for a box (faces −x, +x, −y, +y, −z, +z).
    pub surfaces: Vec<Surface>,
    /// Normals face inwards (the room seen from inside).
    pub inward: bool,
}

/// A point light.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Light {
    /// Position, world frame.
    pub position: [f64; 3],
    /// RGB intensity.
    pub intensity: [f32; 3],
}

/// A ray hit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hit {
    /// Distance along the (unit) ray.
    pub t: f64,
    /// Index of the object hit.
    pub object: usize,
    /// Which surface of the object (face for boxes).
    pub surface: usize,
    /// Surface normal, world frame, facing the ray.
    pub normal: Vector3<f64>,
    /// Texture coordinates in metres on the surface.
    pub uv_metres: [f64; 2],
}

/// Objects and lights, with cached world bounding boxes for fast rejection.
#[derive(Debug, Clone, PartialEq)]
pub struct Scene {
    /// All objects.
    pub objects: Vec<Object>,
    /// Point lights.
    pub lights: Vec<Light>,
    /// Ambient light level.
    pub ambient: f32,
    bounds: Vec<[f32; 6]>,
    bvh: Bvh,
    /// Objects tested for every ray (rooms).
    unbounded: Vec<usize>,
}

/// A bounding volume hierarchy over some of a scene's objects.
#[derive(Debug, Clone, PartialEq)]
pub struct Bvh {
    nodes: Vec<Node>,
    /// Object indices in hierarchy order.
    order: Vec<usize>,
}

impl Bvh {
    fn new(mut order: Vec<usize>, bounds: &[[f32; 6]]) -> Bvh {
        let mut nodes = Vec::new();
        if !order.is_empty() {
            let n = order.len();
            build(&mut nodes, &mut order, 0, n, bounds);
        }
        Bvh { nodes, order }
    }

    /// Number of objects in the hierarchy.
    pub fn len(&self) -> usize {
        self.order.len()
    }

    /// Whether it holds no object.
    pub fn is_empty(&self) -> bool {
        self.order.is_empty()
    }
}

const EPS: f64 = 1e-7;

impl Object {
    /// The surface used for face `index`.
    pub fn surface(&self, index: usize) -> &Surface {
        &self.surfaces[index.min(self.surfaces.len() - 1)]
    }

    /// World-frame axis-aligned bounds `[min x, min y, min z, max x, max y, max z]`.
    pub fn world_bounds(&self) -> [f64; 6] {
        let half = match self.shape {
            Shape::Box { half } => half,
            Shape::Cylinder { radius, half_height } => [radius, radius, half_height],
            Shape::Sphere { radius } => [radius; 3],
        };
        let mut b =
            [f64::INFINITY, f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY];
        for corner in 0..8 {
            let local = Point3::new(
                if corner & 1 == 0 { -half[0] } else { half[0] },
                if corner & 2 == 0 { -half[1] } else { half[1] },
                if corner & 4 == 0 { -half[2] } else { half[2] },
            );
            let w = self.world_from_object * local;
            for k in 0..3 {
                b[k] = b[k].min(w[k]);
                b[k + 3] = b[k + 3].max(w[k]);
            }
        }
        b
    }

    /// Nearest intersection with `t` in `(EPS, t_max)`, in the object's frame; returns (t, local normal pointing
    /// against the ray, surface index, uv in metres).
    fn intersect(
        &self,
        origin: &Point3<f64>,
        direction: &Vector3<f64>,
        t_max: f64,
    ) -> Option<(f64, Vector3<f64>, usize, [f64; 2])> {
        let o = self.world_from_object.inverse_transform_point(origin);
        let d = self.world_from_object.inverse_transform_vector(direction);
        match self.shape {
            Shape::Box { half } => intersect_box(&o, &d, &half, self.inward, t_max),
            Shape::Cylinder { radius, half_height } => intersect_cylinder(&o, &d, radius, half_height, t_max),
            Shape::Sphere { radius } => intersect_sphere(&o, &d, radius, t_max),
        }
    }
}

fn intersect_box(
    o: &Point3<f64>,
    d: &Vector3<f64>,
    half: &[f64; 3],
    inward: bool,
    t_max: f64,
) -> Option<(f64, Vector3<f64>, usize, [f64; 2])> {
    let (mut t_near, mut t_far) = (f64::NEG_INFINITY, f64::INFINITY);
    let (mut axis_near, mut axis_far) = (0, 0);
    for k in 0..3 {
        if d[k].abs() < 1e-300 {
            if o[k].abs() > half[k] {
                return None;
            }
            continue;
        }
        let (mut t0, mut t1) = ((-half[k] - o[k]) / d[k], (half[k] - o[k]) / d[k]);
        if t0 > t1 {
            std::mem::swap(&mut t0, &mut t1);
        }
        if t0 > t_near {
            t_near = t0;
            axis_near = k;
        }
        if t1 < t_far {
            t_far = t1;
            axis_far = k;
        }
    }
    if t_near > t_far {
        return None;
    }
    // From outside the first crossing counts; a room is seen from inside, so its far crossing does.
    let (t, axis) = if inward || t_near <= EPS { (t_far, axis_far) } else { (t_near, axis_near) };
    if t <= EPS || t >= t_max {
        return None;
    }
    let p = o + d * t;
    let positive = p[axis] > 0.0;
    let mut normal = Vector3::zeros();
    normal[axis] = if positive { 1.0 } else { -1.0 };
    if normal.dot(d) > 0.0 {
        normal = -normal;
    }
    let face = axis * 2 + positive as usize;
    let (a, b) = ((axis + 1) % 3, (axis + 2) % 3);
    Some((t, normal, face, [p[a], p[b]]))
}

fn intersect_cylinder(
    o: &Point3<f64>,
    d: &Vector3<f64>,
    r: f64,
    h: f64,
    t_max: f64,
) -> Option<(f64, Vector3<f64>, usize, [f64; 2])> {
    let mut best: Option<(f64, Vector3<f64>, usize, [f64; 2])> = None;
    let mut consider = |t: f64, n: Vector3<f64>, s: usize, uv: [f64; 2]| {
        if t > EPS && t < t_max && best.is_none_or(|b| t < b.0) {
            best = Some((t, if n.dot(d) > 0.0 { -n } else { n }, s, uv));
        }
    };
    let a = d.x * d.x + d.y * d.y;
    if a > 1e-300 {
        let b = o.x * d.x + o.y * d.y;
        let c = o.x * o.x + o.y * o.y - r * r;
        let disc = b * b - a * c;
        if disc >= 0.0 {
            let sq = disc.sqrt();
            for t in [(-b - sq) / a, (-b + sq) / a] {
                let p = o + d * t;
                if p.z.abs() <= h {
                    consider(t, Vector3::new(p.x, p.y, 0.0) / r, 0, [p.y.atan2(p.x) * r, p.z]);
                }
            }
        }
    }
    if d.z.abs() > 1e-300 {
        for (z, s) in [(-h, 1), (h, 2)] {
            let t = (z - o.z) / d.z;
            let p = o + d * t;
            if p.x * p.x + p.y * p.y <= r * r {
                consider(t, Vector3::new(0.0, 0.0, z.signum()), s, [p.x, p.y]);
            }
        }
    }
    best
}

fn intersect_sphere(
    o: &Point3<f64>,
    d: &Vector3<f64>,
    r: f64,
    t_max: f64,
) -> Option<(f64, Vector3<f64>, usize, [f64; 2])> {
    let b = o.coords.dot(d);
    let c = o.coords.norm_squared() - r * r;
    let disc = b * b - d.norm_squared() * c;
    if disc < 0.0 {
        return None;
    }
    let sq = disc.sqrt();
    let a = d.norm_squared();
    let t = [(-b - sq) / a, (-b + sq) / a].into_iter().find(|&t| t > EPS && t < t_max)?;
    let p = o + d * t;
    let mut n = p.coords / r;
    if n.dot(d) > 0.0 {
        n = -n;
    }
    Some((t, n, 0, [p.y.atan2(p.x) * r, (p.z / r).clamp(-1.0, 1.0).acos() * r]))
}

/// A node of the bounding volume hierarchy over object bounds.
#[derive(Debug, Clone, PartialEq)]
struct Node {
    bounds: [f32; 6],
    /// Leaf: `first..first + count` in `order`; inner: children at `first` and `first + 1`... stored as indices.
    first: usize,
    count: usize,
    left: usize,
    right: usize,
}

/// Objects per leaf.
const LEAF_SIZE: usize = 2;

fn union(a: &[f32; 6], b: &[f32; 6]) -> [f32; 6] {
    [a[0].min(b[0]), a[1].min(b[1]), a[2].min(b[2]), a[3].max(b[3]), a[4].max(b[4]), a[5].max(b[5])]
}

/// Entry distance of a ray into `b` if it enters before `t_max`, by the slab test (with a small margin).
#[inline]
fn slab(b: &[f32; 6], origin: &[f32; 3], inv: &[f32; 3], t_max: f32) -> Option<f32> {
    let (mut t0, mut t1) = (0.0f32, t_max);
    for k in 0..3 {
        let a = (b[k] - 1e-4 - origin[k]) * inv[k];
        let c = (b[k + 3] + 1e-4 - origin[k]) * inv[k];
        let (near, far) = if a < c { (a, c) } else { (c, a) };
        // Plain comparisons rather than f32::max/min, whose NaN handling doubled the cost of this hot loop; a NaN
        // (0 · ∞ on a slab boundary) simply fails both comparisons and leaves the interval as it was.
        if near > t0 {
            t0 = near;
        }
        if far < t1 {
            t1 = far;
        }
    }
    (t0 <= t1).then_some(t0)
}

impl Scene {
    /// A scene from objects and lights.
    pub fn new(objects: Vec<Object>, lights: Vec<Light>, ambient: f32) -> Self {
        let bounds: Vec<[f32; 6]> = objects.iter().map(|o| o.world_bounds().map(|v| v as f32)).collect();
        // Rooms enclose everything and are hit by every ray: they stay outside the hierarchy.
        let (unbounded, order): (Vec<usize>, Vec<usize>) = (0..objects.len()).partition(|&i| objects[i].inward);
        let bvh = Bvh::new(order, &bounds);
        Scene { objects, lights, ambient, bounds, bvh, unbounded }
    }

    /// A hierarchy over the bounded objects whose world bounds pass `keep` (for example those in a view frustum:
    /// primary rays need only those, which shortens their traversal).
    pub fn subset(&self, keep: impl Fn(&[f32; 6]) -> bool) -> Bvh {
        let order = self.bvh.order.iter().copied().filter(|&i| keep(&self.bounds[i])).collect();
        Bvh::new(order, &self.bounds)
    }

    /// The nearest hit of the ray `origin + t·direction` (direction of unit length), skipping object `skip`.
    pub fn trace(&self, origin: &Point3<f64>, direction: &Vector3<f64>, skip: Option<usize>) -> Option<Hit> {
        self.trace_in(&self.bvh, origin, direction, skip, None)
    }

    /// [`Scene::trace`] with a choice of hierarchy, testing object `hint` first: neighbouring primary rays mostly hit the same object, and a
    /// close first hit lets the traversal skip everything behind it.
    /// The search covers the rooms and the objects of `bvh` (the scene's own, or a [`Scene::subset`]).
    pub fn trace_in(
        &self,
        bvh: &Bvh,
        origin: &Point3<f64>,
        direction: &Vector3<f64>,
        skip: Option<usize>,
        hint: Option<usize>,
    ) -> Option<Hit> {
        let mut best_t = f64::INFINITY;
        let mut best = None;
        let test = |i: usize, best_t: &mut f64, best: &mut Option<Hit>| {
            if Some(i) == skip {
                return;
            }
            let object = &self.objects[i];
            if let Some((t, n, s, uv)) = object.intersect(origin, direction, *best_t) {
                *best_t = t;
                *best = Some(Hit {
                    t,
                    object: i,
                    surface: s,
                    normal: object.world_from_object.rotation * n,
                    uv_metres: uv,
                });
            }
        };
        if let Some(h) = hint.filter(|&h| h < self.objects.len()) {
            test(h, &mut best_t, &mut best);
        }
        for &i in &self.unbounded {
            if Some(i) != hint {
                test(i, &mut best_t, &mut best);
            }
        }
        if bvh.nodes.is_empty() {
            return best;
        }
        let o = [origin.x as f32, origin.y as f32, origin.z as f32];
        let inv = [1.0 / direction.x as f32, 1.0 / direction.y as f32, 1.0 / direction.z as f32];
        let mut stack = [0usize; 128];
        let mut top = 0;
        if slab(&bvh.nodes[0].bounds, &o, &inv, best_t as f32 + 1e-3).is_some() {
            stack[0] = 0;
            top = 1;
        }
        while top > 0 {
            top -= 1;
            let node = &bvh.nodes[stack[top]];
            if node.count > 0 {
                for &i in &bvh.order[node.first..node.first + node.count] {
                    if slab(&self.bounds[i], &o, &inv, best_t as f32 + 1e-3).is_some() {
                        test(i, &mut best_t, &mut best);
                    }
                }
                continue;
            }
            let limit = best_t as f32 + 1e-3;
            let (l, r) = (
                slab(&bvh.nodes[node.left].bounds, &o, &inv, limit),
                slab(&bvh.nodes[node.right].bounds, &o, &inv, limit),
            );
            // Push the farther child first so the nearer one is searched first and tightens `best_t`.
            match (l, r) {
                (Some(a), Some(b)) => {
                    let (near, far) = if a <= b { (node.left, node.right) } else { (node.right, node.left) };
                    stack[top] = far;
                    stack[top + 1] = near;
                    top += 2;
                }
                (Some(_), None) => {
                    stack[top] = node.left;
                    top += 1;
                }
                (None, Some(_)) => {
                    stack[top] = node.right;
                    top += 1;
                }
                (None, None) => {}
            }
        }
        best
    }
}

fn surface_area(b: &[f32; 6]) -> f32 {
    let (x, y, z) = ((b[3] - b[0]).max(0.0), (b[4] - b[1]).max(0.0), (b[5] - b[2]).max(0.0));
    x * y + y * z + z * x
}

const EMPTY: [f32; 6] =
    [f32::INFINITY, f32::INFINITY, f32::INFINITY, f32::NEG_INFINITY, f32::NEG_INFINITY, f32::NEG_INFINITY];

/// Builds the hierarchy over `order[start..end]` with the surface-area heuristic (12 bins along the longest axis of
/// the centroids); returns the node index. Against median splits it gained about 10% on the office preset.
fn build(nodes: &mut Vec<Node>, order: &mut [usize], start: usize, end: usize, bounds: &[[f32; 6]]) -> usize {
    let b = order[start..end].iter().fold(EMPTY, |acc, &i| union(&acc, &bounds[i]));
    let index = nodes.len();
    nodes.push(Node { bounds: b, first: start, count: end - start, left: 0, right: 0 });
    let n = end - start;
    if n <= LEAF_SIZE {
        return index;
    }
    let centre = |i: usize, k: usize| 0.5 * (bounds[i][k] + bounds[i][k + 3]);
    let range = |k: usize| {
        order[start..end]
            .iter()
            .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), &i| (lo.min(centre(i, k)), hi.max(centre(i, k))))
    };
    let axis = (0..3).max_by(|&a, &c| {
        let (ra, rc) = (range(a), range(c));
        (ra.1 - ra.0).total_cmp(&(rc.1 - rc.0))
    });
    let axis = axis.unwrap_or(0);
    let (lo, hi) = range(axis);
    order[start..end].sort_by(|&a, &c| centre(a, axis).total_cmp(&centre(c, axis)));
    let mut mid = (start + end) / 2;
    if hi > lo {
        // Evaluate the split before each position where the bin changes.
        const BINS: usize = 12;
        let bin = |i: usize| (((centre(i, axis) - lo) / (hi - lo) * BINS as f32) as usize).min(BINS - 1);
        let mut best_cost = surface_area(&b) * n as f32;
        let mut prefix = vec![EMPTY; n + 1];
        for k in 0..n {
            prefix[k + 1] = union(&prefix[k], &bounds[order[start + k]]);
        }
        let mut suffix = EMPTY;
        for k in (1..n).rev() {
            suffix = union(&suffix, &bounds[order[start + k]]);
            if bin(order[start + k]) == bin(order[start + k - 1]) {
                continue;
            }
            let cost = surface_area(&prefix[k]) * k as f32 + surface_area(&suffix) * (n - k) as f32;
            if cost < best_cost {
                best_cost = cost;
                mid = start + k;
            }
        }
    }
    let left = build(nodes, order, start, mid, bounds);
    let right = build(nodes, order, mid, end, bounds);
    nodes[index] = Node { bounds: b, first: 0, count: 0, left, right };
    index
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion};

    fn object(shape: Shape, at: [f64; 3], yaw: f64, inward: bool) -> Object {
        Object {
            name: "test".into(),
            shape,
            world_from_object: Isometry3::from_parts(
                Translation3::new(at[0], at[1], at[2]),
                UnitQuaternion::from_euler_angles(0.0, 0.0, yaw),
            ),
            surfaces: vec![Surface::plain(Material::Wood)],
            inward,
        }
    }

    #[test]
    fn analytic_distances_to_box_cylinder_sphere_and_room() {
        let scene = Scene::new(
            vec![
                object(Shape::Box { half: [0.5, 0.5, 0.5] }, [3.0, 0.0, 0.0], 0.3, false),
                object(Shape::Cylinder { radius: 0.25, half_height: 1.0 }, [0.0, 2.0, 0.0], 0.0, false),
                object(Shape::Sphere { radius: 0.5 }, [0.0, -4.0, 0.0], 0.0, false),
                object(Shape::Box { half: [10.0, 10.0, 3.0] }, [0.0, 0.0, 0.0], 0.0, true),
            ],
            vec![],
            0.3,
        );
        let o = Point3::origin();
        // Rotated box: distance along x to its near face is 3 - 0.5/cos(0.3)... the face is rotated, solve exactly.
        let hit = scene.trace(&o, &Vector3::x(), None).unwrap();
        assert_eq!(hit.object, 0);
        let expected = 3.0 - 0.5 / 0.3f64.cos();
        assert!((hit.t - expected).abs() < 1e-9, "{} vs {expected}", hit.t);
        let hit = scene.trace(&o, &Vector3::y(), None).unwrap();
        assert!((hit.t - 1.75).abs() < 1e-9 && hit.object == 1);
        assert!((hit.normal - Vector3::new(0.0, -1.0, 0.0)).norm() < 1e-9);
        let hit = scene.trace(&o, &-Vector3::y(), None).unwrap();
        assert!((hit.t - 3.5).abs() < 1e-9 && hit.object == 2);
        // Straight up: the room's ceiling at 3 m, seen from inside.
        let hit = scene.trace(&o, &Vector3::z(), None).unwrap();
        assert!((hit.t - 3.0).abs() < 1e-9 && hit.object == 3);
        assert_eq!(hit.surface, 5, "+z face");
        assert!((hit.normal - Vector3::new(0.0, 0.0, -1.0)).norm() < 1e-9, "normal faces the viewer");
        // Skipping the box shows what is behind it: the room wall at x = 10.
        let hit = scene.trace(&o, &Vector3::x(), Some(0)).unwrap();
        assert!((hit.t - 10.0).abs() < 1e-9);
    }
}
