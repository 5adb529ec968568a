//! The trainer: one loop for every objective.
//!
//! Per optimiser step: reseed torch's RNG from (seed, step) so drop-path
//! and friends are a function of the step (what makes resume exact without
//! saving RNG state; the loader is already a function of (seed, epoch,
//! item)); set lr and weight decay from the schedules; run `accum_steps`
//! micro-batches (loss / accum, backward); let the objective adjust
//! gradients; clip; AdamW step; the objective's after-step hook (EMA,
//! centre). Non-finite losses stop the run naming the step, the terms and
//! the last good checkpoint. SIGINT/SIGTERM save a checkpoint and return.
//! `Trainer` holds the parts; the optimiser, the loss scaler and the
//! objective are `Stateful`, so a checkpoint saves and restores them by
//! iterating over them; `RunDir` names the run folder's files.

pub mod amp;
pub mod checkpoint;
pub mod dist;
pub mod log;
pub mod optim;
pub mod run_dir;
pub mod schedule;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Once;
use std::time::Instant;

use anyhow::{bail, Context, Result};

use crate::config::Recipe;
use crate::data::loader::{open_source, Batch, Loader, LoaderConfig};
use crate::data::augment::denormalise;
use crate::objectives::{self, NoReduce, Objective, StepContext};
use checkpoint::CheckpointMeta;
pub use run_dir::RunDir;
use optim::AdamW;
use schedule::Schedules;

static INTERRUPTED: AtomicBool = AtomicBool::new(false);

/// Installs the SIGINT/SIGTERM handler once; the loop polls the flag.
fn install_interrupt_handler() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        let _ = ctrlc::set_handler(|| INTERRUPTED.store(true, Ordering::SeqCst));
    });
}

/// Something measured on the network being trained, every `log.segscore_every_steps`
/// steps, and logged beside the loss (TensorBoard and JSONL). The trainer
/// holds only this seam; the segmentation score that fills it lives above
/// (`eval::segscore::KitchenProbe`), and the caller passes it in.
pub trait StepProbe: Send + Sync {
    /// Scalars for `step`, from the objective's named weights (as a checkpoint stores them).
    fn measure(&self, step: u64, weights: &[(String, tch::Tensor)]) -> Result<std::collections::BTreeMap<String, f64>>;
}

#[derive(Clone, Default)]
pub struct TrainOptions {
    /// A checkpoint folder or a run folder (its latest checkpoint).
    pub resume: Option<PathBuf>,
    pub progress: bool,
    /// Stop (as if interrupted) after this many steps in this process: for tests of resume.
    pub stop_after: Option<u64>,
    /// Delete the run folder's checkpoints and log first (without it, a folder that holds checkpoints needs `resume`).
    pub overwrite: bool,
    /// Measured every `log.segscore_every_steps` steps on rank 0 (nothing when None or 0).
    pub probe: Option<std::sync::Arc<dyn StepProbe>>,
}

impl std::fmt::Debug for TrainOptions {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TrainOptions").field("resume", &self.resume).field("progress", &self.progress).field("stop_after", &self.stop_after).field("overwrite", &self.overwrite).field("probe", &self.probe.is_some()).finish()
    }
}

#[derive(Debug)]
pub struct TrainSummary {
    pub run_dir: PathBuf,
    /// This process's rank (0 when not distributed); only rank 0 writes logs and checkpoints.
    pub rank: usize,
    pub steps: u64,
    pub final_checkpoint: Option<PathBuf>,
    pub interrupted: bool,
    pub losses: Vec<(u64, f64)>,
    pub samples_per_sec: f64,
    pub loader_wait_fraction: f64,
    pub skipped_clips: u64,
    /// The first skipped clips and why.
    pub skipped_examples: Vec<String>,
}

/// `step` -> a torch seed (SplitMix64 of seed and step).
fn step_seed(seed: u64, step: u64) -> i64 {
    let mut z = seed.wrapping_add(step.wrapping_mul(0x9E37_79B9_7F4A_7C15));
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    ((z ^ (z >> 31)) >> 1) as i64
}

