//! The seed paper's ten visual shifts (Kitchen-Shift style: four lightings,
//! three textures, three distractor levels), as the protocol, the grid and
//! the report name them. Each simulator applies them to its own scene at
//! run time, never to the training data (the kitchen's: `kitchen::shifts`).

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize, serde::Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
#[value(rename_all = "snake_case")]
pub enum Shift {
    None,
    Darker,
    Brighter,
    CastLeft,
    CastRight,
    Wood,
    Metal,
    Tile,
    CrackerBox,
    Medium,
    Hard,
}

impl Shift {
    /// No shift and the seed paper's ten (4 lightings, 3 textures, 3 distractor levels).
    pub const ALL: [Shift; 11] = [Shift::None, Shift::Darker, Shift::Brighter, Shift::CastLeft, Shift::CastRight, Shift::Wood, Shift::Metal, Shift::Tile, Shift::CrackerBox, Shift::Medium, Shift::Hard];
    /// The lighting and texture shifts alone (the quick protocol's suite, as before distractors existed).
    pub const LIGHTING_AND_TEXTURE: [Shift; 8] = [Shift::None, Shift::Darker, Shift::Brighter, Shift::CastLeft, Shift::CastRight, Shift::Wood, Shift::Metal, Shift::Tile];

    pub fn name(self) -> &'static str {
        match self {
            Shift::None => "none",
            Shift::Darker => "darker",
            Shift::Brighter => "brighter",
            Shift::CastLeft => "cast_left",
            Shift::CastRight => "cast_right",
            Shift::Wood => "wood",
            Shift::Metal => "metal",
            Shift::Tile => "tile",
            Shift::CrackerBox => "cracker_box",
            Shift::Medium => "medium",
            Shift::Hard => "hard",
        }
    }

    /// The distractor level it shows (0: none): every distractor of the simulator's distractors at or below it.
    pub fn distractor_level(self) -> u8 {
        match self {
            Shift::CrackerBox => 1,
            Shift::Medium => 2,
            Shift::Hard => 3,
            _ => 0,
        }
    }

    pub fn is_texture(self) -> bool {
        matches!(self, Shift::Wood | Shift::Metal | Shift::Tile)
    }
}
