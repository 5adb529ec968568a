//! `egossl bench ...`: throughput measurements reported in docs/PERFORMANCE.md.

use std::path::Path;
use std::time::Instant;

use anyhow::Result;

use crate::data::loader::{format_of_manifest, open_source, Loader, LoaderConfig};
use crate::models::ModelConfig;
use crate::objectives::ObjectiveConfig;

/// Augmented items/s of the loader for one objective's sample spec.
/// Crops are `size` (DINO's local crops `size` x 96 / 224), every other setting the objective's default.
pub fn loader(manifest: &Path, objective: &ObjectiveConfig, batch_size: usize, workers: usize, batches: usize, size: u32) -> Result<()> {
    let source = open_source(format_of_manifest(manifest), manifest, 1)?;
    let mut objective = objective.clone();
    if let ObjectiveConfig::Dino(d) = &mut objective {
        (d.global_size, d.local_size) = (size, size * 96 / 224);
    }
    let spec = objective.recipe().sample_spec(&ModelConfig { img_size: size as i64, ..ModelConfig::default() });
    let cfg = LoaderConfig { batch_size, workers, prefetch: 2, seed: 0, rank: 0, world_size: 1, drop_last: true };
    let loader = Loader::new(source, spec, cfg)?;
    let per_epoch = loader.batches_per_epoch().max(1);
    let t = Instant::now();
    let mut done = 0;
    'outer: for epoch in 0.. {
        for batch in loader.epoch(epoch, 0) {
            batch?;
            done += 1;
            if done >= batches {
                break 'outer;
            }
        }
        if per_epoch == 0 {
            break;
        }
    }
    let secs = t.elapsed().as_secs_f64();
    let items = (done * batch_size) as f64;
    println!(
        "loader {}: {done} batches x {batch_size} items, {workers} workers, crop {size}: {:.1} items/s ({:.3} s/batch)",
        objective.name(),
        items / secs,
        secs / done.max(1) as f64
    );
    Ok(())
}

/// Closed-loop env steps/s of the rollout pool at a protocol's settings:
/// `episodes` unshifted episodes of a fresh (untrained) BC policy on `rep`,
/// each the full horizon (an untrained policy does not succeed), on `workers` threads of `lanes` lock-step environments.
pub fn rollouts(rep: crate::eval::bc::Representation, name: &str, image_size: usize, horizon: usize, episodes: usize, workers: usize, lanes: usize) -> Result<()> {
    use crate::eval::bc::Policy;
    use crate::eval::kitchen::View;
    use crate::eval::rollouts::{RolloutPool, Task};
    use crate::eval::shifts::Shift;
    // The policy's input width: the representation's features of one rendered frame, plus proprioception.
    let mut env = crate::eval::kitchen::Kitchen::new(image_size)?;
    let placement = env.placement(0)?;
    env.reset(&placement);
    let frame = env.render(View::Left)?;
    let width = rep.features(std::slice::from_ref(&frame), &[env.task_state()]).size()[1] + 9;
    let policy = Policy::new(width, 0);
    let tasks: Vec<Task> = (0..episodes as u64).map(|e| Task { shift: Shift::None, view: View::Left, seed: 90_000 + e }).collect();
    let (steps, secs) = std::thread::scope(|scope| -> Result<(usize, f64)> {
        let pool = RolloutPool::start(scope, workers, lanes, image_size)?;
        let t = Instant::now();
        let done = pool.run(&rep, &policy, tasks, horizon)?;
        Ok((done.iter().map(|e| e.steps).sum(), t.elapsed().as_secs_f64()))
    })?;
    println!("rollouts {name}: {episodes} episodes, {steps} env steps, {workers} workers x {lanes} lanes, render {image_size} px: {:.1} env steps/s", steps as f64 / secs);
    Ok(())
}

/// `egossl kitchen render`: the three views as PNG files, and the render rate.
pub fn render(out: &Path, seed: Option<u64>, size: usize, shift: crate::eval::shifts::Shift) -> Result<()> {
    use crate::eval::kitchen::{Kitchen, Placement, View};
    let mut env = Kitchen::new(size)?;
    let placement = match seed {
        Some(seed) => env.placement(seed)?,
        None => Placement::nominal(),
    };
    env.reset(&placement);
    let baseline = crate::eval::shifts::Baseline::of(&env);
    crate::eval::shifts::apply(&mut env, &baseline, shift)?;
    let t = std::time::Instant::now();
    let mut frames = 0;
    for view in View::ALL {
        let img = env.render(view)?;
        let path = std::path::PathBuf::from(format!("{}_{}.png", out.display(), view.name()));
        img.save(&path)?;
        println!("wrote {}", path.display());
    }
    while t.elapsed().as_secs_f64() < 3.0 {
        env.render(View::Front)?;
        frames += 1;
    }
    println!("render: {:.1} fps at {size}x{size}", (frames + 3) as f64 / t.elapsed().as_secs_f64());
    Ok(())
}
