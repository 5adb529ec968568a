//! Encoders behind one interface: image batch -> embedding (and, for ViT,
//! patch tokens and attention). ViT follows timm's names, ResNet
//! torchvision's (via tch's `vision::resnet`, which uses the same names;
//! the classifier is removed).

use tch::nn::{self, ModuleT};
use tch::Tensor;

use crate::config::ModelConfig;

pub mod heads;
pub mod text;
pub mod vit;

pub use vit::{VisionTransformer, VitConfig, VitOutput};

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