/// A part of training whose state a checkpoint carries beside the weights
/// (the optimiser's moments, the loss scaler, an objective's extra state):
/// named tensors out, the same names back in. Saving and resuming iterate
/// over the parts instead of naming each.
pub trait Stateful {
    fn state(&self) -> Vec<(String, tch::Tensor)>;
    fn load_state(&mut self, state: &BTreeMap<String, tch::Tensor>) -> Result<()>;
}

impl Stateful for Box<dyn Objective> {
    fn state(&self) -> Vec<(String, tch::Tensor)> {
        Objective::state(&**self)
    }
    fn load_state(&mut self, state: &BTreeMap<String, tch::Tensor>) -> Result<()> {
        Objective::load_state(&mut **self, state)
    }
}

/// An absent part (no loss scaler in fp32) has no state.
impl<T: Stateful> Stateful for Option<T> {
    fn state(&self) -> Vec<(String, tch::Tensor)> {
        self.as_ref().map(Stateful::state).unwrap_or_default()
    }
    fn load_state(&mut self, state: &BTreeMap<String, tch::Tensor>) -> Result<()> {
        self.as_mut().map_or(Ok(()), |part| part.load_state(state))
    }
}

/// A run folder belongs to one run: starting a run (not resuming) where
/// checkpoints already are is refused, unless `overwrite` deletes them and
/// the log first.
fn claim_run_folder(dir: &RunDir, overwrite: bool) -> Result<()> {
    let ckpt_root = &dir.checkpoints();
    // Step folders or pointers; a partial `.step-N.tmp` of a run killed before its first save is not a checkpoint.
    let has_checkpoints = std::fs::read_dir(ckpt_root).is_ok_and(|entries| entries.flatten().any(|e| !e.file_name().to_string_lossy().starts_with('.')));
    if !has_checkpoints {
        return Ok(());
    }
    if !overwrite {
        bail!("{} already holds a run's checkpoints: pass --resume {} to continue it, or --overwrite to delete them and start again", dir.path().display(), dir.path().display());
    }
    eprintln!("--overwrite: deleting {} and the run's log", ckpt_root.display());
    std::fs::remove_dir_all(ckpt_root).with_context(|| format!("cannot delete {}", ckpt_root.display()))?;
    let _ = std::fs::remove_file(dir.log());
    let _ = std::fs::remove_dir_all(dir.tensorboard());
    Ok(())
}

/// Collective timeout for multi-process runs (EGOSSL_DIST_TIMEOUT_SEC, default 300 s).
fn dist_timeout() -> Result<std::time::Duration> {
    Ok(std::time::Duration::from_secs_f64(crate::util::env_number("EGOSSL_DIST_TIMEOUT_SEC")?.unwrap_or(300.0)))
}

/// Trains `recipe` (docs/TRAINING.md): `Trainer::new`, then `Trainer::run`.
pub fn train(recipe: &Recipe, opts: &TrainOptions) -> Result<TrainSummary> {
    Trainer::new(recipe, opts)?.run()
}

/// One run's training. `new` does the setup (process group, device,
/// networks, run folder, loader, schedules), the resume and the broadcast
/// from rank 0; `step`, `log` and `checkpoint` are one optimiser step's
/// parts; `run` loops over them until the last step or a stop.
pub struct Trainer<'a> {
    recipe: &'a Recipe,
    opts: &'a TrainOptions,
    /// Rank 0's hold on the run folder (util::FolderLock), released when the trainer is dropped.
    _lock: Option<crate::util::FolderLock>,
    dir: RunDir,
    rank: usize,
    world: usize,
    group: Option<dist::ProcessGroup>,
    parts: StepParts,
    loader: Loader,
    schedules: Schedules,
    steps_per_epoch: u64,
    total_steps: u64,
    /// Items per optimiser step over all ranks.
    total_batch: usize,
    /// Optimiser steps done.
    step: u64,
    samples_seen: u64,
    last_good: Option<PathBuf>,
    last_loss: f64,
    log: Option<log::RunLog>,
}

