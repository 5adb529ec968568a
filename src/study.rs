//! `egossl study STUDY.toml`: one file names the data, the encoders (recipes
//! to pretrain, existing runs or encoder folders, public checkpoints to
//! import, random-init baselines) and the eval protocol; one command runs
//! what is missing and ends with the seed paper's report.
//!
//! Stages, each reading the previous one's outputs from the study folder:
//! - `pretrain`: the data (synthesised when asked and absent), every recipe
//!   encoder trained into `runs/<name>/` (skipped when its final checkpoint
//!   is there, resumed from its latest checkpoint when a run was cut off),
//!   every import written to `encoders/<name>/`;
//! - `eval`: the BC grid on all encoders (+ head-masking variants), demos
//!   cached in `kitchen_demos/`, finished cells kept in `eval/cells/`, all
//!   runs in `eval/results.json`;
//! - `report`: `report.md`, `figure2.png`, `figure3.png`, `viewpoint.png`.
//!
//! A study killed at any point and restarted gives the results of an
//! uninterrupted one: training resumes exactly, demos and cells are written
//! atomically and reused only when what made them matches.

use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::{bail, Context, Result};
use serde::Deserialize;

use crate::config::{Recipe, RecipeError};
use crate::toml_lines::{find_key_line, find_line_in_table_array, line_of_offset};
use crate::eval::bc::ControlName;
use crate::eval::protocol::Protocol;
use crate::eval::report;
use crate::encoder::import::PublicLayout;
use crate::objectives::Network;
use crate::util::FieldError;

/// The study file as written; `Study::parse` checks it into a `StudySpec`.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct StudyFile {
    study: StudySection,
    data: DataSection,
    encoder: Vec<EncoderTable>,
    /// `protocol = "quick" | "r3m" | "seed_paper"` plus any `Protocol` field to override.
    eval: toml::Table,
}

/// A study, checked: its sections and its typed encoders.
#[derive(Clone, Debug)]
pub struct StudySpec {
    pub study: StudySection,
    pub data: DataSection,
    pub encoders: Vec<EncoderSpec>,
}

#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StudySection {
    pub name: String,
    /// The study folder (default `studies/<name>`).
    #[serde(default)]
    pub out: Option<PathBuf>,
    /// Device for eval encoders (`auto`, `cpu`, `cuda`, `cuda:N`); recipes name their own.
    #[serde(default = "auto")]
    pub device: String,
}

fn auto() -> String {
    "auto".into()
}

#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DataSection {
    /// Prepared clips (`egossl prepare`'s manifest.jsonl); every recipe encoder trains on it.
    pub manifest: PathBuf,
    /// When the manifest is absent, synthesise and prepare the demo dataset
    /// (as `egossl demo` does) in the folder above `clips/`.
    #[serde(default)]
    pub synthesize: bool,
    /// What `synthesize` renders: `tabletop` (default) or `kitchen` (egocentric FrankaKitchen video, docs/DATA.md).
    #[serde(default)]
    pub scene: crate::synth::Scene,
}

/// One `[[encoder]]` table as written: exactly one of `recipe`, `path`,
/// `import` (with `file`), `random_like`, `control`; `EncoderTable::checked`
/// makes it an `EncoderSpec`, naming the key of the first problem.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct EncoderTable {
    name: String,
    #[serde(default)]
    recipe: Option<PathBuf>,
    #[serde(default)]
    set: Vec<String>,
    #[serde(default)]
    path: Option<PathBuf>,
    #[serde(default)]
    import: Option<String>,
    #[serde(default)]
    file: Option<PathBuf>,
    #[serde(default)]
    random_like: Option<String>,
    #[serde(default)]
    control: Option<String>,
    #[serde(default)]
    optional: bool,
    #[serde(default)]
    head_masking: bool,
    #[serde(default)]
    student: bool,
    #[serde(default)]
    seeds: Option<Vec<u64>>,
}

