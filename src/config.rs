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

use crate::models::ModelConfig;
use crate::objectives::ObjectiveConfig;
use crate::toml_lines::{find_key_line, line_of_offset};

pub use crate::data::loader::DataConfig;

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
    /// `kind` and that objective's settings (objectives::ObjectiveConfig).
    pub objective: ObjectiveConfig,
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
    pub precision: Precision,
    #[serde(default = "defaults::output_dir")]
    pub output_dir: PathBuf,
    pub epochs: u32,
    /// Stop after this many optimiser steps (0: run all epochs).
    #[serde(default)]
    pub max_steps: u64,
}

/// `run.precision`: fp32, or autocast in bf16 (CPU or CUDA) or fp16 with
/// loss scaling (CUDA; fp32 on CPU); train/amp.rs implements them.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    Fp32,
    Fp16,
    Bf16,
}

/// `optim.schedule`: what lr and weight decay do after the warm-up.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Schedule {
    /// Cosine to `min_lr` / `weight_decay_end` at the last step (DINO, MAE).
    Cosine,
    /// Held (R3M).
    Constant,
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
    pub schedule: Schedule,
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
            schedule: Schedule::Cosine,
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
    /// The seed paper's segmentation score of the ViT being trained, on fixed
    /// held-out kitchen frames, this often (0: never; docs/TRAINING.md).
    pub segscore_every_steps: u64,
    /// Kitchen start placements per view (left and right) the score reads.
    pub segscore_frames: u64,
}

impl Default for LogConfig {
    fn default() -> Self {
        Self { every_steps: 10, images_every_steps: 500, segscore_every_steps: 0, segscore_frames: 4 }
    }
}

mod defaults {
    use std::path::PathBuf;
    pub fn device() -> String { "auto".into() }
    pub fn precision() -> super::Precision { super::Precision::Fp32 }
    pub fn output_dir() -> PathBuf { "checkpoints".into() }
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

    /// As `load`, without requiring the data to exist (`egossl bench step` makes its batches up).
    pub fn load_without_data(path: &Path, overrides: &[String]) -> Result<Self, RecipeError> {
        Self::parse_checked(path, &read_text(path, "recipe")?, overrides, false)
    }

    /// A run's saved `recipe.toml`, to rebuild its model: its training data need not be here.
    /// A run folder's `recipe.toml`; one written before objective settings
    /// moved into `[objective]` is read in the old layout too.
    pub fn load_saved(path: &Path, overrides: &[String]) -> Result<Self, RecipeError> {
        let text = read_text(path, "recipe")?;
        let text = upgrade_objective_sections(&text).unwrap_or(text);
        Self::parse_checked(path, &text, overrides, false)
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
        if let Some((section, line)) = objective_sections(text) {
            return Err(RecipeError {
                file: file.to_owned(),
                line: Some(line),
                field: Some(section.clone()),
                message: format!("objective settings go in [objective] beside `kind`: move the keys of [{section}] there"),
            });
        }
        // First pass: line-accurate errors for what the file itself says.
        let _: Recipe = toml::from_str(text).map_err(|e| objective_key_line(toml_error(e), text))?;
        let mut table: toml::Table = toml::from_str(text).map_err(toml_error)?;
        for assignment in overrides {
            apply_override(&mut table, assignment).map_err(|message| RecipeError {
                file: file.to_owned(),
                line: None,
                field: Some(assignment.split('=').next().unwrap_or("").to_owned()),
                message,
            })?;
        }
        let recipe: Recipe = toml::Value::Table(table).try_into().map_err(|e: toml::de::Error| RecipeError {
            file: file.to_owned(),
            line: None,
            field: first_bad_override(text, overrides),
            message: format!("after --set: {}", e.message()),
        })?;
        recipe.validate(&src)?;
        Ok(recipe)
    }

