//! Encoders in and out of egossl, as one on-disk contract: the *encoder
//! folder*, `model.safetensors` whose keys and shapes are exactly timm's
//! `VisionTransformer` (or torchvision's `resnet*` without `fc`) plus
//! `config.json` naming the constructor and arguments that rebuild it, the
//! embedding it yields and the preprocessing it expects.
//!
//! - `export` writes one from a training run (DINO: teacher or student);
//! - `import` writes one from a public checkpoint (DINO, MAE/MVP, R3M),
//!   after validating every key and shape; `.pth` pickles are converted to
//!   safetensors in Python first (docs/EXPORT.md) and never unpickled here;
//! - `Encoder::load` reads a run, a checkpoint or an encoder folder, so
//!   `embed`, `probe` and eval treat imported and self-trained encoders alike.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, Context, Result};
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

use crate::config::Recipe;
use crate::models::ModelConfig;
use crate::data::augment::{IMAGENET_MEAN, IMAGENET_STD};
use crate::models::Backbone;
use crate::objectives::Network;
use crate::train::checkpoint;

pub const WEIGHTS: &str = "model.safetensors";
pub const CONFIG: &str = "config.json";
const FORMAT: &str = "egossl-encoder/1";

/// Which vector an image becomes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Pooling {
    /// The CLS token after the final LayerNorm (timm `global_pool="token"`); ResNet: global average pool.
    Cls,
    /// Mean of the patch tokens after the final LayerNorm (timm `global_pool="avg", fc_norm=False`).
    Mean,
}

/// `config.json` of an encoder folder.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct EncoderConfig {
    pub format: String,
    /// `timm` or `torchvision`.
    pub library: String,
    pub model_name: String,
    /// Keyword arguments for `timm.create_model(model_name, pretrained=False, num_classes=0, **model_kwargs)`.
    pub model_kwargs: serde_json::Map<String, Value>,
    pub pooling: Pooling,
    pub embed_dim: i64,
    /// The egossl architecture (what `model` in a recipe says).
    pub model: ModelConfig,
    pub mean: [f32; 3],
    pub std: [f32; 3],
    pub preprocess: String,
    /// Where the weights came from: run, checkpoint, step, objective, network; or the imported file.
    pub source: BTreeMap<String, Value>,
}

impl EncoderConfig {
    pub fn new(model: &ModelConfig, embed_dim: i64, pooling: Pooling, source: BTreeMap<String, Value>) -> Result<Self> {
        let (library, model_name, model_kwargs) = if model.arch.starts_with("vit") {
            let (depth, heads) = (12, embed_dim / 64);
            let mut kwargs = json!({
                "img_size": model.img_size, "patch_size": model.patch_size,
                "embed_dim": embed_dim, "depth": depth, "num_heads": heads,
            });
            if pooling == Pooling::Mean {
                kwargs["global_pool"] = json!("avg");
                kwargs["fc_norm"] = json!(false);
            }
            let size = model.arch.trim_start_matches("vit_");
            ("timm", format!("vit_{size}_patch16_224"), kwargs)
        } else {
            if pooling == Pooling::Mean {
                bail!("a ResNet has one pooled embedding; --pooling mean is for ViTs");
            }
            ("torchvision", model.arch.clone(), json!({}))
        };
        let Value::Object(model_kwargs) = model_kwargs else { unreachable!("built as an object") };
        Ok(Self {
            format: FORMAT.into(),
            library: library.into(),
            model_name,
            model_kwargs,
            pooling,
            embed_dim,
            model: ModelConfig { drop_path: 0.0, ..model.clone() },
            mean: IMAGENET_MEAN,
            std: IMAGENET_STD,
            preprocess: format!(
                "RGB in [0, 1]; resize the short side to {} (bicubic), centre-crop {}; subtract mean, divide by std",
                (model.img_size as f64 * 256.0 / 224.0).round(),
                model.img_size
            ),
            source,
        })
    }

