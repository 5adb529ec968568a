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

use anyhow::{bail, Context, Result};
use serde::Deserialize;

use crate::config::{find_line_in_table_array, line_of_offset, Recipe, RecipeError};
use crate::eval::bc::{ControlName, Representation};
use crate::eval::kitchen::View;
use crate::eval::protocol::{self, Entry, Protocol};
use crate::eval::{attention, report};
use crate::encoder::import::PublicLayout;
use crate::encoder::Encoder;
use crate::objectives::Network;

#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StudyFile {
    pub study: StudySection,
    pub data: DataSection,
    #[serde(rename = "encoder")]
    pub encoders: Vec<EncoderSpec>,
    /// `protocol = "quick" | "r3m" | "seed_paper"` plus any `Protocol` field to override.
    pub eval: toml::Table,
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
    pub scene: crate::data::Scene,
}

/// One encoder of the study: exactly one of `recipe`, `path`, `import`, `random_like`, `control`.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EncoderSpec {
    pub name: String,
    /// Pretrain with this recipe (its `data.manifest` becomes the study's).
    #[serde(default)]
    pub recipe: Option<PathBuf>,
    /// Recipe overrides, `section.key=value`.
    #[serde(default)]
    pub set: Vec<String>,
    /// An existing run, checkpoint or encoder folder.
    #[serde(default)]
    pub path: Option<PathBuf>,
    /// A public checkpoint layout (`dino`, `mae`, `r3m`) to import from `file` (safetensors).
    #[serde(default)]
    pub import: Option<String>,
    #[serde(default)]
    pub file: Option<PathBuf>,
    /// The named encoder's architecture at random init (seed 0).
    #[serde(default)]
    pub random_like: Option<String>,
    /// One of the probe's controls (`state`, `blind`, `pixels`, `privileged`); `name` must be the control's name.
    #[serde(default)]
    pub control: Option<String>,
    /// A `path` or `file` that does not exist skips this encoder (with a notice) instead of failing.
    #[serde(default)]
    pub optional: bool,
    /// Also evaluate Figure 3's head-masked variants (ViT only).
    #[serde(default)]
    pub head_masking: bool,
    /// DINO: which network to evaluate (teacher, the default, or student).
    #[serde(default)]
    pub student: bool,
    /// Several pretraining runs of a `recipe` encoder (each its `run.seed`, run
    /// folder `runs/<name>-pre<S>`), or init seeds of a `random_like` one; the
    /// report's row pools them and its intervals resample them first.
    #[serde(default)]
    pub seeds: Option<Vec<u64>>,
}

/// One pretraining run (or random init) of a study encoder.
#[derive(Clone, Debug, PartialEq)]
pub struct RunOf {
    /// None: the encoder is one run, named after the encoder.
    pub seed: Option<u64>,
    /// The run folder's name under `runs/`.
    pub folder: String,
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
    pub spec: StudyFile,
    pub protocol: Protocol,
    pub dir: PathBuf,
}