    /// The recipe as TOML with every default written out.
    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("recipes serialise")
    }

    fn validate(&self, src: &Source) -> Result<(), RecipeError> {
        src.check(!self.run.name.trim().is_empty(), "run.name", "must not be empty")?;
        src.check(
            crate::util::is_safe_name(&self.run.name),
            "run.name",
            "must be a plain folder name: letters, digits, `_`, `-`, `.`, and not `.` or `..`",
        )?;
        src.check(parse_device(&self.run.device).is_some(), "run.device", "allowed: cpu, cuda, cuda:N, auto")?;
        src.check(self.run.epochs >= 1, "run.epochs", "must be at least 1")?;
        src.check(
            !src.check_data || self.data.manifest.is_file(),
            "data.manifest",
            &format!("no such file: {} (run `egossl prepare` first)", self.data.manifest.display()),
        )?;
        src.check(self.data.batch_size >= 1, "data.batch_size", "must be at least 1")?;
        src.check(self.data.workers >= 1, "data.workers", "must be at least 1")?;
        src.check((1..=MAX_PREFETCH).contains(&self.data.prefetch), "data.prefetch", &format!("must be between 1 and {MAX_PREFETCH} batches"))?;
        if let Err(e) = self.model.validate() {
            return Err(src.error(&format!("model.{}", e.field), &e.message));
        }
        self.validate_optim(src)?;
        if let Err(e) = self.objective.recipe().validate(&self.model, self.data.batch_size) {
            return Err(src.error(&e.field, &e.message));
        }
        src.check(self.checkpoint.keep_last >= 1, "checkpoint.keep_last", "must be at least 1")?;
        src.check(self.checkpoint.every_steps >= 1, "checkpoint.every_steps", "must be at least 1")?;
        src.check(self.log.every_steps >= 1, "log.every_steps", "must be at least 1")?;
        src.check((1..=100).contains(&self.log.segscore_frames), "log.segscore_frames", "must be between 1 and 100")?;
        src.check(self.log.segscore_every_steps == 0 || self.model.arch.is_vit(), "log.segscore_every_steps", "the segmentation score reads attention heads: a ViT only (set 0)")?;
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
        Ok(())
    }

}

/// Batches the loader may hold ready (each slot of its channel is allocated up front).
pub const MAX_PREFETCH: usize = 1024;

/// The device a run asks for, checked against what libtorch sees: asking for
/// a GPU that is not there is an error here, not a panic inside tch.
pub fn probe_device(spec: &str) -> anyhow::Result<tch::Device> {
    let device = parse_device(spec).ok_or_else(|| anyhow::anyhow!("device `{spec}`: allowed: cpu, cuda, cuda:N, auto"))?;
    if let tch::Device::Cuda(i) = device {
        let visible = if tch::Cuda::is_available() { tch::Cuda::device_count() as usize } else { 0 };
        if i >= visible {
            anyhow::bail!("device `{spec}`: CUDA device {i} requested, but libtorch sees {visible} CUDA device(s)");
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
/// The old layout's objective sections (`[dino]`, `[mae]`, `[r3m]` beside
/// `[objective] kind = ...`): the first one's name and line.
fn objective_sections(text: &str) -> Option<(String, usize)> {
    let table: toml::Table = toml::from_str(text).ok()?;
    let section = table.keys().find(|k| table[*k].is_table() && ObjectiveConfig::named(k).is_ok())?.clone();
    let line = text.lines().position(|l| l.trim() == format!("[{section}]")).map_or(1, |i| i + 1);
    Some((section, line))
}

/// The old layout rewritten: the section named by `objective.kind` merged
/// into `[objective]` and the other objectives' sections (which were
/// ignored) dropped. None when `text` is not in the old layout.
fn upgrade_objective_sections(text: &str) -> Option<String> {
    objective_sections(text)?;
    let mut table: toml::Table = toml::from_str(text).ok()?;
    let kind = table.get("objective")?.get("kind")?.as_str()?.to_owned();
    let settings = table.get(&kind).and_then(|v| v.as_table()).cloned().unwrap_or_default();
    table.retain(|k, _| ObjectiveConfig::named(k).is_err());
    table.get_mut("objective")?.as_table_mut()?.extend(settings);
    toml::to_string(&table).ok()
}

/// Errors inside `[objective]` come through its `kind` tag without a key's
/// position; point them at the key they name when it is written there.
fn objective_key_line(mut error: RecipeError, text: &str) -> RecipeError {
    let named = error.message.split('`').nth(1).map(str::to_owned);
    if let Some(line) = named.and_then(|key| find_key_line(text, &format!("objective.{key}"))) {
        error.line = Some(line);
    }
    error
}

/// The key of the first override after which the recipe no longer
/// deserialises (the one a type or variant error comes from).
fn first_bad_override(text: &str, overrides: &[String]) -> Option<String> {
    let mut table: toml::Table = toml::from_str(text).ok()?;
    for assignment in overrides {
        apply_override(&mut table, assignment).ok()?;
        if toml::Value::Table(table.clone()).try_into::<Recipe>().is_err() {
            return assignment.split_once('=').map(|(key, _)| key.trim().to_owned());
        }
    }
    None
}

/// Applies `section.key=value`. Setting `objective.kind` to another objective
/// starts that objective's settings from its defaults (the old kind's keys
/// would not belong to it); later assignments then set them.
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
    let switches_objective = path.trim() == "objective.kind" && node.get("kind") != Some(&value);
    if switches_objective {
        node.clear();
    }
    node.insert(last.to_owned(), value);
    Ok(())
}

/// A recipe or study file's text, or the error naming it (`what`: "recipe", "study").
pub fn read_text(path: &Path, what: &str) -> Result<String, RecipeError> {
    std::fs::read_to_string(path).map_err(|e| RecipeError { file: path.to_owned(), line: None, field: None, message: format!("cannot read {what}: {e}") })
}