/// Where a study encoder's weights come from.
#[derive(Clone, Debug)]
pub enum EncoderSource {
    /// Pretrain with this recipe (the study's data and run folder), with these
    /// `section.key=value` overrides; once per seed when `seeds` is given (each
    /// its `run.seed`, run folder `runs/<name>-pre<S>`).
    Recipe { recipe: PathBuf, set: Vec<String>, seeds: Option<Vec<u64>> },
    /// An existing run, checkpoint or encoder folder.
    Path(PathBuf),
    /// A public checkpoint layout to import from `file` (safetensors) into `encoders/<name>/`.
    Import { layout: PublicLayout, file: PathBuf },
    /// The named encoder's architecture at random init: seed 0, or one init per seed.
    RandomLike { like: String, seeds: Option<Vec<u64>> },
    /// One of the probe's controls; the row is named after it.
    Control(ControlName),
}

/// One encoder of the study.
#[derive(Clone, Debug)]
pub struct EncoderSpec {
    pub name: String,
    pub source: EncoderSource,
    /// A `path` or `file` that does not exist skips this encoder (with a notice) instead of failing.
    pub optional: bool,
    /// Also evaluate Figure 3's head-masked variants (ViT only).
    pub head_masking: bool,
    /// DINO: which network to evaluate (teacher, the default, or student).
    pub student: bool,
}

impl EncoderTable {
    /// The typed encoder, or the key to blame and what is wrong.
    fn checked(self) -> Result<EncoderSpec, FieldError> {
        let Self { name, recipe, set, path, import, file, random_like, control, optional, head_masking, student, seeds } = self;
        if name.is_empty() || !name.chars().all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-') {
            return Err(FieldError::new("name", format!("`{name}`: names must be unique and use only letters, digits, `_` and `-`")));
        }
        if let Some(bad) = set.iter().find(|s| ["run.name", "run.output_dir", "data.manifest"].contains(&set_key(s))) {
            return Err(FieldError::new("set", format!("`{bad}`: the study decides the run folder and the data")));
        }
        let given = [recipe.is_some(), path.is_some(), import.is_some(), random_like.is_some(), control.is_some()];
        if given.iter().filter(|g| **g).count() != 1 {
            return Err(FieldError::new("name", "give exactly one of `recipe`, `path`, `import` (with `file`), `random_like` or `control`"));
        }
        if let Some(seeds) = &seeds {
            seeds_problem(seeds, recipe.is_some() || random_like.is_some(), &set).map_err(|m| FieldError::new("seeds", m))?;
        }
        if !set.is_empty() && recipe.is_none() {
            return Err(FieldError::new("set", "`set` overrides a recipe: it is for `recipe` encoders only"));
        }
        let source = match (recipe, path, import, random_like, control) {
            (Some(recipe), ..) => EncoderSource::Recipe { recipe, set, seeds },
            (_, Some(path), ..) => EncoderSource::Path(path),
            (_, _, Some(layout), ..) => {
                let layout = <PublicLayout as clap::ValueEnum>::from_str(&layout, true).map_err(|_| FieldError::new("import", format!("unknown layout `{layout}` (dino, mae, mvp, r3m)")))?;
                EncoderSource::Import { layout, file: file.ok_or_else(|| FieldError::new("import", "`import` needs `file`"))? }
            }
            (.., Some(like), _) => EncoderSource::RandomLike { like, seeds },
            (.., Some(c)) => {
                let kind = <ControlName as clap::ValueEnum>::from_str(&c, false).map_err(|_| FieldError::new("control", format!("unknown control `{c}` (state, blind, pixels, privileged)")))?;
                if name != c {
                    return Err(FieldError::new("name", format!("a control's row is named after it: name = \"{c}\"")));
                }
                EncoderSource::Control(kind)
            }
            _ => unreachable!("exactly one is given"),
        };
        Ok(EncoderSpec { name, source, optional, head_masking, student })
    }
}

