//! Room generator: walls, floor, ceiling, windows and doors, furniture from boxes, cylinders and spheres, each part
//! with a plausible material, for a few named presets.

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use matfusion_core::Material::{self, *};

use crate::rng::Rng;
use crate::scene::{Finish, Light, Object, Scene, Shape, Surface};

/// Named scene families.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Preset {
    /// Desks, monitors, chairs, shelves of books, a sofa, plants, a person, windows.
    #[default]
    Office,
    /// Lab benches with stone tops, bottles, metal cabinets, a sink, a person.
    Lab,
    /// Counters, a sink, a fridge, a table with fruit, tiles.
    Kitchen,
    /// A long narrow space with doors, posters, a bench, a mirror.
    Corridor,
    /// Concrete, brick, painted metal: drums, pipes, crates, warning signs, puddles, an observation window.
    Decommissioning,
}

impl Preset {
    /// All presets.
    pub const ALL: [Preset; 5] =
        [Preset::Office, Preset::Lab, Preset::Kitchen, Preset::Corridor, Preset::Decommissioning];

    /// Parses a preset name.
    pub fn from_name(name: &str) -> Option<Preset> {
        Preset::ALL.into_iter().find(|p| p.name() == name.to_ascii_lowercase())
    }

    /// The preset's name.
    pub fn name(self) -> &'static str {
        match self {
            Preset::Office => "office",
            Preset::Lab => "lab",
            Preset::Kitchen => "kitchen",
            Preset::Corridor => "corridor",
            Preset::Decommissioning => "decommissioning",
        }
    }
}

/// A generated room: the scene and the region the camera may move in.
#[derive(Debug, Clone)]
pub struct GeneratedScene {
    /// Objects and lights.
    pub scene: Scene,
    /// Room size (x, y, z), metres; the room spans `[0, size]`.
    pub room_size: Vector3<f64>,
    /// Centre of the free region (z = 0).
    pub free_centre: Vector3<f64>,
    /// Half extents of the free region (z unused).
    pub free_half: Vector3<f64>,
}

/// Materials each preset draws its room surfaces from.
struct Palette {
    size: ([f64; 2], [f64; 2], [f64; 2]),
    walls: &'static [Material],
    floor: &'static [Material],
    ceiling: &'static [Material],
}

fn palette(preset: Preset) -> Palette {
    match preset {
        Preset::Office => Palette {
            size: ([5.0, 7.0], [4.5, 6.0], [2.7, 3.0]),
            walls: &[Painted, Wallpaper, Painted],
            floor: &[Carpet, Wood, Carpet],
            ceiling: &[Painted],
        },
        Preset::Lab => Palette {
            size: ([6.0, 8.0], [5.0, 6.5], [2.8, 3.2]),
            walls: &[Painted, Tile],
            floor: &[Tile, Stone],
            ceiling: &[Painted],
        },
        Preset::Kitchen => Palette {
            size: ([4.5, 5.5], [4.0, 5.0], [2.6, 2.8]),
            walls: &[Tile, Wallpaper, Painted],
            floor: &[Tile, Stone, Wood],
            ceiling: &[Painted],
        },
        Preset::Corridor => Palette {
            size: ([2.6, 3.0], [8.0, 10.0], [2.6, 2.9]),
            walls: &[Painted, Brick],
            floor: &[Tile, Stone, Carpet],
            ceiling: &[Painted],
        },
        Preset::Decommissioning => Palette {
            size: ([7.0, 9.0], [6.0, 8.0], [3.5, 4.5]),
            walls: &[Stone, Brick, Painted],
            floor: &[Stone],
            ceiling: &[Stone, Painted],
        },
    }
}

/// Builds objects in a local frame placed in the world.
struct Builder {
    rng: Rng,
    objects: Vec<Object>,
}

/// Where a piece of furniture stands: footprint centre on the floor and heading (local +y faces the room).
#[derive(Clone, Copy)]
struct Place {
    x: f64,
    y: f64,
    yaw: f64,
}

