//! Rendered sequences: a scene, a camera path and sensor settings, written as a TUM RGB-D folder with labels.

use std::io::Write;
use std::path::Path;

use serde::{Deserialize, Serialize};

use matfusion_core::material::NUM_MATERIALS;
use matfusion_core::{DepthImage, Error, Image, PinholeCamera, Pose, Result, RgbdFrame, StampedPose};
use matfusion_io::atomic::{write_atomic, write_folder_atomically};
use matfusion_io::camera_file::{CameraFile, Preset as CameraPreset};
use matfusion_io::images::{write_png_u16, write_png_u8};
use matfusion_io::labels::write_label_png;
use matfusion_io::write_tum_trajectory;

use crate::generate::{generate, GeneratedScene, Preset};
use crate::library::TextureLibrary;
use crate::path::{CameraPath, PathConfig};
use crate::render::{sensor_depth, DepthNoiseConfig, RenderedView, Renderer};
use crate::rng::{hash64, Rng};

/// Depth scale of the written PNGs (TUM's).
pub const DEPTH_SCALE: f32 = 5000.0;

/// Everything that determines a rendered sequence; written as `scene.toml` so any frame can be re-rendered.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct SynthConfig {
    /// Scene family.
    pub preset: Preset,
    /// Seed of the room, the path and the sensor noise.
    pub seed: u64,
    /// Number of frames.
    pub frames: usize,
    /// Frame rate, Hz.
    pub fps: f64,
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Timestamp of the first frame, seconds.
    pub start_time: f64,
    /// Camera motion.
    pub path: PathConfig,
    /// Depth degradation (`enabled = false` for clean depth).
    pub depth_noise: DepthNoiseConfig,
    /// Average three sub-frame renders over half the frame interval.
    pub motion_blur: bool,
    /// Amplitude of the smooth auto-exposure gain change (0 = none).
    pub exposure_jitter: f32,
}

impl Default for SynthConfig {
    fn default() -> Self {
        SynthConfig {
            preset: Preset::Office,
            seed: 7,
            frames: 300,
            fps: 30.0,
            width: 640,
            height: 480,
            start_time: 0.0,
            path: PathConfig::default(),
            depth_noise: DepthNoiseConfig::default(),
            motion_blur: false,
            exposure_jitter: 0.05,
        }
    }
}

impl SynthConfig {
    /// Checks ranges, naming the first value out of its range.
    pub fn validate(&self) -> Result<()> {
        let finite_non_negative = |v: f64| v.is_finite() && v >= 0.0;
        let problem = if self.frames == 0 {
            Some("frames must be at least 1".to_string())
        } else if !(self.fps.is_finite() && self.fps > 0.0) {
            Some(format!("fps {} must be a finite number above zero", self.fps))
        } else if !(8..=8192).contains(&self.width) || !(8..=8192).contains(&self.height) {
            Some(format!("size {}x{} outside 8–8192 pixels per side", self.width, self.height))
        } else if !finite_non_negative(self.path.speed_mps) {
            Some(format!("speed {} m/s must be a finite number, zero or more", self.path.speed_mps))
        } else if !finite_non_negative(self.path.rotation_dps) {
            Some(format!("rotation {} °/s must be a finite number, zero or more", self.path.rotation_dps))
        } else {
            None
        };
        match problem {
            Some(problem) => Err(Error::Invalid(format!("invalid synth config: {problem}"))),
            None => Ok(()),
        }
    }

    /// TUM freiburg1's pinhole intrinsics (no distortion), scaled to the configured image size.
    pub fn camera(&self) -> PinholeCamera {
        let fr1 = CameraPreset::TumFreiburg1.camera();
        let (sx, sy) = (self.width as f64 / fr1.width as f64, self.height as f64 / fr1.height as f64);
        PinholeCamera::new(
            self.width,
            self.height,
            fr1.fx * sx,
            fr1.fy * sy,
            (fr1.cx + 0.5) * sx - 0.5,
            (fr1.cy + 0.5) * sy - 0.5,
        )
    }
}

/// One rendered frame as a sensor would deliver it, with its ground truth.
#[derive(Debug, Clone)]
pub struct SynthFrame {
    /// Seconds.
    pub timestamp: f64,
    /// Ground-truth `world_from_camera`.
    pub world_from_camera: Pose,
    /// Colour.
    pub colour: Image<u8>,
    /// Depth as written (u16, [`DEPTH_SCALE`] per metre, 0 = no measurement).
    pub depth: Image<u16>,
    /// Material per pixel.
    pub labels: Image<u8>,
    /// The clean render behind it.
    pub view: RenderedView,
}

/// A scene, a path and a camera, ready to render any frame.
pub struct Sequence<'a> {
    config: SynthConfig,
    generated: GeneratedScene,
    library: &'a TextureLibrary,
    path: CameraPath,
    camera: PinholeCamera,
}