/// What one optimiser step did.
pub struct StepOutcome {
    /// Where training was during the step.
    ctx: StepContext,
    loss: f64,
    terms: BTreeMap<String, f64>,
    grad_norm: f64,
    lr: f64,
    weight_decay: f64,
    seconds: f64,
    /// The step's first micro-batch, for the image log.
    first_batch: Option<crate::data::loader::Batch>,
    /// Items in this process's micro-batches.
    items: usize,
}

/// Where this process's share of the run started, for rates.
struct Timing {
    started: Instant,
    loader_wait: std::time::Duration,
    step: u64,
}

impl<'a> Trainer<'a> {
    pub fn new(recipe: &'a Recipe, opts: &'a TrainOptions) -> Result<Self> {
        let env = dist::DistEnv::from_env()?;
        let mut device = crate::config::probe_device(&recipe.run.device).context("run.device")?;
        if let (tch::Device::Cuda(_), Some(env)) = (device, &env) {
            device = tch::Device::Cuda(env.local_rank);
        }
        let group = env.map(|env| dist::ProcessGroup::init(&env, dist_timeout()?, dist::Backend::for_device(device))).transpose()?;
        let (rank, world) = group.as_ref().map(|g| (g.rank, g.world_size)).unwrap_or((0, 1));
        tch::manual_seed(recipe.run.seed as i64);
        let parts = StepParts::new(recipe, device)?;
        // The data is read and checked before the run folder is touched: a bad manifest must not cost an `--overwrite` run its checkpoints.
        let source = open_source(recipe.data.format, &recipe.data.manifest, recipe.data.decode_threads)?;
        let loader_cfg = LoaderConfig {
            batch_size: recipe.data.batch_size,
            workers: recipe.data.workers,
            prefetch: recipe.data.prefetch,
            seed: recipe.run.seed,
            rank,
            world_size: world,
            drop_last: true,
        };
        let loader = Loader::new(source, recipe.objective.recipe().sample_spec(&recipe.model), loader_cfg)?;
        let accum = recipe.optim.accum_steps;
        let steps_per_epoch = (loader.batches_per_epoch() / accum) as u64;
        if steps_per_epoch == 0 {
            bail!("{} clips give no full optimiser step at batch_size {} x accum_steps {}", loader.source().len(), recipe.data.batch_size, accum);
        }
        let dir = RunDir::of(recipe);
        // Rank 0 is the run's one writer: it owns the folder before it changes anything in it.
        let lock = if rank == 0 {
            crate::util::create_dir_all(dir.path())?;
            let lock = crate::util::FolderLock::acquire(dir.path(), "run")?;
            if opts.resume.is_none() {
                claim_run_folder(&dir, opts.overwrite)?;
                crate::util::write_atomic(&dir.recipe(), recipe.to_toml().as_bytes())?;
            }
            Some(lock)
        } else {
            None
        };
        let mut total_steps = steps_per_epoch * recipe.run.epochs as u64;
        if recipe.run.max_steps > 0 {
            total_steps = total_steps.min(recipe.run.max_steps);
        }
        let total_batch = recipe.data.batch_size * accum * world;
        let schedules = Schedules {
            lr: if recipe.optim.scale_lr_with_batch { recipe.optim.base_lr * total_batch as f64 / 256.0 } else { recipe.optim.base_lr },
            min_lr: recipe.optim.min_lr,
            warmup_steps: (recipe.optim.warmup_epochs * steps_per_epoch as f64).round() as u64,
            total_steps,
            weight_decay: recipe.optim.weight_decay,
            weight_decay_end: recipe.optim.weight_decay_end,
            constant: recipe.optim.schedule == crate::config::Schedule::Constant,
        };
        let mut trainer = Self {
            recipe,
            opts,
            _lock: lock,
            dir,
            rank,
            world,
            group,
            parts,
            loader,
            schedules,
            steps_per_epoch,
            total_steps,
            total_batch,
            step: 0,
            samples_seen: 0,
            last_good: None,
            last_loss: f64::NAN,
            log: None,
        };
        if let Some(resume) = &opts.resume {
            trainer.resume(resume)?;
            // Written only once the checkpoint has loaded into this recipe's networks: a recipe that does not fit leaves the run as it was.
            if trainer.is_main() {
                crate::util::write_atomic(&trainer.dir.recipe(), recipe.to_toml().as_bytes())?;
            }
        }
        if let Some(g) = &trainer.group {
            // Every rank starts from rank 0's weights and objective state.
            let mut shared: Vec<tch::Tensor> = checkpoint::store_tensors(&trainer.parts.objective.stores()).into_iter().map(|(_, t)| t).collect();
            shared.extend(Stateful::state(&trainer.parts.objective).into_iter().map(|(_, t)| t));
            g.broadcast(&shared, 0)?;
        }
        if trainer.is_main() {
            trainer.log = Some(log::RunLog::open_at_step(trainer.dir.path(), trainer.step)?);
        }
        Ok(trainer)
    }