impl Place {
    fn frame(&self) -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::new(self.x, self.y, 0.0),
            UnitQuaternion::from_euler_angles(0.0, 0.0, self.yaw),
        )
    }
}

impl Builder {
    fn surface(&mut self, material: Material) -> Surface {
        let tint = self.rng.range(0.9, 1.1) as f32;
        Surface {
            material,
            texture: self.rng.below(64),
            uv_scale: self.rng.range(0.8, 1.25) as f32,
            uv_rotation: if self.rng.chance(0.5) { 0.0 } else { self.rng.range(0.0, std::f64::consts::TAU) as f32 },
            uv_offset: [self.rng.unit() as f32, self.rng.unit() as f32],
            gain: [0, 1, 2].map(|_| tint * self.rng.range(0.94, 1.06) as f32),
            finish: Finish::typical(material),
        }
    }

    fn push(&mut self, name: &str, shape: Shape, world_from_object: Isometry3<f64>, material: Material) {
        let surface = self.surface(material);
        self.objects.push(Object {
            name: name.into(),
            shape,
            world_from_object,
            surfaces: vec![surface],
            inward: false,
        });
    }

    /// A box of `size` whose centre is at `centre` in the place's frame.
    fn cuboid(&mut self, name: &str, place: Place, centre: [f64; 3], size: [f64; 3], material: Material) {
        let pose = place.frame() * Translation3::new(centre[0], centre[1], centre[2]);
        self.push(name, Shape::Box { half: size.map(|s| s * 0.5) }, pose, material);
    }

    /// An upright cylinder standing on `base` (place frame).
    fn cylinder(&mut self, name: &str, place: Place, base: [f64; 3], radius: f64, height: f64, material: Material) {
        let pose = place.frame() * Translation3::new(base[0], base[1], base[2] + height * 0.5);
        self.push(name, Shape::Cylinder { radius, half_height: height * 0.5 }, pose, material);
    }

    /// A horizontal cylinder (axis along the place's x) centred at `centre`.
    fn bar(&mut self, name: &str, place: Place, centre: [f64; 3], radius: f64, length: f64, material: Material) {
        let pose = place.frame()
            * Translation3::new(centre[0], centre[1], centre[2])
            * UnitQuaternion::from_euler_angles(0.0, std::f64::consts::FRAC_PI_2, 0.0);
        self.push(name, Shape::Cylinder { radius, half_height: length * 0.5 }, pose, material);
    }

    fn sphere(&mut self, name: &str, place: Place, centre: [f64; 3], radius: f64, material: Material) {
        let pose = place.frame() * Translation3::new(centre[0], centre[1], centre[2]);
        self.push(name, Shape::Sphere { radius }, pose, material);
    }

    fn pick(&mut self, items: &[Material]) -> Material {
        *self.rng.pick(items)
    }
}

/// Furniture kinds, with their footprint (width along the wall, depth into the room).
#[derive(Debug, Clone, Copy, PartialEq)]
enum Piece {
    Desk,
    Shelf,
    Cabinet,
    Counter,
    Sink,
    Fridge,
    Sofa,
    Chair,
    Lamp,
    Plant,
    Person,
    Mirror,
    Window,
    GlassWindow,
    Door,
    Poster,
    Bench,
    Drum,
    Pipes,
    Crates,
    Sign,
    Bin,
}

impl Piece {
    fn footprint(self) -> (f64, f64) {
        match self {
            Piece::Desk => (1.4, 0.7),
            Piece::Shelf => (1.0, 0.35),
            Piece::Cabinet => (0.9, 0.5),
            Piece::Counter => (1.2, 0.6),
            Piece::Sink => (0.9, 0.6),
            Piece::Fridge => (0.7, 0.65),
            Piece::Sofa => (1.8, 0.85),
            Piece::Chair => (0.5, 0.5),
            Piece::Lamp => (0.4, 0.4),
            Piece::Plant => (0.65, 0.65),
            Piece::Person => (0.6, 0.4),
            Piece::Mirror => (0.7, 0.05),
            Piece::Window | Piece::GlassWindow => (1.2, 0.08),
            Piece::Door => (0.9, 0.06),
            Piece::Poster => (0.6, 0.02),
            Piece::Bench => (1.5, 0.45),
            Piece::Drum => (0.65, 0.65),
            Piece::Pipes => (2.0, 0.3), // the puddle in front extends 0.9 m into the room
            Piece::Crates => (1.2, 0.8),
            Piece::Sign => (0.5, 0.02),
            Piece::Bin => (0.4, 0.4),
        }
    }

