//! Closed-loop evaluation spread over worker threads. Each worker owns
//! `lanes` environments (MjData + EGL renderer, created on that thread) and
//! its own copy of the encoder and policy, and steps its environments in
//! lock-step: every step renders each live lane, then runs one batched
//! encoder + policy forward for all of them. Mesa's llvmpipe runs a
//! context's work on the calling thread, so one renderer cannot use the
//! machine; one worker per core can.
//!
//! The encoder forward always has `lanes` rows: lanes without an episode
//! are padded with a copy of a live row. Matrix kernels pick their algorithm
//! by shape (a single row goes to gemv, several to gemm, which round
//! differently), so a fixed shape keeps the features from depending on how
//! many other episodes share the step. A gemm's rounding also depends on a
//! row's position in the batch (measured: the same input row gives other
//! bits at another row), so the policy, which turns features into actions,
//! runs one row at a time (it is a small MLP): for `state`, `blind` and
//! `pixels`, whose features are computed per row, a result depends on its
//! task alone, not on the worker, lane or neighbours that ran it (tested).
//! An encoder's batched features can still differ by lane at rounding
//! level (~1e-7); episodes are handed out one at a time as lanes free up and
//! put back in task order.

use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{mpsc, Arc};

use anyhow::{anyhow, Result};
use tch::Tensor;

use super::bc::{rows, Policy, Representation};
use super::demos::Episode;
use super::kitchen::{Kitchen, TaskState, View};
use super::kitchen::shifts;
use super::shifts::Shift;
use super::kitchen::task::Task;

/// Closed-loop env steps taken, and wall nanoseconds of the evaluations that took them (all workers), process-wide.
pub static ROLLOUT_STEPS: AtomicU64 = AtomicU64::new(0);
pub static ROLLOUT_NANOS: AtomicU64 = AtomicU64::new(0);

/// The parts of a closed-loop step, in the order `Budget` reports them.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Part {
    /// MuJoCo's substeps and the success bookkeeping of `Kitchen::step`.
    Physics,
    /// Rendering the episode's view and reading its pixels back.
    Render,
    /// Eval preprocessing of the frames (resize, crop, normalise) into the encoder's batch.
    Preprocess,
    /// The representation's features: the encoder's batched forward, or a control's.
    Encoder,
    /// The policy's forward, row by row.
    Policy,
}

impl Part {
    pub const ALL: [Part; 5] = [Part::Physics, Part::Render, Part::Preprocess, Part::Encoder, Part::Policy];

    pub fn name(self) -> &'static str {
        match self {
            Part::Physics => "physics",
            Part::Render => "render",
            Part::Preprocess => "preprocess",
            Part::Encoder => "encoder forward",
            Part::Policy => "policy",
        }
    }
}

/// A pool's worker-thread nanoseconds in each `Part`, and in its worker loops in all (the rest is bookkeeping: episode starts, shifts, copies), and the env steps its episodes took.
#[derive(Default)]
struct Timers {
    parts: [AtomicU64; 5],
    work: AtomicU64,
    env_steps: AtomicU64,
}

thread_local! {
    /// The timers of the pool this worker thread belongs to.
    static TIMERS: std::cell::RefCell<Option<Arc<Timers>>> = const { std::cell::RefCell::new(None) };
}

/// Times `f` as `part` of the closed loop, on this worker's pool's timers.
fn timed<T>(part: Part, f: impl FnOnce() -> T) -> T {
    let t = std::time::Instant::now();
    let out = f();
    TIMERS.with(|timers| timers.borrow().as_ref().map(|timers| timers.parts[part as usize].fetch_add(t.elapsed().as_nanos() as u64, Ordering::Relaxed)));
    out
}

/// Where a pool's worker time went, over all its runs so far.
#[derive(Clone, Debug, PartialEq)]
pub struct Budget {
    /// Worker-thread seconds per part, in `Part::ALL` order.
    pub parts: [f64; 5],
    /// Worker-thread seconds inside the worker loops.
    pub work: f64,
    /// Closed-loop env steps of the finished episodes.
    pub env_steps: u64,
}

impl Budget {
    fn of(timers: &Timers) -> Self {
        Budget {
            parts: std::array::from_fn(|i| timers.parts[i].load(Ordering::Relaxed) as f64 * 1e-9),
            work: timers.work.load(Ordering::Relaxed) as f64 * 1e-9,
            env_steps: timers.env_steps.load(Ordering::Relaxed),
        }
    }

