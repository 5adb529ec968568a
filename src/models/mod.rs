//! Encoders behind one interface: image batch -> embedding (and, for ViT,
//! patch tokens and attention). ViT follows timm's names, ResNet
//! torchvision's (via tch's `vision::resnet`, which uses the same names;
//! the classifier is removed).

use tch::nn::{self, ModuleT};
use tch::Tensor;

use serde::{Deserialize, Serialize};

pub mod flops;
pub mod heads;
pub mod text;
pub mod vit;

pub use vit::{VisionTransformer, VitConfig, VitOutput};

/// The architectures egossl builds. Every fact about one (family, width,
/// depth, heads, its names in timm and torchvision) is in `facts`, which
/// recipes, the models, export and import all read.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Deserialize, Serialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum Arch {
    VitTiny,
    VitSmall,
    VitBase,
    Resnet18,
    Resnet34,
    Resnet50,
}

/// How an architecture is built.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Family {
    Vit,
    /// torchvision's ResNet: blocks in `layer3`, and whether they are bottlenecks (identify a state dict).
    ResNet { layer3_blocks: usize, bottleneck: bool },
}

/// One architecture's facts.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ArchFacts {
    /// As recipes and `config.json` write it.
    pub name: &'static str,
    pub family: Family,
    /// The embedding's size.
    pub width: i64,
    /// Transformer blocks, or ResNet depth.
    pub depth: i64,
    /// Attention heads (ViT; 0 for a ResNet).
    pub heads: i64,
}

impl Arch {
    pub const ALL: [Arch; 6] = [Arch::VitTiny, Arch::VitSmall, Arch::VitBase, Arch::Resnet18, Arch::Resnet34, Arch::Resnet50];

    pub fn facts(self) -> ArchFacts {
        let vit = |name, width, heads| ArchFacts { name, family: Family::Vit, width, depth: 12, heads };
        let resnet = |name, width, depth, layer3_blocks, bottleneck| ArchFacts { name, family: Family::ResNet { layer3_blocks, bottleneck }, width, depth, heads: 0 };
        match self {
            Arch::VitTiny => vit("vit_tiny", 192, 3),
            Arch::VitSmall => vit("vit_small", 384, 6),
            Arch::VitBase => vit("vit_base", 768, 12),
            Arch::Resnet18 => resnet("resnet18", 512, 18, 2, false),
            Arch::Resnet34 => resnet("resnet34", 512, 34, 6, false),
            Arch::Resnet50 => resnet("resnet50", 2048, 50, 6, true),
        }
    }

    pub fn name(self) -> &'static str {
        self.facts().name
    }

    pub fn is_vit(self) -> bool {
        self.facts().family == Family::Vit
    }

    /// The architecture whose facts satisfy `matches` (import reads a state dict's shapes this way).
    pub fn find(matches: impl Fn(&ArchFacts) -> bool) -> Option<Arch> {
        Arch::ALL.into_iter().find(|a| matches(&a.facts()))
    }

    /// The names of every architecture, for messages.
    pub fn names() -> String {
        Arch::ALL.map(|a| a.name()).join(", ")
    }

    /// The ViT's configuration at `patch_size` and `img_size` (no drop-path); None for a ResNet.
    pub fn vit_config(self, patch_size: i64, img_size: i64) -> Option<VitConfig> {
        let f = self.facts();
        (f.family == Family::Vit).then_some(VitConfig { embed_dim: f.width, depth: f.depth, heads: f.heads, patch_size, img_size, mlp_ratio: 4, drop_path: 0.0 })
    }

    /// timm's registered model name for this ViT at `patch_size` (its
    /// `model_args` set the sizes; timm registers no ViT-Tiny/8, so the
    /// tiny name is always patch 16).
    pub fn timm_name(self, patch_size: i64) -> String {
        let size = self.name().trim_start_matches("vit_");
        let patch = if self == Arch::VitTiny { 16 } else { patch_size };
        format!("vit_{size}_patch{patch}_224")
    }
}

impl std::fmt::Display for Arch {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// The architecture a recipe, an encoder folder or an import describes.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    #[serde(default = "model_defaults::arch")]
    pub arch: Arch,
    #[serde(default = "model_defaults::patch_size")]
    pub patch_size: i64,
    /// Input size the position embeddings are trained at.
    #[serde(default = "model_defaults::img_size")]
    pub img_size: i64,
    #[serde(default = "model_defaults::drop_path")]
    pub drop_path: f64,
    /// ViT attention heads when not the architecture's usual count (MVP's
    /// ViT-S has 12 heads of width 32, not 6 of 64); shapes cannot tell them
    /// apart, so an import takes it from its layout and config.json carries it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub num_heads: Option<i64>,
}

