//! Recipes: typed TOML run descriptions, their validation and overrides.
//!
//! A recipe is read in two passes. The file text is deserialised first so
//! that syntax errors, unknown keys and wrong types are reported with the
//! file, line and key; then `--set section.key=value` overrides are applied
//! to the parsed table and the result is deserialised again and validated.
//! Range checks name the field and the line it was set on.

use std::fmt;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

/// A recipe problem: which file, where, which field, and what is allowed.
#[derive(Debug, thiserror::Error)]
pub struct RecipeError {
    pub file: PathBuf,
    pub line: Option<usize>,
    pub field: Option<String>,
    pub message: String,
}

impl fmt::Display for RecipeError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.file.display())?;
        if let Some(line) = self.line {
            write!(f, ":{line}")?;
        }
        if let Some(field) = &self.field {
            write!(f, ": field `{field}`")?;
        }
        write!(f, ": {}", self.message)
    }
}

#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Recipe {
    pub run: RunConfig,
    pub data: DataConfig,
    #[serde(default)]
    pub model: ModelConfig,
    pub objective: ObjectiveConfig,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub dino: Option<DinoConfig>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mae: Option<MaeConfig>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub r3m: Option<R3mConfig>,
    #[serde(default)]
    pub optim: OptimConfig,
    #[serde(default)]
    pub checkpoint: CheckpointConfig,
    #[serde(default)]
    pub log: LogConfig,
}

#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RunConfig {
    pub name: String,
    #[serde(default)]
    pub seed: u64,
    /// `cpu`, `cuda`, `cuda:N` or `auto` (CUDA when libtorch sees a GPU).
    #[serde(default = "defaults::device")]
    pub device: String,
    /// `fp32`, `fp16` (autocast + loss scaling, CUDA only) or `bf16` (autocast on CPU or CUDA); train/amp.rs.
    #[serde(default = "defaults::precision")]
    pub precision: String,
    #[serde(default = "defaults::output_dir")]
    pub output_dir: PathBuf,
    pub epochs: u32,
    /// Stop after this many optimiser steps (0: run all epochs).
    #[serde(default)]
    pub max_steps: u64,
}

#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct DataConfig {
    /// `clips` (a `prepare` manifest.jsonl) or `r3m_frames` (manifest.csv + JPEG folders).
    #[serde(default = "defaults::data_format")]
    pub format: String,
    /// The manifest file.
    pub manifest: PathBuf,
    /// Items per optimiser step per process.
    pub batch_size: usize,
    #[serde(default = "defaults::workers")]
    pub workers: usize,
    /// Batches decoded ahead of the trainer (bounds memory).
    #[serde(default = "defaults::prefetch")]
    pub prefetch: usize,
    /// FFmpeg codec threads per decoded clip.
    #[serde(default = "defaults::one")]
    pub decode_threads: usize,
}

#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    /// vit_tiny | vit_small | vit_base | resnet18 | resnet34 | resnet50
    #[serde(default = "defaults::arch")]
    pub arch: String,
    #[serde(default = "defaults::patch_size")]
    pub patch_size: i64,
    /// Input size the position embeddings are trained at.
    #[serde(default = "defaults::img_size")]
    pub img_size: i64,
    #[serde(default = "defaults::drop_path")]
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
            arch: defaults::arch(),
            patch_size: defaults::patch_size(),
            img_size: defaults::img_size(),
            drop_path: defaults::drop_path(),
        }
    }
}

#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ObjectiveConfig {
    /// `dino`, `mae` or `r3m`.
    pub kind: String,
}

/// DINO hyperparameters; defaults are the paper's (REFERENCE.md).
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct DinoConfig {
    pub out_dim: i64,
    pub hidden_dim: i64,
    pub bottleneck_dim: i64,
    pub norm_last_layer: bool,
    pub teacher_temp: f64,
    pub warmup_teacher_temp: f64,
    pub warmup_teacher_temp_epochs: u32,
    pub student_temp: f64,
    pub center_momentum: f64,
    pub momentum_teacher: f64,
    pub freeze_last_layer_epochs: u32,
    pub global_crops: usize,
    pub local_crops: usize,
    pub global_size: u32,
    pub local_size: u32,
    pub global_scale: [f32; 2],
    pub local_scale: [f32; 2],
    /// Weight of the KoLeo regulariser on the student's backbone embeddings
    /// of the global crops (DINOv2's 0.1); 0, the DINO paper, switches it off.
    pub koleo_weight: f64,
}