    /// What was spent since `earlier`, a budget of the same pool.
    pub fn since(&self, earlier: &Budget) -> Budget {
        Budget { parts: std::array::from_fn(|i| self.parts[i] - earlier.parts[i]), work: self.work - earlier.work, env_steps: self.env_steps - earlier.env_steps }
    }

    /// The worker time outside the named parts.
    pub fn bookkeeping(&self) -> f64 {
        (self.work - self.parts.iter().sum::<f64>()).max(0.0)
    }
}

/// Environments each worker steps in lock-step (the rows of every forward).
pub const DEFAULT_LANES: usize = 4;

/// One episode to run: the task, the scene shift, the rendered view, the start.
#[derive(Clone, Copy, Debug)]
pub struct Rollout {
    pub task: Task,
    pub shift: Shift,
    pub view: View,
    /// The episode's placement seed.
    pub seed: u64,
}

struct Batch {
    rep: Representation,
    policy: Policy,
    tasks: Arc<Vec<Rollout>>,
    next: Arc<AtomicUsize>,
    horizon: usize,
    results: mpsc::Sender<(usize, Result<Episode>)>,
}

/// Worker threads, each owning its lanes' Kitchens; lives inside a `std::thread::scope`.
pub struct RolloutPool {
    workers: Vec<mpsc::Sender<Batch>>,
    timers: Arc<Timers>,
}

/// Workers to use: `EGOSSL_ROLLOUT_WORKERS`, else the cores SLURM gave the
/// task (`SLURM_CPUS_PER_TASK`), else the cores this process may run on.
pub fn default_workers() -> Result<usize> {
    workers_from(|k| std::env::var(k).ok())
}

/// `default_workers` reading the environment through `var`; a value that is not a count is an error naming its variable.
pub fn workers_from(var: impl Fn(&str) -> Option<String>) -> Result<usize> {
    let count = |k: &str| crate::util::env_number_from(k, &var).map(|n| n.map(|n| n as usize));
    Ok(match count("EGOSSL_ROLLOUT_WORKERS")? {
        Some(n) => n,
        None => count("SLURM_CPUS_PER_TASK")?.unwrap_or_else(|| std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)),
    })
}

/// One environment of a worker, with the episode it is running.
struct Lane {
    env: Kitchen,
    baseline: shifts::Baseline,
    /// The rollout's index and its furthest progress so far, while an episode runs.
    episode: Option<(usize, f64)>,
}

impl RolloutPool {
    /// Starts `workers` threads in `scope`, each creating `lanes` Kitchens at `image_size`.
    /// Each worker runs torch on its own thread only: the workers already fill the cores.
    pub fn start<'scope>(scope: &'scope std::thread::Scope<'scope, '_>, workers: usize, lanes: usize, image_size: usize) -> Result<Self> {
        let mut senders = Vec::new();
        let timers = Arc::new(Timers::default());
        let main_threads = tch::get_num_threads();
        let (ready_tx, ready_rx) = mpsc::channel::<Result<()>>();
        for _ in 0..workers.max(1) {
            let (tx, rx) = mpsc::channel::<Batch>();
            let ready = ready_tx.clone();
            let pool_timers = timers.clone();
            scope.spawn(move || {
                tch::set_num_threads(1);
                TIMERS.with(|t| *t.borrow_mut() = Some(pool_timers.clone()));
                let lanes = (0..lanes.max(1))
                    .map(|_| {
                        let env = Kitchen::new(image_size)?;
                        Ok(Lane { baseline: shifts::Baseline::of(&env), env, episode: None })
                    })
                    .collect::<Result<Vec<_>>>();
                let mut lanes = match lanes {
                    Ok(lanes) => lanes,
                    Err(e) => return ready.send(Err(e)).unwrap_or(()),
                };
                let _ = ready.send(Ok(()));
                for batch in rx {
                    let started = std::time::Instant::now();
                    let worked = work(&mut lanes, &batch);
                    pool_timers.work.fetch_add(started.elapsed().as_nanos() as u64, Ordering::Relaxed);
                    if let Err(e) = worked {
                        lanes.iter_mut().for_each(|l| l.episode = None);
                        let _ = batch.results.send((usize::MAX, Err(e)));
                    }
                }
            });
            senders.push(tx);
        }
        drop(ready_tx);
        for _ in 0..senders.len() {
            ready_rx.recv().map_err(|_| anyhow!("a rollout worker died while starting"))??;
        }
        // torch's thread count is also a process-wide setting: give the calling thread (BC training) its own back.
        tch::set_num_threads(main_threads);
        Ok(Self { workers: senders, timers })
    }

    /// Where this pool's worker time went so far (every part is timed inside its worker's loop, so the parts add up to at most `work` once a run has returned).
    pub fn budget(&self) -> Budget {
        Budget::of(&self.timers)
    }

    /// The worker threads.
    pub fn workers(&self) -> usize {
        self.workers.len()
    }

    /// The episode of each task, in task order.
    pub fn run(&self, rep: &Representation, policy: &Policy, tasks: Vec<Rollout>, horizon: usize) -> Result<Vec<Episode>> {
        let started = std::time::Instant::now();
        let n = tasks.len();
        let tasks = Arc::new(tasks);
        let next = Arc::new(AtomicUsize::new(0));
        let (tx, rx) = mpsc::channel();
        for worker in &self.workers {
            let batch = Batch { rep: rep.try_clone()?, policy: policy.try_clone()?, tasks: tasks.clone(), next: next.clone(), horizon, results: tx.clone() };
            worker.send(batch).map_err(|_| anyhow!("a rollout worker has stopped"))?;
        }
        drop(tx);
        let mut done: Vec<Option<Episode>> = vec![None; n];
        for (i, result) in rx {
            let episode = result?;
            done[i] = Some(episode);
        }
        ROLLOUT_NANOS.fetch_add(started.elapsed().as_nanos() as u64, Ordering::Relaxed);
        done.into_iter().map(|d| d.ok_or_else(|| anyhow!("a rollout worker stopped mid-batch"))).collect()
    }
}

