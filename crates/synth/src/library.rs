//! The texture library: for every material class, the photographic textures found on this machine plus procedural
//! ones.

use std::io::Read;
use std::path::{Path, PathBuf};
use std::sync::Once;

use matfusion_core::material::NUM_MATERIALS;
use matfusion_core::Material;

use crate::gimp_pattern::decode_pattern;
use crate::procedural::procedural_texture;
use crate::sources::{Package, TextureSource, GIMP_PATTERN_DIRS, SOURCES, SWEETHOME3D_JARS, SWEETHOME3D_TEXTURE_DIR};
use crate::texture::Texture;

/// Procedural variants added to every class (so classes with photographs still vary, and classes without have some).
const PROCEDURAL_VARIANTS: u64 = 2;

/// Where to look for the texture packages: system paths first, then caches.
#[derive(Debug, Clone, PartialEq)]
pub struct TextureSearch {
    /// Folders that hold GIMP's `patterns/` tree (the folder with `Wood/`, `Stone/`, …).
    pub gimp_pattern_dirs: Vec<PathBuf>,
    /// Candidate paths of `sweethome3d.jar`.
    pub sweethome3d_jars: Vec<PathBuf>,
}

impl Default for TextureSearch {
    /// System paths, then `$MATFUSION_TEXTURE_CACHE` or `~/.cache/matfusion-textures`, where
    /// `apt-get download sweethome3d && dpkg -x sweethome3d_*.deb DIR` puts the jar without a Java runtime.
    fn default() -> Self {
        let mut search = TextureSearch {
            gimp_pattern_dirs: GIMP_PATTERN_DIRS.iter().map(PathBuf::from).collect(),
            sweethome3d_jars: SWEETHOME3D_JARS.iter().map(PathBuf::from).collect(),
        };
        let cache = std::env::var_os("MATFUSION_TEXTURE_CACHE")
            .map(PathBuf::from)
            .or_else(|| std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".cache/matfusion-textures")));
        if let Some(cache) = cache {
            search.gimp_pattern_dirs.push(cache.join("usr/share/gimp/2.0/patterns"));
            search.sweethome3d_jars.push(cache.join("usr/share/sweethome3d/sweethome3d.jar"));
        }
        search
    }
}

impl TextureSearch {
    /// No package paths at all: procedural textures only (tests that must not depend on the machine).
    pub fn none() -> Self {
        TextureSearch { gimp_pattern_dirs: Vec::new(), sweethome3d_jars: Vec::new() }
    }
}

/// Textures per material class.
#[derive(Debug, Clone)]
pub struct TextureLibrary {
    by_class: Vec<Vec<Texture>>,
    photographic: usize,
    missing_packages: Vec<&'static str>,
}

static WARN_MISSING: Once = Once::new();

impl TextureLibrary {
    /// Loads every texture of [`SOURCES`] that can be found, then adds procedural variants. Never fails: a package
    /// that is absent is reported once (log warning) and the library falls back to procedural textures.
    pub fn load(search: &TextureSearch) -> Self {
        let mut by_class: Vec<Vec<Texture>> = vec![Vec::new(); NUM_MATERIALS];
        let gimp = search.gimp_pattern_dirs.iter().find(|d| d.is_dir());
        let mut jar = search.sweethome3d_jars.iter().find(|p| p.is_file()).and_then(|p| open_jar(p));
        let mut photographic = 0;
        for source in SOURCES {
            let texture = match source.package {
                Package::GimpData => gimp.and_then(|dir| load_pattern(&dir.join(source.path), source)),
                Package::SweetHome3d => jar.as_mut().and_then(|(path, archive)| load_jar_jpeg(path, archive, source)),
            };
            if let Some(t) = texture {
                by_class[source.class as usize].push(t);
                photographic += 1;
            }
        }
        let mut missing_packages = Vec::new();
        if gimp.is_none() {
            missing_packages.push("gimp-data");
        }
        if jar.is_none() {
            missing_packages.push("sweethome3d");
        }
        if !missing_packages.is_empty() {
            WARN_MISSING.call_once(|| {
                tracing::warn!(
                    "texture packages not found ({}): using procedural textures for their classes",
                    missing_packages.join(", ")
                )
            });
        }
        for (class, textures) in Material::ALL.iter().zip(&mut by_class) {
            textures.extend((0..PROCEDURAL_VARIANTS).map(|v| procedural_texture(*class, v)));
        }
        TextureLibrary { by_class, photographic, missing_packages }
    }

    /// The textures of `class` (never empty).
    pub fn textures(&self, class: Material) -> &[Texture] {
        &self.by_class[class as usize]
    }

    /// Number of photographic textures loaded.
    pub fn photographic_count(&self) -> usize {
        self.photographic
    }

    /// Packages that were not found.
    pub fn missing_packages(&self) -> &[&'static str] {
        &self.missing_packages
    }
}

fn load_pattern(path: &Path, source: &TextureSource) -> Option<Texture> {
    let bytes = std::fs::read(path).ok()?;
    match decode_pattern(&bytes, path) {
        Ok(p) => Some(Texture::from_rgb8(
            p.width,
            p.height,
            &p.rgb,
            source.tile_metres,
            format!("gimp-data:{}", source.path),
        )),
        Err(e) => {
            tracing::warn!("skipping texture: {e}");
            None
        }
    }
}

type Jar = (PathBuf, zip::ZipArchive<std::fs::File>);

fn open_jar(path: &Path) -> Option<Jar> {
    let file = std::fs::File::open(path).ok()?;
    match zip::ZipArchive::new(file) {
        Ok(archive) => Some((path.to_path_buf(), archive)),
        Err(e) => {
            tracing::warn!("{}: not a readable jar: {e}", path.display());
            None
        }
    }
}

fn load_jar_jpeg(
    jar_path: &Path,
    archive: &mut zip::ZipArchive<std::fs::File>,
    source: &TextureSource,
) -> Option<Texture> {
    let name = format!("{SWEETHOME3D_TEXTURE_DIR}{}", source.path);
    let mut bytes = Vec::new();
    archive.by_name(&name).ok()?.read_to_end(&mut bytes).ok()?;
    match image::load_from_memory(&bytes) {
        Ok(img) => {
            let rgb = img.into_rgb8();
            let (w, h) = rgb.dimensions();
            Some(Texture::from_rgb8(
                w as usize,
                h as usize,
                rgb.as_raw(),
                source.tile_metres,
                format!("sweethome3d:{}", source.path),
            ))
        }
        Err(e) => {
            tracing::warn!("{}!{name}: cannot decode: {e}", jar_path.display());
            None
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn procedural_only_library_covers_every_class() {
        let lib = TextureLibrary::load(&TextureSearch::none());
        assert_eq!(lib.photographic_count(), 0);
        assert_eq!(lib.missing_packages(), ["gimp-data", "sweethome3d"]);
        for class in Material::ALL {
            assert_eq!(lib.textures(class).len(), PROCEDURAL_VARIANTS as usize);
        }
    }

    #[test]
    fn installed_packages_provide_photographs() {
        let lib = TextureLibrary::load(&TextureSearch::default());
        if std::env::var("CI").is_ok_and(|v| v == "true") {
            // .ci/run installs both packages; every listed file must load.
            assert_eq!(lib.missing_packages(), [] as [&str; 0]);
            assert_eq!(lib.photographic_count(), SOURCES.len());
        }
        for class in Material::ALL {
            let photos = lib.textures(class).iter().filter(|t| !t.source.starts_with("procedural")).count();
            let listed = SOURCES.iter().filter(|s| s.class == class).count();
            assert!(photos <= listed);
        }
    }
}