impl Default for DinoConfig {
    fn default() -> Self {
        Self {
            out_dim: 65536,
            hidden_dim: 2048,
            bottleneck_dim: 256,
            norm_last_layer: true,
            teacher_temp: 0.04,
            warmup_teacher_temp: 0.04,
            warmup_teacher_temp_epochs: 0,
            student_temp: 0.1,
            center_momentum: 0.9,
            momentum_teacher: 0.996,
            freeze_last_layer_epochs: 1,
            global_crops: 2,
            local_crops: 8,
            global_size: 224,
            local_size: 96,
            global_scale: [0.4, 1.0],
            local_scale: [0.05, 0.4],
            koleo_weight: 0.0,
        }
    }
}

/// MAE hyperparameters; defaults are the paper's (REFERENCE.md).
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

/// R3M hyperparameters; defaults are the paper's (REFERENCE.md).
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct R3mConfig {
    /// Weights of the four terms; 0 switches a term off (R3M's ablations).
    pub tcn_weight: f64,
    pub lang_weight: f64,
    pub l1_weight: f64,
    pub l2_weight: f64,
    /// Negatives drawn from other clips of the batch, per term.
    pub negatives: usize,
    /// Frame-sampling window (R3M's alpha).
    pub alpha: f32,
    /// Hidden width of the language reward MLP.
    pub lang_hidden: i64,
    /// Folder with the sentence encoder's model.safetensors, tokenizer.json
    /// and config.json (default: all-MiniLM-L6-v2 from the bootstrap's venv).
    pub sentence_encoder: Option<PathBuf>,
    /// Longest tokenised caption (sentence-transformers' max_seq_length).
    pub max_tokens: usize,
}

impl Default for R3mConfig {
    fn default() -> Self {
        Self {
            tcn_weight: 1.0,
            lang_weight: 1.0,
            l1_weight: 1e-5,
            l2_weight: 1e-5,
            negatives: 3,
            alpha: 0.2,
            lang_hidden: 1024,
            sentence_encoder: None,
            max_tokens: 256,
        }
    }
}

#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct OptimConfig {
    /// Learning rate for a total batch of 256 (scaled linearly).
    pub base_lr: f64,
    pub min_lr: f64,
    pub warmup_epochs: f64,
    pub weight_decay: f64,
    pub weight_decay_end: f64,
    pub betas: [f64; 2],
    /// Per-tensor gradient norm clip (DINO); 0 disables.
    pub clip_grad: f64,
    /// Global gradient norm clip; 0 disables.
    pub clip_grad_global: f64,
    /// Micro-batches per optimiser step.
    pub accum_steps: usize,
    /// Multiply base_lr by total batch / 256 (DINO, MAE); R3M uses its lr as is.
    pub scale_lr_with_batch: bool,
    /// `cosine` (after warm-up, to min_lr) or `constant` (R3M).
    pub schedule: String,
}

impl Default for OptimConfig {
    fn default() -> Self {
        Self {
            base_lr: 5e-4,
            min_lr: 1e-6,
            warmup_epochs: 10.0,
            weight_decay: 0.04,
            weight_decay_end: 0.4,
            betas: [0.9, 0.999],
            clip_grad: 3.0,
            clip_grad_global: 0.0,
            accum_steps: 1,
            scale_lr_with_batch: true,
            schedule: "cosine".into(),
        }
    }
}

#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct CheckpointConfig {
    pub every_steps: u64,
    pub keep_last: usize,
}

impl Default for CheckpointConfig {
    fn default() -> Self {
        Self { every_steps: 500, keep_last: 3 }
    }
}

