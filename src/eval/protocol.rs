//! The evaluation grid: tasks x representations x seeds x demo counts x views. Each
//! cell trains a BC policy, evaluates it every `eval_every` steps on
//! unshifted *validation* episodes (their own start seeds) and on held-out
//! demos' actions, keeps the checkpoint with the best validation success
//! (ties: the lower held-out action error), and evaluates that checkpoint
//! once on fresh *test* start seeds: unshifted, under every shift and on
//! every other view. The test never chooses anything. Every test episode is
//! kept (start seed, outcome, steps to success, maximum door opening), so
//! reports can pair encoders over the same starts. Start seeds of demos,
//! held-out demos, validation, test and the privileged control come from
//! separate streams (`start_seed`), so no flag can make two of them meet.
//! Finished cells are saved one file each, keyed by the representation, the
//! protocol and the evaluation code's fingerprint (`fingerprint::cells`),
//! and reused when all three match; each cell's BC loss, held-out action
//! error and validation success go to `logs/<cell>/` (JSONL and TensorBoard).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{bail, Result};

use super::bc::{demo_rows, training_rows, Inputs, Policy, Representation};
use super::demos::{Demo, Episode};
use super::kitchen::{Kitchen, View, HORIZON};
use super::rollouts::{Rollout, RolloutPool};
use super::kitchen::task::Task;
use super::shifts::Shift;
use super::workers::{CellCost, Manifest};
use crate::claim::{Attempt, Claims};
use crate::util::FieldError;

#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Protocol {
    pub name: String,
    /// The tasks every representation is evaluated on (default: the sliding door alone).
    #[serde(default = "super::kitchen::task::default_tasks")]
    pub tasks: Vec<Task>,
    pub seeds: Vec<u64>,
    pub demo_counts: Vec<usize>,
    pub views: Vec<View>,
    pub bc_steps: usize,
    pub eval_every: usize,
    /// Unshifted validation episodes at every evaluation (checkpoint selection).
    pub val_episodes: usize,
    /// Held-out demos whose action error is logged and breaks validation ties.
    pub val_demos: usize,
    /// Unshifted test episodes at the chosen checkpoint.
    pub episodes: usize,
    /// Test episodes per shift and per other view at the chosen checkpoint.
    pub shift_episodes: usize,
    pub shifts: Vec<Shift>,
    /// Viewpoint shift: a policy trained on each of `views` is also evaluated
    /// (no scene shift) on each of these other views.
    #[serde(default)]
    pub viewpoint_views: Vec<View>,
    pub horizon: usize,
    /// Rendered frame size (the encoder resizes to its own input size).
    pub image_size: usize,
    pub batch_size: i64,
    pub lr: f64,
    /// Fine-tune the encoder end to end with the policy (Adam at `finetune_lr`) instead of freezing it.
    #[serde(default)]
    pub finetune: bool,
    #[serde(default = "default_finetune_lr")]
    pub finetune_lr: f64,
    /// Environments each rollout worker steps in lock-step: the rows of every
    /// batched encoder + policy forward (docs/EVAL.md). Part of the protocol
    /// because a different batch shape may round differently.
    #[serde(default = "default_rollout_lanes")]
    pub rollout_lanes: usize,
    /// The frozen encoders' forward precision (autocast; `bf16` runs their
    /// matmuls and convolutions on the CPU's bf16 units; docs/EVAL.md,
    /// "Precision"). Part of each cell's key.
    #[serde(default = "default_encoder_precision")]
    pub encoder_precision: crate::config::Precision,
    /// The most optimiser steps of the `privileged` control's training
    /// (it stops earlier once its validation error stops falling;
    /// the privileged module's `Settings`). Part of the protocol: the control is its
    /// instrument check's reference.
    #[serde(default = "default_privileged_steps")]
    pub privileged_steps: usize,
}

/// The privileged control's step budget where a protocol does not set one.
pub const DEFAULT_PRIVILEGED_STEPS: usize = 6000;

fn default_privileged_steps() -> usize {
    DEFAULT_PRIVILEGED_STEPS
}

fn default_encoder_precision() -> crate::config::Precision {
    crate::config::Precision::Fp32
}

fn default_rollout_lanes() -> usize {
    super::rollouts::DEFAULT_LANES
}

fn default_finetune_lr() -> f64 {
    1e-4
}

/// The largest sizes a protocol may ask for (beyond them a typo is likelier than a plan).
const MAX_IMAGE_SIZE: usize = 1024;
const MAX_HORIZON: usize = 10_000;
const MAX_EPISODES: usize = 100_000;
/// The most optimiser steps a BC or privileged run may take (1000× the quick protocol's).
const MAX_STEPS: usize = 10_000_000;
const MAX_LANES: usize = 256;

impl Protocol {
    /// R3M's kitchen grid (docs/EVAL.md, "Protocols"): 3 seeds x 5/10/25
    /// demos x the `left` and `right` views (R3M's `left_cap2`,
    /// `right_cap2`), 20000 BC steps evaluated every 1000 on 50 validation
    /// episodes, then 50 test episodes unshifted and 20 per shift at the
    /// chosen checkpoint; frames rendered at 256.
    pub fn r3m() -> Self {
        Self {
            name: "r3m".into(),
            tasks: super::kitchen::task::default_tasks(),
            seeds: vec![0, 1, 2],
            demo_counts: vec![5, 10, 25],
            views: vec![View::Left, View::Right],
            bc_steps: 20000,
            eval_every: 1000,
            val_episodes: 50,
            val_demos: 5,
            episodes: 50,
            shift_episodes: 20,
            shifts: Shift::ALL.to_vec(),
            viewpoint_views: Vec::new(),
            horizon: HORIZON,
            image_size: 256,
            batch_size: 32,
            lr: 1e-3,
            finetune: false,
            finetune_lr: default_finetune_lr(),
            rollout_lanes: default_rollout_lanes(),
            encoder_precision: default_encoder_precision(),
            privileged_steps: default_privileged_steps(),
        }
    }

