//! What an eval grid costs, known before launch (`egossl study --plan`): the
//! cells it holds, the closed-loop env steps and BC steps they imply, and the
//! time they take on this machine, from a short calibration of each kind of
//! representation in the grid (one recorded demo, a few batched rollout
//! steps, a few hundred BC steps).
//!
//! Env step counts are upper bounds: an episode stops at its success, so a
//! policy that succeeds early runs fewer. Times use the rates measured here:
//! rollouts (physics, rendering, the encoder's batched forward and the
//! policy), the encoder embedding demo frames, and BC optimiser steps.

use std::time::Instant;

use anyhow::Result;

use super::bc::{training_rows, Control, Inputs, Policy, Representation};
use super::kitchen::{Kitchen, View};
use super::protocol::{start_seed, Protocol, Purpose};
use super::rollouts::{Rollout, RolloutPool};
use super::shifts::Shift;
use super::workers::duration;
use crate::models::ModelConfig;

/// What one representation of a plan row is, for calibrating its cost.
#[derive(Clone, Debug)]
pub enum PlanRep {
    Encoder(ModelConfig),
    Control(Control),
}

impl PlanRep {
    pub fn label(&self) -> String {
        match self {
            PlanRep::Encoder(m) if m.arch.is_vit() => format!("{}/{} at {} px", m.arch, m.patch_size, m.img_size),
            PlanRep::Encoder(m) => format!("{} at {} px", m.arch, m.img_size),
            PlanRep::Control(c) => format!("control {}", c.name()),
        }
    }
}

/// One row of the study, as the plan counts it.
pub struct PlanRow {
    pub name: String,
    /// Representations the row evaluates on every task (pretraining runs x (1 + head-masked variants)).
    pub representations: usize,
    pub what: String,
    /// None: the row is skipped (`what` says why).
    pub rep: Option<PlanRep>,
}

/// The work of one cell of `p` trained on `view`, at most.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CellWork {
    pub validation_episodes: usize,
    pub test_episodes: usize,
    /// Closed-loop env steps, at most (every episode to the horizon).
    pub env_steps: usize,
    /// Demo frames the representation embeds (train + held-out demos, at most the horizon each).
    pub frames: usize,
    pub bc_steps: usize,
}

impl CellWork {
    pub fn of(p: &Protocol, view: View) -> Self {
        let rounds = p.bc_steps / p.eval_every + usize::from(p.bc_steps % p.eval_every != 0);
        let validation_episodes = rounds * p.val_episodes;
        let test_episodes = super::protocol::test_episodes(p, view);
        let max_demos = p.demo_counts.iter().copied().max().unwrap_or(0);
        Self { validation_episodes, test_episodes, env_steps: (validation_episodes + test_episodes) * p.horizon, frames: (max_demos + p.val_demos) * p.horizon, bc_steps: p.bc_steps }
    }
}

/// Rates measured for one kind of representation.
#[derive(Clone, Copy, Debug)]
struct Rates {
    rollout_steps_per_s: f64,
    frames_per_s: f64,
    bc_steps_per_s: f64,
}

impl Rates {
    fn cell_seconds(&self, w: &CellWork) -> f64 {
        w.env_steps as f64 / self.rollout_steps_per_s + w.frames as f64 / self.frames_per_s + w.bc_steps as f64 / self.bc_steps_per_s
    }
}

/// Rollout steps each calibration episode runs.
const CALIBRATION_STEPS: usize = 8;
/// BC steps timed per representation.
const CALIBRATION_BC_STEPS: usize = 200;

fn calibrate(rep: &PlanRep, pool: &RolloutPool, demo: &super::demos::Demo, p: &Protocol, device: tch::Device) -> Result<Rates> {
    let rep = match rep {
        PlanRep::Encoder(model) => Representation::Encoder(crate::encoder::Encoder::random(model, device, crate::encoder::Pooling::Cls, 0)?),
        PlanRep::Control(c) => Representation::Control(*c),
    };
    let view = p.views[0];
    let t = Instant::now();
    let (x, y) = training_rows(&rep, std::slice::from_ref(demo), view);
    let frames_per_s = x.size()[0] as f64 / t.elapsed().as_secs_f64().max(1e-6);
    let policy = Policy::new(x.size()[1], 0);
    let t = Instant::now();
    policy.fit(&Inputs::Frozen(x), &y, CALIBRATION_BC_STEPS, p.batch_size, p.lr, 0, |_, _, _| Ok(()))?;
    let bc_steps_per_s = CALIBRATION_BC_STEPS as f64 / t.elapsed().as_secs_f64().max(1e-6);
    let rollouts: Vec<Rollout> = (0..(pool.workers() * p.rollout_lanes) as u64).map(|e| Rollout { task: p.tasks[0], shift: Shift::None, view, seed: start_seed(Purpose::Test, 0, e) }).collect();
    let t = Instant::now();
    let steps: usize = pool.run(&rep, &policy, rollouts, CALIBRATION_STEPS)?.iter().map(|e| e.steps).sum();
    let rollout_steps_per_s = steps as f64 / t.elapsed().as_secs_f64().max(1e-6);
    Ok(Rates { rollout_steps_per_s, frames_per_s, bc_steps_per_s })
}