#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct LogConfig {
    pub every_steps: u64,
    /// Write a few augmented input crops to TensorBoard this often (0: never).
    pub images_every_steps: u64,
}

impl Default for LogConfig {
    fn default() -> Self {
        Self { every_steps: 10, images_every_steps: 500 }
    }
}

mod defaults {
    use std::path::PathBuf;
    pub fn device() -> String { "auto".into() }
    pub fn precision() -> String { "fp32".into() }
    pub fn output_dir() -> PathBuf { "checkpoints".into() }
    pub fn data_format() -> String { "clips".into() }
    pub fn workers() -> usize { 2 }
    pub fn prefetch() -> usize { 4 }
    pub fn one() -> usize { 1 }
    pub fn arch() -> String { "vit_small".into() }
    pub fn patch_size() -> i64 { 16 }
    pub fn img_size() -> i64 { 224 }
    pub fn drop_path() -> f64 { 0.1 }
}

/// Where a recipe came from, kept for error messages.
struct Source<'a> {
    file: &'a Path,
    text: &'a str,
    /// Whether `data.manifest` must exist (not for a finished run's saved recipe).
    check_data: bool,
}

impl Source<'_> {
    fn error(&self, field: &str, message: impl Into<String>) -> RecipeError {
        RecipeError {
            file: self.file.to_owned(),
            line: find_key_line(self.text, field),
            field: Some(field.to_owned()),
            message: message.into(),
        }
    }

    /// Ok when `ok`, else the error for `field` with `message`.
    fn check(&self, ok: bool, field: &str, message: &str) -> Result<(), RecipeError> {
        if ok {
            Ok(())
        } else {
            Err(self.error(field, message))
        }
    }
}

impl Recipe {
    /// Reads, overrides (`section.key=value`), validates. Relative data paths
    /// are resolved against the current directory, as a user typed them.
    pub fn load(path: &Path, overrides: &[String]) -> Result<Self, RecipeError> {
        Self::parse(path, &read_text(path, "recipe")?, overrides)
    }

    /// A run's saved `recipe.toml`, to rebuild its model: its training data need not be here.
    pub fn load_saved(path: &Path, overrides: &[String]) -> Result<Self, RecipeError> {
        Self::parse_checked(path, &read_text(path, "recipe")?, overrides, false)
    }

    pub fn parse(file: &Path, text: &str, overrides: &[String]) -> Result<Self, RecipeError> {
        Self::parse_checked(file, text, overrides, true)
    }

    fn parse_checked(file: &Path, text: &str, overrides: &[String], check_data: bool) -> Result<Self, RecipeError> {
        let src = Source { file, text, check_data };
        let toml_error = |e: toml::de::Error| RecipeError {
            file: file.to_owned(),
            line: e.span().map(|s| line_of_offset(text, s.start)),
            field: None,
            message: e.message().to_owned(),
        };
        // First pass: line-accurate errors for what the file itself says.
        let _: Recipe = toml::from_str(text).map_err(toml_error)?;
        let mut table: toml::Table = toml::from_str(text).map_err(toml_error)?;
        for assignment in overrides {
            apply_override(&mut table, assignment).map_err(|message| RecipeError {
                file: file.to_owned(),
                line: None,
                field: Some(assignment.split('=').next().unwrap_or("").to_owned()),
                message,
            })?;
        }
        let recipe: Recipe = toml::Value::Table(table).try_into().map_err(|e: toml::de::Error| {
            RecipeError { file: file.to_owned(), line: None, field: None, message: format!("after --set: {}", e.message()) }
        })?;
        recipe.validate(&src)?;
        Ok(recipe)
    }