    /// The PyTorch lines that rebuild this encoder from its folder's data
    /// (docs/EXPORT.md). Printed for the user; never stored in the folder,
    /// which holds no code.
    pub fn pytorch_snippet(&self) -> Vec<String> {
        if self.library == "timm" {
            vec![
                "import json, timm, safetensors.torch".to_owned(),
                "cfg = json.load(open(\"config.json\"))".to_owned(),
                "model = timm.create_model(cfg[\"model_name\"], pretrained=False, num_classes=0, **cfg[\"model_kwargs\"])".to_owned(),
                "model.load_state_dict(safetensors.torch.load_file(\"model.safetensors\")); model.eval()".to_owned(),
            ]
        } else {
            vec![
                "import torch, torchvision, safetensors.torch".to_owned(),
                format!("model = torchvision.models.{}(weights=None); model.fc = torch.nn.Identity()", self.model_name),
                "model.load_state_dict(safetensors.torch.load_file(\"model.safetensors\")); model.eval()".to_owned(),
            ]
        }
    }
}

/// A frozen encoder with its config, from any of the three sources.
pub struct Encoder {
    pub backbone: Backbone,
    pub config: EncoderConfig,
    vs: VarStore,
}

impl Encoder {
    /// From an encoder folder (has config.json), or a run / checkpoint folder.
    pub fn load(path: &Path, device: Device, network: Network, pooling: Option<Pooling>) -> Result<Self> {
        if path.join(CONFIG).is_file() {
            return Self::from_folder(path, device, pooling);
        }
        let (ckpt, recipe) = checkpoint::run_of(path, &[])?;
        Self::from_checkpoint(&ckpt, &recipe, device, network, pooling.unwrap_or(Pooling::Cls))
    }

    fn build(model: &ModelConfig, device: Device) -> Result<(VarStore, Backbone)> {
        let vs = VarStore::new(device);
        let model = ModelConfig { drop_path: 0.0, ..model.clone() };
        let backbone = Backbone::new(&vs.root(), &model)?;
        Ok((vs, backbone))
    }

    pub fn from_checkpoint(ckpt: &Path, recipe: &Recipe, device: Device, network: Network, pooling: Pooling) -> Result<Self> {
        let kind = recipe.objective.name();
        let prefix = recipe.objective.recipe().encoder_prefix(network);
        let loaded = checkpoint::load(ckpt)?;
        let weights: BTreeMap<String, Tensor> =
            loaded.weights.iter().filter_map(|(k, v)| k.strip_prefix(prefix).map(|k| (k.to_owned(), v.shallow_clone()))).collect();
        let (vs, backbone) = Self::build(&recipe.model, device)?;
        checkpoint::copy_named(vs.variables(), &weights).with_context(|| format!("{}: encoder `{prefix}`", ckpt.display()))?;
        let source = BTreeMap::from([
            ("run".to_owned(), json!(recipe.run.name)),
            ("checkpoint".to_owned(), json!(ckpt.display().to_string())),
            ("step".to_owned(), json!(loaded.meta.step)),
            ("weights_sha256".to_owned(), json!(checkpoint::weights_sha256(ckpt)?)),
            ("objective".to_owned(), json!(kind)),
            ("network".to_owned(), json!(if recipe.objective.has_two_networks() { format!("{network:?}").to_lowercase() } else { "encoder".into() })),
        ]);
        let config = EncoderConfig::new(&recipe.model, backbone.embed_dim(), pooling, source)?;
        Ok(Self { backbone, config, vs })
    }

    pub fn from_folder(dir: &Path, device: Device, pooling: Option<Pooling>) -> Result<Self> {
        let text = std::fs::read_to_string(dir.join(CONFIG)).with_context(|| format!("cannot read {}", dir.join(CONFIG).display()))?;
        let mut config: EncoderConfig = serde_json::from_str(&text).with_context(|| format!("{}: not an egossl encoder config", dir.join(CONFIG).display()))?;
        if config.format != FORMAT {
            bail!("{}: format `{}`, expected `{FORMAT}`", dir.display(), config.format);
        }
        if let Err((field, message)) = config.model.validate() {
            bail!("{}: field `model.{field}`: {message}", dir.join(CONFIG).display());
        }
        let weights = read_weights(&dir.join(WEIGHTS))?;
        let (vs, backbone) = Self::build(&config.model, device)?;
        checkpoint::copy_named(vs.variables(), &weights).with_context(|| dir.join(WEIGHTS).display().to_string())?;
        if backbone.embed_dim() != config.embed_dim {
            bail!("{}: field `embed_dim` says {}, but `model.arch` {} has {}", dir.join(CONFIG).display(), config.embed_dim, config.model.arch, backbone.embed_dim());
        }
        if let Some(p) = pooling.filter(|p| *p != config.pooling) {
            config = EncoderConfig::new(&config.model, config.embed_dim, p, config.source)?;
        }
        Ok(Self { backbone, config, vs })
    }

