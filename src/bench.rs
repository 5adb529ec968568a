//! `egossl bench ...`: throughput measurements reported in docs/PERFORMANCE.md.

use std::path::Path;
use std::time::Instant;

use anyhow::Result;

use crate::config::DinoConfig;
use crate::data::loader::{format_of_manifest, open_source, Loader, LoaderConfig};
use crate::objectives::{dino, sample_spec};

/// Augmented items/s of the loader for one objective's sample spec.
pub fn loader(manifest: &Path, objective: &str, batch_size: usize, workers: usize, batches: usize, size: u32) -> Result<()> {
    let source = open_source(format_of_manifest(manifest), manifest, 1)?;
    let spec = if objective == "dino" {
        dino::sample_spec(&DinoConfig { global_size: size, local_size: size * 96 / 224, ..DinoConfig::default() })
    } else {
        let mut spec = sample_spec(objective, None)?;
        spec.crops.iter_mut().for_each(|c| c.size = size);
        spec
    };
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
        "loader {objective}: {done} batches x {batch_size} items, {workers} workers, crop {size}: {:.1} items/s ({:.3} s/batch)",
        items / secs,
        secs / done.max(1) as f64
    );
    Ok(())
}
