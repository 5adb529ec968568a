//! MAE: masked autoencoders (He et al. 2022), as MVP pretrains them.
//!
//! The image is cut into p x p patches with fixed 2-D sin-cos position
//! embeddings. Per sample, uniform noise is argsorted and the first
//! L (1 - r) patches are kept; the ViT encoder sees only those (plus CLS).
//! A light decoder maps the latent to its width, appends a learnable mask
//! token for every dropped patch, restores the original order with the
//! inverse permutation, adds its own fixed sin-cos position embeddings, and
//! predicts each patch's p*p*3 pixels. The loss is the per-patch MSE against
//! the patchified image (each target patch normalised by its own mean and
//! variance with `norm_pix_loss`), averaged over the masked patches only.
//!
//! Variable names: the encoder is a timm `VisionTransformer` under
//! `mae.encoder.`; the decoder uses MAE's names (`decoder_embed`,
//! `mask_token`, `decoder_pos_embed`, `decoder_blocks.{i}`, `decoder_norm`,
//! `decoder_pred`) under `mae.decoder.`.

use std::collections::BTreeMap;

use anyhow::{bail, Result};
use tch::nn::{self, Module, VarStore};
use tch::{Device, Kind, Tensor};

use serde::{Deserialize, Serialize};

use super::{require, term, Losses, Network, Objective, ObjectiveRecipe, StepContext};
use crate::data::augment::CropSpec;
use crate::data::loader::{Batch, FrameDraw, SampleSpec};
use crate::models::vit::{layer_norm, sincos_2d, Block};
use crate::models::{Backbone, ModelConfig, VisionTransformer};

/// The checkpoint prefix of MAE's store and the path of its encoder in it.
const STORE: &str = "mae";
const ENCODER: &str = "encoder";

/// MAE hyperparameters; defaults are the paper's (docs/OBJECTIVES.md).
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct MaeConfig {
    pub mask_ratio: f64,
    pub decoder_dim: i64,
    pub decoder_depth: i64,
    pub decoder_heads: i64,
    pub norm_pix_loss: bool,
}

impl Default for MaeConfig {
    fn default() -> Self {
        Self { mask_ratio: 0.75, decoder_dim: 512, decoder_depth: 8, decoder_heads: 16, norm_pix_loss: true }
    }
}

/// MAE's augmentation: RandomResizedCrop(scale 0.2-1, bicubic) + flip.
pub fn crop(size: u32) -> CropSpec {
    CropSpec { flip_p: 0.5, ..CropSpec::plain(size, [0.2, 1.0]) }
}

/// One crop per item.
pub fn sample_spec(size: u32) -> SampleSpec {
    SampleSpec { frames: FrameDraw::Single, crops: vec![crop(size)], shared_crop: false, caption: false }
}

impl ObjectiveRecipe for MaeConfig {
    fn step_flops(&self, model: &ModelConfig, batch: usize) -> Option<f64> {
        use crate::models::flops;
        let facts = model.arch.facts();
        let (p, patches) = (model.patch_size, (model.img_size / model.patch_size).pow(2));
        let keep = (patches as f64 * (1.0 - self.mask_ratio)) as i64;
        let dd = self.decoder_dim;
        let encoder = flops::patch_embedding(facts.width, p, patches) + flops::transformer_blocks(facts.width, facts.depth, keep + 1, 4);
        let decoder = 2.0 * ((keep + 1) * facts.width * dd) as f64 + flops::transformer_blocks(dd, self.decoder_depth, patches + 1, 4) + 2.0 * (patches * dd * 3 * p * p) as f64;
        Some(batch as f64 * 3.0 * (encoder + decoder))
    }

    fn validate(&self, model: &ModelConfig, _batch_size: usize) -> Result<(), crate::util::FieldError> {
        let m = self;
        require(model.arch.is_vit(), "model.arch", "MAE needs a ViT (vit_tiny, vit_small, vit_base)")?;
        let patches = (model.img_size / model.patch_size).pow(2);
        let keep = (patches as f64 * (1.0 - m.mask_ratio)) as i64;
        require(m.mask_ratio > 0.0 && m.mask_ratio < 1.0 && keep >= 1, "objective.mask_ratio", "must be in (0, 1) and keep at least one patch")?;
        require(m.decoder_dim >= 4 && m.decoder_dim % 4 == 0, "objective.decoder_dim", "must be a positive multiple of 4")?;
        require(m.decoder_heads >= 1 && m.decoder_dim % m.decoder_heads == 0, "objective.decoder_heads", "must divide objective.decoder_dim")?;
        require(m.decoder_depth >= 1, "objective.decoder_depth", "must be at least 1")
    }