    fn is_main(&self) -> bool {
        self.rank == 0
    }

    /// Weights, every `Stateful` part and the counters from the checkpoint of `resume` (a run or checkpoint folder).
    fn resume(&mut self, resume: &Path) -> Result<()> {
        if self.is_main() {
            checkpoint::recover(&RunDir::new(resume).checkpoints())?;
        }
        let ckpt = checkpoint::load(&checkpoint::resolve(resume)?)?;
        let p = &mut self.parts;
        checkpoint::restore_stores(&p.objective.stores(), &ckpt.weights)?;
        let parts: [&mut dyn Stateful; 3] = [&mut p.optimizer, &mut p.objective, &mut p.scaler];
        for part in parts {
            part.load_state(&ckpt.state)?;
        }
        self.step = ckpt.meta.step;
        self.samples_seen = ckpt.meta.samples_seen;
        self.last_loss = ckpt.meta.loss;
        eprintln!("resumed from {} at step {}", ckpt.dir.display(), self.step);
        self.last_good = Some(ckpt.dir);
        Ok(())
    }

    fn last_good_name(&self) -> String {
        self.last_good.as_ref().map(|p| p.display().to_string()).unwrap_or_else(|| "none".into())
    }

    /// One optimiser step on `accum_steps` micro-batches from `batches`.
    fn step(&mut self, batches: &mut crate::data::loader::EpochIter) -> Result<StepOutcome> {
        let step = self.step;
        let ctx = StepContext { step, total_steps: self.total_steps, steps_per_epoch: self.steps_per_epoch };
        tch::manual_seed(step_seed(self.recipe.run.seed, step));
        let (lr, weight_decay) = (self.schedules.lr_at(step), self.schedules.weight_decay_at(step));
        let outcome = self
            .parts
            .step(batches, ctx, lr, weight_decay, self.group.as_ref())
            .map_err(|e| anyhow::anyhow!("{e:#}; last good checkpoint: {}", self.last_good_name()))?;
        self.samples_seen += (outcome.items * self.world) as u64;
        self.step += 1;
        self.last_loss = outcome.loss;
        Ok(outcome)
    }

    /// The step's scalars (every `log.every_steps` and at the last step) and crops (every `log.images_every_steps`), on rank 0.
    fn log(&mut self, outcome: &StepOutcome, timing: &Timing) -> Result<()> {
        let (step, recipe) = (self.step, self.recipe);
        let Some(log) = self.log.as_mut() else { return Ok(()) };
        if step % recipe.log.every_steps == 0 || step == self.total_steps {
            let elapsed = timing.started.elapsed().as_secs_f64().max(1e-9);
            let mut values = outcome.terms.clone();
            values.insert("loss".into(), outcome.loss);
            values.insert("lr".into(), outcome.lr);
            values.insert("weight_decay".into(), outcome.weight_decay);
            values.insert("grad_norm".into(), outcome.grad_norm);
            values.insert("step_seconds".into(), outcome.seconds);
            values.insert("samples_per_sec".into(), ((step - timing.step) as usize * self.total_batch) as f64 / elapsed);
            values.insert("loader_wait_fraction".into(), (self.loader.stats.wait() - timing.loader_wait).as_secs_f64() / elapsed);
            values.extend(self.parts.objective.scalars(&outcome.ctx));
            log.scalars(step, &values)?;
        }
        if recipe.log.images_every_steps > 0 && (step == 1 || step % recipe.log.images_every_steps == 0) {
            if let Some(batch) = &outcome.first_batch {
                log_crops(log, step, batch)?;
            }
        }
        Ok(())
    }

