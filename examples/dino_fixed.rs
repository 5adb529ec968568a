// Diagnostic: DINO on one fixed batch (repeated), printing loss and entropies.
use std::path::Path;
use egossl::config::Recipe;
use egossl::data::loader::{open_source, Loader, LoaderConfig};
use egossl::objectives::{self, NoReduce, StepContext};
use egossl::train::optim::AdamW;
fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let recipe = Recipe::load(Path::new("recipes/demo_dino.toml"), &args)?;
    tch::manual_seed(0);
    let mut obj = objectives::build(&recipe, tch::Device::Cpu)?;
    let source = open_source("clips", &recipe.data.manifest, 1)?;
    let loader = Loader::new(source, obj.sample_spec(), LoaderConfig { batch_size: recipe.data.batch_size, workers: 2, prefetch: 2, seed: 0, rank: 0, world_size: 1, drop_last: true })?;
    let batches: Vec<_> = loader.epoch(0, 0).take(4).collect::<Result<Vec<_>, _>>()?;
    let mut opt = AdamW::new(obj.trainable(), [0.9, 0.999]);
    for step in 0..200u64 {
        let ctx = StepContext { step, total_steps: 200, steps_per_epoch: 1000 };
        opt.zero_grad();
        let l = obj.loss(&batches[(step % 4) as usize], &ctx)?;
        l.total.backward();
        if step == 0 || step == 100 {
            for p in opt.params.iter().filter(|p| p.name.contains("head") || p.name.contains("blocks.11") || p.name.contains("patch_embed")) {
                let g = p.tensor.grad();
                println!("  {} |p|={:.4} |g|={:.3e}", p.name, p.tensor.norm().double_value(&[]), if g.defined() { g.norm().double_value(&[]) } else { -1.0 });
            }
        }
        opt.clip_per_tensor(3.0);
        opt.step(5e-4, 0.04);
        obj.after_step(&ctx, &NoReduce)?;
        if step % 10 == 0 { println!("{step} {:?}", l.terms); }
    }
    Ok(())
}
