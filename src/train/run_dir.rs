//! A run folder's layout, named in one place: the resolved `recipe.toml`,
//! `log.jsonl`, the TensorBoard folder `tb/`, and `ckpt/` with the step
//! folders and the `latest` / `final` pointers (train/checkpoint.rs).

use std::path::{Path, PathBuf};

use crate::config::Recipe;

#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RunDir(PathBuf);

impl RunDir {
    pub fn new(path: impl Into<PathBuf>) -> Self {
        Self(path.into())
    }

    /// `run.output_dir / run.name`.
    pub fn of(recipe: &Recipe) -> Self {
        Self(recipe.run.output_dir.join(&recipe.run.name))
    }

    pub fn path(&self) -> &Path {
        &self.0
    }

    /// The resolved recipe the run was started with.
    pub fn recipe(&self) -> PathBuf {
        self.0.join("recipe.toml")
    }

    /// One JSON record per logged step.
    pub fn log(&self) -> PathBuf {
        self.0.join("log.jsonl")
    }

    pub fn tensorboard(&self) -> PathBuf {
        self.0.join("tb")
    }

    /// Step folders and pointers.
    pub fn checkpoints(&self) -> PathBuf {
        self.0.join("ckpt")
    }

    /// Whether training ran to its last step (the `final` pointer is written then).
    pub fn is_finished(&self) -> bool {
        self.checkpoints().join("final.json").is_file()
    }
}