    /// The step probe's scalars into the log, every `log.segscore_every_steps` steps and at the last.
    fn probe(&mut self) -> Result<()> {
        let every = self.recipe.log.segscore_every_steps;
        let (Some(probe), Some(log)) = (self.opts.probe.clone(), self.log.as_mut()) else { return Ok(()) };
        if every == 0 || (self.step % every != 0 && self.step != self.total_steps) {
            return Ok(());
        }
        let weights = checkpoint::store_tensors(&self.parts.objective.stores());
        let values = probe.measure(self.step, &weights)?;
        log.scalars(self.step, &values)
    }

    /// What a progress line says about the latest step: loss, lr, step time, the loader's share of wall time, peak memory.
    fn progress_message(&self, outcome: &StepOutcome, timing: &Timing) -> String {
        let elapsed = timing.started.elapsed().as_secs_f64().max(1e-9);
        let wait = (self.loader.stats.wait() - timing.loader_wait).as_secs_f64() / elapsed;
        format!(
            "loss {:.4}  lr {:.2e}  {:.2} s/step  data wait {:.0}%  peak RSS {:.1} GB",
            outcome.loss,
            outcome.lr,
            outcome.seconds,
            100.0 * wait,
            crate::util::peak_rss_mib() / 1024.0
        )
    }

    /// Saves the weights and every `Stateful` part at the current step, keeping the newest `checkpoint.keep_last`.
    fn checkpoint(&self) -> Result<PathBuf> {
        let meta = CheckpointMeta {
            step: self.step,
            loss: self.last_loss,
            samples_seen: self.samples_seen,
            objective: self.recipe.objective.name().to_owned(),
            run_name: self.recipe.run.name.clone(),
            files: Default::default(),
        };
        let p = &self.parts;
        let parts: [&dyn Stateful; 3] = [&p.optimizer, &p.objective, &p.scaler];
        let state = parts.iter().flat_map(|part| part.state()).collect();
        let root = self.dir.checkpoints();
        let path = checkpoint::save(&root, &meta, checkpoint::store_tensors(&p.objective.stores()), state)?;
        checkpoint::prune(&root, self.recipe.checkpoint.keep_last)?;
        Ok(path)
    }

    /// SIGINT/SIGTERM, or `stop_after` steps in this process; agreed across ranks.
    fn stop_requested(&self, steps_at_start: u64) -> Result<bool> {
        let stop = INTERRUPTED.load(Ordering::SeqCst) || self.opts.stop_after.is_some_and(|n| self.step - steps_at_start >= n);
        match &self.group {
            Some(g) => g.any(stop),
            None => Ok(stop),
        }
    }

