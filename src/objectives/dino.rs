//! DINO: self-distillation with no labels (Caron et al. 2021).

use crate::config::DinoConfig;
use crate::data::augment::CropSpec;
use crate::data::loader::{FrameDraw, SampleSpec};

/// Multi-crop: 2 global crops (blur p 1.0 / 0.1, solarise p 0 / 0.2) and
/// `local_crops` local crops (blur p 0.5), one frame per item.
pub fn sample_spec(cfg: &DinoConfig) -> SampleSpec {
    let mut crops = vec![
        CropSpec::dino_global1(cfg.global_size, cfg.global_scale),
        CropSpec::dino_global2(cfg.global_size, cfg.global_scale),
    ];
    crops.extend((0..cfg.local_crops).map(|_| CropSpec::dino_local(cfg.local_size, cfg.local_scale)));
    SampleSpec { frames: FrameDraw::Single, crops, shared_crop: false, caption: false }
}
