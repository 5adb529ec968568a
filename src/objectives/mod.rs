//! Objectives: the one seam between the trainer and the methods.
//!
//! The trainer owns the loop, optimiser, schedules, precision, checkpoints
//! and logging; an objective owns its networks (in its VarStores), declares
//! what a batch must contain (`SampleSpec`), computes named loss terms for a
//! batch at a step, and gets hooks around the optimiser step (DINO's EMA
//! teacher and centre). It saves and restores its own extra state and hands
//! out its encoder for eval and export. A new method is one new file here
//! plus one arm in `build`.

use std::collections::BTreeMap;

use anyhow::Result;
use tch::nn::VarStore;
use tch::{Device, Tensor};

use crate::config::Recipe;
use crate::data::loader::{Batch, SampleSpec};
use crate::models::Backbone;

pub mod dino;
pub mod mae;
pub mod r3m;

/// Where training is, for schedules inside an objective.
#[derive(Clone, Copy, Debug)]
pub struct StepContext {
    /// Optimiser steps done before this one.
    pub step: u64,
    pub total_steps: u64,
    pub steps_per_epoch: u64,
}

impl StepContext {
    pub fn epoch(&self) -> u64 {
        self.step / self.steps_per_epoch.max(1)
    }
}

/// A batch's losses: the scalar to minimise, and every term by name
/// (unweighted loss terms and monitors such as entropies; logged, not summed).
pub struct Losses {
    pub total: Tensor,
    pub terms: BTreeMap<String, f64>,
}

/// Cross-rank reduction an objective may need (DINO's centre). The trainer
/// passes the process group's all-reduce; single-process training passes
/// `NoReduce`.
pub trait Reduce {
    /// Sums `t` in place across ranks.
    fn all_reduce_sum(&self, t: &mut Tensor) -> Result<()>;
    fn world_size(&self) -> usize;
}

pub struct NoReduce;

impl Reduce for NoReduce {
    fn all_reduce_sum(&self, _t: &mut Tensor) -> Result<()> {
        Ok(())
    }
    fn world_size(&self) -> usize {
        1
    }
}

pub trait Objective {
    fn name(&self) -> &'static str;
    /// What the loader must produce for this objective.
    fn sample_spec(&self) -> SampleSpec;
    /// The parameters the optimiser trains.
    fn trainable(&self) -> &VarStore;
    /// Every store to checkpoint, by prefix (e.g. "student", "teacher").
    fn stores(&self) -> Vec<(&'static str, &VarStore)>;
    /// Losses for one (micro-)batch at a step.
    fn loss(&mut self, batch: &Batch, ctx: &StepContext) -> Result<Losses>;
    /// Called after backward, before the optimiser step (e.g. freeze layers).
    fn before_step(&mut self, _ctx: &StepContext) {}
    /// Called after each optimiser step (EMA teachers, centres).
    fn after_step(&mut self, _ctx: &StepContext, _reduce: &dyn Reduce) -> Result<()> {
        Ok(())
    }
    /// Scalars worth logging at a step (momentum, temperatures).
    fn scalars(&self, _ctx: &StepContext) -> BTreeMap<String, f64> {
        BTreeMap::new()
    }
    /// Extra state beyond the stores' variables (DINO's centre).
    fn state(&self) -> Vec<(String, Tensor)> {
        Vec::new()
    }
    fn load_state(&mut self, _state: &BTreeMap<String, Tensor>) -> Result<()> {
        Ok(())
    }
    /// The encoder eval and export use (DINO: the teacher backbone).
    fn encoder(&self) -> &Backbone;
    /// Parameter-name prefix of the encoder's variables in `stores()`
    /// (e.g. "teacher.backbone.").
    fn encoder_prefix(&self) -> &'static str;
}

/// Where each objective keeps its encoder in a checkpoint's weights (DINO:
/// the teacher's backbone unless `student`).
pub fn encoder_prefix(kind: &str, student: bool) -> Result<&'static str> {
    Ok(match (kind, student) {
        ("dino", false) => "teacher.backbone.",
        ("dino", true) => "student.backbone.",
        ("mae", _) => "mae.encoder.",
        ("r3m", _) => "r3m.encoder.",
        (other, _) => anyhow::bail!("unknown objective `{other}` (allowed: dino, mae, r3m)"),
    })
}

/// Builds the objective a recipe names, on `device`.
pub fn build(recipe: &Recipe, device: Device) -> Result<Box<dyn Objective>> {
    match recipe.objective.kind.as_str() {
        "dino" => Ok(Box::new(dino::Dino::new(recipe, device)?)),
        "mae" => Ok(Box::new(mae::Mae::new(recipe, device)?)),
        "r3m" => Ok(Box::new(r3m::R3m::new(recipe, device)?)),
        other => anyhow::bail!("unknown objective `{other}` (allowed: dino, mae, r3m)"),
    }
}

/// The sample spec of an objective by name, sized from a recipe when given
/// (used by `data inspect` and the loader benchmark without building networks).
pub fn sample_spec(kind: &str, recipe: Option<&Recipe>) -> Result<SampleSpec> {
    let size = recipe.map(|r| r.model.img_size as u32).unwrap_or(224);
    Ok(match kind {
        "dino" => dino::sample_spec(&recipe.map(|r| r.dino()).unwrap_or_default()),
        "mae" => mae::sample_spec(size),
        "r3m" => r3m::sample_spec(&recipe.map(|r| r.r3m()).unwrap_or_default(), size),
        other => anyhow::bail!("unknown objective `{other}` (allowed: dino, mae, r3m)"),
    })
}