    /// Steps until the last one or a stop, then the final (or interrupted) checkpoint.
    pub fn run(mut self) -> Result<TrainSummary> {
        install_interrupt_handler();
        let bar = crate::progress::Progress::new_if(self.opts.progress && self.is_main(), self.total_steps, "train", "steps");
        bar.set_position(self.step);
        let timing = Timing { started: Instant::now(), loader_wait: self.loader.stats.wait(), step: self.step };
        // A resumed run that had already finished trains nothing and keeps its final checkpoint as it is.
        let already_finished = self.opts.resume.is_some() && self.step >= self.total_steps;
        if already_finished && self.is_main() {
            eprintln!("the run already finished at step {} of {}: nothing to train, the final checkpoint is kept as it is", self.step, self.total_steps);
        }
        let (mut losses, mut interrupted) = (Vec::new(), false);
        'epochs: while self.step < self.total_steps {
            let epoch = self.step / self.steps_per_epoch;
            let start_micro = ((self.step % self.steps_per_epoch) as usize) * self.recipe.optim.accum_steps;
            let mut batches = self.loader.epoch(epoch, start_micro);
            while self.step < self.total_steps && self.step / self.steps_per_epoch == epoch {
                let outcome = self.step(&mut batches)?;
                losses.push((self.step, outcome.loss));
                bar.set_message(self.progress_message(&outcome, &timing));
                bar.set_position(self.step);
                self.log(&outcome, &timing)?;
                self.probe()?;
                if self.is_main() && self.step % self.recipe.checkpoint.every_steps == 0 && self.step < self.total_steps {
                    self.last_good = Some(self.checkpoint()?);
                }
                if self.stop_requested(timing.step)? {
                    interrupted = true;
                    break 'epochs;
                }
            }
        }
        bar.finish();
        let final_checkpoint = if already_finished {
            self.last_good.clone()
        } else if self.is_main() && (interrupted || self.step == self.total_steps) {
            let path = self.checkpoint()?;
            if !interrupted {
                let name = path.file_name().expect("named").to_string_lossy().to_string();
                checkpoint::set_pointer(&self.dir.checkpoints(), "final", &name, self.step)?;
            }
            Some(path)
        } else {
            None
        };
        let elapsed = timing.started.elapsed().as_secs_f64().max(1e-9);
        let stats = &self.loader.stats;
        Ok(TrainSummary {
            run_dir: self.dir.path().to_owned(),
            rank: self.rank,
            steps: self.step,
            final_checkpoint,
            interrupted,
            losses,
            samples_per_sec: ((self.step - timing.step) as usize * self.total_batch) as f64 / elapsed,
            loader_wait_fraction: (stats.wait() - timing.loader_wait).as_secs_f64() / elapsed,
            skipped_clips: stats.skipped.load(Ordering::Relaxed),
            skipped_examples: stats.skipped_names.lock().map(|n| n.iter().take(5).cloned().collect()).unwrap_or_default(),
        })
    }
}

/// The parts one optimiser step touches, without the run around it (folder,
/// loader, schedules, log, checkpoints): `Trainer` steps them on the
/// loader's batches, `egossl bench step` on synthetic ones.
pub struct StepParts {
    pub objective: Box<dyn Objective>,
    pub optimizer: AdamW,
    pub scaler: Option<amp::LossScaler>,
    pub device: tch::Device,
    precision: crate::config::Precision,
    accum_steps: usize,
    /// (per-tensor, global) clipping thresholds; 0 is off.
    clip: (f64, f64),
}

impl StepParts {
    /// The recipe's objective, its networks, AdamW and (fp16 on CUDA) the loss scaler, on `device`.
    pub fn new(recipe: &Recipe, device: tch::Device) -> Result<Self> {
        let objective = recipe.objective.recipe().build(&recipe.model, device)?;
        let optimizer = AdamW::new(objective.trainable(), recipe.optim.betas);
        Ok(Self {
            objective,
            optimizer,
            scaler: recipe.run.precision.scales_loss_on(device).then(amp::LossScaler::default),
            device,
            precision: recipe.run.precision,
            accum_steps: recipe.optim.accum_steps,
            clip: (recipe.optim.clip_grad, recipe.optim.clip_grad_global),
        })
    }

