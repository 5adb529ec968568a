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
use std::path::Path;

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

use crate::config::{Precision, Recipe};
use crate::models::ModelConfig;
use crate::data::augment::{IMAGENET_MEAN, IMAGENET_STD};
use crate::models::Backbone;
use crate::objectives::Network;
use crate::train::checkpoint;

pub mod card;
pub mod embed;
pub mod import;
pub mod preprocess;
pub mod weights;

use weights::{read_weights, write_safetensors};

pub const WEIGHTS: &str = "model.safetensors";
pub const CONFIG: &str = "config.json";
/// Frames per encoder forward when embedding many (bounds memory).
pub const EMBED_CHUNK: usize = 64;
const FORMAT: &str = "egossl-encoder/2";
/// What egossl before the timm layout wrote (a flat config.json); still read.
const LEGACY_FORMAT: &str = "egossl-encoder/1";
pub const MODEL_CARD: &str = "README.md";
/// Eval preprocessing resizes the short side to floor(size / 0.875) (256 at 224), as timm does.
pub const EVAL_CROP_PCT: f64 = 0.875;

/// Which vector an image becomes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Pooling {
    /// The CLS token after the final LayerNorm (timm `global_pool="token"`); ResNet: global average pool.
    Cls,
    /// Mean of the patch tokens after the final LayerNorm (timm `global_pool="avg", fc_norm=False`).
    Mean,
}

/// egossl's part of an encoder folder's `config.json`, stored under the
/// key `egossl` beside timm's own fields (`EncoderConfig::to_json`), where
/// timm and the Hugging Face hub ignore it.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct EncoderConfig {
    pub format: String,
    pub pooling: Pooling,
    pub embed_dim: i64,
    /// The egossl architecture (what `model` in a recipe says).
    pub model: ModelConfig,
    /// ImageNet's statistics, as the decimals torchvision writes (the f32 constants egossl normalises with).
    pub mean: [f64; 3],
    pub std: [f64; 3],
    pub preprocess: String,
    /// Where the weights came from: run, checkpoint, step, objective, network, data, recipe; or the imported file.
    pub source: BTreeMap<String, Value>,
}

impl EncoderConfig {
    pub fn new(model: &ModelConfig, embed_dim: i64, pooling: Pooling, source: BTreeMap<String, Value>) -> Result<Self> {
        if !model.arch.is_vit() && pooling == Pooling::Mean {
            bail!("a ResNet has one pooled embedding; --pooling mean is for ViTs");
        }
        Ok(Self {
            format: FORMAT.into(),
            pooling,
            embed_dim,
            model: ModelConfig { drop_path: 0.0, ..model.clone() },
            mean: IMAGENET_MEAN.map(shortest_decimal),
            std: IMAGENET_STD.map(shortest_decimal),
            preprocess: format!(
                "RGB in [0, 1]; resize the short side to {} (bicubic; timm's crop_pct {EVAL_CROP_PCT}), centre-crop {}; subtract mean, divide by std",
                preprocess::resize_short_side(model.img_size as u32),
                model.img_size
            ),
            source,
        })
    }

    /// timm's registered model name: `vit_{size}_patch{p}_224` (timm has no
    /// ViT-Tiny/8, so tiny is always patch 16 and `model_args` set the
    /// patch), or `resnet{n}`, whose timm names are torchvision's.
    pub fn timm_architecture(&self) -> String {
        if self.model.arch.is_vit() {
            self.model.arch.timm_name(self.model.patch_size)
        } else {
            self.model.arch.name().to_owned()
        }
    }

    /// The `model_args` timm passes to the constructor: every size of a
    /// ViT, and the pooling; nothing for a ResNet.
    pub fn timm_model_args(&self) -> serde_json::Map<String, Value> {
        let facts = self.model.arch.facts();
        let mut args = serde_json::Map::new();
        if self.model.arch.is_vit() {
            for (k, v) in [("img_size", self.model.img_size), ("patch_size", self.model.patch_size), ("embed_dim", facts.width), ("depth", facts.depth), ("num_heads", self.model.heads())] {
                args.insert(k.into(), json!(v));
            }
            if self.pooling == Pooling::Mean {
                args.insert("global_pool".into(), json!("avg"));
                args.insert("fc_norm".into(), json!(false));
            }
        }
        args
    }