    /// The full version of the seed paper (Burns et al., CoRL 2024): R3M's
    /// grid at 10 demos only, frozen encoder, both views, 3 seeds, 50
    /// in-domain test episodes and 20 per shift.
    pub fn seed_paper() -> Self {
        Self { name: "seed_paper".into(), demo_counts: vec![10], ..Self::r3m() }
    }

    /// CPU-sized: 1 seed, 100 demos, the left view, 10000 BC steps
    /// evaluated every 2500 on 10 validation episodes, 100 unshifted test
    /// episodes and 20 per shift, frames at 128. 100 demos and 10000 steps,
    /// not R3M's 25 and 20000: with 25 demos the `state` control stays near
    /// 80% (docs/EVAL.md), below the calibration ceiling. 100 unshifted
    /// starts, not R3M's 50: at 100 demos a random-init ViT reaches ~82%
    /// unshifted against the privileged encoder's ~94%, and 50 paired starts
    /// give that gap an interval of about +-12 points, so the instrument
    /// check could not tell them apart (docs/EVAL.md, "Controls"). Lighting
    /// and texture shifts only (add distractors with `shifts`), so its cost
    /// stays what it was before distractors existed. The privileged control
    /// trains for at most 500 steps, not 6000: on the demo's 100 test starts
    /// it succeeded 92 times after 500 steps, 87 after 1000 and 86 after the
    /// 3250 the stopping rule ran to (docs/EVAL.md, "Controls"), in a sixth
    /// of the time.
    pub fn quick() -> Self {
        Self {
            name: "quick".into(),
            seeds: vec![0],
            demo_counts: vec![100],
            views: vec![View::Left],
            bc_steps: 10000,
            eval_every: 2500,
            val_episodes: 10,
            episodes: 100,
            shift_episodes: 20,
            shifts: Shift::LIGHTING_AND_TEXTURE.to_vec(),
            image_size: 128,
            viewpoint_views: vec![],
            privileged_steps: 500,
            ..Self::r3m()
        }
    }