enum Kind<'a> {
    Recipe(&'a Path),
    Path(&'a Path),
    Import(PublicLayout, &'a Path),
    RandomLike(&'a str),
    Control(ControlName),
}

impl EncoderSpec {
    fn kind(&self) -> Result<Kind<'_>, String> {
        let given = [self.recipe.is_some(), self.path.is_some(), self.import.is_some(), self.random_like.is_some(), self.control.is_some()];
        if given.iter().filter(|g| **g).count() != 1 {
            return Err("give exactly one of `recipe`, `path`, `import` (with `file`), `random_like` or `control`".into());
        }
        if let Some(c) = &self.control {
            let kind = <ControlName as clap::ValueEnum>::from_str(c, false).map_err(|_| format!("unknown control `{c}` (state, blind, pixels, privileged)"))?;
            if &self.name != c {
                return Err(format!("a control's row is named after it: name = \"{c}\""));
            }
            return Ok(Kind::Control(kind));
        }
        Ok(match (&self.recipe, &self.path, &self.import, &self.random_like) {
            (Some(r), ..) => Kind::Recipe(r),
            (_, Some(p), ..) => Kind::Path(p),
            (_, _, Some(layout), _) => {
                let layout = <PublicLayout as clap::ValueEnum>::from_str(layout, true).map_err(|_| format!("unknown layout `{layout}` (dino, mae, r3m)"))?;
                Kind::Import(layout, self.file.as_deref().ok_or("`import` needs `file`")?)
            }
            (.., Some(other)) => Kind::RandomLike(other),
            _ => unreachable!("one is given"),
        })
    }
}

impl EncoderSpec {
    fn seeds_problem(&self) -> Option<String> {
        let seeds = self.seeds.as_ref()?;
        if self.recipe.is_none() && self.random_like.is_none() {
            return Some("`seeds` is for `recipe` encoders (pretraining runs) and `random_like` ones (init seeds)".into());
        }
        if seeds.is_empty() {
            return Some("give at least one seed, or leave `seeds` out".into());
        }
        if seeds.iter().enumerate().any(|(i, s)| seeds[..i].contains(s)) {
            return Some(format!("{seeds:?}: each seed once"));
        }
        if self.set.iter().any(|s| s.split('=').next().unwrap_or("").trim() == "run.seed") {
            return Some("`seeds` sets each run's `run.seed`: leave `run.seed` out of `set`".into());
        }
        None
    }

    /// The runs of this encoder: one per seed, or the encoder itself.
    pub fn runs(&self) -> Vec<RunOf> {
        match &self.seeds {
            Some(seeds) => seeds.iter().map(|&s| RunOf { seed: Some(s), folder: format!("{}-pre{s}", self.name) }).collect(),
            None => vec![RunOf { seed: None, folder: self.name.clone() }],
        }
    }
}

impl Study {
    pub fn load(file: &Path) -> Result<Self, RecipeError> {
        Self::parse(file, &crate::config::read_text(file, "study")?)
    }

    pub fn parse(file: &Path, text: &str) -> Result<Self, RecipeError> {
        let error = |line: Option<usize>, field: &str, message: String| RecipeError { file: file.to_owned(), line, field: Some(field.to_owned()), message };
        let spec: StudyFile = toml::from_str(text).map_err(|e| RecipeError { file: file.to_owned(), line: e.span().map(|s| line_of_offset(text, s.start)), field: None, message: e.message().to_owned() })?;
        if !crate::util::is_safe_name(&spec.study.name) {
            return Err(error(crate::config::find_key_line(text, "study.name"), "study.name", format!("`{}`: a plain folder name (letters, digits, `_`, `-`, `.`; not `.` or `..`)", spec.study.name)));
        }
        let mut names: Vec<&str> = Vec::new();
        for (i, enc) in spec.encoders.iter().enumerate() {
            let field = |key: &str| format!("encoder[{i}].{key}");
            let line = |key: &str| find_line_in_table_array(text, "encoder", i, key);
            if names.contains(&enc.name.as_str()) || !enc.name.chars().all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-') || enc.name.is_empty() {
                return Err(error(line("name"), &field("name"), format!("`{}`: names must be unique and use only letters, digits, `_` and `-`", enc.name)));
            }
            names.push(&enc.name);
            if let Some(bad) = enc.set.iter().find(|s| ["run.name", "run.output_dir", "data.manifest"].contains(&s.split('=').next().unwrap_or("").trim())) {
                return Err(error(line("set"), &field("set"), format!("`{bad}`: the study decides the run folder and the data")));
            }
            if let Some(m) = enc.seeds_problem() {
                return Err(error(line("seeds"), &field("seeds"), m));
            }
            match enc.kind() {
                Err(m) => return Err(error(line("name"), &field("name"), m)),
                Ok(Kind::RandomLike(other)) if !spec.encoders.iter().any(|e| e.name == other && e.random_like.is_none()) => {
                    return Err(error(line("random_like"), &field("random_like"), format!("no encoder named `{other}` (that is not itself random) to copy the architecture of")));
                }
                Ok(_) => {}
            }
        }
        let protocol = eval_protocol(&spec.eval).map_err(|(key, m)| error(find_line_in_table(text, "eval", &key), &format!("eval.{key}"), m))?;
        let dir = spec.study.out.clone().unwrap_or_else(|| Path::new("studies").join(&spec.study.name));
        Ok(Self { file: file.to_owned(), spec, protocol, dir })
    }

    fn runs_dir(&self) -> PathBuf {
        self.dir.join("runs")
    }

    fn eval_dir(&self) -> PathBuf {
        self.dir.join("eval")
    }

    /// The recipe of one pretraining run: its own recipe, the study's data and run folder, the run's seed, then the encoder's overrides.
    pub fn recipe(&self, enc: &EncoderSpec, run: &RunOf, recipe: &Path) -> Result<Recipe> {
        let mut set = vec![
            format!("data.manifest={}", toml_string(&self.spec.data.manifest)),
            format!("run.output_dir={}", toml_string(&self.runs_dir())),
            format!("run.name={}", toml_string(Path::new(&run.folder))),
        ];
        set.extend(run.seed.map(|s| format!("run.seed={s}")));
        set.extend(enc.set.iter().cloned());
        Ok(Recipe::load(recipe, &set).with_context(|| format!("study encoder `{}`", enc.name))?)
    }

    /// Runs the stages (all when `only` is None).
    pub fn run(&self, only: Option<Stage>) -> Result<()> {
        std::fs::create_dir_all(&self.dir).with_context(|| format!("cannot create {}", self.dir.display()))?;
        let text = std::fs::read(&self.file)?;
        crate::util::write_atomic(&self.dir.join("study.toml"), &text)?;
        if only.is_none() || only == Some(Stage::Pretrain) {
            self.pretrain()?;
        }
        if only.is_none() || only == Some(Stage::Eval) {
            self.eval()?;
        }
        if only.is_none() || only == Some(Stage::Report) {
            self.report()?;
        }
        Ok(())
    }

    fn pretrain(&self) -> Result<()> {
        let manifest = &self.spec.data.manifest;
        if !manifest.is_file() {
            if !self.spec.data.synthesize {
                bail!("{}: data.manifest {} does not exist (prepare it with `egossl prepare`, or set data.synthesize = true for the demo data)", self.file.display(), manifest.display());
            }
            let root = manifest.parent().and_then(Path::parent).context("data.manifest must be DIR/clips/manifest.jsonl to synthesise into DIR")?;
            crate::data::demo_dataset(root, self.spec.data.scene)?;
        }
        for enc in &self.spec.encoders {
            match enc.kind().map_err(anyhow::Error::msg)? {
                Kind::Recipe(path) => {
                    for run in enc.runs() {
                        self.pretrain_one(enc, &run, path)?;
                    }
                }
                Kind::Import(layout, file) => self.import_one(enc, layout, file)?,
                Kind::Control(ControlName::Privileged) => crate::eval::privileged::train_if_missing(&self.privileged_dir(), &self.protocol)?,
                Kind::Path(_) | Kind::RandomLike(_) | Kind::Control(_) => {}
            }
        }
        Ok(())
    }

    fn privileged_dir(&self) -> PathBuf {
        self.dir.join("encoders").join("privileged")
    }

    fn pretrain_one(&self, enc: &EncoderSpec, run_of: &RunOf, recipe_path: &Path) -> Result<()> {
        let recipe = self.recipe(enc, run_of, recipe_path)?;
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
        let summary = crate::train::train(&recipe, &crate::train::TrainOptions { resume, progress: true, ..Default::default() })?;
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
        let cfg = crate::encoder::import::import(layout, file, &out)?;
        println!("[study] {}: imported {} ({}) -> {}", enc.name, file.display(), cfg.model.arch, out.display());
        Ok(())
    }

    /// Where each run of an encoder has its weights for eval; empty for random-init and skipped optional ones.
    fn encoder_sources(&self, enc: &EncoderSpec) -> Result<Vec<(Option<u64>, PathBuf)>> {
        let path = match enc.kind().map_err(anyhow::Error::msg)? {
            Kind::Recipe(_) => {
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
            Kind::Import(_, file) => {
                let dir = self.dir.join("encoders").join(&enc.name);
                if !dir.join(crate::encoder::CONFIG).is_file() {
                    if enc.optional && !file.is_file() {
                        return Ok(Vec::new());
                    }
                    bail!("study encoder `{}`: not imported yet; run `egossl study {} --only pretrain`", enc.name, self.file.display());
                }
                dir
            }
            Kind::Path(path) if enc.optional && !path.exists() => {
                println!("[study] {}: {} not found, skipping this optional encoder", enc.name, path.display());
                return Ok(Vec::new());
            }
            Kind::Path(path) => path.to_owned(),
            Kind::Control(ControlName::Privileged) => {
                let dir = self.privileged_dir();
                if !dir.join(crate::encoder::CONFIG).is_file() {
                    bail!("study control `privileged`: not trained yet; run `egossl study {} --only pretrain`", self.file.display());
                }
                dir
            }
            Kind::RandomLike(_) | Kind::Control(_) => return Ok(Vec::new()),
        };
        Ok(vec![(None, path)])
    }

    /// The encoders to evaluate, in the file's order (each run of each), head-masking variants after them.
    fn encoders(&self) -> Result<Vec<Entry>> {
        let device = crate::config::parse_device(&self.spec.study.device).with_context(|| format!("study.device `{}`", self.spec.study.device))?;
        let mut loaded: Vec<Entry> = Vec::new();
        let mut variants = Vec::new();
        for enc in &self.spec.encoders {
            let network = if enc.student { Network::Student } else { Network::Teacher };
            if let Some(other) = &enc.random_like {
                let Some(idx) = self.spec.encoders.iter().position(|e| &e.name == other) else { unreachable!("validated") };
                let Some((_, path)) = self.encoder_sources(&self.spec.encoders[idx])?.into_iter().next() else {
                    println!("[study] {}: `{other}` is skipped, so is its random-init copy", enc.name);
                    continue;
                };
                let like = Encoder::load(&path, device, Network::Teacher, None)?;
                for run in enc.runs() {
                    let rep = Representation::Encoder(Encoder::random_like(&like, run.seed.unwrap_or(0) as i64)?);
                    loaded.push(Entry { row: enc.name.clone(), pretrain_seed: run.seed, rep });
                }
                continue;
            }
            let fixed_control = match enc.kind() {
                Ok(Kind::Control(c)) => c.fixed(),
                _ => None,
            };
            if let Some(c) = fixed_control {
                loaded.push(Entry::single(enc.name.clone(), Representation::Control(c)));
                continue;
            }
            for (seed, path) in self.encoder_sources(enc)? {
                loaded.push(Entry { row: enc.name.clone(), pretrain_seed: seed, rep: Representation::Encoder(Encoder::load(&path, device, network, None)?) });
                if enc.head_masking {
                    let masked = attention::head_masking_variants(&enc.name, || Encoder::load(&path, device, network, None), self.protocol.image_size, View::Left)?;
                    // Pooled over pretraining runs, a row is "the door head", whichever head that is in each run.
                    let row = |n: String| if seed.is_some() { n.trim_end_matches(|c: char| c.is_ascii_digit()).to_owned() } else { n };
                    variants.extend(masked.into_iter().map(|(n, e)| Entry { row: row(n), pretrain_seed: seed, rep: Representation::Encoder(e) }));
                }
            }
        }
        loaded.extend(variants);
        Ok(loaded)
    }

    fn eval(&self) -> Result<()> {
        let encoders = self.encoders()?;
        let p = &self.protocol;
        let demos = self.dir.join("kitchen_demos").join(format!("size{}", p.image_size));
        println!("[study] eval: {} encoders, protocol `{}` -> {}", encoders.len(), p.name, self.eval_dir().display());
        let results = protocol::run(&encoders, p, &demos, &self.eval_dir(), crate::eval::rollouts::default_workers(), true)?;
        report::save_results(&self.eval_dir().join("results.json"), p, &results)
    }

    fn report(&self) -> Result<()> {
        let saved = report::load(&self.eval_dir().join("results.json"))?;
        let md = report::write(&self.dir, &format!("Study `{}`", self.spec.study.name), &saved.protocol, &saved.runs, saved.provenance.as_ref())?;
        println!("{md}");
        println!("[study] wrote {}", self.dir.join("report.md").display());
        Ok(())
    }
}

/// `protocol` names the base; every other key overrides that field of it.
fn eval_protocol(eval: &toml::Table) -> Result<Protocol, (String, String)> {
    let name = match eval.get("protocol") {
        Some(toml::Value::String(n)) => n.as_str(),
        Some(_) => return Err(("protocol".into(), "must be a string: quick, r3m or seed_paper".into())),
        None => "quick",
    };
    let base = Protocol::by_name(name).map_err(|e| ("protocol".to_owned(), e.to_string()))?;
    let toml::Value::Table(base) = toml::Value::try_from(&base).expect("a protocol serialises") else { unreachable!("a struct is a table") };
    let mut table = base.clone();
    for (key, value) in eval.iter().filter(|(k, _)| *k != "protocol") {
        if key == "name" || !base.contains_key(key) {
            return Err((key.clone(), format!("not a protocol field (fields: {})", base.keys().filter(|k| *k != "name").cloned().collect::<Vec<_>>().join(", "))));
        }
        // Each field is checked alone against the base, so the error names it.
        let mut alone = base.clone();
        alone.insert(key.clone(), value.clone());
        toml::Value::Table(alone).try_into::<Protocol>().map_err(|e| (key.clone(), e.message().to_owned()))?;
        table.insert(key.clone(), value.clone());
    }
    let p: Protocol = toml::Value::Table(table).try_into().map_err(|e: toml::de::Error| ("protocol".to_owned(), e.message().to_owned()))?;
    p.validate()?;
    Ok(p)
}

fn find_line_in_table(text: &str, table: &str, key: &str) -> Option<usize> {
    crate::config::find_key_line(text, &format!("{table}.{key}"))
}

/// A path as a TOML string literal for `--set`.
fn toml_string(path: &Path) -> String {
    toml::Value::String(path.display().to_string()).to_string()
}
