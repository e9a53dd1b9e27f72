//! The synthetic material world: indoor rooms whose every surface has a known MINC material, textured with real
//! photographs from installed Debian packages (or procedural textures), rendered into RGB-D frames with
//! ground-truth depth, material labels and camera poses.
//!
//! The renderer is a ray caster (one primary ray per pixel; one bounce for mirrors and glass) over boxes,
//! cylinders and spheres, lit by ambient and point lights with Lambert and Blinn–Phong terms. Depth is degraded like
//! a Kinect v1's (axial noise growing with z², loss on glass, mirrors, sky, at grazing angles, behind depth edges and
//! beyond 4–5 m) unless clean depth is asked for. Everything is deterministic in the seed.
#![deny(missing_docs)]

pub mod generate;
pub mod gimp_pattern;
pub mod library;
pub mod patches;
pub mod path;
pub mod procedural;
pub mod render;
pub mod rng;
pub mod scene;
pub mod sequence;
pub mod sources;
pub mod texture;

pub use generate::{generate, GeneratedScene, Preset};
pub use library::{TextureLibrary, TextureSearch};
pub use path::{CameraPath, PathConfig, PathKind};
pub use render::{DepthNoiseConfig, RenderedView, Renderer};
pub use sequence::{write_tum_folder, Sequence, SynthConfig, SynthFrame};