    pub const NAMES: [&'static str; 3] = ["quick", "r3m", "seed_paper"];

    pub fn by_name(name: &str) -> Result<Self> {
        match name {
            "quick" => Ok(Self::quick()),
            "r3m" => Ok(Self::r3m()),
            "seed_paper" => Ok(Self::seed_paper()),
            other => bail!("unknown protocol `{other}` ({})", Self::NAMES.join(", ")),
        }
    }

    /// The one way a protocol is customised, by a study's `[eval]` table and
    /// by `egossl eval`'s flags and `--set`: `protocol` names the base (default
    /// `quick`); every other key overrides that field of it, checked alone so
    /// the error names it. An `eval_every` left at the base's value is capped at
    /// `bc_steps` (a short run is evaluated at its end either way).
    pub fn overlay(table: &toml::Table) -> Result<Self, FieldError> {
        let name = match table.get("protocol") {
            Some(toml::Value::String(n)) => n.as_str(),
            Some(_) => return Err(FieldError::new("protocol", "must be a string: quick, r3m or seed_paper")),
            None => "quick",
        };
        let base = Self::by_name(name).map_err(|e| FieldError::new("protocol", e))?;
        let toml::Value::Table(base) = toml::Value::try_from(&base).expect("a protocol serialises") else { unreachable!("a struct is a table") };
        let mut merged = base.clone();
        for (key, value) in table.iter().filter(|(k, _)| *k != "protocol") {
            if key == "name" || !base.contains_key(key) {
                return Err(FieldError::new(key, format!("not a protocol field (fields: {})", base.keys().filter(|k| *k != "name").cloned().collect::<Vec<_>>().join(", "))));
            }
            let mut alone = base.clone();
            alone.insert(key.clone(), value.clone());
            toml::Value::Table(alone).try_into::<Self>().map_err(|e| FieldError::new(key, e.message()))?;
            merged.insert(key.clone(), value.clone());
        }
        let mut p: Self = toml::Value::Table(merged).try_into().map_err(|e: toml::de::Error| FieldError::new("protocol", e.message()))?;
        if !table.contains_key("eval_every") {
            p.eval_every = p.eval_every.min(p.bc_steps).max(1);
        }
        p.validate()?;
        Ok(p)
    }

    /// Every range the grid relies on; the error names the field.
    pub fn validate(&self) -> Result<(), FieldError> {
        let positive = |name: &str, v: usize, max: usize| if v == 0 || v > max { Err(FieldError::new(name, format!("must be between 1 and {max} (got {v})"))) } else { Ok(()) };
        positive("bc_steps", self.bc_steps, MAX_STEPS)?;
        positive("eval_every", self.eval_every, MAX_STEPS)?;
        positive("val_episodes", self.val_episodes, MAX_EPISODES)?;
        positive("episodes", self.episodes, MAX_EPISODES)?;
        positive("shift_episodes", self.shift_episodes, MAX_EPISODES)?;
        positive("horizon", self.horizon, MAX_HORIZON)?;
        positive("image_size", self.image_size, MAX_IMAGE_SIZE)?;
        positive("rollout_lanes", self.rollout_lanes, MAX_LANES)?;
        positive("privileged_steps", self.privileged_steps, MAX_STEPS)?;
        if self.val_demos > MAX_EPISODES {
            return Err(FieldError::new("val_demos", format!("must be at most {MAX_EPISODES}")));
        }
        if self.batch_size < 1 {
            return Err(FieldError::new("batch_size", format!("must be at least 1 (got {})", self.batch_size)));
        }
        if !(self.lr > 0.0 && self.lr.is_finite()) || !(self.finetune_lr > 0.0 && self.finetune_lr.is_finite()) {
            return Err(FieldError::new("lr", "lr and finetune_lr must be positive and finite"));
        }
        let nonempty = [("tasks", self.tasks.is_empty()), ("seeds", self.seeds.is_empty()), ("demo_counts", self.demo_counts.is_empty()), ("views", self.views.is_empty()), ("shifts", self.shifts.is_empty())];
        if let Some((name, _)) = nonempty.iter().find(|c| c.1) {
            return Err(FieldError::new(name, "must not be empty"));
        }
        let repeat = [
            ("tasks", first_repeat(&self.tasks).map(|t| t.name().to_owned())),
            ("seeds", first_repeat(&self.seeds).map(u64::to_string)),
            ("demo_counts", first_repeat(&self.demo_counts).map(usize::to_string)),
            ("views", first_repeat(&self.views).map(|v| v.name().to_owned())),
            ("shifts", first_repeat(&self.shifts).map(|s| s.name().to_owned())),
            ("viewpoint_views", first_repeat(&self.viewpoint_views).map(|v| v.name().to_owned())),
        ];
        if let Some((name, Some(value))) = repeat.into_iter().find(|(_, r)| r.is_some()) {
            return Err(FieldError::new(name, format!("`{value}` is listed twice (each value names one part of the grid)")));
        }
        if let Some(v) = self.viewpoint_views.iter().find(|v| self.views.contains(v)) {
            return Err(FieldError::new("viewpoint_views", format!("`{}` is also a training view (`views`): a policy tested on its own view is no viewpoint shift", v.name())));
        }
        if self.demo_counts.iter().any(|&d| d == 0 || d > MAX_EPISODES) {
            return Err(FieldError::new("demo_counts", format!("every demo count must be between 1 and {MAX_EPISODES}")));
        }
        if let Some(s) = self.seeds.iter().find(|&&s| s >= MAX_POLICY_SEED) {
            return Err(FieldError::new("seeds", format!("policy seeds must be below {MAX_POLICY_SEED} (got {s})")));
        }
        if !self.shifts.contains(&Shift::None) {
            return Err(FieldError::new("shifts", "must include `none` (the unshifted test)"));
        }
        Ok(())
    }

    /// `validate` as an anyhow error naming the field.
    pub fn validated(self) -> Result<Self> {
        self.validate().map_err(|e| anyhow::anyhow!("protocol field `{}`: {}", e.field, e.message))?;
        Ok(self)
    }
}

/// The first value `list` holds more than once.
pub fn first_repeat<T: PartialEq>(list: &[T]) -> Option<&T> {
    list.iter().enumerate().find(|(i, v)| list[..*i].contains(v)).map(|(_, v)| v)
}

/// `egossl eval`'s protocol flags: a base, `--set` for any field, and the
/// common fields as flags of their own; all go through `Protocol::overlay`.
#[derive(Clone, Debug, clap::Args)]
pub struct ProtocolArgs {
    /// quick (CPU: 1 seed, 100 demos, left view, 10000 BC steps, 100 test episodes + 20 per shift), r3m (R3M's grid:
    /// 3 seeds x 5/10/25 demos x left/right) or seed_paper (Burns et al. 2024: 3 seeds x 10 demos x left/right); docs/EVAL.md.
    #[arg(long, default_value = "quick", value_parser = clap::builder::PossibleValuesParser::new(Protocol::NAMES))]
    pub protocol: String,
    /// Set any protocol field, as a study's `[eval]` table does: `--set rollout_lanes=4`,
    /// `--set 'views=["left", "right"]'` (TOML values; repeatable; docs/EVAL.md).
    #[arg(long = "set")]
    pub set: Vec<String>,
    /// BC optimiser steps per cell (for short checks).
    #[arg(long)]
    pub bc_steps: Option<usize>,
    /// Unshifted test episodes per cell.
    #[arg(long)]
    pub episodes: Option<usize>,
    /// Test episodes per shift and per other view.
    #[arg(long)]
    pub shift_episodes: Option<usize>,
    /// Validation episodes at each evaluation during BC training.
    #[arg(long)]
    pub val_episodes: Option<usize>,
    /// Kitchen tasks to train and test (one cell per task; default: the protocol's, the sliding door).
    #[arg(long, value_enum, num_args = 1..)]
    pub tasks: Option<Vec<super::kitchen::task::Task>>,
    /// Kitchen-Shift shifts to test under (default: the protocol's).
    #[arg(long, value_enum, num_args = 1..)]
    pub shifts: Option<Vec<Shift>>,
    /// BC policy seeds (one cell per seed).
    #[arg(long, num_args = 1..)]
    pub seeds: Option<Vec<u64>>,
    /// Demonstrations per BC run (one cell per count).
    #[arg(long, num_args = 1..)]
    pub demo_counts: Option<Vec<usize>>,
    /// Cameras the policies are trained and tested on (one cell per view).
    #[arg(long, value_enum, num_args = 1..)]
    pub views: Option<Vec<View>>,
    /// Viewpoint shift: also evaluate each policy on these other views.
    #[arg(long, value_enum, num_args = 1..)]
    pub viewpoint_views: Option<Vec<View>>,
    /// BC steps between validation checkpoints.
    #[arg(long)]
    pub eval_every: Option<usize>,
    /// Fine-tune the encoder end to end with the BC policy (Adam at --finetune-lr) instead of freezing it.
    #[arg(long)]
    pub finetune: bool,
    /// With --finetune: the encoder's learning rate.
    #[arg(long)]
    pub finetune_lr: Option<f64>,
}

impl ProtocolArgs {
    /// The base protocol with `--set`, then the flags given, laid over it.
    pub fn protocol(&self) -> Result<Protocol> {
        let mut table = overrides(&self.set)?;
        let flags = [
            ("bc_steps", value(&self.bc_steps)),
            ("eval_every", value(&self.eval_every)),
            ("seeds", value(&self.seeds)),
            ("demo_counts", value(&self.demo_counts)),
            ("views", value(&self.views)),
            ("viewpoint_views", value(&self.viewpoint_views)),
            ("episodes", value(&self.episodes)),
            ("shift_episodes", value(&self.shift_episodes)),
            ("val_episodes", value(&self.val_episodes)),
            ("tasks", value(&self.tasks)),
            ("shifts", value(&self.shifts)),
            ("finetune_lr", value(&self.finetune_lr)),
            ("finetune", value(&self.finetune.then_some(true))),
        ];
        // A flag left out leaves the base's (or --set's) value.
        for (key, v) in flags {
            let flag = || format!("--{}", key.replace('_', "-"));
            // TOML integers stop at 2^63 - 1: a larger flag value is out of every field's range.
            if let Some(v) = v.transpose().map_err(|_| anyhow::anyhow!("{}: a value is too large (every count and seed is below 2^63)", flag()))? {
                table.insert(key.to_owned(), v);
            }
        }
        table.insert("protocol".into(), toml::Value::String(self.protocol.clone()));
        Protocol::overlay(&table).map_err(|e| anyhow::anyhow!("--protocol / --set: protocol field `{}`: {}", e.field, e.message))
    }
}

/// A flag's value as TOML, or the error when it has no TOML form (an integer of 2^63 or more).
fn value<T: serde::Serialize>(flag: &Option<T>) -> Option<Result<toml::Value, toml::ser::Error>> {
    flag.as_ref().map(toml::Value::try_from)
}

/// `KEY=VALUE` overrides (TOML values) as a table for `Protocol::overlay`.
pub fn overrides(set: &[String]) -> Result<toml::Table> {
    let mut table = toml::Table::new();
    for item in set {
        let Some((key, value)) = item.split_once('=') else { bail!("--set `{item}`: give KEY=VALUE") };
        let parsed: toml::Table = toml::from_str(&format!("v = {}", value.trim())).map_err(|e| anyhow::anyhow!("--set `{item}`: `{}` is not a TOML value ({})", value.trim(), e.message()))?;
        table.insert(key.trim().to_owned(), parsed["v"].clone());
    }
    Ok(table)
}

/// One test episode at the chosen checkpoint.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EpisodeRecord {
    /// The start (placement) seed: the same for every representation, so comparisons pair on it.
    pub start: u64,
    pub success: bool,
    pub steps: usize,
    #[serde(default)]
    pub success_step: Option<usize>,
    /// The furthest the task joint moved towards its goal (`Kitchen::progress`).
    #[serde(alias = "max_opening")]
    pub max_progress: f64,
}