/// The key of a `section.key=value` override.
fn set_key(set: &str) -> &str {
    set.split('=').next().unwrap_or("").trim()
}

fn seeds_problem(seeds: &[u64], seeded_kind: bool, set: &[String]) -> Result<(), String> {
    if !seeded_kind {
        return Err("`seeds` is for `recipe` encoders (pretraining runs) and `random_like` ones (init seeds)".into());
    }
    if seeds.is_empty() {
        return Err("give at least one seed, or leave `seeds` out".into());
    }
    if let Some(s) = crate::eval::protocol::first_repeat(seeds) {
        return Err(format!("{seeds:?}: each seed once ({s} is listed twice)"));
    }
    if set.iter().any(|s| set_key(s) == "run.seed") {
        return Err("`seeds` sets each run's `run.seed`: leave `run.seed` out of `set`".into());
    }
    Ok(())
}

/// One pretraining run (or random init) of a study encoder.
#[derive(Clone, Debug, PartialEq)]
pub struct RunOf {
    /// None: the encoder is one run, named after the encoder.
    pub seed: Option<u64>,
    /// The run folder's name under `runs/`.
    pub folder: String,
}

impl EncoderSpec {
    /// The runs of this encoder: one per seed, or the encoder itself.
    pub fn runs(&self) -> Vec<RunOf> {
        match &self.source {
            EncoderSource::Recipe { seeds: Some(seeds), .. } | EncoderSource::RandomLike { seeds: Some(seeds), .. } => {
                seeds.iter().map(|&s| RunOf { seed: Some(s), folder: format!("{}-pre{s}", self.name) }).collect()
            }
            _ => vec![RunOf { seed: None, folder: self.name.clone() }],
        }
    }