    /// The same architecture at random initialisation (seeded): the baseline eval compares against.
    pub fn random_like(other: &Encoder, seed: i64) -> Result<Self> {
        Self::random(&other.config.model, other.device(), other.config.pooling, seed)
    }

    /// A `model` at random initialisation (seeded).
    pub fn random(model: &ModelConfig, device: Device, pooling: Pooling, seed: i64) -> Result<Self> {
        tch::manual_seed(seed);
        let (vs, backbone) = Self::build(model, device)?;
        let source = BTreeMap::from([("random_init_seed".to_owned(), json!(seed))]);
        let config = EncoderConfig::new(model, backbone.embed_dim(), pooling, source)?;
        Ok(Self { backbone, config, vs })
    }

    /// An independent copy (same weights, config and device), e.g. for another thread.
    pub fn try_clone(&self) -> Result<Self> {
        let (mut vs, backbone) = Self::build(&self.config.model, self.device())?;
        vs.copy(&self.vs)?;
        Ok(Self { backbone, config: self.config.clone(), vs })
    }

    /// The seed paper's head masking: zero the q/k/v weights of every head of
    /// the last block but those in `keep` (ViT only).
    pub fn keep_last_block_heads(&mut self, keep: &[i64]) -> Result<()> {
        let Some(vit) = self.backbone.vit() else { bail!("head masking needs a ViT") };
        vit.mask_heads(vit.num_blocks() - 1, keep);
        self.config.source.insert("kept_heads".into(), json!(keep));
        Ok(())
    }

    pub fn heads(&self) -> Option<i64> {
        self.backbone.vit().map(|v| v.cfg.heads)
    }

    /// SHA-256 (hex) of every variable's name, shape and values: what
    /// identifies the weights whatever folder or checkpoint they came from.
    pub fn weights_sha256(&self) -> String {
        use sha2::Digest;
        let mut hasher = sha2::Sha256::new();
        let mut vars: Vec<(String, Tensor)> = self.vs.variables().into_iter().collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        for (name, t) in vars {
            hasher.update(name.as_bytes());
            hasher.update(format!("{:?}", t.size()).as_bytes());
            let values = Vec::<f32>::try_from(t.detach().to_device(Device::Cpu).to_kind(tch::Kind::Float).flatten(0, -1)).unwrap_or_default();
            hasher.update(values.iter().flat_map(|v| v.to_le_bytes()).collect::<Vec<u8>>());
        }
        hasher.finalize().iter().map(|b| format!("{b:02x}")).collect()
    }

    pub fn device(&self) -> Device {
        self.vs.device()
    }

    /// [B, 3, S, S] normalised images -> [B, D] embeddings, in eval mode.
    pub fn embed(&self, images: &Tensor) -> Tensor {
        tch::no_grad(|| self.forward(images))
    }

    /// `embed` with gradients to the weights (BatchNorm and drop-path stay in
    /// eval mode): for fine-tuning the encoder in BC.
    pub fn forward(&self, images: &Tensor) -> Tensor {
        self.backbone.forward_pooled(images, false, self.config.pooling == Pooling::Mean)
    }

    /// The weights, for an optimiser that fine-tunes them.
    /// The backbone in training mode (BatchNorm statistics update): for training an encoder inside egossl.
    pub fn forward_train(&self, images: &Tensor) -> Tensor {
        self.backbone.forward_pooled(images, true, self.config.pooling == Pooling::Mean)
    }