impl EpisodeRecord {
    fn of(start: u64, e: &Episode) -> Self {
        Self { start, success: e.success, steps: e.steps, success_step: e.success_step, max_progress: e.max_progress }
    }
}

/// One evaluation during BC training (validation data only).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Evaluation {
    pub step: usize,
    /// Mean training loss over the steps since the previous evaluation.
    pub train_loss: f64,
    /// Mean squared action error on the held-out demos (NaN without them; JSON writes NaN as null).
    #[serde(deserialize_with = "nan_if_null")]
    pub val_action_error: f64,
    pub val_successes: usize,
    pub val_episodes: usize,
}

fn nan_if_null<'de, D: serde::Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Ok(<Option<f64> as serde::Deserialize>::deserialize(d)?.unwrap_or(f64::NAN))
}

/// One (representation, seed, demos, view, condition) result.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RunResult {
    /// The report row: every pretraining run of one study encoder shares it.
    pub encoder: String,
    /// The pretraining run's seed when the row pools several (`seeds = [..]` in a study); None: the row is one encoder.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pretrain_seed: Option<u64>,
    /// The encoder was evaluated at random initialisation (the instrument check sets `privileged` against it).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub random_init: bool,
    /// The task (results written before tasks existed: the sliding door).
    #[serde(default = "super::kitchen::task::sliding_door")]
    pub task: Task,
    pub seed: u64,
    pub demos: usize,
    /// The view the policy was trained on.
    pub view: View,
    pub shift: Shift,
    /// The view it was evaluated on when that is another one (viewpoint shift; `shift` is then `none`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub eval_view: Option<View>,
    /// The BC step of the checkpoint chosen on validation.
    pub chosen_step: usize,
    /// Test episodes at that checkpoint.
    pub episodes: Vec<EpisodeRecord>,
    /// The cell's evaluations during training (the same for every condition of a cell).
    pub evaluations: Vec<Evaluation>,
}

impl RunResult {
    pub fn successes(&self) -> usize {
        self.episodes.iter().filter(|e| e.success).count()
    }

    pub fn success_rate(&self) -> f64 {
        self.successes() as f64 / self.episodes.len().max(1) as f64
    }

    /// R3M's number: the best validation success over evaluations (not a test result).
    pub fn best_validation(&self) -> f64 {
        self.evaluations.iter().map(|e| e.val_successes as f64 / e.val_episodes.max(1) as f64).fold(0.0, f64::max)
    }
}

/// A finished cell on disk: what it was computed from, and its runs.
#[derive(serde::Serialize, serde::Deserialize)]
struct Cell {
    key: serde_json::Value,
    runs: Vec<RunResult>,
    /// Wall time the cell took (`egossl study --status` reports the cost per cell); not part of results.json.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    seconds: Option<f64>,
    /// Where those seconds went (`egossl study --status` shows the mean over finished cells).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    cost: Option<CellCost>,
    /// Why the cell has no runs: it crashed its worker on every attempt (`crate::supervise`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    failed: Option<String>,
}

/// A cell left out of the results: it crashed its worker `supervise::MAX_ATTEMPTS` times.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FailedCell {
    pub cell: String,
    pub task: Task,
    pub representation: String,
    pub why: String,
}

/// What a grid produced: every saved cell's results, and the cells that failed.
#[derive(Clone, Debug, Default)]
pub struct Grid {
    pub runs: Vec<RunResult>,
    pub failed: Vec<FailedCell>,
}

