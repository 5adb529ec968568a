//! `data inspect`: what a prepared dataset holds (clips, videos, frames,
//! caption statistics) and a contact sheet PNG of augmented crops exactly
//! as the loader makes them for an objective.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::Result;
use image::{imageops, Rgb, RgbImage};

use crate::data::augment::denormalise;
use crate::data::loader::{ClipSource, Loader, LoaderConfig, SampleSpec};

#[derive(Debug, serde::Serialize)]
pub struct DatasetStats {
    pub clips: usize,
    pub total_frames: usize,
    pub unique_captions: usize,
    pub empty_captions: usize,
    pub mean_caption_words: f64,
    pub top_captions: Vec<(String, usize)>,
    pub top_verbs: Vec<(String, usize)>,
    pub frames_min: usize,
    pub frames_max: usize,
}

pub fn dataset_stats(source: &dyn ClipSource) -> DatasetStats {
    let mut captions: BTreeMap<String, usize> = BTreeMap::new();
    let mut verbs: BTreeMap<String, usize> = BTreeMap::new();
    let (mut words, mut frames, mut empty) = (0usize, Vec::new(), 0usize);
    for i in 0..source.len() {
        let c = source.caption(i);
        if c.is_empty() {
            empty += 1;
        }
        *captions.entry(c.to_owned()).or_default() += 1;
        let w: Vec<&str> = c.split_whitespace().collect();
        words += w.len();
        if let Some(v) = w.first() {
            *verbs.entry(v.to_string()).or_default() += 1;
        }
        frames.push(source.frames(i));
    }
    let top = |m: &BTreeMap<String, usize>| {
        let mut v: Vec<(String, usize)> = m.iter().map(|(k, n)| (k.clone(), *n)).collect();
        v.sort_by(|a, b| b.1.cmp(&a.1).then(a.0.cmp(&b.0)));
        v.truncate(10);
        v
    };
    DatasetStats {
        clips: source.len(),
        total_frames: frames.iter().sum(),
        unique_captions: captions.len(),
        empty_captions: empty,
        mean_caption_words: words as f64 / source.len().max(1) as f64,
        top_captions: top(&captions),
        top_verbs: top(&verbs),
        frames_min: frames.iter().copied().min().unwrap_or(0),
        frames_max: frames.iter().copied().max().unwrap_or(0),
    }
}

/// A grid: one row per item, one cell per (view, frame), cells `cell` px.
pub fn contact_sheet(source: std::sync::Arc<dyn ClipSource>, spec: &SampleSpec, items: usize, seed: u64, cell: u32, out: &Path) -> Result<()> {
    let loader = Loader::new(
        source.clone(),
        spec.clone(),
        LoaderConfig { batch_size: 1, workers: 1, prefetch: 1, seed, rank: 0, world_size: 1, drop_last: false },
    )?;
    let order = loader.epoch_order(0);
    let cols: usize = spec.crops.len() * spec.frames.count();
    let rows = items.min(order.len());
    let pad = 2;
    let mut sheet = RgbImage::from_pixel((cols as u32) * (cell + pad), rows as u32 * (cell + pad), Rgb([255, 255, 255]));
    for (row, &clip) in order.iter().take(rows).enumerate() {
        let (_, views) = loader.item_views(0, clip)?;
        let mut col = 0;
        for (crop, data) in spec.crops.iter().zip(&views) {
            let per_frame = (3 * crop.size * crop.size) as usize;
            for frame in data.chunks_exact(per_frame) {
                let img = imageops::resize(&denormalise(frame, crop.size), cell, cell, imageops::FilterType::Triangle);
                imageops::replace(&mut sheet, &img, (col * (cell + pad)) as i64, (row as u32 * (cell + pad)) as i64);
                col += 1;
            }
        }
    }
    sheet.save(out)?;
    Ok(())
}

/// `mae-visualize`: a PNG grid, one row per item (the narrated frame of the
/// first `items` clips, eval preprocessing at the model's size): original,
/// masked, reconstruction, reconstruction + visible patches.
pub fn mae_grid(mae: &crate::objectives::mae::Mae, source: &dyn ClipSource, items: usize, size: u32, cell: u32, seed: i64, out: &Path) -> Result<()> {
    let n = items.min(source.len());
    let frames = (0..n).map(|clip| Ok(source.read(clip, &[source.frames(clip) / 2])?.remove(0))).collect::<Result<Vec<_>>>()?;
    let images = crate::encoder::preprocess::batch(&frames, size).to_device(mae.trainable_device());
    let panels = crate::objectives::mae::reconstruction_panels(mae, &images, seed);
    let mut sheet = RgbImage::from_pixel(4 * cell + 5 * 2, n as u32 * (cell + 2) + 2, Rgb([255, 255, 255]));
    for (row, panel) in panels.iter().enumerate() {
        for (col, t) in panel.iter().enumerate() {
            let chw: Vec<f32> = Vec::try_from(t.to(tch::Device::Cpu).to_kind(tch::Kind::Float).flatten(0, -1))?;
            let tile = imageops::resize(&denormalise(&chw, size), cell, cell, imageops::FilterType::Nearest);
            imageops::overlay(&mut sheet, &tile, (2 + col as u32 * (cell + 2)) as i64, (2 + row as u32 * (cell + 2)) as i64);
        }
    }
    sheet.save(out)?;
    Ok(())
}

/// `egossl data inspect`: counts and caption statistics as JSON, and a contact sheet of `objective`'s augmented crops.
pub fn data_report(manifest: &Path, objective: &crate::objectives::ObjectiveConfig, sheet: Option<&Path>, items: usize, seed: u64) -> Result<()> {
    let source = crate::data::loader::open_source(crate::data::loader::format_of_manifest(manifest), manifest, 1)?;
    let stats = dataset_stats(&*source);
    println!("{}", serde_json::to_string_pretty(&stats)?);
    if let Some(sheet) = sheet {
        let spec = objective.recipe().sample_spec(&crate::models::ModelConfig::default());
        contact_sheet(source, &spec, items, seed, 96, sheet)?;
        println!("contact sheet: {}", sheet.display());
    }
    Ok(())
}

/// `egossl mae-visualize`: the reconstruction grid of an MAE run.
pub fn mae_visualize(run: &Path, out: &Path, items: usize, seed: i64) -> Result<()> {
    let (ckpt, recipe, device) = crate::train::checkpoint::run_on_device(run, &[])?;
    let crate::objectives::ObjectiveConfig::Mae(cfg) = &recipe.objective else {
        anyhow::bail!("{} is a `{}` run; mae-visualize needs an MAE run", run.display(), recipe.objective.name());
    };
    let mae = crate::objectives::mae::Mae::new(cfg, &recipe.model, device)?;
    let loaded = crate::train::checkpoint::load(&ckpt)?;
    crate::train::checkpoint::restore_stores(&crate::objectives::Objective::stores(&mae), &loaded.weights)?;
    let source = crate::data::loader::open_source(recipe.data.format, &recipe.data.manifest, 1)?;
    mae_grid(&mae, &*source, items, recipe.model.img_size as u32, 128, seed, out)?;
    println!("wrote {} ({} rows: original | masked | reconstruction | reconstruction + visible)", out.display(), items.min(source.len()));
    Ok(())
}