/// The largest input side a model description may ask for (beyond it a typo is likelier than a plan).
pub const MAX_IMG_SIZE: i64 = 4096;

impl ModelConfig {
    /// The ViT's attention heads: `num_heads`, or the architecture's (0 for a ResNet).
    pub fn heads(&self) -> i64 {
        self.num_heads.unwrap_or(self.arch.facts().heads)
    }

    /// Every range the model code relies on, for recipes, encoder `config.json` and imports alike: the field and why.
    pub fn validate(&self) -> Result<(), crate::util::FieldError> {
        let fail = |field: &str, message: String| Err(crate::util::FieldError::new(field, message));
        if ![8, 16].contains(&self.patch_size) {
            return fail("patch_size", format!("allowed: 8, 16 (got {})", self.patch_size));
        }
        if !(self.img_size > 0 && self.img_size <= MAX_IMG_SIZE && self.img_size % self.patch_size == 0) {
            return fail("img_size", format!("must be a positive multiple of patch_size, at most {MAX_IMG_SIZE} (got {})", self.img_size));
        }
        if let Some(h) = self.num_heads {
            let width = self.arch.facts().width;
            if !self.arch.is_vit() || h < 1 || width % h != 0 {
                return fail("num_heads", format!("must divide the ViT's width {width} (got {h}{})", if self.arch.is_vit() { "" } else { " on a ResNet" }));
            }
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
            num_heads: None,
        }
    }
}

mod model_defaults {
    pub fn arch() -> super::Arch { super::Arch::VitSmall }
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
        let resnet = |net: Box<dyn ModuleT>| Backbone::ResNet { net, dim: cfg.arch.facts().width, depth: cfg.arch.facts().depth };
        Ok(match cfg.arch {
            Arch::VitTiny | Arch::VitSmall | Arch::VitBase => {
                let vit = cfg.arch.vit_config(cfg.patch_size, cfg.img_size).expect("a ViT");
                Backbone::Vit(VisionTransformer::new(p, VitConfig { drop_path: cfg.drop_path, heads: cfg.heads(), ..vit }))
            }
            Arch::Resnet18 => resnet(Box::new(tch::vision::resnet::resnet18_no_final_layer(p))),
            Arch::Resnet34 => resnet(Box::new(tch::vision::resnet::resnet34_no_final_layer(p))),
            Arch::Resnet50 => resnet(Box::new(tch::vision::resnet::resnet50_no_final_layer(p))),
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
    /// drop-path / BatchNorm statistics. A ResNet sees its input
    /// channels-last where that is faster (`feeds_channels_last`), which its
    /// convolutions keep; the numbers are the same.
    pub fn forward(&self, images: &Tensor, train: bool) -> Tensor {
        match self {
            Backbone::Vit(v) => v.forward_full(images, train, false).cls,
            Backbone::ResNet { net, .. } if Self::feeds_channels_last(images) => {
                net.forward_t(&crate::kernels::channels_last(images).expect("a 4-D image batch"), train)
            }
            Backbone::ResNet { net, .. } => net.forward_t(images, train),
        }
    }

    /// Whether a ResNet gets `images` channels-last: always on CUDA (its
    /// convolution kernels prefer it, tensor cores most of all), on CPU from
    /// 128 px up. Measured on 2 cores, R3M ResNet-18 steps of 16 x 5 frames:
    /// channels-last 1.4x faster at 224 px, 1.19x at 160, 1.07x at 128, even
    /// at 96 and 9% slower at 64 (docs/PERFORMANCE.md).
    pub fn feeds_channels_last(images: &Tensor) -> bool {
        images.device().is_cuda() || images.size().last().is_some_and(|&side| side >= 128)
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

/// Copies `weights[name]` into each target variable (converting the dtype),
/// failing with every missing key and shape mismatch by name. Keys of
/// `weights` that no target asks for are ignored.
pub fn copy_named(targets: impl IntoIterator<Item = (String, Tensor)>, weights: &std::collections::BTreeMap<String, Tensor>) -> anyhow::Result<()> {
    let mut problems = Vec::new();
    tch::no_grad(|| {
        for (name, mut t) in targets {
            match weights.get(&name) {
                None => problems.push(format!("missing `{name}`")),
                Some(src) if src.size() != t.size() => problems.push(format!("`{name}`: source shape {:?}, model shape {:?}", src.size(), t.size())),
                Some(src) => t.copy_(&src.to_kind(t.kind())),
            }
        }
    });
    if problems.is_empty() {
        return Ok(());
    }
    problems.sort();
    const SHOWN: usize = 8;
    let more = problems.len().saturating_sub(SHOWN);
    problems.truncate(SHOWN);
    if more > 0 {
        problems.push(format!("and {more} more"));
    }
    anyhow::bail!("{}", problems.join("; "))
}