impl<'a> Sequence<'a> {
    /// Generates the scene and path of `config`.
    pub fn new(config: &SynthConfig, library: &'a TextureLibrary) -> Result<Self> {
        config.validate()?;
        let generated = generate(config.preset, config.seed);
        let duration = config.frames as f64 / config.fps;
        let path = CameraPath::new(&config.path, duration, generated.free_centre, generated.free_half, config.seed);
        Ok(Sequence { camera: config.camera(), config: config.clone(), generated, library, path })
    }

    /// The generated room.
    pub fn scene(&self) -> &GeneratedScene {
        &self.generated
    }

    /// The camera.
    pub fn camera(&self) -> &PinholeCamera {
        &self.camera
    }

    /// Number of frames.
    pub fn frames(&self) -> usize {
        self.config.frames
    }

    /// Timestamp of frame `index`.
    pub fn timestamp(&self, index: usize) -> f64 {
        self.config.start_time + index as f64 / self.config.fps
    }

    /// Ground-truth pose of frame `index`.
    pub fn pose(&self, index: usize) -> Pose {
        self.path.pose_at(index as f64 / self.config.fps)
    }

    /// Renders frame `index`.
    pub fn render(&self, index: usize) -> SynthFrame {
        let t = index as f64 / self.config.fps;
        let renderer = Renderer::new(&self.generated.scene, self.library);
        let mut exposure_rng = Rng::derive(self.config.seed, 0xE1);
        let phase = exposure_rng.range(0.0, std::f64::consts::TAU);
        let exposure = 1.0
            + self.config.exposure_jitter
                * ((0.7 * t + phase).sin() * 0.7 + (1.9 * t + 2.0 * phase).sin() * 0.3) as f32;
        let pose = self.path.pose_at(t);
        let view = renderer.render(&self.camera, &pose, exposure);
        let colour = if self.config.motion_blur {
            let half = 0.25 / self.config.fps;
            let before = renderer.render(&self.camera, &self.path.pose_at(t - half), exposure);
            let after = renderer.render(&self.camera, &self.path.pose_at(t + half), exposure);
            let mut blurred = view.colour.clone();
            for ((v, &b), &c) in blurred.data_mut().iter_mut().zip(before.colour.data()).zip(after.colour.data()) {
                *v = ((*v as u16 + b as u16 + c as u16 + 1) / 3) as u8;
            }
            blurred
        } else {
            view.colour.clone()
        };
        let depth =
            sensor_depth(&view, &self.config.depth_noise, DEPTH_SCALE, hash64(self.config.seed ^ hash64(index as u64)));
        SynthFrame {
            timestamp: self.timestamp(index),
            world_from_camera: pose,
            colour,
            depth,
            labels: view.labels.clone(),
            view,
        }
    }
}

impl Sequence<'_> {
    /// Renders frame `index` as the RGB-D frame a reader of the written folder would return (ground truth and
    /// labels attached), for code that consumes frames directly.
    pub fn rgbd_frame(&self, index: usize) -> Result<RgbdFrame> {
        let f = self.render(index);
        let mut frame =
            RgbdFrame::new(index, f.timestamp, f.colour, DepthImage::new(f.depth, DEPTH_SCALE)?, self.camera)?;
        frame.ground_truth = Some(f.world_from_camera);
        frame.labels = Some(f.labels);
        Ok(frame)
    }
}

/// Per-class pixel counts over a sequence (index 23 counts unknown pixels).
pub type ClassHistogram = [u64; NUM_MATERIALS + 1];

/// Adds a label image to a histogram.
pub fn count_classes(histogram: &mut ClassHistogram, labels: &Image<u8>) {
    for &l in labels.data() {
        histogram[(l as usize).min(NUM_MATERIALS)] += 1;
    }
}

/// The contents of `scene.toml`.
#[derive(Serialize)]
struct SceneFile<'a> {
    generator: &'static str,
    config: &'a SynthConfig,
    textures: Vec<String>,
}

/// Writes the sequence as a TUM RGB-D folder at `out`: `rgb/`, `depth/`, `labels/`, `rgb.txt`, `depth.txt`,
/// `labels.txt`, `groundtruth.txt`, `camera.toml`, `scene.toml`, through [`write_folder_atomically`], so a failure
/// never leaves a half-written dataset; `out` must not exist or be empty.
/// `progress` is called after each frame.
pub fn write_tum_folder(sequence: &Sequence, out: &Path, mut progress: impl FnMut(usize)) -> Result<ClassHistogram> {
    write_folder_atomically(out, |dir| write_into(sequence, dir, &mut progress))
}