    pub fn var_store(&self) -> &VarStore {
        &self.vs
    }

    /// The state dict in timm / torchvision names (ResNet BatchNorms get
    /// torchvision's `num_batches_tracked` buffer).
    pub fn state_dict(&self) -> Vec<(String, Tensor)> {
        let mut out: Vec<(String, Tensor)> = self.vs.variables().into_iter().map(|(k, v)| (k, v.detach().to(Device::Cpu))).collect();
        let tracked: Vec<(String, Tensor)> = out
            .iter()
            .filter_map(|(k, _)| k.strip_suffix(".running_mean").map(|b| (format!("{b}.num_batches_tracked"), Tensor::from(0i64))))
            .collect();
        out.extend(tracked);
        out.sort_by(|a, b| a.0.cmp(&b.0));
        out
    }

    /// Writes the encoder folder so that weights and config change together:
    /// both go into a temporary sibling folder that then replaces `dir`.
    /// An existing `dir` must be an encoder folder (only these two files).
    pub fn save(&self, dir: &Path) -> Result<()> {
        if let Ok(entries) = std::fs::read_dir(dir) {
            let foreign: Vec<String> = entries.flatten().map(|e| e.file_name().to_string_lossy().to_string()).filter(|n| n != WEIGHTS && n != CONFIG).collect();
            if !foreign.is_empty() {
                bail!("{} holds files that are not an encoder's ({}): write the encoder to a new or empty folder", dir.display(), foreign.join(", "));
            }
        }
        let name = dir.file_name().context("the encoder folder has no name")?.to_string_lossy().to_string();
        let parent = dir.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
        std::fs::create_dir_all(parent).with_context(|| format!("cannot create {}", parent.display()))?;
        let tmp = parent.join(format!(".{name}.{}.tmp", std::process::id()));
        let result = (|| -> Result<()> {
            if tmp.exists() {
                std::fs::remove_dir_all(&tmp)?;
            }
            std::fs::create_dir_all(&tmp)?;
            write_safetensors(&tmp.join(WEIGHTS), &self.state_dict(), HashMap::from([("format".to_owned(), "pt".to_owned())]))?;
            crate::util::write_atomic(&tmp.join(CONFIG), serde_json::to_string_pretty(&self.config)?.as_bytes())?;
            crate::util::fsync_dir(&tmp)?;
            crate::util::replace_dir(&tmp, dir, &parent.join(format!(".{name}.old")))
        })();
        if result.is_err() {
            let _ = std::fs::remove_dir_all(&tmp);
        }
        result.with_context(|| format!("cannot write the encoder folder {}", dir.display()))
    }
}

/// Reads a safetensors file into a name -> tensor map.
pub fn read_weights(path: &Path) -> Result<BTreeMap<String, Tensor>> {
    Ok(Tensor::read_safetensors(path).with_context(|| format!("cannot read {}", path.display()))?.into_iter().collect())
}

/// Raw bytes and dtype of one tensor, for the safetensors writer.
struct Bytes {
    dtype: safetensors::Dtype,
    shape: Vec<usize>,
    data: Vec<u8>,
}

impl safetensors::View for &Bytes {
    fn dtype(&self) -> safetensors::Dtype {
        self.dtype
    }
    fn shape(&self) -> &[usize] {
        &self.shape
    }
    fn data(&self) -> std::borrow::Cow<'_, [u8]> {
        (&self.data[..]).into()
    }
    fn data_len(&self) -> usize {
        self.data.len()
    }
}

fn to_bytes(t: &Tensor) -> Result<Bytes> {
    let t = t.to(Device::Cpu).contiguous();
    let shape = t.size().iter().map(|&d| d as usize).collect();
    let (dtype, data) = match t.kind() {
        Kind::Int64 => (safetensors::Dtype::I64, Vec::<i64>::try_from(t.flatten(0, -1))?.iter().flat_map(|v| v.to_le_bytes()).collect()),
        _ => (safetensors::Dtype::F32, Vec::<f32>::try_from(t.to_kind(Kind::Float).flatten(0, -1))?.iter().flat_map(|v| v.to_le_bytes()).collect()),
    };
    Ok(Bytes { dtype, shape, data })
}

