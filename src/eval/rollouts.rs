//! Closed-loop evaluation spread over worker threads, each with its own
//! environment (MjData + EGL renderer, created on that thread) and its own
//! copy of the encoder and policy: Mesa's llvmpipe runs the vertex work of
//! one context on the calling thread, so one renderer cannot use the
//! machine; several can. Episodes are handed out one at a time and their
//! results put back in episode order, so a result does not depend on which
//! worker ran it.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{mpsc, Arc};

use anyhow::{anyhow, Result};

use super::bc::{rollout, Policy, Representation};
use super::expert::Episode;
use super::kitchen::{Kitchen, View};
use super::shifts::{self, Shift};

/// One episode to run: the scene shift, the rendered view, the start.
#[derive(Clone, Copy, Debug)]
pub struct Task {
    pub shift: Shift,
    pub view: View,
    /// The episode's placement seed.
    pub seed: u64,
}

struct Batch {
    rep: Representation,
    policy: Policy,
    tasks: Arc<Vec<Task>>,
    next: Arc<AtomicUsize>,
    horizon: usize,
    results: mpsc::Sender<(usize, Result<Episode>)>,
}

/// Worker threads, each owning a Kitchen; lives inside a `std::thread::scope`.
pub struct RolloutPool {
    workers: Vec<mpsc::Sender<Batch>>,
}

/// Workers to use: `EGOSSL_ROLLOUT_WORKERS`, else the machine's cores.
pub fn default_workers() -> usize {
    std::env::var("EGOSSL_ROLLOUT_WORKERS").ok().and_then(|v| v.parse().ok()).filter(|n| *n > 0).unwrap_or_else(|| std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1))
}

impl RolloutPool {
    /// Starts `workers` threads in `scope`, each creating its Kitchen at `image_size`.
    pub fn start<'scope>(scope: &'scope std::thread::Scope<'scope, '_>, workers: usize, image_size: usize) -> Result<Self> {
        let mut senders = Vec::new();
        let (ready_tx, ready_rx) = mpsc::channel::<Result<()>>();
        for _ in 0..workers.max(1) {
            let (tx, rx) = mpsc::channel::<Batch>();
            let ready = ready_tx.clone();
            scope.spawn(move || {
                let mut env = match Kitchen::new(image_size) {
                    Ok(env) => env,
                    Err(e) => return ready.send(Err(e)).unwrap_or(()),
                };
                let baseline = shifts::Baseline::of(&env);
                let _ = ready.send(Ok(()));
                for batch in rx {
                    work(&mut env, &baseline, batch);
                }
            });
            senders.push(tx);
        }
        drop(ready_tx);
        for _ in 0..senders.len() {
            ready_rx.recv().map_err(|_| anyhow!("a rollout worker died while starting"))??;
        }
        Ok(Self { workers: senders })
    }

    /// The episode of each task, in task order.
    pub fn run(&self, rep: &Representation, policy: &Policy, tasks: Vec<Task>, horizon: usize) -> Result<Vec<Episode>> {
        let started = std::time::Instant::now();
        let n = tasks.len();
        let tasks = Arc::new(tasks);
        let next = Arc::new(AtomicUsize::new(0));
        let (tx, rx) = mpsc::channel();
        for worker in self.workers.iter().take(n.max(1)) {
            let batch = Batch { rep: rep.try_clone()?, policy: policy.try_clone()?, tasks: tasks.clone(), next: next.clone(), horizon, results: tx.clone() };
            worker.send(batch).map_err(|_| anyhow!("a rollout worker has stopped"))?;
        }
        drop(tx);
        let mut done: Vec<Option<Episode>> = vec![None; n];
        for (i, result) in rx {
            done[i] = Some(result?);
        }
        super::bc::ROLLOUT_NANOS.fetch_add(started.elapsed().as_nanos() as u64, Ordering::Relaxed);
        done.into_iter().map(|d| d.ok_or_else(|| anyhow!("a rollout worker stopped mid-batch"))).collect()
    }
}

fn work(env: &mut Kitchen, baseline: &shifts::Baseline, batch: Batch) {
    loop {
        let i = batch.next.fetch_add(1, Ordering::SeqCst);
        let Some(task) = batch.tasks.get(i) else { return };
        let result = shifts::apply(env, baseline, task.shift).and_then(|_| rollout(env, &batch.rep, &batch.policy, task.view, task.seed, batch.horizon));
        if batch.results.send((i, result)).is_err() {
            return;
        }
    }
}