    /// `config.json` as timm writes it for the hub (`architecture`,
    /// `num_classes` 0: a feature extractor, `num_features`, `global_pool`,
    /// `model_args`, `pretrained_cfg` with the eval preprocessing), so that
    /// `timm.create_model("local-dir:DIR", pretrained=True)` rebuilds the
    /// encoder; egossl's own fields under `egossl`.
    pub fn to_json(&self) -> Value {
        let vit = self.model.arch.is_vit();
        let size = self.model.img_size;
        let global_pool = match (vit, self.pooling) {
            (true, Pooling::Cls) => "token",
            _ => "avg",
        };
        json!({
            "architecture": self.timm_architecture(),
            "num_classes": 0,
            "num_features": self.embed_dim,
            "global_pool": global_pool,
            "model_args": self.timm_model_args(),
            "pretrained_cfg": {
                "tag": "egossl",
                "custom_load": false,
                "input_size": [3, size, size],
                "fixed_input_size": vit,
                "interpolation": "bicubic",
                "crop_pct": EVAL_CROP_PCT,
                "crop_mode": "center",
                "mean": self.mean,
                "std": self.std,
                "num_classes": 0,
                "pool_size": null,
                "first_conv": if vit { "patch_embed.proj" } else { "conv1" },
                "classifier": if vit { "head" } else { "fc" },
            },
            "egossl": self,
        })
    }

    /// Reads `config.json`: timm's layout with egossl's fields under
    /// `egossl` (this version), or the flat `egossl-encoder/1` file earlier
    /// versions wrote (its `library`, `model_name`, `model_kwargs` are
    /// derived again here, not read).
    pub fn from_json(text: &str) -> Result<Self> {
        let value: Value = serde_json::from_str(text).context("not JSON")?;
        let (inner, legacy) = match value.get("egossl") {
            Some(inner) => (inner.clone(), false),
            None => (value.clone(), true),
        };
        let format = inner.get("format").and_then(Value::as_str).unwrap_or("");
        let expected = if legacy { LEGACY_FORMAT } else { FORMAT };
        if format != expected {
            bail!("field `{}format`: `{format}`, expected `{expected}` (not an egossl encoder folder, or one from a newer egossl)", if legacy { "" } else { "egossl." });
        }
        let mut config: Self = serde_json::from_value(inner).context("not an egossl encoder config")?;
        config.format = FORMAT.into();
        if !legacy {
            let architecture = value.get("architecture").and_then(Value::as_str).unwrap_or("");
            if architecture != config.timm_architecture() {
                bail!("field `architecture`: `{architecture}`, but `egossl.model` describes timm's `{}`", config.timm_architecture());
            }
        }
        Ok(config)
    }

    /// The PyTorch lines that load this encoder's folder (docs/EXPORT.md).
    /// Printed for the user; never stored as code in the folder.
    pub fn pytorch_snippet(&self, folder: &Path) -> Vec<String> {
        vec![
            "import timm".to_owned(),
            format!("model = timm.create_model(\"local-dir:{}\", pretrained=True).eval()", folder.display()),
            "transform = timm.data.create_transform(**timm.data.resolve_data_config({}, model=model))".to_owned(),
        ]
    }
}

/// The f64 whose decimal is the f32's shortest one (0.485f32 -> 0.485, not 0.48500001430511475).
fn shortest_decimal(v: f32) -> f64 {
    v.to_string().parse().expect("a float's decimal parses")
}