/// Starts the next task on `lane`, if any is left.
fn start_episode(lane: &mut Lane, batch: &Batch) -> Result<()> {
    let i = batch.next.fetch_add(1, Ordering::SeqCst);
    let Some(task) = batch.tasks.get(i) else { return Ok(()) };
    if lane.env.task != task.task {
        lane.env.set_task(task.task)?;
    }
    shifts::apply(&mut lane.env, &lane.baseline, task.shift)?;
    let placement = lane.env.placement(task.seed)?;
    lane.env.reset(&placement);
    lane.episode = Some((i, lane.env.progress()));
    Ok(())
}

/// Steps this worker's lanes in lock-step until no task is left.
fn work(lanes: &mut [Lane], batch: &Batch) -> Result<()> {
    loop {
        for lane in lanes.iter_mut().filter(|l| l.episode.is_none()) {
            start_episode(lane, batch)?;
        }
        let live: Vec<usize> = (0..lanes.len()).filter(|&l| lanes[l].episode.is_some()).collect();
        if live.is_empty() {
            return Ok(());
        }
        let actions = act(lanes, &live, batch)?;
        for (&l, action) in live.iter().zip(actions) {
            let lane = &mut lanes[l];
            timed(Part::Physics, || lane.env.step(&action));
            let (i, max_progress) = lane.episode.as_mut().expect("a live lane");
            *max_progress = max_progress.max(lane.env.progress());
            if lane.env.success() || lane.env.steps >= batch.horizon {
                ROLLOUT_STEPS.fetch_add(lane.env.steps as u64, Ordering::Relaxed);
                TIMERS.with(|timers| timers.borrow().as_ref().map(|timers| timers.env_steps.fetch_add(lane.env.steps as u64, Ordering::Relaxed)));
                let episode = super::kitchen::expert::outcome(&lane.env, *max_progress);
                if batch.results.send((*i, Ok(episode))).is_err() {
                    return Ok(());
                }
                lane.episode = None;
            }
        }
    }
}