    fn sample_spec(&self, model: &ModelConfig) -> SampleSpec {
        sample_spec(model.img_size as u32)
    }

    /// The encoder, whichever network is asked for (MAE has one).
    fn encoder_prefix(&self, _network: Network) -> String {
        format!("{STORE}.{ENCODER}.")
    }

    fn build(&self, model: &ModelConfig, device: Device) -> Result<Box<dyn Objective>> {
        Ok(Box::new(Mae::new(self, model, device)?))
    }
}

/// [B, 3, H, W] -> [B, (H/p)(W/p), p*p*3]: patches row-major over the grid
/// (the patch embedding's token order), pixels (row, column, channel).
pub fn patchify(images: &Tensor, p: i64) -> Tensor {
    let (b, c, h, w) = images.size4().expect("NCHW");
    let (gh, gw) = (h / p, w / p);
    images.reshape([b, c, gh, p, gw, p]).permute([0, 2, 4, 3, 5, 1]).reshape([b, gh * gw, p * p * c])
}

/// Inverse of `patchify` for a gh x gw grid.
pub fn unpatchify(patches: &Tensor, p: i64, gh: i64, gw: i64) -> Tensor {
    let b = patches.size()[0];
    patches.reshape([b, gh, gw, p, p, 3]).permute([0, 5, 1, 3, 2, 4]).reshape([b, 3, gh * p, gw * p])
}

/// Per-sample random masking from `noise` [B, L]: ascending argsort, the
/// first `keep` indices are kept. Returns (ids_keep [B, keep], mask [B, L]
/// with 1 = removed, in the original order, ids_restore [B, L]).
pub fn random_masking(noise: &Tensor, keep: i64) -> (Tensor, Tensor, Tensor) {
    let (b, l) = noise.size2().expect("noise is [B, L]");
    let ids_shuffle = noise.argsort(1, false);
    let ids_restore = ids_shuffle.argsort(1, false);
    let ids_keep = ids_shuffle.narrow(1, 0, keep);
    let shuffled = Tensor::cat(
        &[Tensor::zeros([b, keep], (Kind::Float, noise.device())), Tensor::ones([b, l - keep], (Kind::Float, noise.device()))],
        1,
    );
    let mask = shuffled.gather(1, &ids_restore, false);
    (ids_keep, mask, ids_restore)
}

/// Rows of `x` [B, L, D] picked per sample by `ids` [B, K] -> [B, K, D].
pub fn gather_tokens(x: &Tensor, ids: &Tensor) -> Tensor {
    let d = x.size()[2];
    let index = ids.unsqueeze(-1).expand([ids.size()[0], ids.size()[1], d], true);
    x.gather(1, &index, false)
}

/// Each patch's mean and sqrt(unbiased variance + 1e-6), [B, L, 1] each.
fn patch_stats(patches: &Tensor) -> (Tensor, Tensor) {
    let mean = patches.mean_dim([-1i64].as_slice(), true, Kind::Float);
    let var = patches.var_dim([-1i64].as_slice(), true, true);
    (mean, (var + 1e-6).sqrt())
}

/// Each patch normalised by its own mean and (unbiased) variance, eps 1e-6.
pub fn norm_pix_targets(patches: &Tensor) -> Tensor {
    let (mean, std) = patch_stats(patches);
    (patches - mean) / std
}

/// Mean over masked patches (mask 1) of the per-patch mean squared error.
pub fn mae_loss(pred: &Tensor, target: &Tensor, mask: &Tensor) -> Tensor {
    let per_patch = (pred - target).square().mean_dim([-1i64].as_slice(), false, Kind::Float);
    (per_patch * mask).sum(Kind::Float) / mask.sum(Kind::Float)
}