/// A frozen encoder with its config, from any of the three sources.
pub struct Encoder {
    pub backbone: Backbone,
    pub config: EncoderConfig,
    /// `embed_images`'s autocast precision (fp32 unless set; a runtime choice, not saved with the weights).
    pub precision: Precision,
    vs: VarStore,
}

impl Encoder {
    /// From an encoder folder (has config.json), or a run / checkpoint folder.
    pub fn load(path: &Path, device: Device, network: Network, pooling: Option<Pooling>) -> Result<Self> {
        if !path.exists() {
            recover_folder(path)?;
        }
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
        let (vs, backbone) = Self::encoder_of(loaded.weights.iter(), recipe, device, network).with_context(|| format!("{}: encoder `{prefix}`", ckpt.display()))?;
        let source = BTreeMap::from([
            ("run".to_owned(), json!(recipe.run.name)),
            ("checkpoint".to_owned(), json!(ckpt.display().to_string())),
            ("step".to_owned(), json!(loaded.meta.step)),
            ("weights_sha256".to_owned(), json!(checkpoint::weights_sha256(ckpt)?)),
            ("objective".to_owned(), json!(kind)),
            ("data".to_owned(), json!(recipe.data.manifest.display().to_string())),
            ("recipe".to_owned(), json!(recipe.to_toml())),
            ("network".to_owned(), json!(if recipe.objective.has_two_networks() { format!("{network:?}").to_lowercase() } else { "encoder".into() })),
        ]);
        let config = EncoderConfig::new(&recipe.model, backbone.embed_dim(), pooling, source)?;
        Ok(Self { backbone, config, precision: Precision::Fp32, vs })
    }

