//! Encoders behind one interface: image batch -> embedding (and, for ViT,
//! patch tokens and attention). ViT follows timm's names, ResNet
//! torchvision's (via tch's `vision::resnet`, which uses the same names;
//! the classifier is removed).

use tch::nn::{self, ModuleT};
use tch::Tensor;

use serde::{Deserialize, Serialize};

pub mod heads;
pub mod text;
pub mod vit;

pub use vit::{VisionTransformer, VitConfig, VitOutput};

/// The architecture a recipe, an encoder folder or an import describes.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    /// vit_tiny | vit_small | vit_base | resnet18 | resnet34 | resnet50
    #[serde(default = "model_defaults::arch")]
    pub arch: String,
    #[serde(default = "model_defaults::patch_size")]
    pub patch_size: i64,
    /// Input size the position embeddings are trained at.
    #[serde(default = "model_defaults::img_size")]
    pub img_size: i64,
    #[serde(default = "model_defaults::drop_path")]
    pub drop_path: f64,
}

/// The largest input side a model description may ask for (beyond it a typo is likelier than a plan).
pub const MAX_IMG_SIZE: i64 = 4096;

impl ModelConfig {
    /// Every range the model code relies on, for recipes, encoder `config.json` and imports alike: (field, message).
    pub fn validate(&self) -> Result<(), (String, String)> {
        const ARCHS: [&str; 6] = ["vit_tiny", "vit_small", "vit_base", "resnet18", "resnet34", "resnet50"];
        let fail = |field: &str, message: String| Err((field.to_owned(), message));
        if !ARCHS.contains(&self.arch.as_str()) {
            return fail("arch", format!("allowed: {}", ARCHS.join(", ")));
        }
        if ![8, 16].contains(&self.patch_size) {
            return fail("patch_size", format!("allowed: 8, 16 (got {})", self.patch_size));
        }
        if !(self.img_size > 0 && self.img_size <= MAX_IMG_SIZE && self.img_size % self.patch_size == 0) {
            return fail("img_size", format!("must be a positive multiple of patch_size, at most {MAX_IMG_SIZE} (got {})", self.img_size));
        }
        if !(0.0..1.0).contains(&self.drop_path) {
            return fail("drop_path", format!("must be in [0, 1) (got {})", self.drop_path));
        }
        Ok(())
    }
}

impl Default for ModelConfig {
    fn default() -> Self {
        Self {
            arch: model_defaults::arch(),
            patch_size: model_defaults::patch_size(),
            img_size: model_defaults::img_size(),
            drop_path: model_defaults::drop_path(),
        }
    }
}

mod model_defaults {
    pub fn arch() -> String { "vit_small".into() }
    pub fn patch_size() -> i64 { 16 }
    pub fn img_size() -> i64 { 224 }
    pub fn drop_path() -> f64 { 0.1 }
}

#[derive(Debug)]
pub enum Backbone {
    Vit(VisionTransformer),
    ResNet { net: Box<dyn ModuleT>, dim: i64, depth: i64 },
}

impl Backbone {
    pub fn new(p: &nn::Path, cfg: &ModelConfig) -> anyhow::Result<Self> {
        let vit = |mut c: VitConfig| {
            c.drop_path = cfg.drop_path;
            Backbone::Vit(VisionTransformer::new(p, c))
        };
        Ok(match cfg.arch.as_str() {
            "vit_tiny" => vit(VitConfig::tiny(cfg.patch_size, cfg.img_size)),
            "vit_small" => vit(VitConfig::small(cfg.patch_size, cfg.img_size)),
            "vit_base" => vit(VitConfig::base(cfg.patch_size, cfg.img_size)),
            "resnet18" => Backbone::ResNet { net: Box::new(tch::vision::resnet::resnet18_no_final_layer(p)), dim: 512, depth: 18 },
            "resnet34" => Backbone::ResNet { net: Box::new(tch::vision::resnet::resnet34_no_final_layer(p)), dim: 512, depth: 34 },
            "resnet50" => Backbone::ResNet { net: Box::new(tch::vision::resnet::resnet50_no_final_layer(p)), dim: 2048, depth: 50 },
            other => anyhow::bail!("unknown model.arch `{other}`"),
        })
    }

    pub fn embed_dim(&self) -> i64 {
        match self {
            Backbone::Vit(v) => v.cfg.embed_dim,
            Backbone::ResNet { dim, .. } => *dim,
        }
    }

    /// [B, 3, H, W] normalised images -> [B, D] embeddings (ViT: CLS after
    /// the final norm; ResNet: global average pool). `train` switches
    /// drop-path / BatchNorm statistics.
    pub fn forward(&self, images: &Tensor, train: bool) -> Tensor {
        match self {
            Backbone::Vit(v) => v.forward_full(images, train, false).cls,
            Backbone::ResNet { net, .. } => net.forward_t(images, train),
        }
    }

    /// `forward`, or for a ViT with `mean_patches` the mean of the normed
    /// patch tokens instead of the CLS token (a ResNet always pools).
    pub fn forward_pooled(&self, images: &Tensor, train: bool, mean_patches: bool) -> Tensor {
        match (self, mean_patches) {
            (Backbone::Vit(v), true) => v.forward_full(images, train, false).patches.mean_dim([1i64].as_slice(), false, tch::Kind::Float),
            _ => self.forward(images, train),
        }
    }

    pub fn vit(&self) -> Option<&VisionTransformer> {
        match self {
            Backbone::Vit(v) => Some(v),
            Backbone::ResNet { .. } => None,
        }
    }
}
