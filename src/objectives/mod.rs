//! Objectives: the one seam between the trainer and the methods.
//!
//! Each objective declares the `SampleSpec` its batches need from the
//! loader. (The full `Objective` trait — networks, loss terms, hooks,
//! state — arrives with the trainer.)

use crate::config::Recipe;
use crate::data::augment::CropSpec;
use crate::data::loader::{FrameDraw, SampleSpec};

pub mod dino;

/// The sample spec of an objective by name, sized from a recipe when given.
pub fn sample_spec(kind: &str, recipe: Option<&Recipe>) -> anyhow::Result<SampleSpec> {
    let size = recipe.map(|r| r.model.img_size as u32).unwrap_or(224);
    Ok(match kind {
        "dino" => dino::sample_spec(&recipe.map(|r| r.dino()).unwrap_or_default()),
        "mae" => SampleSpec { frames: FrameDraw::Single, crops: vec![CropSpec::mae(size)], shared_crop: false, caption: false },
        "r3m" => SampleSpec {
            frames: FrameDraw::R3m { alpha: 0.2 },
            crops: vec![CropSpec::r3m(size)],
            shared_crop: true,
            caption: true,
        },
        other => anyhow::bail!("unknown objective `{other}` (allowed: dino, mae, r3m)"),
    })
}
