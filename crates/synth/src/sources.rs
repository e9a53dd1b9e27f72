//! Where each material's photographic textures come from.
//!
//! Textures are read at run time from installed Debian packages and never copied into the repository (their
//! licences differ from ours). Classes without a photograph, and every class when the packages are absent, use
//! procedural textures (see [`crate::procedural`]).
//!
//! | class | GIMP patterns (`gimp-data`, `/usr/share/gimp/2.0/patterns/`) | Sweet Home 3D textures (`sweethome3d.jar`) |
//! |---|---|---|
//! | brick | `Stone/brick.pat` | `smallBricks.jpg`, `smallRedBricks.jpg`, `smallWhiteBricks.jpg` |
//! | carpet | `Legacy/fibers.pat` | |
//! | fabric | `Fabric/burlap.pat` | |
//! | foliage | `Plant/leaves.pat` | `boxTree.jpg`, `grass.jpg` |
//! | food | `Food/java.pat`, `Food/choc_swirl.pat` | |
//! | hair | `Animal/leopard.pat` (fur) | |
//! | leather | `Animal/leather.pat` | |
//! | other | `Legacy/warning.pat`, `Legacy/redcube.pat`, `Legacy/qube1.pat`, `Legacy/3dgreen.pat` | |
//! | painted | | `roughcast.jpg` |
//! | paper | `Paper/paper.pat`, `Paper/crinklepaper.pat` | |
//! | polished stone | `Stone/marble1.pat`, `Stone/marble2.pat`, `Stone/marble3.pat`, `Stone/pink_marble.pat`, `Stone/granite1.pat` | `marbleWall.jpg` |
//! | sky | `Sky/sky.pat` | `blueSky.jpg`, `cloudy.jpg`, `veryCloudy.jpg` |
//! | stone | `Stone/rock.pat`, `Stone/slate.pat`, `Stone/stone33.pat`, `Stone/cracked.pat`, `Stone/ground1.pat`, `Stone/terra.pat` | `stoneWall.jpg`, `stone2Wall.jpg`, `stone3Wall.jpg`, `pavingStone.jpg`, `pebbles.jpg` |
//! | tile | | `beigeTile.jpg`, `blackAndWhiteTiles.jpg`, `blueTiles.jpg`, `darkBlueTile.jpg`, `greyTile.jpg`, `lightBlueTile.jpg`, `redTiles.jpg`, `stoneTiles.jpg`, `wallBeigeTile.jpg` |
//! | wallpaper | `Legacy/pastel.pat`, `Legacy/bluegrid.pat`, `Legacy/Stripes2px.pat` | |
//! | water | `Water/pool.pat` | |
//! | wood | `Wood/wood1.pat` … `Wood/wood5.pat`, `Wood/walnut.pat`, `Wood/pine.pat`, `Wood/parque1.pat` … `parque3.pat`, `Wood/burlwood.pat`, `Wood/corkboard.pat` | `oldWoodenFloor.jpg`, `woodenFloor.jpg` |
//! | ceramic, glass, metal, mirror, plastic, skin | — (procedural only) | |
//!
//! Sweet Home 3D paths are under `com/eteks/sweethome3d/io/resources/textures/` in the jar.

use matfusion_core::Material;

/// Which package a texture file is in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Package {
    /// `gimp-data`: a `.pat` file below the patterns folder.
    GimpData,
    /// `sweethome3d`: a JPEG inside the jar.
    SweetHome3d,
}

/// One photographic texture: its class, package, path within the package, and the world size of one tile.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TextureSource {
    /// Material class.
    pub class: Material,
    /// Package holding the file.
    pub package: Package,
    /// Path relative to the package's texture folder.
    pub path: &'static str,
    /// Metres covered by one tile of the image.
    pub tile_metres: f32,
}

const fn src(class: Material, package: Package, path: &'static str, tile_metres: f32) -> TextureSource {
    TextureSource { class, package, path, tile_metres }
}

use Material::*;
use Package::{GimpData as G, SweetHome3d as S};