    /// Whether the row is pretraining runs or random inits (the rows `seeds` multiplies).
    pub fn is_seeded_kind(&self) -> bool {
        matches!(self.source, EncoderSource::Recipe { .. } | EncoderSource::RandomLike { .. })
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Stage {
    Pretrain,
    Eval,
    Report,
}

/// A study file, validated, with its folder.
pub struct Study {
    pub file: PathBuf,
    pub spec: StudySpec,
    pub protocol: Protocol,
    pub dir: PathBuf,
}

impl Study {
    pub fn load(file: &Path) -> Result<Self, RecipeError> {
        Self::parse(file, &crate::config::read_text(file, "study")?)
    }

    pub fn parse(file: &Path, text: &str) -> Result<Self, RecipeError> {
        let error = |line: Option<usize>, field: &str, message: String| RecipeError { file: file.to_owned(), line, field: Some(field.to_owned()), message };
        let spec: StudyFile = toml::from_str(text).map_err(|e| RecipeError { file: file.to_owned(), line: e.span().map(|s| line_of_offset(text, s.start)), field: None, message: e.message().to_owned() })?;
        if !crate::util::is_safe_name(&spec.study.name) {
            return Err(error(find_key_line(text, "study.name"), "study.name", format!("`{}`: a plain folder name (letters, digits, `_`, `-`, `.`; not `.` or `..`)", spec.study.name)));
        }
        let mut encoders: Vec<EncoderSpec> = Vec::new();
        for (i, table) in spec.encoder.into_iter().enumerate() {
            let blame = |key: &str, m: String| error(find_line_in_table_array(text, "encoder", i, key), &format!("encoder[{i}].{key}"), m);
            let enc = table.checked().map_err(|e| blame(&e.field, e.message))?;
            if encoders.iter().any(|e| e.name == enc.name) {
                return Err(blame("name", format!("`{}`: names must be unique and use only letters, digits, `_` and `-`", enc.name)));
            }
            encoders.push(enc);
        }
        for (i, enc) in encoders.iter().enumerate() {
            if let EncoderSource::RandomLike { like, .. } = &enc.source {
                if !encoders.iter().any(|e| &e.name == like && !matches!(e.source, EncoderSource::RandomLike { .. })) {
                    let m = format!("no encoder named `{like}` (that is not itself random) to copy the architecture of");
                    return Err(error(find_line_in_table_array(text, "encoder", i, "random_like"), &format!("encoder[{i}].random_like"), m));
                }
            }
        }
        let protocol = Protocol::overlay(&spec.eval).map_err(|e| error(find_line_in_table(text, "eval", &e.field), &format!("eval.{}", e.field), e.message))?;
        let dir = spec.study.out.clone().unwrap_or_else(|| Path::new("studies").join(&spec.study.name));
        Ok(Self { file: file.to_owned(), spec: StudySpec { study: spec.study, data: spec.data, encoders }, protocol, dir })
    }

    fn runs_dir(&self) -> PathBuf {
        self.dir.join("runs")
    }

    fn eval_dir(&self) -> PathBuf {
        self.dir.join("eval")
    }

    /// The recipe of one pretraining run: its own recipe, the study's data and run folder, the run's seed, then the encoder's overrides.
    pub fn recipe(&self, enc: &EncoderSpec, run: &RunOf, recipe: &Path, overrides: &[String]) -> Result<Recipe> {
        let mut set = vec![
            format!("data.manifest={}", toml_string(&self.spec.data.manifest)),
            format!("run.output_dir={}", toml_string(&self.runs_dir())),
            format!("run.name={}", toml_string(Path::new(&run.folder))),
        ];
        set.extend(run.seed.map(|s| format!("run.seed={s}")));
        set.extend(overrides.iter().cloned());
        Ok(Recipe::load(recipe, &set).with_context(|| format!("study encoder `{}`", enc.name))?)
    }

    /// Runs the stages (all when `only` is None); `lease` governs the claims
    /// of workers sharing the study folder (docs/STUDY.md, "Workers").
    pub fn run(&self, only: Option<Stage>, lease: Duration) -> Result<()> {
        crate::util::create_dir_all(&self.dir)?;
        // The folder keeps the study file it was made from; an eval worker records it only once it has
        // joined the folder's grid (a worker of another study file stops without touching anything).
        let text = std::fs::read(&self.file)?;
        let record = || crate::util::write_atomic(&self.dir.join("study.toml"), &text);
        // One study process at a time owns the folder, except eval-only workers, which share it by design.
        let _owner = match only {
            Some(Stage::Eval) => None,
            _ => Some(crate::util::FolderLock::acquire(&self.dir, "study")?),
        };
        if only != Some(Stage::Eval) {
            record()?;
        }
        if only.is_none() || only == Some(Stage::Pretrain) {
            self.pretrain(lease)?;
        }
        if only.is_none() || only == Some(Stage::Eval) {
            self.eval(lease)?;
        }
        if only == Some(Stage::Eval) {
            record()?;
        }
        if only.is_none() || only == Some(Stage::Report) {
            self.report()?;
        }
        Ok(())
    }

    fn pretrain(&self, lease: Duration) -> Result<()> {
        let manifest = &self.spec.data.manifest;
        if !manifest.is_file() {
            if !self.spec.data.synthesize {
                bail!("{}: data.manifest {} does not exist (prepare it with `egossl prepare`, or set data.synthesize = true for the demo data)", self.file.display(), manifest.display());
            }
            let root = manifest.parent().and_then(Path::parent).context("data.manifest must be DIR/clips/manifest.jsonl to synthesise into DIR")?;
            crate::synth::demo_dataset(root, self.spec.data.scene)?;
        }
        for enc in &self.spec.encoders {
            match &enc.source {
                EncoderSource::Recipe { recipe, set, .. } => {
                    for run in enc.runs() {
                        self.pretrain_one(enc, &run, recipe, set)?;
                    }
                }
                EncoderSource::Import { layout, file } => self.import_one(enc, *layout, file)?,
                EncoderSource::Control(ControlName::Privileged) => {
                    for &task in &self.protocol.tasks {
                        crate::eval::privileged::train_if_missing(&self.privileged_dir().join(task.name()), &self.protocol, task, lease)?;
                    }
                }
                EncoderSource::Path(_) | EncoderSource::RandomLike { .. } | EncoderSource::Control(_) => {}
            }
        }
        Ok(())
    }

    fn privileged_dir(&self) -> PathBuf {
        self.dir.join("encoders").join("privileged")
    }

    fn pretrain_one(&self, enc: &EncoderSpec, run_of: &RunOf, recipe_path: &Path, overrides: &[String]) -> Result<()> {
        let recipe = self.recipe(enc, run_of, recipe_path, overrides)?;
        let label = &run_of.folder;
        let dir = crate::train::RunDir::of(&recipe);
        let run = dir.path().to_owned();
        // Compared as recipes, not as text: a run saved in an older layout is the same recipe.
        let saved = dir.recipe().is_file().then(|| Recipe::load_saved(&dir.recipe(), &[]));
        if saved.is_some_and(|s| s.map_or(true, |s| s != recipe)) {
            bail!("study run `{}`: {} was trained with another recipe than {} now resolves to; delete that run folder (or rename the encoder) to retrain", label, run.display(), recipe_path.display());
        }
        if dir.is_finished() {
            println!("[study] {label}: final checkpoint present, not retraining");
            return Ok(());
        }
        let resume = crate::train::checkpoint::resolve(&run).ok().map(|_| run.clone());
        println!("[study] {label}: {} {} -> {}", if resume.is_some() { "resuming" } else { "pretraining" }, recipe_path.display(), run.display());
        let summary = crate::train::train(&recipe, &crate::train::TrainOptions { resume, progress: true, probe: crate::eval::segscore::KitchenProbe::for_recipe(&recipe)?, ..Default::default() })?;
        if summary.interrupted {
            bail!("study interrupted while pretraining `{label}` (step {}); run the study again to resume", summary.steps);
        }
        if summary.skipped_clips > 0 {
            println!("[study] {label}: skipped {} clips that failed to decode", summary.skipped_clips);
        }
        Ok(())
    }

    fn import_one(&self, enc: &EncoderSpec, layout: PublicLayout, file: &Path) -> Result<()> {
        let out = self.dir.join("encoders").join(&enc.name);
        if out.join(crate::encoder::CONFIG).is_file() {
            return Ok(());
        }
        if !file.is_file() && enc.optional {
            println!("[study] {}: {} not found, skipping this optional encoder", enc.name, file.display());
            return Ok(());
        }
        let cfg = crate::encoder::import::import(layout, file, &out, true)?;
        println!("[study] {}: imported {} ({}) -> {}", enc.name, file.display(), cfg.model.arch, out.display());
        Ok(())
    }

    /// Where each run of an encoder has its weights for eval; empty for random-init and skipped optional ones.
    fn encoder_sources(&self, enc: &EncoderSpec) -> Result<Vec<(Option<u64>, PathBuf)>> {
        let path = match &enc.source {
            EncoderSource::Recipe { .. } => {
                // Not through the recipe: an eval-only job need not have the training data.
                let mut runs = Vec::new();
                for run_of in enc.runs() {
                    let run = self.runs_dir().join(&run_of.folder);
                    if !crate::train::RunDir::new(&run).is_finished() {
                        bail!("study encoder `{}`: pretraining has not finished ({} has no final checkpoint); run `egossl study {} --only pretrain`", enc.name, run.display(), self.file.display());
                    }
                    runs.push((run_of.seed, run));
                }
                return Ok(runs);
            }
            EncoderSource::Import { file, .. } => {
                let dir = self.dir.join("encoders").join(&enc.name);
                if !dir.join(crate::encoder::CONFIG).is_file() {
                    if enc.optional && !file.is_file() {
                        return Ok(Vec::new());
                    }
                    bail!("study encoder `{}`: not imported yet; run `egossl study {} --only pretrain`", enc.name, self.file.display());
                }
                dir
            }
            EncoderSource::Path(path) if enc.optional && !path.exists() => {
                println!("[study] {}: {} not found, skipping this optional encoder", enc.name, path.display());
                return Ok(Vec::new());
            }
            EncoderSource::Path(path) => path.to_owned(),
            EncoderSource::Control(ControlName::Privileged) => {
                let dir = self.privileged_dir();
                if !self.protocol.tasks.iter().all(|t| dir.join(t.name()).join(crate::encoder::CONFIG).is_file()) {
                    bail!("study control `privileged`: not trained yet; run `egossl study {} --only pretrain`", self.file.display());
                }
                dir
            }
            EncoderSource::RandomLike { .. } | EncoderSource::Control(_) => return Ok(Vec::new()),
        };
        Ok(vec![(None, path)])
    }

    /// The rows to evaluate, in the file's order, each run of each encoder.
    fn rows(&self) -> Result<Vec<crate::eval::Row>> {
        use crate::eval::Row;
        let mut rows = Vec::new();
        for enc in &self.spec.encoders {
            let network = if enc.student { Network::Student } else { Network::Teacher };
            match &enc.source {
                EncoderSource::RandomLike { like, .. } => {
                    let Some(idx) = self.spec.encoders.iter().position(|e| &e.name == like) else { unreachable!("validated") };
                    let Some((_, path)) = self.encoder_sources(&self.spec.encoders[idx])?.into_iter().next() else {
                        println!("[study] {}: `{like}` is skipped, so is its random-init copy", enc.name);
                        continue;
                    };
                    rows.extend(enc.runs().into_iter().map(|run| Row::RandomLike { row: enc.name.clone(), pretrain_seed: run.seed, like: path.clone(), seed: run.seed.unwrap_or(0) as i64 }));
                }
                EncoderSource::Control(c) => rows.push(match c.fixed() {
                    Some(fixed) => Row::Control(fixed),
                    None => Row::Privileged { dir: self.encoder_sources(enc)?.remove(0).1 },
                }),
                _ => {
                    let sources = self.encoder_sources(enc)?;
                    rows.extend(sources.into_iter().map(|(seed, path)| Row::Encoder { row: enc.name.clone(), pretrain_seed: seed, path, network, head_masking: enc.head_masking }));
                }
            }
        }
        Ok(rows)
    }

    fn eval(&self, lease: Duration) -> Result<()> {
        let device = crate::config::probe_device(&self.spec.study.device).context("study.device")?;
        let p = &self.protocol;
        let encoders = crate::eval::entries(&self.rows()?, p, device, lease)?;
        println!("[study] eval: {} encoders, protocol `{}` -> {} (host {}, pid {}, lease {} s)", encoders.len(), p.name, self.eval_dir().display(), crate::claim::host(), std::process::id(), lease.as_secs_f64());
        crate::eval::evaluate(&encoders, p, &self.dir.join("kitchen_demos"), &self.eval_dir(), lease)?;
        Ok(())
    }

    /// `--plan`: the eval grid, the work it implies and its time per worker here (a short calibration).
    pub fn plan(&self) -> Result<String> {
        let device = crate::config::probe_device(&self.spec.study.device).context("study.device")?;
        let rows = self.spec.encoders.iter().map(|enc| self.plan_row(enc)).collect::<Result<Vec<_>>>()?;
        let text = crate::eval::plan::render(&rows, &self.protocol, device, crate::eval::rollouts::default_workers()?)?;
        Ok(format!("plan of study `{}` (protocol `{}`, {})\n{text}", self.spec.study.name, self.protocol.name, self.file.display()))
    }

    /// One encoder as the plan counts it: its representations per task and the architecture it calibrates.
    fn plan_row(&self, enc: &EncoderSpec) -> Result<crate::eval::plan::PlanRow> {
        use crate::eval::plan::{PlanRep, PlanRow};
        let runs = enc.runs().len();
        let row = |representations: usize, what: String, rep: Option<PlanRep>| PlanRow { name: enc.name.clone(), representations, what, rep };
        let model = match &enc.source {
            EncoderSource::Control(c) => {
                return Ok(match c.fixed() {
                    Some(fixed) => row(1, format!("control {}", c.name()), Some(PlanRep::Control(fixed))),
                    None => {
                        let s = crate::eval::privileged::Settings::for_protocol(&self.protocol);
                        let model = crate::models::ModelConfig { arch: s.arch, img_size: s.img_size, ..Default::default() };
                        row(1, format!("control privileged (one {} per task)", model.arch), Some(PlanRep::Encoder(model)))
                    }
                });
            }
            EncoderSource::RandomLike { like, .. } => {
                let Some(like) = self.spec.encoders.iter().find(|e| &e.name == like) else { unreachable!("validated") };
                let mut base = self.plan_row(like)?;
                base.name = enc.name.clone();
                base.representations = runs;
                base.what = format!("{runs} random init(s) of {}", base.rep.as_ref().map_or("?".into(), |r| r.label()));
                return Ok(base);
            }
            EncoderSource::Recipe { recipe, set, .. } => crate::config::Recipe::load_without_data(recipe, set).with_context(|| format!("study encoder `{}`", enc.name))?.model,
            EncoderSource::Path(path) | EncoderSource::Import { file: path, .. } => {
                let path = match &enc.source {
                    EncoderSource::Import { .. } => self.dir.join("encoders").join(&enc.name),
                    _ => path.clone(),
                };
                match crate::encoder::Encoder::load(&path, tch::Device::Cpu, Network::Teacher, None) {
                    Ok(e) => e.config.model.clone(),
                    Err(_) if enc.optional => return Ok(row(0, format!("skipped: {} absent (optional)", path.display()), None)),
                    Err(e) => return Err(e).with_context(|| format!("study encoder `{}`: cannot plan without its weights (run `--only pretrain` first)", enc.name)),
                }
            }
        };
        let masked = if enc.head_masking && model.arch.is_vit() { crate::eval::report::MASKED_SUFFIXES.len() } else { 0 };
        let what = format!("{runs} run(s){}", if masked > 0 { format!(" + {masked} head-masked variants each") } else { String::new() });
        Ok(row(runs * (1 + masked), what, Some(PlanRep::Encoder(model))))
    }

    /// `--status`: the eval grid's progress as the study folder shows it.
    pub fn status(&self, lease: Duration) -> Result<String> {
        let status = crate::eval::workers::Status::read(&self.eval_dir(), lease).with_context(|| format!("study `{}` ({})", self.spec.study.name, self.eval_dir().display()))?;
        Ok(format!("study `{}`, eval folder {}\n{}", self.spec.study.name, self.eval_dir().display(), status.render()))
    }

    fn report(&self) -> Result<()> {
        let saved = report::load(&self.eval_dir().join("results.json"))?;
        let device = crate::config::probe_device(&self.spec.study.device).context("study.device")?;
        let md = crate::eval::write_report(&self.dir, &format!("Study `{}`", self.spec.study.name), &saved.protocol, &saved.runs, &saved.failed, saved.provenance.as_ref(), &self.rows()?, device)?;
        println!("{md}");
        println!("[study] wrote {}", self.dir.join("report.md").display());
        Ok(())
    }
}

fn find_line_in_table(text: &str, table: &str, key: &str) -> Option<usize> {
    find_key_line(text, &format!("{table}.{key}"))
}

/// A path as a TOML string literal for `--set`.
fn toml_string(path: &Path) -> String {
    toml::Value::String(path.display().to_string()).to_string()
}