    /// Whether it hangs on the wall above other things (and so needs no floor slot of its own).
    fn on_wall(self) -> bool {
        matches!(self, Piece::Mirror | Piece::Poster | Piece::Sign | Piece::Window | Piece::GlassWindow)
    }
}

fn pieces(preset: Preset) -> Vec<Piece> {
    use Piece::*;
    match preset {
        Preset::Office => vec![
            Desk,
            Chair,
            Desk,
            Shelf,
            Shelf,
            Sofa,
            Plant,
            Person,
            Lamp,
            Bin,
            Cabinet,
            Window,
            GlassWindow,
            Poster,
            Mirror,
            Door,
        ],
        Preset::Lab => vec![
            Counter,
            Counter,
            Sink,
            Cabinet,
            Cabinet,
            Shelf,
            Person,
            Plant,
            Bin,
            Chair,
            Desk,
            GlassWindow,
            Window,
            Sign,
            Door,
        ],
        Preset::Kitchen => vec![
            Counter,
            Sink,
            Counter,
            Fridge,
            Cabinet,
            Shelf,
            Plant,
            Chair,
            Bin,
            Window,
            GlassWindow,
            Mirror,
            Poster,
            Door,
        ],
        Preset::Corridor => {
            vec![Door, Bench, Plant, Door, Cabinet, Bin, Person, Shelf, Door, Mirror, Poster, Window, Poster, Sign]
        }
        Preset::Decommissioning => {
            vec![Drum, Drum, Pipes, Crates, Cabinet, Drum, Shelf, Person, Bin, Crates, Sign, Sign, GlassWindow, Door]
        }
    }
}

/// Generates the room of `preset` for `seed`.
pub fn generate(preset: Preset, seed: u64) -> GeneratedScene {
    let mut b = Builder { rng: Rng::derive(seed, preset as u64), objects: Vec::new() };
    let pal = palette(preset);
    let size = Vector3::new(
        b.rng.range(pal.size.0[0], pal.size.0[1]),
        b.rng.range(pal.size.1[0], pal.size.1[1]),
        b.rng.range(pal.size.2[0], pal.size.2[1]),
    );

    // The room: a box seen from inside, one surface per face (−x, +x, −y, +y, floor, ceiling).
    let wall = b.pick(pal.walls);
    let accent = b.pick(pal.walls);
    let floor = b.pick(pal.floor);
    let ceiling = b.pick(pal.ceiling);
    let wall_surface = b.surface(wall);
    let surfaces = vec![
        wall_surface.clone(),
        b.surface(accent),
        wall_surface.clone(),
        wall_surface,
        b.surface(floor),
        b.surface(ceiling),
    ];
    b.objects.push(Object {
        name: "room".into(),
        shape: Shape::Box { half: [size.x * 0.5, size.y * 0.5, size.z * 0.5] },
        world_from_object: Isometry3::translation(size.x * 0.5, size.y * 0.5, size.z * 0.5),
        surfaces,
        inward: true,
    });

    place_along_walls(&mut b, preset, &size);
    place_centre(&mut b, preset, &size);

    let mut lights = Vec::new();
    let (nx, ny) = (((size.x / 3.0).round() as usize).max(1), ((size.y / 3.0).round() as usize).max(1));
    let warm = b.rng.range(0.9, 1.0) as f32;
    for i in 0..nx {
        for j in 0..ny {
            let intensity = (0.9 / (nx * ny) as f32).max(0.3);
            lights.push(Light {
                position: [size.x * (i as f64 + 0.5) / nx as f64, size.y * (j as f64 + 0.5) / ny as f64, size.z - 0.3],
                intensity: [intensity, intensity * warm, intensity * warm * warm],
            });
        }
    }
    let margin = if preset == Preset::Corridor { 1.0 } else { 1.35 };
    let free_half = Vector3::new((size.x * 0.5 - margin).max(0.15), (size.y * 0.5 - margin).max(0.15), 0.0);
    GeneratedScene {
        scene: Scene::new(b.objects, lights, 0.35),
        room_size: size,
        free_centre: Vector3::new(size.x * 0.5, size.y * 0.5, 0.0),
        free_half,
    }
}

