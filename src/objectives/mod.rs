//! Objectives: the one seam between the trainer and the methods.
//!
//! The trainer owns the loop, optimiser, schedules, precision, checkpoints
//! and logging; an objective owns its networks (in its VarStores), declares
//! what a batch must contain (`SampleSpec`), computes named loss terms for a
//! batch at a step, and gets hooks around the optimiser step (DINO's EMA
//! teacher and centre). It saves and restores its own extra state.
//!
//! A new method is one new file here (its `Objective`, and its config as an
//! `ObjectiveRecipe`: defaults, validation, augmentation presets, sample
//! spec, encoder prefix, constructor) plus one `ObjectiveConfig` arm.

use std::collections::BTreeMap;

use anyhow::Result;
use serde::{Deserialize, Serialize};
use tch::nn::VarStore;
use tch::{Device, Tensor};

use crate::models::ModelConfig;
use crate::data::loader::{Batch, SampleSpec};

pub mod dino;
pub mod mae;
pub mod r3m;
#[cfg(test)]
pub mod toy;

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
/// (unweighted loss terms and monitors such as entropies; logged, not
/// summed). Terms stay on the device as 0-d tensors: the trainer reads them
/// with the loss and the gradient norm in one host transfer per step.
pub struct Losses {
    pub total: Tensor,
    pub terms: BTreeMap<String, Tensor>,
}

/// A loss term as `Losses` holds it: detached, 0-d, f32.
pub fn term(t: &Tensor) -> Tensor {
    t.detach().to_kind(tch::Kind::Float).reshape([] as [i64; 0])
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
}

/// Which network of a run holds the encoder to take: DINO trains a student
/// and a teacher (the DINO authors release the teacher); the other
/// objectives have one encoder, which either name selects.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Network {
    Teacher,
    Student,
}

/// What an objective's `[objective]` section provides. Each objective's file
/// implements it on its config, beside the `Objective` it builds.
pub trait ObjectiveRecipe {
    /// Range checks on the section, given the model and the batch size: (field path, e.g. `objective.alpha`, message).
    fn validate(&self, model: &ModelConfig, batch_size: usize) -> Result<(), crate::util::FieldError>;
    /// What the loader must produce, at the model's input size.
    fn sample_spec(&self, model: &ModelConfig) -> SampleSpec;
    /// Where `network`'s encoder sits in a checkpoint's weights (e.g. "teacher.backbone."):
    /// the store's prefix and the encoder's path in it, from the constants its builder uses.
    fn encoder_prefix(&self, network: Network) -> String;
    /// The objective and its networks for `model`, on `device`.
    fn build(&self, model: &ModelConfig, device: Device) -> Result<Box<dyn Objective>>;
    /// FLOPs of one optimiser step on `batch` samples, counted from the shapes
    /// (`models::flops`): 3 x the forward of what trains (its backward is
    /// about twice its forward, the usual convention), 1 x the forward of
    /// what only runs forward (DINO's teacher). None where not counted.
    fn step_flops(&self, _model: &ModelConfig, _batch: usize) -> Option<f64> {
        None
    }
}

/// A recipe's `[objective]`: `kind` names the objective and the other keys
/// are that objective's settings, so settings of another objective are an
/// error naming the key. Adding an objective is its file plus an arm here
/// and in the two matches below.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum ObjectiveConfig {
    Dino(dino::DinoConfig),
    Mae(mae::MaeConfig),
    R3m(r3m::R3mConfig),
    #[cfg(test)]
    Toy(toy::ToyConfig),
}

impl ObjectiveConfig {
    /// The objective's part of the recipe.
    pub fn recipe(&self) -> &dyn ObjectiveRecipe {
        match self {
            ObjectiveConfig::Dino(c) => c,
            ObjectiveConfig::Mae(c) => c,
            ObjectiveConfig::R3m(c) => c,
            #[cfg(test)]
            ObjectiveConfig::Toy(c) => c,
        }
    }

    /// The `kind` it is written with.
    pub fn name(&self) -> &'static str {
        match self {
            ObjectiveConfig::Dino(_) => "dino",
            ObjectiveConfig::Mae(_) => "mae",
            ObjectiveConfig::R3m(_) => "r3m",
            #[cfg(test)]
            ObjectiveConfig::Toy(_) => "toy",
        }
    }

    /// Whether the teacher and the student are different networks (DINO), so which one was taken is worth saying.
    pub fn has_two_networks(&self) -> bool {
        self.recipe().encoder_prefix(Network::Teacher) != self.recipe().encoder_prefix(Network::Student)
    }

    /// The objective `kind` with every setting at its default; the error lists the kinds.
    pub fn named(kind: &str) -> Result<Self> {
        let table = toml::Table::from_iter([("kind".to_owned(), toml::Value::String(kind.to_owned()))]);
        toml::Value::Table(table).try_into().map_err(|e: toml::de::Error| anyhow::anyhow!("objective `{kind}`: {}", e.message()))
    }
}

/// Ok when `ok`, else the field and its message: what `ObjectiveRecipe::validate` returns.
pub fn require(ok: bool, field: &str, message: impl Into<String>) -> Result<(), crate::util::FieldError> {
    if ok {
        Ok(())
    } else {
        Err(crate::util::FieldError::new(field, message.into()))
    }
}
