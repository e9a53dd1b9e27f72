//! The material taxonomy: the 23 classes of the MINC dataset (Bell et al. 2015), in MINC's order.

use serde::{Deserialize, Serialize};

/// The label value that means "no material known" (unlabelled, ignored in training and evaluation).
pub const UNKNOWN_LABEL: u8 = 255;

/// One of the 23 MINC material classes. `Material as u8` is the class index used in label images and networks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
#[allow(missing_docs)] // the variant names are the documentation
#[repr(u8)]
pub enum Material {
    Brick = 0,
    Carpet,
    Ceramic,
    Fabric,
    Foliage,
    Food,
    Glass,
    Hair,
    Leather,
    Metal,
    Mirror,
    Other,
    Painted,
    Paper,
    Plastic,
    PolishedStone,
    Skin,
    Sky,
    Stone,
    Tile,
    Wallpaper,
    Water,
    Wood,
}

/// Number of material classes.
pub const NUM_MATERIALS: usize = 23;

impl Material {
    /// All classes in MINC's order (index = class id).
    pub const ALL: [Material; NUM_MATERIALS] = [
        Material::Brick,
        Material::Carpet,
        Material::Ceramic,
        Material::Fabric,
        Material::Foliage,
        Material::Food,
        Material::Glass,
        Material::Hair,
        Material::Leather,
        Material::Metal,
        Material::Mirror,
        Material::Other,
        Material::Painted,
        Material::Paper,
        Material::Plastic,
        Material::PolishedStone,
        Material::Skin,
        Material::Sky,
        Material::Stone,
        Material::Tile,
        Material::Wallpaper,
        Material::Water,
        Material::Wood,
    ];

    /// The class with index `label`, or `None` for [`UNKNOWN_LABEL`] and other out-of-range values.
    pub fn from_label(label: u8) -> Option<Material> {
        Self::ALL.get(label as usize).copied()
    }

    /// The class index (0..23).
    pub fn label(self) -> u8 {
        self as u8
    }

    /// MINC's identifier (lowercase, no spaces: `polishedstone`).
    pub fn minc_name(self) -> &'static str {
        MINC_NAMES[self as usize]
    }

    /// A name for display (`polished stone`).
    pub fn display_name(self) -> &'static str {
        match self {
            Material::PolishedStone => "polished stone",
            other => other.minc_name(),
        }
    }

    /// Parses MINC's identifier or the display name, case-insensitively.
    pub fn from_name(name: &str) -> Option<Material> {
        let wanted: String = name.chars().filter(|c| !c.is_whitespace() && *c != '_').collect();
        Self::ALL.into_iter().find(|m| m.minc_name().eq_ignore_ascii_case(&wanted))
    }

    /// A fixed colour for drawing this class (sRGB). Chosen to be distinct from each other and mnemonic where
    /// possible (sky blue, foliage green, brick red); the test suite checks that no two are close.
    pub fn colour(self) -> [u8; 3] {
        PALETTE[self as usize]
    }
}

impl std::fmt::Display for Material {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.display_name())
    }
}

/// The colour drawn for [`UNKNOWN_LABEL`] pixels.
pub const UNKNOWN_COLOUR: [u8; 3] = [0, 0, 0];

/// Colour of a label value, [`UNKNOWN_COLOUR`] for anything that is not a class.
pub fn label_colour(label: u8) -> [u8; 3] {
    Material::from_label(label).map_or(UNKNOWN_COLOUR, Material::colour)
}

/// The colour image with each pixel's material colour blended over it with `opacity` (labels of the same size).
pub fn label_overlay(colour: &crate::Image<u8>, labels: &crate::Image<u8>, opacity: f32) -> crate::Image<u8> {
    let mut out = colour.clone();
    for (px, &l) in out.data_mut().chunks_exact_mut(3).zip(labels.data()) {
        for (v, t) in px.iter_mut().zip(label_colour(l)) {
            *v = (*v as f32 * (1.0 - opacity) + t as f32 * opacity).round() as u8;
        }
    }
    out
}

const MINC_NAMES: [&str; NUM_MATERIALS] = [
    "brick",
    "carpet",
    "ceramic",
    "fabric",
    "foliage",
    "food",
    "glass",
    "hair",
    "leather",
    "metal",
    "mirror",
    "other",
    "painted",
    "paper",
    "plastic",
    "polishedstone",
    "skin",
    "sky",
    "stone",
    "tile",
    "wallpaper",
    "water",
    "wood",
];

const PALETTE: [[u8; 3]; NUM_MATERIALS] = [
    [178, 34, 34],   // brick: firebrick red
    [128, 0, 128],   // carpet: purple
    [244, 164, 96],  // ceramic: sandy brown (terracotta)
    [255, 105, 180], // fabric: pink
    [34, 139, 34],   // foliage: forest green
    [255, 165, 0],   // food: orange
    [0, 255, 255],   // glass: cyan
    [101, 67, 33],   // hair: dark brown
    [210, 105, 30],  // leather: chocolate
    [112, 128, 144], // metal: slate grey
    [192, 192, 255], // mirror: pale periwinkle
    [128, 128, 0],   // other: olive
    [70, 130, 180],  // painted: steel blue
    [255, 255, 255], // paper: white
    [255, 0, 255],   // plastic: magenta
    [0, 0, 139],     // polished stone: dark blue
    [255, 218, 185], // skin: peach
    [135, 206, 250], // sky: light sky blue
    [105, 105, 105], // stone: dim grey
    [0, 128, 128],   // tile: teal
    [189, 183, 107], // wallpaper: dark khaki
    [0, 0, 255],     // water: blue
    [139, 90, 43],   // wood: tan brown
];

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn order_and_names_follow_minc() {
        assert_eq!(Material::ALL.len(), 23);
        for (i, m) in Material::ALL.iter().enumerate() {
            assert_eq!(m.label() as usize, i);
            assert_eq!(Material::from_label(i as u8), Some(*m));
            assert_eq!(Material::from_name(m.minc_name()), Some(*m));
            assert_eq!(Material::from_name(m.display_name()), Some(*m));
        }
        assert_eq!(Material::ALL[0].minc_name(), "brick");
        assert_eq!(Material::ALL[15].minc_name(), "polishedstone");
        assert_eq!(Material::ALL[22].minc_name(), "wood");
        assert_eq!(Material::from_label(UNKNOWN_LABEL), None);
        assert_eq!(Material::from_label(23), None);
    }

    #[test]
    fn colours_are_distinct() {
        for a in Material::ALL {
            assert_ne!(a.colour(), UNKNOWN_COLOUR, "{a} drawn like unknown");
            for b in Material::ALL {
                if a < b {
                    let d: i32 = a.colour().iter().zip(b.colour()).map(|(&x, y)| (x as i32 - y as i32).abs()).sum();
                    assert!(d >= 60, "{a} and {b} colours too close ({d})");
                }
            }
        }
    }
}