    /// One optimiser step at `ctx` on `accum_steps` micro-batches from `batches`:
    /// losses and backward, the gradient average over `group`, fp16 unscaling,
    /// the objective's hooks, clipping, AdamW. The loss, its terms and the
    /// gradient norm come to the host together, once, before the optimiser
    /// moves anything: a non-finite loss or gradient stops the step there.
    pub fn step(&mut self, batches: &mut dyn Iterator<Item = Result<Batch>>, ctx: StepContext, lr: f64, weight_decay: f64, group: Option<&dist::ProcessGroup>) -> Result<StepOutcome> {
        let started = Instant::now();
        let accum = self.accum_steps as f64;
        self.optimizer.zero_grad();
        let (mut loss, mut terms) = (None::<tch::Tensor>, BTreeMap::<String, tch::Tensor>::new());
        let (mut first_batch, mut items) = (None, 0);
        for _ in 0..self.accum_steps {
            let batch = batches.next().context("loader ended early")??;
            items += batch.clip_index.len();
            let l = amp::autocast(self.precision, self.device, || self.objective.loss(&batch, &ctx))?;
            let loss_scale = self.scaler.as_ref().map_or(1.0, |s| s.scale);
            let mean_part = l.total.detach().to_kind(tch::Kind::Float) / accum;
            (l.total * (loss_scale / accum)).backward();
            loss = Some(loss.map_or_else(|| mean_part.shallow_clone(), |sum| sum + &mean_part));
            for (k, v) in l.terms {
                let part = v / accum;
                let sum = terms.remove(&k).map_or_else(|| part.shallow_clone(), |sum| sum + &part);
                terms.insert(k, sum);
            }
            first_batch.get_or_insert(batch);
        }
        if let Some(g) = group {
            let grads: Vec<tch::Tensor> = self.optimizer.params.iter().map(|p| p.tensor.grad()).filter(|g| g.defined()).collect();
            g.average_gradients(&grads, GRADIENT_BUCKET_BYTES)?;
        }
        // fp16: unscale; a step with overflowed gradients is skipped (the schedules still advance).
        let finite = match &self.scaler {
            Some(s) => s.unscale(&self.optimizer.params.iter().map(|p| p.tensor.grad()).collect::<Vec<_>>()),
            None => true,
        };
        self.objective.before_step(&ctx);
        let grad_norm = self.optimizer.clip_gradients(self.clip.0, self.clip.1);
        let (mut loss, terms, grad_norm) = read_step_scalars(&loss.context("accum_steps is at least 1")?, terms, &grad_norm);
        let step = ctx.step;
        if !terms.values().all(|v| v.is_finite()) || !loss.is_finite() {
            bail!("non-finite loss at step {step}: {terms:?}");
        }
        if self.scaler.is_none() && !grad_norm.is_finite() {
            bail!("non-finite gradients at step {step} (the loss, {loss}, was finite)");
        }
        if let Some(g) = group {
            let mean_loss = tch::Tensor::from_slice(&[loss as f32]);
            g.all_reduce_sum(std::slice::from_ref(&mean_loss))?;
            loss = mean_loss.double_value(&[0]) / g.world_size as f64;
        }
        if finite {
            self.optimizer.step(lr, weight_decay);
        }
        if let Some(s) = self.scaler.as_mut() {
            s.update(finite);
        }
        // The cross-rank reduction objectives use (none in a single process).
        let reduce: &dyn objectives::Reduce = match group {
            Some(g) => g,
            None => &NoReduce,
        };
        self.objective.after_step(&ctx, reduce)?;
        if let Some(g) = group {
            g.broadcast(&batch_norm_buffers(&*self.objective), 0)?;
        }
        Ok(StepOutcome { ctx, loss, terms, grad_norm, lr, weight_decay, seconds: started.elapsed().as_secs_f64(), first_batch, items })
    }
}

thread_local! {
    static STEP_READS: std::cell::Cell<u64> = const { std::cell::Cell::new(0) };
}

/// Transfers `read_step_scalars` has made on this thread, the training
/// step's one read of device values (tests check a step makes exactly one).
pub fn step_reads() -> u64 {
    STEP_READS.with(|c| c.get())
}