    /// The recipe as TOML with every default written out.
    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("recipes serialise")
    }

    /// The DINO section (defaults when the file has none).
    pub fn dino(&self) -> DinoConfig {
        self.dino.clone().unwrap_or_default()
    }

    /// The MAE section (defaults when the file has none).
    pub fn mae(&self) -> MaeConfig {
        self.mae.clone().unwrap_or_default()
    }

    /// The R3M section (defaults when the file has none).
    pub fn r3m(&self) -> R3mConfig {
        self.r3m.clone().unwrap_or_default()
    }

    fn validate(&self, src: &Source) -> Result<(), RecipeError> {
        src.check(!self.run.name.trim().is_empty(), "run.name", "must not be empty")?;
        src.check(
            crate::util::is_safe_name(&self.run.name),
            "run.name",
            "must be a plain folder name: letters, digits, `_`, `-`, `.`, and not `.` or `..`",
        )?;
        src.check(parse_device(&self.run.device).is_some(), "run.device", "allowed: cpu, cuda, cuda:N, auto")?;
        src.check(["fp32", "fp16", "bf16"].contains(&self.run.precision.as_str()), "run.precision", "allowed: fp32, fp16, bf16")?;
        src.check(self.run.epochs >= 1, "run.epochs", "must be at least 1")?;
        src.check(
            ["clips", "r3m_frames"].contains(&self.data.format.as_str()),
            "data.format",
            "allowed: clips, r3m_frames",
        )?;
        src.check(
            !src.check_data || self.data.manifest.is_file(),
            "data.manifest",
            &format!("no such file: {} (run `egossl prepare` first)", self.data.manifest.display()),
        )?;
        src.check(self.data.batch_size >= 1, "data.batch_size", "must be at least 1")?;
        src.check(self.data.workers >= 1, "data.workers", "must be at least 1")?;
        src.check((1..=MAX_PREFETCH).contains(&self.data.prefetch), "data.prefetch", &format!("must be between 1 and {MAX_PREFETCH} batches"))?;
        if let Err((field, message)) = self.model.validate() {
            return Err(src.error(&format!("model.{field}"), &message));
        }
        src.check(["dino", "mae", "r3m"].contains(&self.objective.kind.as_str()), "objective.kind", "allowed: dino, mae, r3m")?;
        self.validate_optim(src)?;
        match self.objective.kind.as_str() {
            "dino" => self.validate_dino(src)?,
            "mae" => self.validate_mae(src)?,
            _ => self.validate_r3m(src)?,
        }
        src.check(self.checkpoint.keep_last >= 1, "checkpoint.keep_last", "must be at least 1")?;
        src.check(self.checkpoint.every_steps >= 1, "checkpoint.every_steps", "must be at least 1")?;
        src.check(self.log.every_steps >= 1, "log.every_steps", "must be at least 1")?;
        Ok(())
    }

    fn validate_optim(&self, src: &Source) -> Result<(), RecipeError> {
        let o = &self.optim;
        src.check(o.base_lr > 0.0, "optim.base_lr", "must be > 0")?;
        src.check(o.min_lr >= 0.0 && o.min_lr <= o.base_lr, "optim.min_lr", "must be in [0, base_lr]")?;
        src.check(o.warmup_epochs >= 0.0, "optim.warmup_epochs", "must be >= 0")?;
        src.check(o.weight_decay >= 0.0 && o.weight_decay_end >= 0.0, "optim.weight_decay", "must be >= 0")?;
        src.check(o.betas.iter().all(|b| (0.0..1.0).contains(b)), "optim.betas", "each must be in [0, 1)")?;
        src.check(o.clip_grad >= 0.0, "optim.clip_grad", "must be >= 0 (0 disables)")?;
        src.check(o.clip_grad_global >= 0.0, "optim.clip_grad_global", "must be >= 0 (0 disables)")?;
        src.check(o.accum_steps >= 1, "optim.accum_steps", "must be at least 1")?;
        src.check(["cosine", "constant"].contains(&o.schedule.as_str()), "optim.schedule", "allowed: cosine, constant")
    }

    fn validate_mae(&self, src: &Source) -> Result<(), RecipeError> {
        let m = self.mae();
        src.check(self.model.arch.starts_with("vit"), "model.arch", "MAE needs a ViT (vit_tiny, vit_small, vit_base)")?;
        let patches = (self.model.img_size / self.model.patch_size).pow(2);
        let keep = (patches as f64 * (1.0 - m.mask_ratio)) as i64;
        src.check(m.mask_ratio > 0.0 && m.mask_ratio < 1.0 && keep >= 1, "mae.mask_ratio", "must be in (0, 1) and keep at least one patch")?;
        src.check(m.decoder_dim >= 4 && m.decoder_dim % 4 == 0, "mae.decoder_dim", "must be a positive multiple of 4")?;
        src.check(m.decoder_heads >= 1 && m.decoder_dim % m.decoder_heads == 0, "mae.decoder_heads", "must divide mae.decoder_dim")?;
        src.check(m.decoder_depth >= 1, "mae.decoder_depth", "must be at least 1")
    }

    fn validate_r3m(&self, src: &Source) -> Result<(), RecipeError> {
        let r = self.r3m();
        for (w, field) in [(r.tcn_weight, "r3m.tcn_weight"), (r.lang_weight, "r3m.lang_weight"), (r.l1_weight, "r3m.l1_weight"), (r.l2_weight, "r3m.l2_weight")] {
            src.check(w >= 0.0 && w.is_finite(), field, "must be >= 0 (0 switches the term off)")?;
        }
        src.check(r.negatives >= 1, "r3m.negatives", "must be at least 1")?;
        src.check(self.data.batch_size > r.negatives, "data.batch_size", "must exceed r3m.negatives (negatives come from other clips of the batch)")?;
        src.check(r.alpha > 0.0 && r.alpha < 0.5, "r3m.alpha", "must be in (0, 0.5)")?;
        src.check(r.lang_hidden >= 1, "r3m.lang_hidden", "must be at least 1")?;
        src.check(r.max_tokens >= 3, "r3m.max_tokens", "must be at least 3 ([CLS] text [SEP])")
    }

    fn validate_dino(&self, src: &Source) -> Result<(), RecipeError> {
        let d = self.dino();
        let unit_range = |r: [f32; 2]| 0.0 < r[0] && r[0] <= r[1] && r[1] <= 1.0;
        src.check(d.out_dim >= 2, "dino.out_dim", "must be at least 2")?;
        src.check(d.teacher_temp > 0.0 && d.teacher_temp <= 0.07 + 1e-12, "dino.teacher_temp", "must be in (0, 0.07]; above 0.07 DINO is unstable")?;
        src.check(d.warmup_teacher_temp > 0.0, "dino.warmup_teacher_temp", "must be > 0")?;
        src.check(d.student_temp > 0.0, "dino.student_temp", "must be > 0")?;
        src.check(d.koleo_weight >= 0.0, "dino.koleo_weight", "must be >= 0")?;
        src.check((0.0..1.0).contains(&d.center_momentum), "dino.center_momentum", "must be in [0, 1)")?;
        src.check((0.0..=1.0).contains(&d.momentum_teacher), "dino.momentum_teacher", "must be in [0, 1]")?;
        src.check(d.global_crops == 2, "dino.global_crops", "must be 2 (the teacher sees two global views)")?;
        src.check(unit_range(d.global_scale), "dino.global_scale", "must be [lo, hi] with 0 < lo <= hi <= 1")?;
        src.check(unit_range(d.local_scale), "dino.local_scale", "must be [lo, hi] with 0 < lo <= hi <= 1")?;
        src.check(d.global_size > 0 && d.local_size > 0, "dino.global_size", "crop sizes must be > 0")?;
        let vit = self.model.arch.starts_with("vit");
        src.check(!vit || d.global_size as i64 >= self.model.patch_size, "dino.global_size", &format!("must be at least model.patch_size ({})", self.model.patch_size))?;
        src.check(!vit || d.local_crops == 0 || d.local_size as i64 >= self.model.patch_size, "dino.local_size", &format!("must be at least model.patch_size ({}): a smaller crop has no patch", self.model.patch_size))
    }
}