/// What a start (placement) seed is drawn for. Each purpose has its own
/// stream, so no protocol value can make two of them meet (`start_seed`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Purpose {
    /// Training demos (shared by every policy seed: each cell takes the first `n`).
    Demo = 1,
    /// Held-out demos whose action error breaks validation ties.
    HeldOutDemo = 2,
    /// Validation episodes, one stream per policy seed.
    Validation = 3,
    /// Test episodes, the same for every policy seed, representation and condition (so comparisons pair on them).
    Test = 4,
    /// The privileged control's training episodes.
    Privileged = 5,
}

/// Policy seeds are below this (they take 24 bits of a start seed).
pub const MAX_POLICY_SEED: u64 = 1 << 24;
/// Episode indices within one stream are below this (32 bits).
pub const MAX_STREAM_INDEX: u64 = 1 << 32;

/// The start seed of episode `index` of `purpose` (for policy seed `policy_seed`; 0 where the stream is shared):
/// purpose in the top 8 bits, the policy seed in the next 24, the index in the low 32. Distinct
/// (purpose, policy seed, index) give distinct seeds by construction; `Protocol::validate` keeps
/// policy seeds and episode counts inside their fields.
pub fn start_seed(purpose: Purpose, policy_seed: u64, index: u64) -> u64 {
    assert!(policy_seed < MAX_POLICY_SEED && index < MAX_STREAM_INDEX, "start seed out of its stream: policy seed {policy_seed}, index {index}");
    (purpose as u64) << 56 | policy_seed << 32 | index
}

/// One representation of the grid: the report row it belongs to, the
/// pretraining run it is (when the row pools several), itself, and the one
/// task it is for when it is made for a task (the privileged control, a
/// head-masked variant).
pub struct Entry {
    pub row: String,
    pub pretrain_seed: Option<u64>,
    pub rep: Representation,
    pub only_task: Option<Task>,
}

impl Entry {
    /// A row that is one representation, for every task.
    pub fn single(row: impl Into<String>, rep: Representation) -> Self {
        Self { row: row.into(), pretrain_seed: None, rep, only_task: None }
    }

    /// Whether the grid evaluates it on `task`.
    pub fn applies_to(&self, task: Task) -> bool {
        self.only_task.map_or(true, |t| t == task)
    }

    /// The row and pretraining run, as cell files and logs name them: `dino` or `dino-pre1`.
    pub fn run_name(&self) -> String {
        match self.pretrain_seed {
            Some(s) => format!("{}-pre{s}", self.row),
            None => self.row.clone(),
        }
    }
}

/// A cell's file and log name; the sliding door's cells keep the names they had before tasks existed.
fn cell_name(task: Task, encoder: &str, seed: u64, demos: usize, view: View) -> String {
    let prefix = if task == Task::SdoorOpen { String::new() } else { format!("{task}__") };
    format!("{prefix}{encoder}__seed{seed}__demos{demos}__{}", view.name())
}

/// The conditions a cell is tested under: every shift on its view, then each other view unshifted.
fn conditions(p: &Protocol, view: View) -> Vec<(Shift, Option<View>)> {
    p.shifts.iter().map(|&s| (s, None)).chain(p.viewpoint_views.iter().filter(|&&v| v != view).map(|&v| (Shift::None, Some(v)))).collect()
}

/// Test episodes of a cell trained on `view`: the unshifted ones, then `shift_episodes` per other condition.
pub fn test_episodes(p: &Protocol, view: View) -> usize {
    conditions(p, view).iter().map(|&(shift, other)| condition_episodes(p, shift, other)).sum()
}

fn condition_episodes(p: &Protocol, shift: Shift, other_view: Option<View>) -> usize {
    if shift == Shift::None && other_view.is_none() { p.episodes } else { p.shift_episodes }
}

/// The demos a cell trains and validates on, of one task.
pub struct DemoSet {
    pub task: Task,
    pub train: Vec<Demo>,
    pub held_out: Vec<Demo>,
    /// Expert episodes that failed and were left out (their seeds).
    pub failed: Vec<u64>,
}

impl DemoSet {
    /// `train` successful demos of the env's task from the demo stream and `held_out` from the held-out stream, skipping (and counting) failed ones.
    pub fn collect(env: &mut Kitchen, root: &Path, views: &[View], horizon: usize, train: usize, held_out: usize) -> Result<Self> {
        let (mut failed, mut recorded) = (Vec::new(), 0);
        let started = Instant::now();
        let mut take = |purpose: Purpose, n: usize, failed: &mut Vec<u64>| -> Result<Vec<Demo>> {
            let mut demos = Vec::new();
            let mut index = 0;
            while demos.len() < n {
                if index >= 4 * n as u64 + 20 {
                    bail!("the expert failed {} of {index} {purpose:?} demos: the environment or the expert is broken", failed.len());
                }
                let seed = start_seed(purpose, 0, index);
                let task = env.task;
                let (demo, new) = Demo::fetch(root, seed, task, views, horizon, || super::kitchen::expert::record(env, seed, views, horizon))?;
                recorded += usize::from(new);
                if demo.episode.success {
                    demos.push(demo);
                } else {
                    failed.push(seed);
                }
                index += 1;
            }
            Ok(demos)
        };
        let train = take(Purpose::Demo, train, &mut failed)?;
        let held_out = take(Purpose::HeldOutDemo, held_out, &mut failed)?;
        println!("[eval] {}: recorded {recorded} demos, read {} from the cache, in {}", env.task, train.len() + held_out.len() + failed.len() - recorded, super::workers::duration(started.elapsed().as_secs_f64()));
        if !failed.is_empty() {
            let more = failed.len().saturating_sub(5);
            let more = if more > 0 { format!(" and {more} more") } else { String::new() };
            println!("[eval] {}: left out {} failed expert demos (seeds {:?}{more})", env.task, failed.len(), &failed[..failed.len().min(5)]);
        }
        Ok(Self { task: env.task, train, held_out, failed })
    }
}

