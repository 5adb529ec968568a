//! A fourth objective that exists only in test builds, to show what adding a
//! method takes: this file (its config as an `ObjectiveRecipe`, its
//! `Objective`) plus one `ObjectiveConfig` arm. One term: the encoder's
//! embedding of a random crop, through a linear head, regresses the crop's
//! mean colour (MSE). It trains, checkpoints, resumes and exports through
//! the same trainer and encoder loader as DINO, MAE and R3M.

use std::collections::BTreeMap;

use anyhow::Result;
use serde::{Deserialize, Serialize};
use tch::nn::{self, Module, VarStore};
use tch::{Device, Kind};

use super::{require, term, Losses, Network, Objective, ObjectiveRecipe, StepContext};
use crate::data::augment::CropSpec;
use crate::data::loader::{Batch, FrameDraw, SampleSpec};
use crate::models::{Backbone, ModelConfig};

/// The checkpoint prefix of the toy's store and the path of its encoder in it.
const STORE: &str = "toy";
const ENCODER: &str = "encoder";

#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct ToyConfig {
    /// Smallest area fraction of a crop.
    pub min_scale: f32,
}

impl Default for ToyConfig {
    fn default() -> Self {
        Self { min_scale: 0.5 }
    }
}

impl ObjectiveRecipe for ToyConfig {
    fn validate(&self, _model: &ModelConfig, _batch_size: usize) -> Result<(), crate::util::FieldError> {
        require(self.min_scale > 0.0 && self.min_scale <= 1.0, "objective.min_scale", "must be in (0, 1]")
    }

    fn sample_spec(&self, model: &ModelConfig) -> SampleSpec {
        let crop = CropSpec::plain(model.img_size as u32, [self.min_scale, 1.0]);
        SampleSpec { frames: FrameDraw::Single, crops: vec![crop], shared_crop: false, caption: false }
    }

    fn encoder_prefix(&self, _network: Network) -> String {
        format!("{STORE}.{ENCODER}.")
    }

    fn build(&self, model: &ModelConfig, device: Device) -> Result<Box<dyn Objective>> {
        let vs = VarStore::new(device);
        let encoder = Backbone::new(&(vs.root() / ENCODER), model)?;
        let head = nn::linear(vs.root() / "head", encoder.embed_dim(), 3, Default::default());
        Ok(Box::new(Toy { vs, encoder, head }))
    }
}

pub struct Toy {
    vs: VarStore,
    encoder: Backbone,
    head: nn::Linear,
}

impl Objective for Toy {
    fn trainable(&self) -> &VarStore {
        &self.vs
    }

    fn stores(&self) -> Vec<(&'static str, &VarStore)> {
        vec![(STORE, &self.vs)]
    }

    fn loss(&mut self, batch: &Batch, _ctx: &StepContext) -> Result<Losses> {
        let images = batch.views[0].select(1, 0).to_device(self.vs.device());
        let colour = images.mean_dim([2i64, 3].as_slice(), false, Kind::Float);
        let predicted = self.head.forward(&self.encoder.forward(&images, true));
        let loss = (predicted - colour).square().mean(Kind::Float);
        Ok(Losses { terms: BTreeMap::from([("colour".to_owned(), term(&loss))]), total: loss })
    }
}

#[cfg(test)]
mod tests {
    use std::path::Path;

    use crate::config::Recipe;
    use crate::encoder::Encoder;
    use crate::objectives::{Network, ObjectiveConfig};
    use crate::train::{checkpoint, read_log, train, TrainOptions};

    fn recipe(manifest: &Path, out: &Path, min_scale: &str) -> Result<Recipe, crate::config::RecipeError> {
        let text = format!(
            "[run]\nname = \"toy\"\ndevice = \"cpu\"\noutput_dir = \"{}\"\nepochs = 10\nmax_steps = 4\n\n[data]\nmanifest = \"{}\"\nbatch_size = 2\n\n\
             [model]\narch = \"vit_tiny\"\nimg_size = 32\n\n[objective]\nkind = \"toy\"\nmin_scale = {min_scale}\n\n[checkpoint]\nevery_steps = 2\n\n[log]\nevery_steps = 1\n",
            out.display(),
            manifest.display()
        );
        Recipe::parse(Path::new("toy.toml"), &text, &[])
    }

    #[test]
    fn a_test_only_objective_parses_trains_checkpoints_and_exports_through_the_shared_code() {
        let dir = tempfile::tempdir().unwrap();
        crate::synth::tabletop::synthesize(&dir.path().join("raw"), &crate::synth::tabletop::SynthConfig { videos: 2, seconds: 4.0, fps: 10, width: 96, height: 72, seed: 1 }).unwrap();
        let mut opts = crate::data::prepare::PrepareOptions::new(&dir.path().join("raw"), &dir.path().join("clips"));
        opts.short_side = 48;
        crate::data::prepare::prepare(&opts).unwrap();
        let manifest = dir.path().join("clips").join(crate::data::prepare::MANIFEST);

        let e = recipe(&manifest, dir.path(), "0.0").unwrap_err();
        assert_eq!((e.field.as_deref(), e.line), (Some("objective.min_scale"), Some(18)), "{e}");
        let r = recipe(&manifest, dir.path(), "0.6").unwrap();
        assert!(matches!(r.objective, ObjectiveConfig::Toy(ref c) if c.min_scale == 0.6), "{:?}", r.objective);

        let summary = train(&r, &TrainOptions::default()).unwrap();
        assert_eq!(summary.steps, 4);
        let log = read_log(&summary.run_dir).unwrap();
        assert_eq!(log.len(), 4);
        assert!(log.iter().all(|(_, terms)| terms.get("colour").is_some_and(|v| v.is_finite() && *v > 0.0)), "{log:?}");

        // The encoder comes out of the checkpoint through the objective's prefix, and it is the trained one.
        let ckpt = checkpoint::load(&checkpoint::resolve(&summary.run_dir).unwrap()).unwrap();
        let encoder = Encoder::load(&summary.run_dir, tch::Device::Cpu, Network::Teacher, None).unwrap();
        let exported = encoder.state_dict();
        assert!(!exported.is_empty());
        for (name, value) in &exported {
            let saved = &ckpt.weights[&format!("toy.encoder.{name}")];
            assert!(value.equal(saved), "{name} differs from the checkpoint");
        }
        assert_eq!(encoder.config.source["objective"], "toy");
    }
}