/// Walks the four walls and gives each piece a slot; wall-hung pieces go above whatever stands below them.
fn place_along_walls(b: &mut Builder, preset: Preset, size: &Vector3<f64>) {
    // Walls as (start, direction along the wall, inward normal, length).
    let walls = [
        (Vector3::new(0.0, 0.0, 0.0), Vector3::x(), Vector3::y(), size.x),
        (Vector3::new(size.x, 0.0, 0.0), Vector3::y(), -Vector3::x(), size.y),
        (Vector3::new(size.x, size.y, 0.0), -Vector3::x(), -Vector3::y(), size.x),
        (Vector3::new(0.0, size.y, 0.0), -Vector3::y(), Vector3::x(), size.y),
    ];
    let mut cursor = [0.3f64; 4];
    let mut hung = [0.5f64; 4];
    for (k, piece) in pieces(preset).into_iter().enumerate() {
        let (width, depth) = piece.footprint();
        // Try walls starting from a rotating index so pieces spread around the room.
        for attempt in 0..4 {
            let w = (k + attempt) % 4;
            let (start, along, inward, length) = walls[w];
            let slot = if piece.on_wall() { &mut hung[w] } else { &mut cursor[w] };
            if *slot + width + 0.3 > length {
                continue;
            }
            let centre = start + along * (*slot + width * 0.5) + inward * (depth * 0.5 + 0.01);
            *slot += width + b.rng.range(0.1, 0.4);
            let yaw = inward.y.atan2(inward.x) - std::f64::consts::FRAC_PI_2;
            build_piece(b, piece, Place { x: centre.x, y: centre.y, yaw }, size.z);
            break;
        }
    }
}

/// Items in the middle of the room, kept below the camera's height.
fn place_centre(b: &mut Builder, preset: Preset, size: &Vector3<f64>) {
    let centre = Place { x: size.x * 0.5, y: size.y * 0.5, yaw: b.rng.range(-0.3, 0.3) };
    if preset == Preset::Corridor {
        let rug = b.pick(&[Carpet, Carpet, Fabric]);
        b.cuboid("runner rug", centre, [0.0, 0.0, 0.005], [1.0, size.y * 0.6, 0.01], rug);
        return;
    }
    if preset == Preset::Decommissioning {
        let water = Water;
        b.cuboid("puddle", centre, [0.4, -0.3, 0.003], [1.2, 0.9, 0.006], water);
        b.cuboid("crate", centre, [-0.8, 0.6, 0.3], [0.6, 0.6, 0.6], Wood);
        b.cuboid("warning crate", centre, [-0.8, 0.6, 0.7], [0.4, 0.4, 0.2], Other);
        return;
    }
    let rug = b.pick(&[Carpet, Carpet, Fabric]);
    b.cuboid("rug", centre, [0.0, 0.0, 0.005], [2.0, 1.5, 0.01], rug);
    let top = match preset {
        Preset::Kitchen => b.pick(&[Wood, PolishedStone, Glass]),
        Preset::Lab => b.pick(&[Metal, PolishedStone]),
        _ => b.pick(&[Wood, Glass, Wood]),
    };
    table(b, centre, 1.2, 0.8, 0.75, top);
    let on_top = 0.77;
    b.cylinder("fruit bowl", centre, [0.2, 0.1, on_top], 0.13, 0.06, Ceramic);
    for (i, (dx, dy)) in [(0.15, 0.08), (0.24, 0.12), (0.2, 0.02), (0.18, 0.16)].into_iter().enumerate() {
        b.sphere(&format!("fruit {i}"), centre, [dx, dy, on_top + 0.09], 0.045, Food);
    }
    b.cuboid("papers", centre, [-0.3, -0.1, on_top + 0.003], [0.3, 0.21, 0.006], Paper);
    b.cylinder("mug", centre, [-0.35, 0.2, on_top], 0.04, 0.1, Ceramic);
    let bottle = b.pick(&[Glass, Plastic]);
    b.cylinder("bottle", centre, [0.0, 0.25, on_top], 0.035, 0.25, bottle);
    b.cylinder("water in jug", centre, [-0.1, -0.25, on_top], 0.06, 0.14, Water);
}