fn write_into(sequence: &Sequence, dir: &Path, progress: &mut impl FnMut(usize)) -> Result<ClassHistogram> {
    for sub in ["rgb", "depth", "labels"] {
        std::fs::create_dir_all(dir.join(sub)).map_err(|e| Error::io(dir.join(sub), e))?;
    }
    let config = &sequence.config;
    let mut histogram = [0u64; NUM_MATERIALS + 1];
    let mut poses = Vec::with_capacity(config.frames);
    let mut names = Vec::with_capacity(config.frames);
    for index in 0..config.frames {
        let frame = sequence.render(index);
        let name = format!("{:.6}.png", frame.timestamp);
        write_png_u8(&dir.join("rgb").join(&name), &frame.colour)?;
        write_png_u16(&dir.join("depth").join(&name), &frame.depth)?;
        write_label_png(&dir.join("labels").join(&name), &frame.labels)?;
        count_classes(&mut histogram, &frame.labels);
        poses.push(StampedPose { timestamp: frame.timestamp, world_from_camera: frame.world_from_camera });
        names.push((frame.timestamp, name));
        progress(index + 1);
    }
    for (list, folder, what) in [
        ("rgb.txt", "rgb", "color images"),
        ("depth.txt", "depth", "depth maps"),
        ("labels.txt", "labels", "material labels (u8 MINC class index, 255 = unknown)"),
    ] {
        write_atomic(&dir.join(list), |w| {
            writeln!(
                w,
                "# {what}\n# matfusion synth: preset {} seed {}\n# timestamp filename",
                config.preset.name(),
                config.seed
            )?;
            for (t, name) in &names {
                writeln!(w, "{t:.6} {folder}/{name}")?;
            }
            Ok(())
        })?;
    }
    write_tum_trajectory(&dir.join("groundtruth.txt"), &poses)?;
    let camera_file = CameraFile { camera: sequence.camera, depth_scale: Some(DEPTH_SCALE) };
    let camera_toml = toml::to_string(&camera_file).map_err(|e| Error::Invalid(e.to_string()))?;
    write_atomic(&dir.join("camera.toml"), |w| w.write_all(camera_toml.as_bytes()))?;
    let mut textures: Vec<String> = matfusion_core::Material::ALL
        .iter()
        .flat_map(|&m| sequence.library.textures(m).iter().map(move |t| format!("{}: {}", m.minc_name(), t.source)))
        .collect();
    textures.dedup();
    let scene = SceneFile { generator: concat!("matfusion-synth ", env!("CARGO_PKG_VERSION")), config, textures };
    let scene_toml = toml::to_string(&scene).map_err(|e| Error::Invalid(e.to_string()))?;
    write_atomic(&dir.join("scene.toml"), |w| w.write_all(scene_toml.as_bytes()))?;
    Ok(histogram)
}

/// Reads the generating config back from a `scene.toml` written by [`write_tum_folder`].
pub fn read_scene_config(path: &Path) -> Result<SynthConfig> {
    #[derive(Deserialize)]
    struct File {
        config: SynthConfig,
    }
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    let file: File =
        toml::from_str(&text).map_err(|e| Error::parse_at(path, &text, e.span().map(|s| s.start), e.message()))?;
    file.config.validate().map_err(|e| Error::format(path, e.to_string()))?;
    Ok(file.config)
}

/// Halves an RGB image by averaging 2×2 blocks.
fn half_size(image: &Image<u8>) -> Image<u8> {
    let (w, h) = (image.width() / 2, image.height() / 2);
    let mut out = Image::filled(w, h, 3, 0u8);
    for y in 0..h {
        for x in 0..w {
            for c in 0..3 {
                let sum: u32 = [(0, 0), (1, 0), (0, 1), (1, 1)]
                    .iter()
                    .map(|&(dx, dy)| image.pixel(2 * x + dx, 2 * y + dy)[c] as u32)
                    .sum();
                out.pixel_mut(x, y)[c] = ((sum + 2) / 4) as u8;
            }
        }
    }
    out
}

pub use matfusion_core::material::label_overlay;

/// Writes a PNG with `count` frames spread over the sequence: colour (half size) beside its label overlay.
pub fn write_contact_sheet(sequence: &Sequence, count: usize, path: &Path) -> Result<()> {
    let count = count.clamp(1, sequence.config.frames);
    let (w, h) = (sequence.camera.width / 2, sequence.camera.height / 2);
    let mut sheet = Image::filled(2 * w + 4, count as u32 * (h + 4), 3, 255u8);
    for k in 0..count {
        let index = if count == 1 { 0 } else { k * (sequence.config.frames - 1) / (count - 1) };
        let frame = sequence.render(index);
        let left = half_size(&frame.colour);
        let right = half_size(&label_overlay(&frame.colour, &frame.labels, 0.55));
        for (image, x0) in [(left, 0), (right, w + 4)] {
            for y in 0..h {
                for x in 0..w {
                    sheet.pixel_mut(x0 + x, k as u32 * (h + 4) + y).copy_from_slice(image.pixel(x, y));
                }
            }
        }
    }
    write_png_u8(path, &sheet)
}
