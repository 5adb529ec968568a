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

pub mod amp;
pub mod checkpoint;
pub mod dist;
pub mod log;
pub mod optim;
pub mod schedule;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Once;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use indicatif::{ProgressBar, ProgressStyle};

use crate::config::Recipe;
use crate::data::loader::{open_source, Loader, LoaderConfig};
use crate::inspect::denormalise;
use crate::objectives::{self, NoReduce, Objective, StepContext};
use checkpoint::CheckpointMeta;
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

#[derive(Clone, Debug, Default)]
pub struct TrainOptions {
    /// A checkpoint folder or a run folder (its latest checkpoint).
    pub resume: Option<PathBuf>,
    pub progress: bool,
    /// Stop (as if interrupted) after this many steps in this process: for tests of resume.
    pub stop_after: Option<u64>,
    /// Delete the run folder's checkpoints and log first (without it, a folder that holds checkpoints needs `resume`).
    pub overwrite: bool,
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

/// The fp16 loss scaler's state in a checkpoint.
const AMP_SCALER: &str = "amp_loss_scaler";

/// A run folder belongs to one run: starting a run (not resuming) where
/// checkpoints already are is refused, unless `overwrite` deletes them and
/// the log first.
fn claim_run_folder(dir: &Path, ckpt_root: &Path, overwrite: bool) -> Result<()> {
    // Step folders or pointers; a partial `.step-N.tmp` of a run killed before its first save is not a checkpoint.
    let has_checkpoints = std::fs::read_dir(ckpt_root).is_ok_and(|entries| entries.flatten().any(|e| !e.file_name().to_string_lossy().starts_with('.')));
    if !has_checkpoints {
        return Ok(());
    }
    if !overwrite {
        bail!("{} already holds a run's checkpoints: pass --resume {} to continue it, or --overwrite to delete them and start again", dir.display(), dir.display());
    }
    eprintln!("--overwrite: deleting {} and the run's log", ckpt_root.display());
    std::fs::remove_dir_all(ckpt_root).with_context(|| format!("cannot delete {}", ckpt_root.display()))?;
    for file in ["log.jsonl"] {
        let _ = std::fs::remove_file(dir.join(file));
    }
    let _ = std::fs::remove_dir_all(dir.join("tb"));
    Ok(())
}

pub fn run_dir(recipe: &Recipe) -> PathBuf {
    recipe.run.output_dir.join(&recipe.run.name)
}

/// Collective timeout for multi-process runs (EGOSSL_DIST_TIMEOUT_SEC, default 300 s).
fn dist_timeout() -> std::time::Duration {
    let secs = std::env::var("EGOSSL_DIST_TIMEOUT_SEC").ok().and_then(|v| v.parse().ok()).unwrap_or(300);
    std::time::Duration::from_secs(secs)
}

pub fn train(recipe: &Recipe, opts: &TrainOptions) -> Result<TrainSummary> {
    let group = match dist::DistEnv::from_env()? {
        Some(env) => Some(dist::ProcessGroup::init(&env, dist_timeout()).map(|g| (g, env.local_rank))?),
        None => None,
    };
    let (rank, world) = group.as_ref().map(|(g, _)| (g.rank, g.world_size)).unwrap_or((0, 1));
    let is_main = rank == 0;
    let mut device = crate::config::probe_device(&recipe.run.device)?;
    if let (tch::Device::Cuda(_), Some((_, local_rank))) = (device, &group) {
        device = tch::Device::Cuda(*local_rank);
    }
    let group = group.map(|(g, _)| g);
    let reduce: &dyn objectives::Reduce = match &group {
        Some(g) => g,
        None => &NoReduce,
    };
    tch::manual_seed(recipe.run.seed as i64);
    let mut objective = recipe.objective.recipe().build(&recipe.model, device)?;
    let dir = run_dir(recipe);
    let ckpt_root = dir.join("ckpt");
    if is_main && opts.resume.is_none() {
        claim_run_folder(&dir, &ckpt_root, opts.overwrite)?;
    }
    if is_main {
        std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
        crate::util::write_atomic(&dir.join("recipe.toml"), recipe.to_toml().as_bytes())?;
    }

    let source = open_source(&recipe.data.format, &recipe.data.manifest, recipe.data.decode_threads)?;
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
        bail!(
            "{} clips give no full optimiser step at batch_size {} x accum_steps {}",
            loader.source().len(),
            recipe.data.batch_size,
            accum
        );
    }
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
        constant: recipe.optim.schedule == "constant",
    };
    let mut optimizer = AdamW::new(objective.trainable(), recipe.optim.betas);
    let precision = amp::Precision::parse(&recipe.run.precision).context("run.precision")?;
    let mut scaler = precision.scales_loss_on(device).then(amp::LossScaler::default);

    let mut step = 0u64;
    let mut samples_seen = 0u64;
    let mut last_good: Option<PathBuf> = None;
    let mut resumed_loss = f64::NAN;
    if let Some(resume) = &opts.resume {
        if is_main {
            checkpoint::recover(&resume.join("ckpt"))?;
        }
        let ckpt = checkpoint::load(&checkpoint::resolve(resume)?)?;
        checkpoint::restore_stores(&objective.stores(), &ckpt.weights)?;
        optimizer.load_state(&ckpt.state)?;
        objective.load_state(&ckpt.state)?;
        if let (Some(s), Some(t)) = (scaler.as_mut(), ckpt.state.get(AMP_SCALER)) {
            s.restore(t);
        }
        step = ckpt.meta.step;
        samples_seen = ckpt.meta.samples_seen;
        resumed_loss = ckpt.meta.loss;
        eprintln!("resumed from {} at step {step}", ckpt.dir.display());
        last_good = Some(ckpt.dir);
    }
    if let Some(g) = &group {
        // Every rank starts from rank 0's weights and objective state.
        let mut shared: Vec<tch::Tensor> = checkpoint::store_tensors(&objective.stores()).into_iter().map(|(_, t)| t).collect();
        shared.extend(objective.state().into_iter().map(|(_, t)| t));
        g.broadcast(&shared, 0)?;
    }

    install_interrupt_handler();
    let mut log = if is_main { Some(log::RunLog::open_at_step(&dir, step)?) } else { None };
    let bar = if opts.progress && is_main { ProgressBar::new(total_steps) } else { ProgressBar::hidden() };
    bar.set_style(
        ProgressStyle::with_template("train {bar:30} {pos}/{len} steps  {per_sec}  ETA {eta}  {msg}").expect("template"),
    );
    bar.set_position(step);

    let mut losses = Vec::new();
    let started = Instant::now();
    let wait_at_start = loader.stats.wait();
    let steps_at_start = step;
    // A resumed run that had already finished trains nothing and keeps its final checkpoint as it is.
    let already_finished = opts.resume.is_some() && step >= total_steps;
    if already_finished && is_main {
        eprintln!("the run already finished at step {step} of {total_steps}: nothing to train, the final checkpoint is kept as it is");
    }
    let mut last_loss = resumed_loss;
    let mut interrupted = false;
    let save = |objective: &dyn Objective, optimizer: &AdamW, scaler: &Option<amp::LossScaler>, step: u64, loss: f64, samples_seen: u64| -> Result<PathBuf> {
        let meta = CheckpointMeta {
            step,
            loss,
            samples_seen,
            objective: objective.name().to_owned(),
            run_name: recipe.run.name.clone(),
            files: Default::default(),
        };
        let mut state = optimizer.state();
        state.extend(objective.state());
        state.extend(scaler.as_ref().map(|s| (AMP_SCALER.to_owned(), s.state())));
        let path = checkpoint::save(&ckpt_root, &meta, checkpoint::store_tensors(&objective.stores()), state)?;
        checkpoint::prune(&ckpt_root, recipe.checkpoint.keep_last)?;
        Ok(path)
    };

    'epochs: while step < total_steps {
        let epoch = step / steps_per_epoch;
        let start_micro = ((step % steps_per_epoch) as usize) * accum;
        let mut batches = loader.epoch(epoch, start_micro);
        while step < total_steps && step / steps_per_epoch == epoch {
            let ctx = StepContext { step, total_steps, steps_per_epoch };
            tch::manual_seed(step_seed(recipe.run.seed, step));
            let (lr, wd) = (schedules.lr_at(step), schedules.weight_decay_at(step));
            let step_start = Instant::now();
            optimizer.zero_grad();
            let mut terms: BTreeMap<String, f64> = BTreeMap::new();
            let mut loss = 0.0;
            let mut first_batch = None;
            for _ in 0..accum {
                let batch = batches.next().context("loader ended early")??;
                samples_seen += (batch.clip_index.len() * world) as u64;
                let l = amp::autocast(precision, device, || objective.loss(&batch, &ctx))?;
                let total = l.total.double_value(&[]);
                if !l.terms.values().all(|v| v.is_finite()) || !total.is_finite() {
                    bail!(
                        "non-finite loss at step {step}: {:?}; last good checkpoint: {}",
                        l.terms,
                        last_good.as_ref().map(|p| p.display().to_string()).unwrap_or_else(|| "none".into())
                    );
                }
                let loss_scale = scaler.as_ref().map_or(1.0, |s| s.scale);
                (l.total * (loss_scale / accum as f64)).backward();
                loss += total / accum as f64;
                for (k, v) in l.terms {
                    *terms.entry(k).or_default() += v / accum as f64;
                }
                first_batch.get_or_insert(batch);
            }
            if let Some(g) = &group {
                let grads: Vec<tch::Tensor> = optimizer.params.iter().map(|p| p.tensor.grad()).filter(|g| g.defined()).collect();
                g.average_gradients(&grads, GRADIENT_BUCKET_BYTES)?;
                let mean_loss = tch::Tensor::from_slice(&[loss as f32]);
                g.all_reduce_sum(std::slice::from_ref(&mean_loss))?;
                loss = mean_loss.double_value(&[0]) / world as f64;
            }
            // fp16: unscale; a step with overflowed gradients is skipped (the schedules still advance).
            let finite = match &scaler {
                Some(s) => s.unscale(&optimizer.params.iter().map(|p| p.tensor.grad()).collect::<Vec<_>>()),
                None => true,
            };
            objective.before_step(&ctx);
            let grad_norm = optimizer.grad_norm();
            if scaler.is_none() && !grad_norm.is_finite() {
                bail!(
                    "non-finite gradients at step {step} (the loss, {loss}, was finite); last good checkpoint: {}",
                    last_good.as_ref().map(|p| p.display().to_string()).unwrap_or_else(|| "none".into())
                );
            }
            if recipe.optim.clip_grad > 0.0 {
                optimizer.clip_per_tensor(recipe.optim.clip_grad);
            }
            if recipe.optim.clip_grad_global > 0.0 {
                optimizer.clip_global(recipe.optim.clip_grad_global);
            }
            if finite {
                optimizer.step(lr, wd);
            }
            if let Some(s) = scaler.as_mut() {
                s.update(finite);
            }
            objective.after_step(&ctx, reduce)?;
            if let Some(g) = &group {
                g.broadcast(&batch_norm_buffers(&*objective), 0)?;
            }
            step += 1;
            last_loss = loss;
            losses.push((step, loss));
            bar.set_position(step);
            bar.set_message(format!("loss {loss:.4}"));

            if let (Some(log), true) = (log.as_mut(), step % recipe.log.every_steps == 0 || step == total_steps) {
                let elapsed = started.elapsed().as_secs_f64().max(1e-9);
                let mut values = terms.clone();
                values.insert("loss".into(), loss);
                values.insert("lr".into(), lr);
                values.insert("weight_decay".into(), wd);
                values.insert("grad_norm".into(), grad_norm);
                values.insert("step_seconds".into(), step_start.elapsed().as_secs_f64());
                values.insert("samples_per_sec".into(), ((step - steps_at_start) as usize * total_batch) as f64 / elapsed);
                values.insert("loader_wait_fraction".into(), (loader.stats.wait() - wait_at_start).as_secs_f64() / elapsed);
                values.extend(objective.scalars(&ctx));
                log.scalars(step, &values)?;
            }
            if recipe.log.images_every_steps > 0 && (step == 1 || step % recipe.log.images_every_steps == 0) {
                if let (Some(log), Some(batch)) = (log.as_mut(), &first_batch) {
                    log_crops(log, step, batch)?;
                }
            }
            if is_main && step % recipe.checkpoint.every_steps == 0 && step < total_steps {
                last_good = Some(save(&*objective, &optimizer, &scaler, step, loss, samples_seen)?);
            }
            let mut stop = INTERRUPTED.load(Ordering::SeqCst) || opts.stop_after.is_some_and(|n| step - steps_at_start >= n);
            if let Some(g) = &group {
                stop = g.any(stop)?;
            }
            if stop {
                interrupted = true;
                break 'epochs;
            }
        }
    }
    bar.finish_and_clear();
    let final_checkpoint = if already_finished {
        last_good.clone()
    } else if is_main && (interrupted || step == total_steps) {
        let path = save(&*objective, &optimizer, &scaler, step, last_loss, samples_seen)?;
        if !interrupted {
            let name = path.file_name().expect("named").to_string_lossy().to_string();
            checkpoint::set_pointer(&ckpt_root, "final", &name, step)?;
        }
        Some(path)
    } else {
        None
    };
    let elapsed = started.elapsed().as_secs_f64().max(1e-9);
    Ok(TrainSummary {
        run_dir: dir,
        rank,
        steps: step,
        final_checkpoint,
        interrupted,
        losses,
        samples_per_sec: ((step - steps_at_start) as usize * total_batch) as f64 / elapsed,
        loader_wait_fraction: (loader.stats.wait() - wait_at_start).as_secs_f64() / elapsed,
        skipped_clips: loader.stats.skipped.load(Ordering::Relaxed),
        skipped_examples: loader.stats.skipped_names.lock().map(|n| n.iter().take(5).cloned().collect()).unwrap_or_default(),
    })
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
    let text = std::fs::read_to_string(run_dir.join("log.jsonl"))?;
    text.lines()
        .map(|l| {
            let mut m: BTreeMap<String, f64> = serde_json::from_str(l)?;
            let step = m.remove("step").unwrap_or(0.0) as u64;
            Ok((step, m))
        })
        .collect()
}