/// Batches the loader may hold ready (each slot of its channel is allocated up front).
pub const MAX_PREFETCH: usize = 1024;

/// The device a run asks for, checked against what libtorch sees: asking for
/// a GPU that is not there is an error here, not a panic inside tch.
pub fn probe_device(spec: &str) -> anyhow::Result<tch::Device> {
    let device = parse_device(spec).ok_or_else(|| anyhow::anyhow!("run.device `{spec}`: allowed: cpu, cuda, cuda:N, auto"))?;
    if let tch::Device::Cuda(i) = device {
        let visible = if tch::Cuda::is_available() { tch::Cuda::device_count() as usize } else { 0 };
        if i >= visible {
            anyhow::bail!("run.device = `{spec}`: CUDA device {i} requested, but libtorch sees {visible} CUDA device(s)");
        }
    }
    Ok(device)
}

/// `cpu` | `cuda` | `cuda:N` | `auto` -> a tch device (None if malformed).
pub fn parse_device(spec: &str) -> Option<tch::Device> {
    match spec {
        "cpu" => Some(tch::Device::Cpu),
        "cuda" => Some(tch::Device::Cuda(0)),
        "auto" => Some(tch::Device::cuda_if_available()),
        s => s.strip_prefix("cuda:")?.parse().ok().map(tch::Device::Cuda),
    }
}

