//! Public checkpoints into encoder folders: DINO, MAE/MVP and R3M layouts,
//! their encoder tensors renamed to timm / torchvision names, the
//! architecture inferred from the shapes, every key and shape checked.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{anyhow, bail, Context, Result};
use serde_json::json;
use tch::{Device, Tensor};

use super::weights::read_weights;
use super::{Encoder, EncoderConfig, Pooling};
use crate::models::{Arch, Family, ModelConfig};

/// The public checkpoint layouts `import` understands.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum PublicLayout {
    /// DINO: a plain backbone state dict, or a training checkpoint's `teacher` (keys `backbone.*`, head dropped).
    Dino,
    /// MAE: `model` holds timm names; decoder and mask token dropped.
    Mae,
    /// MVP (`ir413/mvp`): MAE's layout, but its ViT-S/16 has 12 heads of width 32 (`vit_s16`), not timm's 6 of 64.
    Mvp,
    /// R3M: `r3m` holds `module.convnet.*` (a torchvision ResNet); language parts dropped.
    R3m,
}

/// Selects the encoder's tensors of a flattened public checkpoint and names them as timm / torchvision do.
pub fn public_encoder_tensors(layout: PublicLayout, all: BTreeMap<String, Tensor>) -> BTreeMap<String, Tensor> {
    let subtree = |all: BTreeMap<String, Tensor>, root: &str| -> BTreeMap<String, Tensor> {
        let root = format!("{root}.");
        if !all.keys().any(|k| k.starts_with(&root)) {
            return all;
        }
        all.into_iter().filter_map(|(k, v)| k.strip_prefix(&root).map(|s| (s.to_owned(), v))).collect()
    };
    let strip = |k: &str, prefixes: &[&str]| -> String {
        let mut k = k;
        while let Some(rest) = prefixes.iter().find_map(|p| k.strip_prefix(p)) {
            k = rest;
        }
        k.to_owned()
    };
    match layout {
        PublicLayout::Dino => subtree(all, "teacher")
            .into_iter()
            .map(|(k, v)| (strip(&k, &["module.", "backbone."]), v))
            .filter(|(k, _)| !k.starts_with("head."))
            .collect(),
        PublicLayout::Mae | PublicLayout::Mvp => subtree(all, "model")
            .into_iter()
            .map(|(k, v)| (strip(&k, &["module."]), v))
            .filter(|(k, _)| !k.starts_with("decoder") && k != "mask_token")
            .collect(),
        PublicLayout::R3m => all
            .into_iter()
            .filter_map(|(k, v)| k.split_once("convnet.").map(|(_, rest)| (rest.to_owned(), v)))
            .filter(|(k, _)| !k.starts_with("fc."))
            .collect(),
    }
}

/// The architecture a timm ViT or torchvision ResNet state dict describes.
pub fn infer_model(weights: &BTreeMap<String, Tensor>) -> Result<ModelConfig> {
    if let (Some(patch), Some(pos)) = (weights.get("patch_embed.proj.weight"), weights.get("pos_embed")) {
        let [dim, _, patch_size, _] = patch.size()[..] else { bail!("patch_embed.proj.weight is not 4-D") };
        let Some(arch) = Arch::find(|f| f.family == Family::Vit && f.width == dim) else {
            bail!("ViT width {dim} is none of {}", vit_widths());
        };
        let [_, tokens, _] = pos.size()[..] else { bail!("pos_embed has shape {:?}, expected [1, tokens, width]", pos.size()) };
        let grid = ((tokens - 1).max(0) as f64).sqrt().round() as i64;
        let model = ModelConfig { arch, patch_size, img_size: grid * patch_size, drop_path: 0.0, num_heads: None };
        model.validate().map_err(|e| anyhow!("the inferred `{}`: {} (patch_embed.proj.weight {:?}, pos_embed {:?})", e.field, e.message, patch.size(), pos.size()))?;
        return Ok(model);
    }
    if weights.contains_key("conv1.weight") {
        let blocks = |layer: usize| (0..).take_while(|i| weights.contains_key(&format!("layer{layer}.{i}.conv1.weight"))).count();
        let bottleneck = weights.contains_key("layer1.0.conv3.weight");
        let (n, b) = (blocks(3), bottleneck);
        let Some(arch) = Arch::find(|f| f.family == Family::ResNet { layer3_blocks: n, bottleneck: b }) else {
            bail!("a ResNet with {n} blocks in layer3 (bottleneck: {b}) is none of 18, 34, 50");
        };
        return Ok(ModelConfig { arch, patch_size: 16, img_size: 224, drop_path: 0.0, num_heads: None });
    }
    bail!("neither a ViT (patch_embed.proj.weight, pos_embed) nor a ResNet (conv1.weight) state dict")
}

/// MVP's `vit_s16` (mvp/backbones/vit.py): embed 384, depth 12, 12 heads.
pub const MVP_VIT_S_HEADS: i64 = 12;

/// "tiny (192), small (384), base (768)": the ViT widths, for messages.
fn vit_widths() -> String {
    Arch::ALL.iter().map(|a| a.facts()).filter(|f| f.family == Family::Vit).map(|f| format!("{} ({})", f.name.trim_start_matches("vit_"), f.width)).collect::<Vec<_>>().join(", ")
}

/// `egossl import`: a public checkpoint (converted to safetensors) as an encoder folder.
/// Every key and shape is checked; missing and unexpected keys are named.
pub fn import(layout: PublicLayout, file: &Path, out: &Path, overwrite: bool) -> Result<EncoderConfig> {
    super::check_target(out, overwrite)?;
    let weights = public_encoder_tensors(layout, read_weights(file)?);
    let mut model = infer_model(&weights).with_context(|| format!("{}: cannot tell the architecture", file.display()))?;
    if layout == PublicLayout::Mvp && model.arch == Arch::VitSmall {
        model.num_heads = Some(MVP_VIT_S_HEADS);
    }
    let (vs, backbone) = Encoder::build(&model, Device::Cpu)?;
    let expected = vs.variables();
    let unexpected: Vec<&String> = weights.keys().filter(|k| !expected.contains_key(*k) && !k.ends_with(".num_batches_tracked")).collect();
    let copied = crate::models::copy_named(expected, &weights);
    match (copied, unexpected.is_empty()) {
        (Ok(()), true) => {}
        (copied, _) => {
            let mut problems: Vec<String> = copied.err().map(|e| e.to_string()).into_iter().collect();
            if !unexpected.is_empty() {
                problems.push(format!("unexpected: {}", unexpected.iter().map(|k| format!("`{k}`")).collect::<Vec<_>>().join(", ")));
            }
            bail!("{} as a {layout:?} checkpoint for {}: {}", file.display(), model.arch, problems.join("; "));
        }
    }
    let source = BTreeMap::from([
        ("imported".to_owned(), json!(file.display().to_string())),
        ("layout".to_owned(), json!(format!("{layout:?}").to_lowercase())),
    ]);
    let config = EncoderConfig::new(&model, backbone.embed_dim(), Pooling::Cls, source)?;
    let encoder = Encoder { backbone, config, precision: crate::config::Precision::Fp32, vs };
    encoder.save_or_new(out, None, overwrite)?;
    Ok(encoder.config)
}