/// Runs one cell: BC on `demos`, checkpoint chosen on validation, then the test under every condition.
/// `status` hears where the cell is (BC step, validation, test episodes), for progress lines.
#[allow(clippy::too_many_arguments)]
pub fn run_cell(pool: &RolloutPool, entry: &Entry, demos: &DemoSet, n: usize, seed: u64, view: View, p: &Protocol, log_dir: &Path, status: &dyn Fn(String)) -> Result<(Vec<RunResult>, CellCost)> {
    let (rep, task) = (&entry.rep, demos.task);
    let budget_before = pool.budget();
    let mut cost = CellCost::default();
    let embedding = Instant::now();
    let label = cell_name(task, &entry.run_name(), seed, n, view);
    let train = &demos.train[..n];
    // A fine-tuned copy per cell: every cell starts from the same pretrained encoder.
    let tuned;
    let (inputs, y, rep) = match (p.finetune, rep) {
        (true, Representation::Encoder(encoder)) => {
            tuned = Representation::Encoder(encoder.try_clone()?);
            let e = tuned.encoder().expect("an encoder");
            let (images, proprio, y) = demo_rows(train, view, |f, _| crate::encoder::preprocess::batch(f, e.config.model.img_size as u32));
            (Inputs::Finetune { encoder: e, images, proprio, lr: p.finetune_lr }, y, &tuned)
        }
        _ => {
            let (x, y) = training_rows(rep, train, view);
            (Inputs::Frozen(x), y, rep)
        }
    };
    let held_out = (!demos.held_out.is_empty()).then(|| training_rows(rep, &demos.held_out, view));
    cost.embed = embedding.elapsed().as_secs_f64();
    let policy = Policy::new(inputs.width(), seed);
    let val_tasks: Vec<Rollout> = (0..p.val_episodes as u64).map(|e| Rollout { task, shift: Shift::None, view, seed: start_seed(Purpose::Validation, seed, e) }).collect();
    let mut log = crate::train::log::RunLog::open(&log_dir.join(&label))?;
    let mut evaluations = Vec::new();
    let mut best: Option<(usize, f64, Policy, Option<Representation>)> = None;
    let mut loss_sum = (0.0, 0usize);
    let fitting = Instant::now();
    policy.fit(&inputs, &y, p.bc_steps, p.batch_size, p.lr, seed, |step, loss, policy| {
        loss_sum = (loss_sum.0 + loss, loss_sum.1 + 1);
        if step % 250 == 0 {
            status(format!("{label}: BC step {step}/{}", p.bc_steps));
        }
        let evaluate = step % p.eval_every == 0 || step == p.bc_steps;
        if !evaluate {
            if step % 50 == 0 {
                log.scalars(step as u64, &BTreeMap::from([("bc/loss".to_owned(), loss)]))?;
            }
            return Ok(());
        }
        let val_action_error = held_out.as_ref().map(|(x, y)| policy.action_error(x, y)).unwrap_or(f64::NAN);
        status(format!("{label}: BC step {step}/{}, {} validation episodes", p.bc_steps, val_tasks.len()));
        let validating = Instant::now();
        let episodes = pool.run(rep, policy, val_tasks.clone(), p.horizon)?;
        cost.validation += validating.elapsed().as_secs_f64();
        let val_successes = episodes.iter().filter(|e| e.success).count();
        let evaluation = Evaluation { step, train_loss: loss_sum.0 / loss_sum.1.max(1) as f64, val_action_error, val_successes, val_episodes: p.val_episodes };
        loss_sum = (0.0, 0);
        let values = [("bc/loss", loss), ("val/action_error", val_action_error), ("val/success", val_successes as f64 / p.val_episodes as f64)];
        log.scalars(step as u64, &values.into_iter().map(|(k, v)| (k.to_owned(), v)).collect())?;
        let better = match &best {
            None => true,
            Some((_, error, ..)) => {
                let best_successes = evaluations.iter().map(|e: &Evaluation| e.val_successes).max().unwrap_or(0);
                val_successes > best_successes || (val_successes == best_successes && val_action_error < *error)
            }
        };
        if better {
            let encoder_copy = if p.finetune { Some(rep.try_clone()?) } else { None };
            best = Some((step, val_action_error, policy.try_clone()?, encoder_copy));
        }
        evaluations.push(evaluation);
        Ok(())
    })?;
    cost.bc_steps = fitting.elapsed().as_secs_f64() - cost.validation;
    let Some((chosen_step, _, chosen, tuned_copy)) = best else { bail!("no evaluation ran (bc_steps 0?)") };
    let rep = tuned_copy.as_ref().unwrap_or(rep);
    let conditions = conditions(p, view);
    let tasks: Vec<Rollout> = conditions
        .iter()
        .flat_map(|&(shift, eval_view)| {
            let count = condition_episodes(p, shift, eval_view);
            (0..count as u64).map(move |e| Rollout { task, shift, view: eval_view.unwrap_or(view), seed: start_seed(Purpose::Test, 0, e) })
        })
        .collect();
    status(format!("{label}: testing BC step {chosen_step} on {} episodes", tasks.len()));
    let testing = Instant::now();
    let episodes = pool.run(rep, &chosen, tasks.clone(), p.horizon)?;
    cost.test = testing.elapsed().as_secs_f64();
    let rollouts = pool.budget().since(&budget_before);
    (cost.rollout_parts, cost.env_steps) = (rollouts.parts, rollouts.env_steps);
    let mut by_condition: BTreeMap<(Shift, Option<View>), Vec<EpisodeRecord>> = BTreeMap::new();
    for (task, episode) in tasks.iter().zip(&episodes) {
        let eval_view = (task.view != view).then_some(task.view);
        by_condition.entry((task.shift, eval_view)).or_default().push(EpisodeRecord::of(task.seed, episode));
    }
    let runs = conditions
        .into_iter()
        .map(|(shift, eval_view)| RunResult {
            encoder: entry.row.clone(),
            pretrain_seed: entry.pretrain_seed,
            random_init: rep.is_random_init(),
            task,
            seed,
            demos: n,
            view,
            shift,
            eval_view,
            chosen_step,
            episodes: by_condition.remove(&(shift, eval_view)).unwrap_or_default(),
            evaluations: evaluations.clone(),
        })
        .collect();
    Ok((runs, cost))
}

