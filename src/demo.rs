//! `egossl demo`: the main job end to end at demo size (docs/README's quick
//! start): data, DINO pretraining, the learning check, the kitchen eval.

use std::path::Path;

use anyhow::Result;

/// `egossl demo`: synthesise and prepare the demo dataset, pretrain DINO
/// (resuming a killed run), run the learning check, then the kitchen eval
/// with the state / blind / privileged controls.
pub fn run(dir: &Path) -> Result<()> {
    let manifest = crate::synth::demo_dataset(dir, crate::synth::Scene::Tabletop)?;
    let objects = dir.join("raw").join(crate::synth::tabletop::PROBE_OBJECTS);
    let sheet = dir.join("contact_sheet_dino.png");
    crate::inspect::data_report(&manifest, &crate::objectives::ObjectiveConfig::named("dino")?, Some(&sheet), 6, 0)?;
    let recipe = crate::config::Recipe::load(Path::new("recipes/demo_dino.toml"), &[format!("data.manifest={}", manifest.display())])?;
    let run = crate::train::RunDir::of(&recipe);
    println!("[demo] DINO pretraining: recipes/demo_dino.toml -> {}", run.path().display());
    let done = run.is_finished();
    if done {
        println!("[demo] final checkpoint present, skipping training (delete the run folder to retrain)");
    } else {
        // A demo killed mid-training continues where it stopped.
        let resume = crate::train::checkpoint::resolve(run.path()).ok().map(|_| run.path().to_owned());
        let summary = crate::train::train_and_report(&recipe, crate::train::TrainOptions { resume, progress: true, probe: crate::eval::segscore::KitchenProbe::for_recipe(&recipe)?, ..Default::default() })?;
        // A stopped demo (Ctrl-C, SIGTERM) stops here: its later stages would measure a part-trained encoder.
        if summary.interrupted {
            anyhow::bail!("demo interrupted while pretraining (step {} of its run); run `./egossl demo` again to resume", summary.steps);
        }
    }
    let run = run.path().to_owned();
    println!("[demo] the learning check (docs/TRAINING.md): frozen teacher vs random init on the object renders");
    for label in [crate::probe::ProbeLabel::Colour, crate::probe::ProbeLabel::Table, crate::probe::ProbeLabel::Shape] {
        crate::probe::probe_run(&run, &crate::probe::ProbeSource::Objects { dir: objects.clone(), zoom: 1.0, label }, crate::encoder::Pooling::Cls, crate::objectives::Network::Teacher)?;
    }
    println!("[demo] FrankaKitchen sliding door, quick protocol (docs/EVAL.md): the demo encoder vs random init, with the state / blind / privileged controls");
    use crate::eval::bc::ControlName;
    let controls = [ControlName::State, ControlName::Blind, ControlName::Privileged];
    crate::eval::command(&[run], &controls, &crate::eval::protocol::Protocol::quick(), &dir.join("eval"), &dir.join("kitchen_demos"), true, false)?;
    Ok(())
}
