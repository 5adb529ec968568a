//! The learning check, end to end at demo size: the demo dataset, the demo
//! DINO recipe exactly as `egossl demo` runs it (1200 steps, about 8 minutes
//! on 2 CPU cores), then frozen-embedding probes of the teacher on the
//! single-object renders. The trained encoder must beat the same
//! architecture at random initialisation clearly on the object's colour, a
//! property the synthetic data controls and draws independently of shape,
//! pattern, table texture and lighting. The margins (25 points for 5-NN, 15
//! for linear) are 5-10 binomial standard errors on the 333 test renders and
//! well under the gains measured (43 and 29 points; docs/TRAINING.md).

use std::path::Path;

use egossl::config::Recipe;
use egossl::synth::tabletop::PROBE_OBJECTS;
use egossl::encoder::{Encoder, Pooling};
use egossl::objectives::Network;
use egossl::probe::{compare, ProbeRow, ProbeSet};
use egossl::train::{train, TrainOptions};
use tch::Device;

fn probe(trained: &Encoder, random: &Encoder, objects: &Path, label: &str) -> Vec<ProbeRow> {
    let set = ProbeSet::from_object_renders(objects, 1.0, label).expect("probe set");
    let rows = compare(("trained", trained), random, &set).expect("probe");
    for r in &rows {
        println!("{label}: {}: 5-NN {:.1}% linear {:.1}% rank {:.1}", r.name, 100.0 * r.knn.accuracy, 100.0 * r.linear.accuracy, r.effective_rank);
    }
    rows
}

#[test]
fn demo_dino_beats_random_init_on_object_colour() {
    let dir = tempfile::tempdir().unwrap();
    let manifest = egossl::synth::demo_dataset(dir.path(), egossl::synth::Scene::Tabletop).expect("demo dataset");
    let overrides = [format!("data.manifest={}", manifest.display()), format!("run.output_dir={}", dir.path().join("runs").display()), "run.device=cpu".to_owned()];
    let recipe = Recipe::load(Path::new("recipes/demo_dino.toml"), &overrides).expect("demo recipe");
    let summary = train(&recipe, &TrainOptions { resume: None, progress: false, ..Default::default() }).expect("training");
    let ckpt = summary.final_checkpoint.expect("a final checkpoint");

    let trained = Encoder::from_checkpoint(&ckpt, &recipe, Device::Cpu, Network::Teacher, Pooling::Cls).unwrap();
    let random = Encoder::random(&recipe.model, Device::Cpu, Pooling::Cls, recipe.run.seed as i64).unwrap();
    let objects = dir.path().join("raw").join(PROBE_OBJECTS);
    let rows = probe(&trained, &random, &objects, "colour");
    let (t, r) = (&rows[0], &rows[1]);
    assert_eq!(t.knn.test_items, 333, "the probe set is 1000 renders, a third held out");
    assert!(t.knn.accuracy >= r.knn.accuracy + 0.25, "5-NN: trained {:.3} vs random init {:.3}", t.knn.accuracy, r.knn.accuracy);
    assert!(t.linear.accuracy >= r.linear.accuracy + 0.15, "linear: trained {:.3} vs random init {:.3}", t.linear.accuracy, r.linear.accuracy);
    assert!(t.effective_rank > 3.0 * r.effective_rank, "KoLeo keeps the embeddings spread: rank {:.1} vs {:.1}", t.effective_rank, r.effective_rank);
}