/// The whole grid for named representations, rollouts on `workers` threads;
/// cells already in `out/cells` are read, not rerun. Any number of processes
/// may run it on the same `out` at once (`super::workers`): each claims the
/// cells it runs, and every one of them ends with the same results.
pub fn run(reps: &[Entry], p: &Protocol, demo_root: &Path, out: &Path, workers: usize, progress: bool, lease: Duration) -> Result<Grid> {
    run_keyed(reps, p, demo_root, out, workers, progress, lease, &super::fingerprint::cells())
}

/// `run` with the evaluation code's fingerprint given: a saved cell is
/// reused only when its representation, the protocol and `code` all match
/// (tests pass another `code` to see a change of code re-run cells).
#[allow(clippy::too_many_arguments)]
pub fn run_keyed(reps: &[Entry], p: &Protocol, demo_root: &Path, out: &Path, workers: usize, progress: bool, lease: Duration, code: &str) -> Result<Grid> {
    let p = p.clone().validated()?;
    crate::util::create_dir_all(out.join("cells"))?;
    let cells = grid_cells(reps, &p, code);
    let manifest = Manifest::of(code, &p, cells.iter().map(|c| (c.name.clone(), &c.key)));
    let claims = Claims::new(lease, manifest.id());
    let _registered = manifest.join(out, &claims)?;
    let mut env = Kitchen::new(p.image_size)?;
    std::thread::scope(|scope| {
        let pool = RolloutPool::start(scope, workers, p.rollout_lanes, p.image_size)?;
        let shared = Shared { pool: &pool, reps, p: &p, demo_root, out, claims: &claims, manifest: &manifest };
        shared.work(&mut env, &cells, progress)
    })?;
    let mut grid = Grid::default();
    for cell in &cells {
        let Some(saved) = saved_cell(out, cell) else { bail!("cell {} was rewritten under another key as this worker finished (a worker of another grid on {}?)", cell.name, out.display()) };
        if let Some(why) = saved.failed {
            grid.failed.push(FailedCell { cell: cell.name.clone(), task: cell.task, representation: reps[cell.entry].run_name(), why });
        }
        grid.runs.extend(saved.runs);
    }
    Ok(grid)
}

/// One cell of the grid: which task, representation, seed, demo count and view, its file name and key.
struct GridCell {
    task: Task,
    entry: usize,
    seed: u64,
    demos: usize,
    view: View,
    name: String,
    /// A saved cell is reused only for the same representation, task, protocol and evaluation code.
    key: serde_json::Value,
}

/// The grid in its one order (tasks, representations, seeds, demo counts, views): the order of results.json.
fn grid_cells(reps: &[Entry], p: &Protocol, code: &str) -> Vec<GridCell> {
    let mut cells = Vec::new();
    for &task in &p.tasks {
        let protocol = Protocol { tasks: vec![task], ..p.clone() };
        for (e, entry) in reps.iter().enumerate().filter(|(_, e)| e.applies_to(task)) {
            let key = serde_json::json!({"representation": entry.rep.key(), "protocol": protocol, "code": code});
            for &seed in &p.seeds {
                for &demos in &p.demo_counts {
                    for &view in &p.views {
                        let name = cell_name(task, &entry.run_name(), seed, demos, view);
                        cells.push(GridCell { task, entry: e, seed, demos, view, name, key: key.clone() });
                    }
                }
            }
        }
    }
    cells
}

/// The saved cell when it was made from this cell's key.
fn saved_cell(out: &Path, cell: &GridCell) -> Option<Cell> {
    let text = std::fs::read_to_string(cell_file(out, &cell.name)).ok()?;
    serde_json::from_str::<Cell>(&text).ok().filter(|c| c.key == cell.key)
}

fn cell_file(out: &Path, name: &str) -> PathBuf {
    out.join("cells").join(format!("{name}.json"))
}

/// What one worker shares with the others: the folder, the claims, and its own rollout pool.
struct Shared<'a> {
    pool: &'a RolloutPool,
    reps: &'a [Entry],
    p: &'a Protocol,
    demo_root: &'a Path,
    out: &'a Path,
    claims: &'a Claims,
    manifest: &'a Manifest,
}