struct Decoder {
    embed: nn::Linear,
    mask_token: Tensor,
    pos_embed: Tensor,
    blocks: Vec<Block>,
    norm: nn::LayerNorm,
    pred: nn::Linear,
}

impl Decoder {
    fn new(p: &nn::Path, cfg: &MaeConfig, encoder_dim: i64, grid: i64, patch: i64) -> Self {
        let d = cfg.decoder_dim;
        let lin = |name: &str, i, o| nn::linear(p / name, i, o, Default::default());
        let pos_embed = p.var_copy("decoder_pos_embed", &sincos_2d(d, grid, true));
        let _ = pos_embed.set_requires_grad(false);
        Self {
            embed: lin("decoder_embed", encoder_dim, d),
            mask_token: p.var("mask_token", &[1, 1, d], nn::Init::Randn { mean: 0.0, stdev: 0.02 }),
            pos_embed,
            blocks: (0..cfg.decoder_depth).map(|i| Block::new(p / "decoder_blocks" / i, d, cfg.decoder_heads, 4, 0.0)).collect(),
            norm: layer_norm(p / "decoder_norm", d),
            pred: lin("decoder_pred", d, patch * patch * 3),
        }
    }

    /// Latent [B, 1 + keep, D_enc] (CLS first) -> pixel predictions [B, L, p*p*3].
    fn forward(&self, latent: &Tensor, ids_restore: &Tensor, train: bool) -> Tensor {
        let x = self.embed.forward(latent);
        let (b, n, d) = x.size3().expect("[B, N, D]");
        let l = ids_restore.size()[1];
        let masks = self.mask_token.expand([b, l + 1 - n, d], true);
        let tokens = gather_tokens(&Tensor::cat(&[x.narrow(1, 1, n - 1), masks], 1), ids_restore);
        let mut x = Tensor::cat(&[x.narrow(1, 0, 1), tokens], 1) + &self.pos_embed;
        for block in &self.blocks {
            x = block.forward(&x, train, false).0;
        }
        let x = self.pred.forward(&self.norm.forward(&x));
        x.narrow(1, 1, l)
    }
}

/// What one masked forward pass produced (for the loss and for pictures).
pub struct MaeOutput {
    /// Predicted patches [B, L, p*p*3] (in target space: normalised pixels
    /// per patch with `norm_pix_loss`).
    pub pred: Tensor,
    pub target: Tensor,
    /// 1 where the patch was removed, [B, L].
    pub mask: Tensor,
}

pub struct Mae {
    cfg: MaeConfig,
    vs: VarStore,
    encoder: Backbone,
    decoder: Decoder,
}

impl Mae {
    pub fn new(cfg: &MaeConfig, model: &ModelConfig, device: Device) -> Result<Self> {
        let cfg = cfg.clone();
        let vs = VarStore::new(device);
        let root = vs.root();
        let mut encoder = Backbone::new(&(&root / ENCODER), model)?;
        let Backbone::Vit(vit) = &mut encoder else { bail!("MAE needs a ViT backbone, got {}", model.arch) };
        vit.use_fixed_sincos_position_embedding();
        let (dim, grid, patch) = (vit.cfg.embed_dim, vit.cfg.grid(), vit.cfg.patch_size);
        let decoder = Decoder::new(&(&root / "decoder"), &cfg, dim, grid, patch);
        let mae = Self { cfg, vs, encoder, decoder };
        mae.init_weights();
        Ok(mae)
    }

    fn vit(&self) -> &VisionTransformer {
        self.encoder.vit().expect("MAE's encoder is a ViT")
    }

    /// The fraction of patches each image hides.
    pub fn mask_ratio(&self) -> f64 {
        self.cfg.mask_ratio
    }