    /// The network `network` of an objective's named weights (a checkpoint's, or a live run's: `train::StepProbe`).
    fn encoder_of<'a>(named: impl Iterator<Item = (&'a String, &'a Tensor)>, recipe: &Recipe, device: Device, network: Network) -> Result<(VarStore, Backbone)> {
        let prefix = recipe.objective.recipe().encoder_prefix(network);
        let weights: BTreeMap<String, Tensor> = named.filter_map(|(k, v)| k.strip_prefix(prefix.as_str()).map(|k| (k.to_owned(), v.shallow_clone()))).collect();
        let (vs, backbone) = Self::build(&recipe.model, device)?;
        crate::models::copy_named(vs.variables(), &weights)?;
        Ok((vs, backbone))
    }

    /// The encoder of a run in progress, from its objective's named weights, for measuring it (source: the run and step).
    pub fn of_live_run(named: &[(String, Tensor)], recipe: &Recipe, step: u64, network: Network) -> Result<Self> {
        let device = named.first().map_or(Device::Cpu, |(_, t)| t.device());
        let (vs, backbone) = Self::encoder_of(named.iter().map(|(k, v)| (k, v)), recipe, device, network)?;
        let source = BTreeMap::from([("run".to_owned(), json!(recipe.run.name)), ("step".to_owned(), json!(step))]);
        let config = EncoderConfig::new(&recipe.model, backbone.embed_dim(), Pooling::Cls, source)?;
        Ok(Self { backbone, config, precision: Precision::Fp32, vs })
    }

    pub fn from_folder(dir: &Path, device: Device, pooling: Option<Pooling>) -> Result<Self> {
        let text = std::fs::read_to_string(dir.join(CONFIG)).with_context(|| format!("cannot read {}", dir.join(CONFIG).display()))?;
        let mut config = EncoderConfig::from_json(&text).with_context(|| format!("{}", dir.join(CONFIG).display()))?;
        if let Err(e) = config.model.validate() {
            bail!("{}: field `model.{}`: {}", dir.join(CONFIG).display(), e.field, e.message);
        }
        let weights = read_weights(&dir.join(WEIGHTS))?;
        let (vs, backbone) = Self::build(&config.model, device)?;
        crate::models::copy_named(vs.variables(), &weights).with_context(|| dir.join(WEIGHTS).display().to_string())?;
        if backbone.embed_dim() != config.embed_dim {
            bail!("{}: field `embed_dim` says {}, but `model.arch` {} has {}", dir.join(CONFIG).display(), config.embed_dim, config.model.arch, backbone.embed_dim());
        }
        if let Some(p) = pooling.filter(|p| *p != config.pooling) {
            config = EncoderConfig::new(&config.model, config.embed_dim, p, config.source)?;
        }
        Ok(Self { backbone, config, precision: Precision::Fp32, vs })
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
        Ok(Self { backbone, config, precision: Precision::Fp32, vs })
    }

    /// An independent copy (same weights, config and device), e.g. for another thread.
    pub fn try_clone(&self) -> Result<Self> {
        let (mut vs, backbone) = Self::build(&self.config.model, self.device())?;
        vs.copy(&self.vs)?;
        Ok(Self { backbone, config: self.config.clone(), precision: self.precision, vs })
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

    /// Embeddings [N, D] (fp32) on the CPU of frames, with eval preprocessing at
    /// the encoder's size, `EMBED_CHUNK` frames per forward, under autocast to `precision`.
    pub fn embed_images(&self, images: &[image::RgbImage]) -> Tensor {
        let rows: Vec<Tensor> = images.chunks(EMBED_CHUNK).map(|chunk| self.embed_preprocessed(&self.preprocess(chunk))).collect();
        Tensor::cat(&rows, 0)
    }

    /// Frames with eval preprocessing at the encoder's size: [N, 3, S, S] on the CPU.
    pub fn preprocess(&self, images: &[image::RgbImage]) -> Tensor {
        preprocess::batch(images, self.config.model.img_size as u32)
    }

    /// Embeddings [N, D] (fp32, CPU) of a `preprocess`ed batch, under autocast to `precision`.
    pub fn embed_preprocessed(&self, batch: &Tensor) -> Tensor {
        crate::train::amp::autocast(self.precision, self.device(), || self.embed(&batch.to_device(self.device()))).to_kind(Kind::Float).to(Device::Cpu)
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

    /// Writes the encoder folder (weights, config, model card with
    /// `evaluation` when given) so that they change together: all go into a
    /// temporary sibling folder that then replaces `dir`. An existing `dir`
    /// must be an encoder folder (only these files).
    pub fn save(&self, dir: &Path, evaluation: Option<&card::Evaluation>) -> Result<()> {
        self.write(dir, evaluation, true)
    }

    /// `save` with `overwrite`; without it into a folder that must not
    /// exist: when another writer's folder lands there first, this one fails
    /// and replaces nothing. What `export` and `import` write with.
    pub fn save_or_new(&self, dir: &Path, evaluation: Option<&card::Evaluation>, overwrite: bool) -> Result<()> {
        self.write(dir, evaluation, overwrite)
    }

    fn write(&self, dir: &Path, evaluation: Option<&card::Evaluation>, replace: bool) -> Result<()> {
        refuse_file(dir)?;
        if let Ok(entries) = std::fs::read_dir(dir) {
            let foreign: Vec<String> = entries.flatten().map(|e| e.file_name().to_string_lossy().to_string()).filter(|n| ![WEIGHTS, CONFIG, MODEL_CARD].contains(&n.as_str())).collect();
            if !foreign.is_empty() {
                bail!("{} holds files that are not an encoder's ({}): write the encoder to a new or empty folder", dir.display(), foreign.join(", "));
            }
        }
        let name = dir.file_name().context("the encoder folder has no name")?.to_string_lossy().to_string();
        let parent = dir.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
        crate::util::create_dir_all(parent)?;
        let tmp = parent.join(format!(".{name}.{}.tmp", std::process::id()));
        let result = (|| -> Result<()> {
            if tmp.exists() {
                std::fs::remove_dir_all(&tmp)?;
            }
            crate::util::create_dir_all(&tmp)?;
            write_safetensors(&tmp.join(WEIGHTS), &self.state_dict(), HashMap::from([("format".to_owned(), "pt".to_owned())]))?;
            crate::util::write_atomic(&tmp.join(CONFIG), serde_json::to_string_pretty(&self.config.to_json())?.as_bytes())?;
            crate::util::write_atomic(&tmp.join(MODEL_CARD), card::render(&self.config, &name, evaluation).as_bytes())?;
            crate::util::fsync_dir(&tmp)?;
            if replace {
                return crate::util::replace_dir(&tmp, dir, &parent.join(format!(".{name}.old")));
            }
            // A rename onto a folder with files fails (ENOTEMPTY), so of two writers racing for one new folder only the first lands.
            std::fs::rename(&tmp, dir).map_err(|e| anyhow::anyhow!("{} was written by someone else meanwhile ({e}); nothing replaced", dir.display()))?;
            crate::util::fsync_dir(parent)
        })();
        if result.is_err() {
            let _ = std::fs::remove_dir_all(&tmp);
        }
        result.with_context(|| format!("cannot write the encoder folder {}", dir.display()))
    }
}

/// Puts back an encoder folder whose replacement was killed after the old
/// folder was moved aside (`.NAME.old`) and before the new one landed, drops
/// the aside copy once the new folder is whole, and removes the temporary
/// folders (`.NAME.PID.tmp`) of writers that are no longer running.
pub fn recover_folder(dir: &Path) -> Result<()> {
    let Some(name) = dir.file_name().map(|n| n.to_string_lossy().to_string()) else { return Ok(()) };
    let parent = dir.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let aside = parent.join(format!(".{name}.old"));
    if aside.is_dir() {
        if dir.exists() {
            std::fs::remove_dir_all(&aside).with_context(|| format!("cannot remove {}", aside.display()))?;
        } else {
            eprintln!("{}: restoring the encoder folder a killed replacement had moved aside ({})", dir.display(), aside.display());
            // Another reader may have restored it first: then the folder is there.
            if std::fs::rename(&aside, dir).is_err() && !dir.is_dir() {
                bail!("cannot restore {} from {}", dir.display(), aside.display());
            }
            crate::util::fsync_dir(parent)?;
        }
    }
    let prefix = format!(".{name}.");
    for entry in std::fs::read_dir(parent).into_iter().flatten().flatten() {
        let file = entry.file_name().to_string_lossy().to_string();
        let Some(pid) = file.strip_prefix(&prefix).and_then(|rest| rest.strip_suffix(".tmp")).and_then(|pid| pid.parse::<u32>().ok()) else { continue };
        if pid != std::process::id() && !Path::new(&format!("/proc/{pid}")).exists() {
            std::fs::remove_dir_all(entry.path()).with_context(|| format!("cannot remove the stale {}", entry.path().display()))?;
        }
    }
    Ok(())
}

/// Recovers `dir` (`recover_folder`), then refuses it when it is a regular file.
fn refuse_file(dir: &Path) -> Result<()> {
    recover_folder(dir)?;
    if dir.exists() && !dir.is_dir() {
        bail!("{} is a file, not an encoder folder: give --out a folder path", dir.display());
    }
    Ok(())
}

/// Refuses to write over an existing encoder folder (or any existing path)
/// unless `overwrite`, before anything is read or written.
pub fn check_target(out: &Path, overwrite: bool) -> Result<()> {
    refuse_file(out)?;
    if out.exists() && !overwrite {
        bail!("{} already exists: pass --overwrite to replace it, or give another --out", out.display());
    }
    Ok(())
}

/// `egossl export`: a run's encoder as an encoder folder, its model card
/// with `evaluation`'s numbers when given.
pub fn export(source: &Path, out: &Path, network: Network, pooling: Pooling, evaluation: Option<&card::Evaluation>, overwrite: bool) -> Result<EncoderConfig> {
    check_target(out, overwrite)?;
    let encoder = Encoder::load(source, Device::Cpu, network, Some(pooling))?;
    encoder.save_or_new(out, evaluation, overwrite)?;
    Ok(encoder.config)
}