/// Writes tensors (f32, or i64 for integer buffers) with string metadata, atomically.
pub fn write_safetensors(path: &Path, tensors: &[(String, Tensor)], metadata: HashMap<String, String>) -> Result<()> {
    let bytes: Vec<(String, Bytes)> = tensors.iter().map(|(k, t)| Ok((k.clone(), to_bytes(t)?))).collect::<Result<_>>()?;
    let data = safetensors::serialize(bytes.iter().map(|(k, b)| (k.as_str(), b)), &Some(metadata))?;
    crate::util::write_atomic(path, &data)
}

/// Reads the metadata of a safetensors file.
pub fn read_safetensors_metadata(path: &Path) -> Result<HashMap<String, String>> {
    let buffer = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    let (_, meta) = safetensors::SafeTensors::read_metadata(&buffer)?;
    Ok(meta.metadata().clone().unwrap_or_default())
}

/// `egossl export`: a run's encoder as an encoder folder.
pub fn export(source: &Path, out: &Path, network: Network, pooling: Pooling) -> Result<EncoderConfig> {
    let encoder = Encoder::load(source, Device::Cpu, network, Some(pooling))?;
    encoder.save(out)?;
    Ok(encoder.config)
}

/// The public checkpoint layouts `import` understands.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum PublicLayout {
    /// DINO: a plain backbone state dict, or a training checkpoint's `teacher` (keys `backbone.*`, head dropped).
    Dino,
    /// MAE / MVP: `model` holds timm names; decoder and mask token dropped.
    Mae,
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
        PublicLayout::Mae => subtree(all, "model")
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
        let arch = match dim {
            192 => "vit_tiny",
            384 => "vit_small",
            768 => "vit_base",
            d => bail!("ViT width {d} is none of tiny (192), small (384), base (768)"),
        };
        let [_, tokens, _] = pos.size()[..] else { bail!("pos_embed has shape {:?}, expected [1, tokens, width]", pos.size()) };
        let grid = ((tokens - 1).max(0) as f64).sqrt().round() as i64;
        let model = ModelConfig { arch: arch.into(), patch_size, img_size: grid * patch_size, drop_path: 0.0 };
        model.validate().map_err(|(field, message)| anyhow!("the inferred `{field}`: {message} (patch_embed.proj.weight {:?}, pos_embed {:?})", patch.size(), pos.size()))?;
        return Ok(model);
    }
    if weights.contains_key("conv1.weight") {
        let blocks = |layer: usize| (0..).take_while(|i| weights.contains_key(&format!("layer{layer}.{i}.conv1.weight"))).count();
        let bottleneck = weights.contains_key("layer1.0.conv3.weight");
        let arch = match (blocks(3), bottleneck) {
            (2, false) => "resnet18",
            (6, false) => "resnet34",
            (6, true) => "resnet50",
            (n, b) => bail!("a ResNet with {n} blocks in layer3 (bottleneck: {b}) is none of 18, 34, 50"),
        };
        return Ok(ModelConfig { arch: arch.into(), patch_size: 16, img_size: 224, drop_path: 0.0 });
    }
    bail!("neither a ViT (patch_embed.proj.weight, pos_embed) nor a ResNet (conv1.weight) state dict")
}

/// `egossl import`: a public checkpoint (converted to safetensors) as an encoder folder.
/// Every key and shape is checked; missing and unexpected keys are named.
pub fn import(layout: PublicLayout, file: &Path, out: &Path) -> Result<EncoderConfig> {
    let weights = public_encoder_tensors(layout, read_weights(file)?);
    let model = infer_model(&weights).with_context(|| format!("{}: cannot tell the architecture", file.display()))?;
    let (vs, backbone) = Encoder::build(&model, Device::Cpu)?;
    let expected = vs.variables();
    let unexpected: Vec<&String> = weights.keys().filter(|k| !expected.contains_key(*k) && !k.ends_with(".num_batches_tracked")).collect();
    let copied = checkpoint::copy_named(expected, &weights);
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
    let encoder = Encoder { backbone, config, vs };
    encoder.save(out)?;
    Ok(encoder.config)
}