fn table(b: &mut Builder, place: Place, w: f64, d: f64, h: f64, top: Material) {
    b.cuboid("table top", place, [0.0, 0.0, h - 0.02], [w, d, 0.04], top);
    let legs = b.pick(&[Wood, Metal]);
    for (sx, sy) in [(-1.0, -1.0), (1.0, -1.0), (-1.0, 1.0), (1.0, 1.0)] {
        b.cylinder("table leg", place, [sx * (w * 0.5 - 0.05), sy * (d * 0.5 - 0.05), 0.0], 0.025, h - 0.04, legs);
    }
}

fn chair(b: &mut Builder, place: Place) {
    let (seat, frame) = (b.pick(&[Leather, Fabric, Plastic, Wood]), b.pick(&[Metal, Wood, Plastic]));
    b.cuboid("chair seat", place, [0.0, 0.0, 0.45], [0.45, 0.45, 0.06], seat);
    b.cuboid("chair back", place, [0.0, -0.2, 0.75], [0.45, 0.05, 0.55], seat);
    for (sx, sy) in [(-1.0, -1.0), (1.0, -1.0), (-1.0, 1.0), (1.0, 1.0)] {
        b.cylinder("chair leg", place, [sx * 0.19, sy * 0.19, 0.0], 0.018, 0.42, frame);
    }
}

fn books(b: &mut Builder, place: Place, x0: f64, x1: f64, y: f64, z: f64, max_h: f64) {
    let mut x = x0;
    while x < x1 - 0.05 {
        let t = b.rng.range(0.02, 0.06);
        let h = b.rng.range(0.6, 1.0) * max_h;
        if b.rng.chance(0.8) {
            let cover = b.pick(&[Paper, Paper, Paper, Leather, Fabric]);
            b.cuboid("book", place, [x + t * 0.5, y, z + h * 0.5], [t, 0.2, h], cover);
        } else if b.rng.chance(0.5) {
            let m = b.pick(&[Glass, Plastic, Ceramic]);
            b.cylinder("bottle", place, [x + 0.04, y, z], 0.035, h, m);
            x += 0.05;
        }
        x += t + 0.003;
    }
}

fn person(b: &mut Builder, place: Place) {
    let clothes = b.pick(&[Fabric, Fabric, Plastic]);
    let trousers = b.pick(&[Fabric, Leather]);
    for sx in [-0.09, 0.09] {
        b.cylinder("leg", place, [sx, 0.0, 0.0], 0.07, 0.85, trousers);
        b.cylinder("arm", place, [sx * 2.6, 0.0, 0.8], 0.045, 0.6, clothes);
        b.sphere("hand", place, [sx * 2.6, 0.0, 0.78], 0.05, Skin);
    }
    b.cuboid("torso", place, [0.0, 0.0, 1.12], [0.4, 0.24, 0.56], clothes);
    b.cylinder("neck", place, [0.0, 0.0, 1.4], 0.05, 0.08, Skin);
    b.sphere("head", place, [0.0, 0.02, 1.58], 0.11, Skin);
    b.sphere("hair", place, [0.0, -0.04, 1.63], 0.12, Hair);
}