/// The step's loss, terms and gradient norm in one device-to-host transfer.
fn read_step_scalars(loss: &tch::Tensor, terms: BTreeMap<String, tch::Tensor>, grad_norm: &tch::Tensor) -> (f64, BTreeMap<String, f64>, f64) {
    let device = loss.device();
    let mut parts: Vec<tch::Tensor> = vec![loss.to_kind(tch::Kind::Double).reshape([1])];
    parts.extend(terms.values().map(|t| t.to_kind(tch::Kind::Double).reshape([1])));
    parts.push(grad_norm.to_device(device).to_kind(tch::Kind::Double).reshape([1]));
    STEP_READS.with(|c| c.set(c.get() + 1));
    let values = Vec::<f64>::try_from(tch::Tensor::cat(&parts, 0).to_device(tch::Device::Cpu)).expect("f64 values");
    let named = terms.into_keys().zip(values[1..values.len() - 1].iter().copied()).collect();
    (values[0], named, values[values.len() - 1])
}

/// Gradients are all-reduced in buckets of about this size (as DDP's 25 MB).
const GRADIENT_BUCKET_BYTES: usize = 25 << 20;

/// BatchNorm running statistics, which ranks would otherwise drift apart in;
/// rank 0's are broadcast after every step (as DDP broadcasts buffers).
fn batch_norm_buffers(objective: &dyn Objective) -> Vec<tch::Tensor> {
    checkpoint::store_tensors(&objective.stores())
        .into_iter()
        .filter(|(name, _)| name.ends_with(".running_mean") || name.ends_with(".running_var"))
        .map(|(_, t)| t)
        .collect()
}

/// The first item's crops of a batch, side by side, as one TensorBoard image.
fn log_crops(log: &mut log::RunLog, step: u64, batch: &crate::data::loader::Batch) -> Result<()> {
    let mut tiles = Vec::new();
    for view in &batch.views {
        let v = view.get(0).get(0).to_kind(tch::Kind::Float).contiguous();
        let size = v.size()[1] as u32;
        let data: Vec<f32> = Vec::<f32>::try_from(v.flatten(0, -1))?;
        tiles.push(denormalise(&data, size));
    }
    let h = tiles.iter().map(|t| t.height()).max().unwrap_or(1);
    let w: u32 = tiles.iter().map(|t| t.width()).sum();
    let mut sheet = image::RgbImage::new(w, h);
    let mut x = 0;
    for t in &tiles {
        image::imageops::replace(&mut sheet, t, x as i64, 0);
        x += t.width();
    }
    log.image(step, "input/crops", &sheet)
}

/// Reads a run's JSONL log: (step, values) per line.
pub fn read_log(run_dir: &Path) -> Result<Vec<(u64, BTreeMap<String, f64>)>> {
    let text = std::fs::read_to_string(RunDir::new(run_dir).log())?;
    text.lines()
        .map(|l| {
            let mut m: BTreeMap<String, f64> = serde_json::from_str(l)?;
            let step = m.remove("step").unwrap_or(0.0) as u64;
            Ok((step, m))
        })
        .collect()
}

/// `egossl train`: trains and prints what the run did and where its files are.
pub fn train_and_report(recipe: &Recipe, opts: TrainOptions) -> Result<TrainSummary> {
    let s = train(recipe, &opts)?;
    if s.rank != 0 {
        return Ok(s);
    }
    let state = if s.interrupted { "interrupted" } else { "finished" };
    println!("training {state} at step {} ({:.1} samples/s, loader wait {:.0}% of wall time)", s.steps, s.samples_per_sec, 100.0 * s.loader_wait_fraction);
    if s.skipped_clips > 0 {
        println!("skipped {} clips that failed to decode, e.g.:\n{}", s.skipped_clips, s.skipped_examples.iter().map(|l| format!("  {l}")).collect::<Vec<_>>().join("\n"));
    }
    if let Some(c) = &s.final_checkpoint {
        println!("checkpoint: {}", c.display());
    }
    let dir = RunDir::new(&s.run_dir);
    println!("logs: {}; TensorBoard: tensorboard --logdir {}", dir.log().display(), dir.tensorboard().display());
    Ok(s)
}