/// The policy's action for each live lane: features from one forward of `lanes.len()` rows (padded with the first live lane), then the policy row by row.
fn act(lanes: &mut [Lane], live: &[usize], batch: &Batch) -> Result<Vec<Vec<f64>>> {
    let padded: Vec<usize> = (0..lanes.len()).map(|r| live.get(r).copied().unwrap_or(live[0])).collect();
    let mut frames = Vec::new();
    if batch.rep.needs_frames() {
        let mut rendered = std::collections::BTreeMap::new();
        for &l in live {
            let task = batch.tasks[lanes[l].episode.expect("a live lane").0];
            let env = &mut lanes[l].env;
            rendered.insert(l, timed(Part::Render, || env.render(task.view))?);
        }
        frames = padded.iter().map(|l| rendered[l].clone()).collect();
    }
    let states: Vec<TaskState> = padded.iter().map(|&l| lanes[l].env.task_state()).collect();
    let proprio: Vec<[f64; 9]> = padded.iter().map(|&l| lanes[l].env.proprio()).collect();
    let features = match &batch.rep {
        Representation::Encoder(encoder) => {
            let images = timed(Part::Preprocess, || encoder.preprocess(&frames));
            timed(Part::Encoder, || encoder.embed_preprocessed(&images))
        }
        control => timed(Part::Encoder, || control.features(&frames, &states)),
    };
    let x = Tensor::cat(&[features, rows(&proprio)], 1);
    // One row at a time: a gemm's rounding depends on a row's position in the batch, not only on the
    // batch's shape, so a batched policy forward would make a task's actions depend on its lane.
    let actions = timed(Part::Policy, || tch::no_grad(|| Tensor::cat(&(0..live.len() as i64).map(|r| batch.policy.forward(&x.narrow(0, r, 1), false)).collect::<Vec<_>>(), 0)).to_kind(tch::Kind::Double));
    Ok(Vec::<Vec<f64>>::try_from(actions)?)
}

/// Prints the closed-loop env steps/s of every rollout so far in this process.
pub fn print_rate() {
    let (steps, nanos) = (ROLLOUT_STEPS.load(std::sync::atomic::Ordering::Relaxed), ROLLOUT_NANOS.load(std::sync::atomic::Ordering::Relaxed));
    if steps > 0 {
        println!("closed-loop rollouts: {steps} env steps at {:.1} steps/s (render + encoder + policy + physics)", steps as f64 / (nanos as f64 * 1e-9));
    }
}

/// What `stress` ran.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct StressCount {
    /// Rollout pools started and dropped (each with fresh renderers on fresh threads).
    pub rounds: usize,
    pub episodes: usize,
    pub env_steps: usize,
    /// Frames the calling thread rendered between pools (as the privileged control and the demos do).
    pub main_thread_frames: usize,
}

/// The rendering path as an eval grid uses it, over and over: each round the
/// calling thread renders an expert episode on a Kitchen it then drops (the
/// privileged control's and the demos' renders), then a fresh pool of
/// `workers` x `lanes` renderers, each made on its worker's thread, runs
/// `episodes_per_round` closed-loop `pixels` episodes under every shift in
/// turn and is dropped. Stops after `episodes` episodes; `round_done` hears
/// the count after each round (progress lines). A renderer bug that needs
/// contexts made and dropped between cells, several per thread, or several
/// threads at once shows here as a crash.
pub fn stress(episodes: usize, episodes_per_round: usize, workers: usize, lanes: usize, image_size: usize, mut round_done: impl FnMut(&StressCount)) -> Result<StressCount> {
    use super::bc::Control;
    let rep = Representation::Control(Control::Pixels);
    let mut count = StressCount::default();
    let mut policy_width = None;
    while count.episodes < episodes {
        let mut env = Kitchen::new(image_size)?;
        let placement = env.placement(count.rounds as u64)?;
        let demo = super::kitchen::expert::run_expert(&mut env, &placement, super::kitchen::HORIZON, |env, _| env.render(View::Left).map(|_| ()))?;
        count.main_thread_frames += demo.steps;
        let width = *policy_width.get_or_insert_with(|| rep.features(&[env.render(View::Left).expect("rendered above")], &[env.task_state()]).size()[1] + 9);
        drop(env);
        let policy = Policy::new(width, count.rounds as u64);
        let n = episodes_per_round.min(episodes - count.episodes).max(1);
        let tasks: Vec<Rollout> = (0..n)
            .map(|e| {
                let k = count.episodes + e;
                Rollout { task: Task::SdoorOpen, shift: Shift::ALL[k % Shift::ALL.len()], view: View::ALL[k % View::ALL.len()], seed: 70_000 + k as u64 }
            })
            .collect();
        let done = std::thread::scope(|scope| -> Result<Vec<Episode>> {
            let pool = RolloutPool::start(scope, workers, lanes, image_size)?;
            pool.run(&rep, &policy, tasks, super::kitchen::HORIZON)
        })?;
        count.rounds += 1;
        count.episodes += done.len();
        count.env_steps += done.iter().map(|e| e.steps).sum::<usize>();
        round_done(&count);
    }
    Ok(count)
}