/// The plan of `rows` under `p`, with times from a calibration on `device` with `workers` rollout threads.
pub fn render(rows: &[PlanRow], p: &Protocol, device: tch::Device, workers: usize) -> Result<String> {
    let per_rep = p.tasks.len() * p.seeds.len() * p.demo_counts.len() * p.views.len();
    let mut out = vec![format!(
        "grid: {} task(s) {:?} x {} seed(s) x demos {:?} x views {:?} = {per_rep} cells per representation",
        p.tasks.len(),
        p.tasks.iter().map(|t| t.name()).collect::<Vec<_>>(),
        p.seeds.len(),
        p.demo_counts,
        p.views.iter().map(|v| v.name()).collect::<Vec<_>>()
    )];
    let works: Vec<(View, CellWork)> = p.views.iter().map(|&v| (v, CellWork::of(p, v))).collect();
    for (v, w) in &works {
        out.push(format!(
            "per cell ({} view): at most {} env steps ({} validation episodes over the BC run + {} test episodes, horizon {}), {} BC steps, {} demo frames embedded",
            v.name(),
            w.env_steps,
            w.validation_episodes,
            w.test_episodes,
            p.horizon,
            w.bc_steps,
            w.frames
        ));
    }
    let mut env = Kitchen::new(p.image_size)?;
    env.set_task(p.tasks[0])?;
    let t = Instant::now();
    let demo = super::kitchen::expert::record(&mut env, start_seed(Purpose::Demo, 0, 0), &p.views, p.horizon)?;
    let expert_steps_per_s = demo.actions.len() as f64 / t.elapsed().as_secs_f64().max(1e-6);
    let demo_steps = (p.demo_counts.iter().copied().max().unwrap_or(0) + p.val_demos) * p.horizon;
    let demo_seconds = demo_steps as f64 / expert_steps_per_s * p.tasks.len() as f64;
    out.push(format!("demos: {} per task recorded once, at most {demo_steps} expert env steps per task ({:.0} steps/s rendering {} view(s) here: at most {} for {} task(s))", demo_steps / p.horizon, expert_steps_per_s, p.views.len(), duration(demo_seconds), p.tasks.len()));
    let mut table = vec!["| row | representations | cells | what | rollout env steps/s | frames/s | BC steps/s | per cell, at most | row, at most |".to_owned(), "|---|---|---|---|---|---|---|---|---|".to_owned()];
    let (mut cells, mut env_steps, mut bc_steps, mut seconds, mut longest) = (0usize, 0usize, 0usize, demo_seconds, 0.0f64);
    let mut measured: Vec<(String, Rates)> = Vec::new();
    std::thread::scope(|scope| -> Result<()> {
        let pool = RolloutPool::start(scope, workers, p.rollout_lanes, p.image_size)?;
        for row in rows {
            let Some(rep) = &row.rep else {
                table.push(format!("| {} | — | 0 | {} | | | | | |", row.name, row.what));
                continue;
            };
            let rates = match measured.iter().find(|(l, _)| *l == rep.label()) {
                Some((_, r)) => *r,
                None => {
                    println!("[plan] calibrating {} ...", rep.label());
                    let r = calibrate(rep, &pool, &demo, p, device)?;
                    measured.push((rep.label(), r));
                    r
                }
            };
            let row_cells = row.representations * per_rep;
            let per_view: Vec<f64> = works.iter().map(|(_, w)| rates.cell_seconds(w)).collect();
            let cell_max = per_view.iter().copied().fold(0.0, f64::max);
            let row_seconds = per_view.iter().sum::<f64>() * (row_cells / p.views.len()) as f64;
            cells += row_cells;
            env_steps += works.iter().map(|(_, w)| w.env_steps).sum::<usize>() * row_cells / p.views.len();
            bc_steps += p.bc_steps * row_cells;
            seconds += row_seconds;
            longest = longest.max(cell_max);
            table.push(format!("| {} | {} | {row_cells} | {} | {:.0} | {:.0} | {:.0} | {} | {} |", row.name, row.representations, row.what, rates.rollout_steps_per_s, rates.frames_per_s, rates.bc_steps_per_s, duration(cell_max), duration(row_seconds)));
        }
        Ok(())
    })?;
    out.push(format!("calibrated on {workers} rollout thread(s) x {} lanes, frames at {} px, device {device:?}:", p.rollout_lanes, p.image_size));
    out.extend(table);
    out.push(format!("whole grid: {cells} cells, at most {env_steps} closed-loop env steps and {bc_steps} BC steps; at most {} of one worker's time here (demos included; a privileged encoder, if any, trains once per task on top: 22 min per task on 2 cores at the demo settings, docs/STUDY.md)", duration(seconds)));
    let per_workers: Vec<String> = [1usize, 4, 16, 64].iter().filter(|&&n| n <= cells.max(1)).map(|&n| format!("{n}: {}", duration((seconds / n as f64).max(longest)))).collect();
    out.push(format!("wall time with N workers like this machine, at most about (never below the longest cell, {}): {}", duration(longest), per_workers.join(", ")));
    Ok(out.join("\n"))
}
