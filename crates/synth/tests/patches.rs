//! The MINC-2500-style patch exporter.

use matfusion_core::Material;
use matfusion_synth::patches::{write_patches, PatchConfig};
use matfusion_synth::{Preset, Sequence, SynthConfig, TextureLibrary, TextureSearch};

#[test]
fn patches_are_pure_balanced_and_listed_in_splits() {
    let library = TextureLibrary::load(&TextureSearch::none());
    let sequences: Vec<Sequence> = [Preset::Kitchen, Preset::Office]
        .into_iter()
        .map(|preset| {
            let config = SynthConfig {
                preset,
                seed: 4,
                frames: 20,
                fps: 1.0,
                width: 160,
                height: 120,
                ..SynthConfig::default()
            };
            Sequence::new(&config, &library).unwrap()
        })
        .collect();
    let parent = tempfile::tempdir().unwrap();
    let dir = tempfile::TempDir::new_in(parent.path()).unwrap();
    std::fs::remove_dir(dir.path()).unwrap();
    let patch_config = PatchConfig { patches: 92, ..PatchConfig::default() };
    let summary = write_patches(&sequences, &patch_config, dir.path(), |_| {}).unwrap();
    assert!(summary.patches > 30, "{summary:?}");
    // The quota is ceil(92 / 23) = 4 per class.
    assert!(summary.per_class.iter().all(|&n| n <= 4), "{:?}", summary.per_class);
    let mut listed = Vec::new();
    for split in ["train1.txt", "validate1.txt", "test1.txt"] {
        let text = std::fs::read_to_string(dir.path().join("labels").join(split)).unwrap();
        listed.extend(text.lines().map(str::to_string));
    }
    listed.sort();
    listed.dedup();
    assert_eq!(listed.len(), summary.patches);
    for line in &listed {
        let class = line.split('/').nth(1).unwrap();
        assert!(Material::from_name(class).is_some(), "{line}");
        let patch = image::open(dir.path().join(line)).unwrap();
        assert_eq!((patch.width(), patch.height()), (24, 24), "96 px at 640 scaled to 160");
    }
    let frames = std::fs::read_dir(dir.path().join("frames/labels")).unwrap().count();
    // Frames 0 and 10 of each sequence, unless the quotas filled up first.
    assert!((2..=4).contains(&frames), "{frames}");
    assert!(write_patches(&[], &patch_config, &parent.path().join("none"), |_| {}).is_err());
    assert!(!parent.path().join("none").exists() && !parent.path().join("none.partial").exists());
    // A second export into the same, now full, folder is refused.
    assert!(write_patches(&sequences, &patch_config, dir.path(), |_| {})
        .unwrap_err()
        .to_string()
        .contains("not empty"));
}
