//! Rendering speed: frames per second at 640×480 for each preset (rendering, sensor depth model, PNG writing).
//! Run: `cargo bench -p matfusion-synth --bench render` (prints `key: value` lines).

use std::time::Instant;

use matfusion_io::images::{write_png_u16, write_png_u8};
use matfusion_synth::{Preset, Sequence, SynthConfig, TextureLibrary, TextureSearch};

fn main() {
    let library = TextureLibrary::load(&TextureSearch::default());
    let frames = std::env::var("BENCH_FRAMES").ok().and_then(|v| v.parse().ok()).unwrap_or(30usize);
    println!("threads: {}", rayon::current_num_threads());
    println!("photographic_textures: {}", library.photographic_count());
    let dir = tempfile::tempdir().expect("temp dir");
    for preset in Preset::ALL {
        let config = SynthConfig { preset, frames, ..SynthConfig::default() };
        let sequence = Sequence::new(&config, &library).expect("valid config");
        let objects = sequence.scene().scene.objects.len();
        let start = Instant::now();
        let mut encode_s = 0.0;
        for i in 0..frames {
            let frame = sequence.render(i);
            let t = Instant::now();
            write_png_u8(&dir.path().join("c.png"), &frame.colour).expect("write");
            write_png_u16(&dir.path().join("d.png"), &frame.depth).expect("write");
            write_png_u8(&dir.path().join("l.png"), &frame.labels).expect("write");
            encode_s += t.elapsed().as_secs_f64();
        }
        let total = start.elapsed().as_secs_f64();
        let name = preset.name();
        println!("{name}_objects: {objects}");
        println!("{name}_render_fps: {:.2}", frames as f64 / (total - encode_s));
        println!("{name}_png_ms_per_frame: {:.1}", 1000.0 * encode_s / frames as f64);
        println!("{name}_total_fps: {:.2}", frames as f64 / total);
    }
}