/// Applies `section.key=value`; the value is TOML (`0.5`, `true`, `[1, 2]`)
/// or, failing that, a bare string.
fn apply_override(table: &mut toml::Table, assignment: &str) -> Result<(), String> {
    let (path, raw) = assignment
        .split_once('=')
        .ok_or_else(|| format!("--set needs section.key=value, got `{assignment}`"))?;
    let value = toml::from_str::<toml::Table>(&format!("v = {raw}"))
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(raw.to_owned()));
    let mut keys: Vec<&str> = path.trim().split('.').collect();
    let last = keys.pop().filter(|k| !k.is_empty()).ok_or_else(|| format!("empty key in `{assignment}`"))?;
    let mut node = table;
    for key in keys {
        node = node
            .entry(key)
            .or_insert_with(|| toml::Value::Table(Default::default()))
            .as_table_mut()
            .ok_or_else(|| format!("`{key}` is not a section"))?;
    }
    node.insert(last.to_owned(), value);
    Ok(())
}

/// A recipe or study file's text, or the error naming it (`what`: "recipe", "study").
pub fn read_text(path: &Path, what: &str) -> Result<String, RecipeError> {
    std::fs::read_to_string(path).map_err(|e| RecipeError { file: path.to_owned(), line: None, field: None, message: format!("cannot read {what}: {e}") })
}

pub fn line_of_offset(text: &str, offset: usize) -> usize {
    text[..offset.min(text.len())].matches('\n').count() + 1
}

/// The 1-based line on which `section.key` is assigned, by scanning table
/// headers and `key =` lines (recipes are flat two-level TOML).
pub fn find_key_line(text: &str, field: &str) -> Option<usize> {
    let (section, key) = field.rsplit_once('.').unwrap_or(("", field));
    let mut current = String::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if let Some(header) = line.strip_prefix('[').and_then(|l| l.split(']').next()) {
            current = header.trim().to_owned();
        } else if current == section {
            if let Some((k, _)) = line.split_once('=') {
                if k.trim().trim_matches('"') == key {
                    return Some(i + 1);
                }
            }
        }
    }
    None
}

/// The 1-based line of `key` in the `index`-th `[[array]]` table (or of that
/// table's header when the key is not written there).
pub fn find_line_in_table_array(text: &str, array: &str, index: usize, key: &str) -> Option<usize> {
    let header = format!("[[{array}]]");
    let mut seen = 0;
    let mut header_line = None;
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.starts_with('[') {
            if header_line.is_some() {
                return header_line;
            }
            if line.replace(' ', "") == header {
                if seen == index {
                    header_line = Some(i + 1);
                }
                seen += 1;
            }
        } else if header_line.is_some() && line.split_once('=').is_some_and(|(k, _)| k.trim().trim_matches('"') == key) {
            return Some(i + 1);
        }
    }
    header_line
}