/// Every photographic texture matfusion looks for (the table above).
pub const SOURCES: &[TextureSource] = &[
    src(Brick, G, "Stone/brick.pat", 0.6),
    src(Brick, S, "smallBricks.jpg", 0.8),
    src(Brick, S, "smallRedBricks.jpg", 0.8),
    src(Brick, S, "smallWhiteBricks.jpg", 0.8),
    src(Carpet, G, "Legacy/fibers.pat", 0.3),
    src(Fabric, G, "Fabric/burlap.pat", 0.15),
    src(Foliage, G, "Plant/leaves.pat", 0.3),
    src(Foliage, S, "boxTree.jpg", 0.5),
    src(Foliage, S, "grass.jpg", 0.5),
    src(Food, G, "Food/java.pat", 0.12),
    src(Food, G, "Food/choc_swirl.pat", 0.12),
    src(Hair, G, "Animal/leopard.pat", 0.2),
    src(Leather, G, "Animal/leather.pat", 0.25),
    src(Other, G, "Legacy/warning.pat", 0.2),
    src(Other, G, "Legacy/redcube.pat", 0.15),
    src(Other, G, "Legacy/qube1.pat", 0.15),
    src(Other, G, "Legacy/3dgreen.pat", 0.15),
    src(Painted, S, "roughcast.jpg", 1.0),
    src(Paper, G, "Paper/paper.pat", 0.2),
    src(Paper, G, "Paper/crinklepaper.pat", 0.2),
    src(PolishedStone, G, "Stone/marble1.pat", 0.5),
    src(PolishedStone, G, "Stone/marble2.pat", 0.5),
    src(PolishedStone, G, "Stone/marble3.pat", 0.5),
    src(PolishedStone, G, "Stone/pink_marble.pat", 0.5),
    src(PolishedStone, G, "Stone/granite1.pat", 0.4),
    src(PolishedStone, S, "marbleWall.jpg", 1.0),
    src(Sky, G, "Sky/sky.pat", 2.0),
    src(Sky, S, "blueSky.jpg", 3.0),
    src(Sky, S, "cloudy.jpg", 3.0),
    src(Sky, S, "veryCloudy.jpg", 3.0),
    src(Stone, G, "Stone/rock.pat", 0.5),
    src(Stone, G, "Stone/slate.pat", 0.5),
    src(Stone, G, "Stone/stone33.pat", 0.5),
    src(Stone, G, "Stone/cracked.pat", 0.5),
    src(Stone, G, "Stone/ground1.pat", 0.5),
    src(Stone, G, "Stone/terra.pat", 0.5),
    src(Stone, S, "stoneWall.jpg", 1.2),
    src(Stone, S, "stone2Wall.jpg", 1.2),
    src(Stone, S, "stone3Wall.jpg", 1.2),
    src(Stone, S, "pavingStone.jpg", 1.0),
    src(Stone, S, "pebbles.jpg", 0.6),
    src(Tile, S, "beigeTile.jpg", 0.6),
    src(Tile, S, "blackAndWhiteTiles.jpg", 0.6),
    src(Tile, S, "blueTiles.jpg", 0.6),
    src(Tile, S, "darkBlueTile.jpg", 0.6),
    src(Tile, S, "greyTile.jpg", 0.6),
    src(Tile, S, "lightBlueTile.jpg", 0.6),
    src(Tile, S, "redTiles.jpg", 0.6),
    src(Tile, S, "stoneTiles.jpg", 0.8),
    src(Tile, S, "wallBeigeTile.jpg", 0.6),
    src(Wallpaper, G, "Legacy/pastel.pat", 0.3),
    src(Wallpaper, G, "Legacy/bluegrid.pat", 0.2),
    src(Wallpaper, G, "Legacy/Stripes2px.pat", 0.1),
    src(Water, G, "Water/pool.pat", 0.6),
    src(Wood, G, "Wood/wood1.pat", 0.4),
    src(Wood, G, "Wood/wood2.pat", 0.4),
    src(Wood, G, "Wood/wood3.pat", 0.4),
    src(Wood, G, "Wood/wood4.pat", 0.4),
    src(Wood, G, "Wood/wood5.pat", 0.4),
    src(Wood, G, "Wood/walnut.pat", 0.4),
    src(Wood, G, "Wood/pine.pat", 0.4),
    src(Wood, G, "Wood/parque1.pat", 0.6),
    src(Wood, G, "Wood/parque2.pat", 0.6),
    src(Wood, G, "Wood/parque3.pat", 0.6),
    src(Wood, G, "Wood/burlwood.pat", 0.4),
    src(Wood, G, "Wood/corkboard.pat", 0.3),
    src(Wood, S, "oldWoodenFloor.jpg", 1.0),
    src(Wood, S, "woodenFloor.jpg", 1.0),
];

/// Default folders searched for GIMP patterns (system first).
pub const GIMP_PATTERN_DIRS: &[&str] = &["/usr/share/gimp/2.0/patterns"];
/// Default locations of the Sweet Home 3D jar (system first, then the user cache `.ci/run` extracts it into).
pub const SWEETHOME3D_JARS: &[&str] = &["/usr/share/sweethome3d/sweethome3d.jar"];
/// Folder inside the jar that holds the textures.
pub const SWEETHOME3D_TEXTURE_DIR: &str = "com/eteks/sweethome3d/io/resources/textures/";