impl Shared<'_> {
    /// Runs every cell not yet saved that no live worker holds, in grid order,
    /// then waits for (or takes over) the cells others hold until all are saved.
    fn work(&self, env: &mut Kitchen, cells: &[GridCell], progress: bool) -> Result<()> {
        let bar = crate::progress::Progress::new_if(progress, cells.len() as u64, "eval", "cells");
        let mut demos: Option<DemoSet> = None;
        let mut pending: Vec<&GridCell> = cells.iter().collect();
        while !pending.is_empty() {
            let mut held_elsewhere = Vec::new();
            for cell in pending {
                bar.set_message(cell.name.clone());
                if saved_cell(self.out, cell).is_none() && !self.run_claimed(env, cell, &mut demos, &bar)? {
                    held_elsewhere.push(cell);
                    continue;
                }
                bar.inc(1);
            }
            if !held_elsewhere.is_empty() {
                bar.note(format!("waiting for {} cells other workers hold", held_elsewhere.len()));
                std::thread::sleep(self.claims.poll());
            }
            pending = held_elsewhere;
        }
        bar.finish();
        Ok(())
    }

    /// Claims the cell and runs it (true), or says another live worker holds it (false).
    fn run_claimed(&self, env: &mut Kitchen, cell: &GridCell, demos: &mut Option<DemoSet>, bar: &crate::progress::Progress) -> Result<bool> {
        let claim = match self.claims.try_claim(&self.out.join("cells").join(&cell.name))? {
            Attempt::Held(claim) => claim,
            Attempt::Busy(seen) => {
                if let Some(h) = seen.holder.as_ref().filter(|h| h.tag != self.claims.tag) {
                    let theirs = Manifest::read(self.out).ok().filter(|m| m.id() == h.tag);
                    let what = theirs.map(|m| m.differences(self.manifest).join("; ")).unwrap_or_else(|| "its manifest is not in the folder".into());
                    bail!("{}: cell {} is held by a worker of another grid (host {}, pid {}, grid {}; this worker's grid is {}): {what}", self.out.display(), cell.name, h.host, h.pid, h.tag, self.claims.tag);
                }
                return Ok(false);
            }
        };
        // Finished by another worker between the look and the claim.
        if saved_cell(self.out, cell).is_some() {
            return Ok(true);
        }
        if demos.as_ref().map(|d| d.task) != Some(cell.task) {
            *demos = None;
            *demos = Some(self.collect_demos(env, cell.task)?);
        }
        let demos = demos.as_ref().expect("collected above");
        let piece = self.out.join("cells").join(&cell.name);
        let key = super::workers::key_hash(&cell.key);
        let crashes = crate::supervise::crashes(&piece, &key);
        let signals = crashes.iter().map(|c| format!("{} (host {}, pid {})", c.signal, c.host, c.pid)).collect::<Vec<_>>().join(", ");
        if crashes.len() >= crate::supervise::MAX_ATTEMPTS {
            eprintln!("[eval] cell {}: crashed its worker {} times ({signals}); saved as failed, the grid goes on", cell.name, crashes.len());
            let failed = Cell { key: cell.key.clone(), runs: Vec::new(), seconds: None, cost: None, failed: Some(format!("crashed its worker {} times: {signals}", crashes.len())) };
            crate::util::write_atomic(&cell_file(self.out, &cell.name), serde_json::to_string_pretty(&failed)?.as_bytes())?;
            return Ok(true);
        }
        let attempt = crashes.len() + 1;
        if attempt > 1 {
            eprintln!("[eval] cell {}: attempt {attempt} of {} after a native crash ({signals})", cell.name, crate::supervise::MAX_ATTEMPTS);
        }
        let _in_cell = crate::supervise::Note::new(&piece, &key)?;
        crate::supervise::fault(&cell.name, attempt);
        let started = std::time::Instant::now();
        let (runs, cost) = run_cell(self.pool, &self.reps[cell.entry], demos, cell.demos, cell.seed, cell.view, self.p, &self.out.join("logs"), &|status| bar.note(status))?;
        let saved = Cell { key: cell.key.clone(), runs, seconds: Some(started.elapsed().as_secs_f64()), cost: Some(cost), failed: None };
        crate::util::write_atomic(&cell_file(self.out, &cell.name), serde_json::to_string_pretty(&saved)?.as_bytes())?;
        drop(claim);
        Ok(true)
    }

    /// The task's demos, recorded by one worker at a time (the others read them from the cache after it).
    fn collect_demos(&self, env: &mut Kitchen, task: Task) -> Result<DemoSet> {
        let max_demos = self.p.demo_counts.iter().copied().max().unwrap_or(0);
        // Demos render the views only when some representation reads frames.
        let views: &[View] = if self.reps.iter().any(|e| e.rep.needs_frames()) { &self.p.views } else { &[] };
        let root = self.demo_root.join(task.name());
        let _claim = self.claims.wait(&root, &format!("the {task} demos another worker is recording"))?;
        env.set_task(task)?;
        DemoSet::collect(env, &root, views, self.p.horizon, max_demos, self.p.val_demos)
    }
}

#[cfg(test)]
mod tests {
    use super::{overrides, Protocol};
    use crate::eval::kitchen::View;

    #[test]
    fn one_overlay_sets_any_field_and_names_the_bad_one() {
        let mut table = overrides(&["rollout_lanes=4".into(), "views=[\"left\", \"right\"]".into(), "bc_steps = 100".into()]).unwrap();
        table.insert("protocol".into(), toml::Value::String("r3m".into()));
        let p = Protocol::overlay(&table).unwrap();
        assert_eq!((p.rollout_lanes, p.views.as_slice(), p.bc_steps, p.name.as_str()), (4, [View::Left, View::Right].as_slice(), 100, "r3m"));
        // The base's eval_every (1000) is capped at the shorter run's length.
        assert_eq!(p.eval_every, 100);
        let bad_key = Protocol::overlay(&overrides(&["bc_stepz=3".into()]).unwrap()).unwrap_err();
        assert_eq!(bad_key.field, "bc_stepz");
        let bad_value = Protocol::overlay(&overrides(&["episodes=\"four\"".into()]).unwrap()).unwrap_err();
        assert_eq!(bad_value.field, "episodes");
        let out_of_range = Protocol::overlay(&overrides(&["rollout_lanes=0".into()]).unwrap()).unwrap_err();
        assert_eq!(out_of_range.field, "rollout_lanes");
        let no_privileged_steps = Protocol::overlay(&overrides(&["privileged_steps=0".into()]).unwrap()).unwrap_err();
        assert_eq!(no_privileged_steps.field, "privileged_steps");
        assert!(overrides(&["no_equals_sign".into()]).is_err());
    }

    #[test]
    fn the_privileged_budget_is_the_protocols_and_older_protocols_read_as_6000() {
        assert_eq!((Protocol::quick().privileged_steps, Protocol::r3m().privileged_steps), (500, 6000));
        // A protocol saved before the field existed (a results.json of an older study) means the old budget.
        let mut saved = serde_json::to_value(Protocol::quick()).unwrap();
        saved.as_object_mut().unwrap().remove("privileged_steps");
        assert_eq!(serde_json::from_value::<Protocol>(saved).unwrap().privileged_steps, 6000);
    }
}