/// What `embed` reads.
pub enum EmbedInput {
    /// Every .png / .jpg / .jpeg in a folder, by name.
    Images(PathBuf),
    /// Frames of a video sampled at `fps`.
    Video { file: PathBuf, fps: f64 },
}

/// `egossl embed`: one row per image or sampled frame into a safetensors
/// file (`embeddings` [N, D]; video: `timestamps` [N]; metadata `names`
/// (JSON list), `source`, `pooling`). Images are read and video frames
/// decoded one batch at a time, so memory is bounded by the batch size
/// whatever the input's length.
pub fn embed(encoder: &Encoder, input: &EmbedInput, out: &Path, batch_size: usize, progress: bool) -> Result<usize> {
    let size = encoder.config.model.img_size as u32;
    let batch_size = batch_size.max(1);
    let (names, timestamps, mut read_batch): (Vec<String>, Option<Vec<f64>>, Box<dyn FnMut(std::ops::Range<usize>) -> Result<Vec<image::RgbImage>>>) = match input {
        EmbedInput::Images(dir) => {
            let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
                .with_context(|| format!("cannot list {}", dir.display()))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.extension().and_then(|e| e.to_str()).is_some_and(|e| ["png", "jpg", "jpeg"].contains(&e.to_lowercase().as_str())))
                .collect();
            files.sort();
            let names = files.iter().map(|f| f.file_name().unwrap_or_default().to_string_lossy().into_owned()).collect();
            let read = move |range: std::ops::Range<usize>| files[range].iter().map(|f| Ok(image::open(f).with_context(|| format!("cannot read {}", f.display()))?.to_rgb8())).collect();
            (names, None, Box::new(read))
        }
        EmbedInput::Video { file, fps } => {
            if !(*fps > 0.0 && fps.is_finite()) {
                bail!("--fps must be a positive number of frames per second (got {fps})");
            }
            let mut reader = crate::data::video::VideoReader::open(file, 0)?;
            let duration = reader.info().duration_sec;
            let times: Vec<f64> = (0..).map(|i| i as f64 / fps).take_while(|t| *t < duration).collect();
            let names = times.iter().map(|t| format!("{}@{t:.3}", file.display())).collect();
            let batch_times = times.clone();
            let read = move |range: std::ops::Range<usize>| reader.frames_at(&batch_times[range], crate::data::video::FrameSize::Native);
            (names, Some(times), Box::new(read))
        }
    };
    if names.is_empty() {
        bail!("nothing to embed");
    }
    let bar = if progress { indicatif::ProgressBar::new(names.len() as u64) } else { indicatif::ProgressBar::hidden() };
    bar.set_style(indicatif::ProgressStyle::with_template("embed {bar:30} {pos}/{len} images  {per_sec}  ETA {eta}").expect("template"));
    let mut rows = Vec::new();
    for start in (0..names.len()).step_by(batch_size) {
        let chunk = read_batch(start..(start + batch_size).min(names.len()))?;
        let inputs: Vec<f32> = chunk.iter().flat_map(|img| crate::probe::eval_preprocess(img, size)).collect();
        let batch = Tensor::from_slice(&inputs).view([chunk.len() as i64, 3, size as i64, size as i64]).to_device(encoder.device());
        rows.push(encoder.embed(&batch).to(Device::Cpu));
        bar.inc(chunk.len() as u64);
    }
    bar.finish_and_clear();
    let mut tensors = vec![("embeddings".to_owned(), Tensor::cat(&rows, 0))];
    if let Some(t) = timestamps {
        tensors.push(("timestamps".to_owned(), Tensor::from_slice(&t).to_kind(Kind::Float)));
    }
    let metadata = HashMap::from([
        ("names".to_owned(), serde_json::to_string(&names)?),
        ("pooling".to_owned(), format!("{:?}", encoder.config.pooling).to_lowercase()),
        ("source".to_owned(), serde_json::to_string(&encoder.config.source)?),
    ]);
    write_safetensors(out, &tensors, metadata)?;
    Ok(names.len())
}