fn build_piece(b: &mut Builder, piece: Piece, place: Place, room_h: f64) {
    let (w, d) = piece.footprint();
    match piece {
        Piece::Desk => {
            let top = b.pick(&[Wood, Wood, Plastic, Glass]);
            table(b, place, w, d, 0.74, top);
            b.cuboid("monitor", place, [0.0, -0.15, 0.98], [0.55, 0.04, 0.34], Plastic);
            b.cuboid("monitor stand", place, [0.0, -0.15, 0.78], [0.08, 0.08, 0.1], Metal);
            b.cuboid("keyboard", place, [0.0, 0.12, 0.755], [0.42, 0.14, 0.02], Plastic);
            b.cuboid("papers", place, [0.45, 0.1, 0.743], [0.21, 0.3, 0.006], Paper);
            b.cylinder("mug", place, [-0.5, 0.1, 0.74], 0.04, 0.1, Ceramic);
            chair(b, place.offset(0.0, 0.55));
        }
        Piece::Shelf => {
            let m = b.pick(&[Wood, Wood, Metal, Painted]);
            let h = 1.8;
            for sx in [-0.5, 0.5] {
                b.cuboid("shelf side", place, [sx * (w - 0.02), 0.0, h * 0.5], [0.02, d, h], m);
            }
            b.cuboid("shelf back", place, [0.0, -d * 0.5 + 0.01, h * 0.5], [w, 0.02, h], m);
            for level in 0..5 {
                let z = 0.05 + level as f64 * 0.42;
                b.cuboid("shelf board", place, [0.0, 0.0, z], [w - 0.04, d, 0.02], m);
                if level < 4 {
                    books(b, place, -w * 0.5 + 0.03, w * 0.5 - 0.03, 0.0, z + 0.01, 0.32);
                }
            }
        }
        Piece::Cabinet => {
            let m = b.pick(&[Wood, Metal, Painted, Plastic]);
            b.cuboid("cabinet", place, [0.0, 0.0, 0.45], [w, d, 0.9], m);
            b.cuboid("cabinet door", place, [-w * 0.25, d * 0.5 + 0.005, 0.45], [w * 0.48, 0.01, 0.84], m);
            b.cuboid("cabinet door", place, [w * 0.25, d * 0.5 + 0.005, 0.45], [w * 0.48, 0.01, 0.84], m);
            b.cylinder("handle", place, [-0.04, d * 0.5 + 0.02, 0.5], 0.01, 0.15, Metal);
            // Foliage here stands for "a small plant on the cabinet".
            let on = b.pick(&[Foliage, Other, Ceramic, Plastic]);
            if on == Foliage {
                build_small_plant(b, place.offset(0.25, 0.0), 0.9);
            } else {
                b.cuboid("box on cabinet", place, [-0.2, 0.0, 1.0], [0.3, 0.25, 0.2], on);
            }
        }
        Piece::Counter | Piece::Sink => {
            let body = b.pick(&[Wood, Plastic, Painted, Metal]);
            b.cuboid("counter", place, [0.0, 0.0, 0.44], [w, d, 0.88], body);
            let top = b.pick(&[PolishedStone, PolishedStone, Wood, Metal]);
            if piece == Piece::Sink {
                let basin = b.pick(&[Metal, Ceramic]);
                b.cuboid("counter top", place, [0.0, -d * 0.35, 0.9], [w, d * 0.3, 0.04], top);
                b.cuboid("counter top", place, [0.0, d * 0.4, 0.9], [w, d * 0.2, 0.04], top);
                b.cuboid("basin", place, [0.0, 0.0, 0.9], [w - 0.1, d * 0.5, 0.04], basin);
                b.cuboid("water in basin", place, [0.0, 0.0, 0.925], [w - 0.14, d * 0.46, 0.01], Water);
                b.cylinder("tap", place, [0.0, -d * 0.35, 0.92], 0.015, 0.25, Metal);
            } else {
                b.cuboid("counter top", place, [0.0, 0.0, 0.9], [w, d, 0.04], top);
                // What stands on a counter: fruit, a loaf, a bottle, a mug.
                let on = 0.92;
                b.cylinder("fruit bowl", place, [-0.3, 0.05, on], 0.14, 0.06, Ceramic);
                for (i, dx) in [-0.38, -0.3, -0.22].into_iter().enumerate() {
                    b.sphere(&format!("fruit {i}"), place, [dx, 0.05, on + 0.09], 0.05, Food);
                }
                b.cuboid("loaf", place, [0.05, 0.0, on + 0.05], [0.25, 0.12, 0.1], Food);
                let bottle = b.pick(&[Glass, Plastic]);
                b.cylinder("bottle", place, [0.3, -0.1, on], 0.035, 0.28, bottle);
                b.cylinder("mug", place, [0.4, 0.1, on], 0.04, 0.1, Ceramic);
            }
        }
        Piece::Fridge => {
            let m = b.pick(&[Metal, Plastic]);
            b.cuboid("fridge", place, [0.0, 0.0, 0.9], [w, d, 1.8], m);
        }
        Piece::Sofa => {
            let m = b.pick(&[Fabric, Leather, Fabric]);
            b.cuboid("sofa base", place, [0.0, 0.05, 0.22], [w, d - 0.1, 0.3], m);
            b.cuboid("sofa back", place, [0.0, -d * 0.5 + 0.1, 0.6], [w, 0.2, 0.6], m);
            for sx in [-0.5, 0.5] {
                b.cuboid("sofa arm", place, [sx * (w - 0.15), 0.05, 0.5], [0.15, d - 0.1, 0.3], m);
            }
            let cushion = b.pick(&[Fabric, Leather]);
            b.cuboid("cushion", place, [-0.4, 0.1, 0.42], [0.65, 0.55, 0.12], cushion);
            b.cuboid("cushion", place, [0.4, 0.1, 0.42], [0.65, 0.55, 0.12], cushion);
        }
        Piece::Chair => chair(b, place),
        Piece::Lamp => {
            b.cylinder("lamp base", place, [0.0, 0.0, 0.0], 0.15, 0.03, Metal);
            b.cylinder("lamp pole", place, [0.0, 0.0, 0.03], 0.015, 1.4, Metal);
            let shade = b.pick(&[Fabric, Paper, Plastic]);
            b.cylinder("lamp shade", place, [0.0, 0.0, 1.4], 0.18, 0.25, shade);
        }
        Piece::Plant => build_small_plant(b, place, 0.0),
        Piece::Person => person(b, place),
        Piece::Mirror => {
            let frame = b.pick(&[Wood, Metal]);
            b.cuboid("mirror frame", place, [0.0, -0.02, 1.45], [w + 0.08, 0.02, 1.08], frame);
            b.cuboid("mirror", place, [0.0, -0.005, 1.45], [w, 0.01, 1.0], Mirror);
        }
        Piece::Window | Piece::GlassWindow => {
            let frame = b.pick(&[Wood, Metal, Plastic]);
            let z = 1.55f64.min(room_h - 0.8);
            b.cuboid("window frame", place, [0.0, -0.035, z], [w + 0.1, 0.01, 1.2], frame);
            b.cuboid("sky", place, [0.0, -0.03, z], [w, 0.01, 1.1], Sky);
            if piece == Piece::GlassWindow {
                b.cuboid("window pane", place, [0.0, 0.0, z], [w, 0.01, 1.1], Glass);
            }
        }
        Piece::Door => {
            b.cuboid("door", place, [0.0, 0.0, 1.02], [w, d, 2.04], Wood);
            b.sphere("door knob", place, [w * 0.38, d * 0.5 + 0.03, 1.0], 0.03, Metal);
        }
        Piece::Poster => {
            let m = b.pick(&[Paper, Paper, Other]);
            b.cuboid("poster", place, [0.0, 0.0, 1.5], [w, d, 0.8], m);
        }
        Piece::Sign => b.cuboid("warning sign", place, [0.0, 0.0, 1.6], [w, d, 0.35], Other),
        Piece::Bench => {
            let m = b.pick(&[Wood, Metal]);
            b.cuboid("bench seat", place, [0.0, 0.0, 0.44], [w, d, 0.05], m);
            for sx in [-0.45, 0.45] {
                b.cuboid("bench leg", place, [sx * w, 0.0, 0.21], [0.05, d, 0.42], Metal);
            }
        }
        Piece::Drum => {
            let m = b.pick(&[Metal, Metal, Plastic, Painted]);
            b.cylinder("drum", place, [0.0, 0.0, 0.0], 0.3, 0.88, m);
        }
        Piece::Pipes => {
            for (k, z) in [0.6, 1.0, 2.2].into_iter().enumerate() {
                let r = [0.08, 0.05, 0.12][k];
                let m = b.pick(&[Metal, Metal, Painted]);
                b.bar("pipe", place, [0.0, 0.0, z], r, w, m);
            }
            // A leak: a puddle on the floor in front of the pipes.
            b.cuboid("puddle", place, [0.2, 0.55, 0.003], [1.1, 0.7, 0.006], Water);
        }
        Piece::Crates => {
            b.cuboid("crate", place, [-0.3, 0.0, 0.3], [0.6, 0.6, 0.6], Wood);
            let m = b.pick(&[Plastic, Other, Wood]);
            b.cuboid("crate", place, [0.32, 0.0, 0.25], [0.55, 0.55, 0.5], m);
            b.cuboid("crate", place, [-0.3, 0.0, 0.8], [0.5, 0.5, 0.4], Other);
        }
        Piece::Bin => {
            let m = b.pick(&[Plastic, Metal]);
            b.cylinder("bin", place, [0.0, 0.0, 0.0], 0.17, 0.4, m);
        }
    }
}