    /// MAE's init: xavier-uniform for every linear weight and the patch
    /// embedding (as a linear over its flattened kernel), zero biases,
    /// LayerNorm (1, 0), CLS and mask tokens normal(0, 0.02).
    fn init_weights(&self) {
        // Sorted: the store is a hash map, and the draws must come in a fixed order.
        let mut variables: Vec<(String, Tensor)> = self.vs.variables().into_iter().collect();
        variables.sort_by(|a, b| a.0.cmp(&b.0));
        tch::no_grad(|| {
            for (name, mut t) in variables {
                let leaf = name.rsplit('.').next().unwrap_or("");
                if name.ends_with("cls_token") || name.ends_with("mask_token") {
                    let _ = t.normal_(0.0, 0.02);
                } else if leaf == "weight" && t.dim() >= 2 {
                    let fan_out = t.size()[0] as f64;
                    let fan_in = t.numel() as f64 / fan_out;
                    let bound = (6.0 / (fan_in + fan_out)).sqrt();
                    let _ = t.uniform_(-bound, bound);
                } else if leaf == "bias" {
                    let _ = t.zero_();
                }
            }
        });
    }

    /// Masks with `noise` [B, L], encodes the visible patches, decodes all.
    pub fn forward(&self, images: &Tensor, noise: &Tensor, train: bool) -> MaeOutput {
        let vit = self.vit();
        let (cls, patches) = vit.embed_parts(images);
        let l = patches.size()[1];
        let keep = self.keep(l);
        let (ids_keep, mask, ids_restore) = random_masking(noise, keep);
        let visible = gather_tokens(&patches, &ids_keep);
        let (latent, _) = vit.forward_tokens(Tensor::cat(&[cls, visible], 1), train, false);
        let pred = self.decoder.forward(&latent, &ids_restore, train);
        let target = patchify(images, vit.cfg.patch_size);
        let target = if self.cfg.norm_pix_loss { norm_pix_targets(&target) } else { target };
        MaeOutput { pred, target, mask }
    }

    /// Patches kept of `l`: floor(L (1 - r)).
    pub fn keep(&self, l: i64) -> i64 {
        ((l as f64) * (1.0 - self.cfg.mask_ratio)) as i64
    }

    pub fn config(&self) -> &MaeConfig {
        &self.cfg
    }

    pub fn trainable_device(&self) -> Device {
        self.vs.device()
    }
}

impl Objective for Mae {
    fn trainable(&self) -> &VarStore {
        &self.vs
    }

    fn stores(&self) -> Vec<(&'static str, &VarStore)> {
        vec![(STORE, &self.vs)]
    }

    fn loss(&mut self, batch: &Batch, _ctx: &StepContext) -> Result<Losses> {
        let device = self.vs.device();
        let images = batch.views[0].select(1, 0).to_device(device);
        let (b, grid) = (images.size()[0], images.size()[2] / self.vit().cfg.patch_size);
        let noise = Tensor::rand([b, grid * grid], (Kind::Float, device));
        let out = self.forward(&images, &noise, true);
        let loss = mae_loss(&out.pred, &out.target, &out.mask);
        let terms = BTreeMap::from([("mae".to_owned(), term(&loss))]);
        Ok(Losses { total: loss, terms })
    }
}

/// Reconstructions for pictures: per item [original, masked (removed
/// patches grey), reconstruction, reconstruction with the visible patches
/// pasted back], each [3, S, S] in normalised-image space. With
/// `norm_pix_loss` the predicted patches are mapped back to pixels with
/// the original patch's own mean and variance (the model never sees them;
/// this is for display only).
pub fn reconstruction_panels(mae: &Mae, images: &Tensor, seed: i64) -> Vec<[Tensor; 4]> {
    let vit = mae.vit();
    let p = vit.cfg.patch_size;
    let (b, s) = (images.size()[0], images.size()[2]);
    let g = s / p;
    tch::manual_seed(seed);
    let noise = Tensor::rand([b, g * g], (Kind::Float, images.device()));
    let out = tch::no_grad(|| mae.forward(images, &noise, false));
    let original = patchify(images, p);
    let pred = if mae.cfg.norm_pix_loss {
        let (mean, std) = patch_stats(&original);
        &out.pred * std + mean
    } else {
        out.pred.shallow_clone()
    };
    let mask = out.mask.unsqueeze(-1);
    let masked = &original * (1.0 - &mask);
    let pasted = &original * (1.0 - &mask) + &pred * &mask;
    let image = |t: &Tensor| unpatchify(t, p, g, g);
    let (masked, pred, pasted) = (image(&masked), image(&pred), image(&pasted));
    (0..b).map(|i| [images.get(i), masked.get(i), pred.get(i), pasted.get(i)]).collect()
}