fn build_small_plant(b: &mut Builder, place: Place, z: f64) {
    let pot = b.pick(&[Ceramic, Plastic, Ceramic]);
    let big = z == 0.0;
    let (r, h) = if big { (0.18, 0.35) } else { (0.08, 0.12) };
    b.cylinder("plant pot", place, [0.0, 0.0, z], r, h, pot);
    b.cylinder("soil", place, [0.0, 0.0, z + h], r * 0.9, 0.005, Stone);
    let leaves = if big { 3 } else { 1 };
    for i in 0..leaves {
        let a = i as f64 * 2.1;
        let lr = if big { 0.22 } else { 0.1 };
        b.sphere(
            "foliage",
            place,
            [
                0.08 * a.cos() * (i > 0) as u8 as f64,
                0.08 * a.sin() * (i > 0) as u8 as f64,
                z + h + lr * (1.0 + 0.8 * i as f64),
            ],
            lr,
            Foliage,
        );
    }
}

impl Place {
    /// The same place moved by (`dx`, `dy`) in its own frame.
    fn offset(self, dx: f64, dy: f64) -> Place {
        let (s, c) = self.yaw.sin_cos();
        Place { x: self.x + c * dx - s * dy, y: self.y + s * dx + c * dy, yaw: self.yaw }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn generation_is_deterministic_and_presets_differ() {
        let a = generate(Preset::Office, 3);
        let b = generate(Preset::Office, 3);
        assert_eq!(a.scene, b.scene);
        assert_ne!(generate(Preset::Office, 4).scene, a.scene);
        for preset in Preset::ALL {
            let g = generate(preset, 1);
            assert!(g.scene.objects.len() > 20, "{preset:?}: {} objects", g.scene.objects.len());
            // Everything lies inside the room.
            for o in &g.scene.objects[1..] {
                let bounds = o.world_bounds();
                for k in 0..3 {
                    assert!(
                        bounds[k] >= -1e-6 && bounds[k + 3] <= g.room_size[k] + 1e-6,
                        "{preset:?}: {} outside the room: {bounds:?}",
                        o.name
                    );
                }
            }
            // Nothing taller than the table's items stands in the camera's free region.
            for o in &g.scene.objects[1..] {
                let bounds = o.world_bounds();
                let inside_x =
                    bounds[3] > g.free_centre.x - g.free_half.x && bounds[0] < g.free_centre.x + g.free_half.x;
                let inside_y =
                    bounds[4] > g.free_centre.y - g.free_half.y && bounds[1] < g.free_centre.y + g.free_half.y;
                if inside_x && inside_y {
                    assert!(bounds[5] < 1.2, "{preset:?}: {} reaches {} m inside the free region", o.name, bounds[5]);
                }
            }
        }
    }
}
