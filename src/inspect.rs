//! `data inspect`: what a prepared dataset holds (clips, videos, frames,
//! caption statistics) and a contact sheet PNG of augmented crops exactly
//! as the loader makes them for an objective.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::Result;
use image::imageops;

use crate::data::augment::denormalise;
use crate::data::loader::{ClipSource, Loader, LoaderConfig, SampleSpec};
use crate::figure::{Grid, Row};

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

/// What a contact sheet column holds: crop i's size and area range, and the frame within the item.
fn crop_heading(crop: &crate::data::augment::CropSpec, index: usize, frame: usize, frames: usize) -> String {
    let which = if frames > 1 { format!("crop {}, frame {}", index + 1, frame + 1) } else { format!("crop {}", index + 1) };
    format!("{which}: {} px, area {}-{}", crop.size, crop.scale[0], crop.scale[1])
}

/// A grid: one row per item (its caption and frames above it), one tile
/// per (crop, frame) as the loader makes them, tiles at least `cell` px.
pub fn contact_sheet(title: &str, source: std::sync::Arc<dyn ClipSource>, spec: &SampleSpec, items: usize, seed: u64, cell: u32, out: &Path) -> Result<()> {
    let loader = Loader::new(
        source.clone(),
        spec.clone(),
        LoaderConfig { batch_size: 1, workers: 1, prefetch: 1, seed, rank: 0, world_size: 1, drop_last: false },
    )?;
    let order = loader.epoch_order(0);
    let frames = spec.frames.count();
    let headings = spec.crops.iter().enumerate().flat_map(|(i, crop)| (0..frames).map(move |f| crop_heading(crop, i, f, frames))).collect();
    let mut rows = Vec::new();
    for &clip in order.iter().take(items) {
        let (frame_index, views) = loader.item_views(0, clip)?;
        let mut tiles = Vec::new();
        for (crop, data) in spec.crops.iter().zip(&views) {
            let per_frame = (3 * crop.size * crop.size) as usize;
            tiles.extend(data.chunks_exact(per_frame).map(|frame| imageops::resize(&denormalise(frame, crop.size), cell, cell, imageops::FilterType::Triangle)));
        }
        let caption = source.caption(clip);
        let label = format!("clip {clip}, frames {frame_index:?}: \"{}\"", if caption.is_empty() { "(no narration)" } else { caption });
        rows.push(Row { label, tiles });
    }
    Grid { title: title.to_owned(), headings, rows, min_cell: cell }.save(out)
}

/// `mae-visualize`: a PNG grid, one row per item (the narrated frame of the
/// first `items` clips, eval preprocessing at the model's size): original,
/// masked, reconstruction, reconstruction + visible patches.
pub fn mae_grid(mae: &crate::objectives::mae::Mae, title: &str, source: &dyn ClipSource, items: usize, size: u32, cell: u32, seed: i64, out: &Path) -> Result<()> {
    let n = items.min(source.len());
    let frames = (0..n).map(|clip| Ok(source.read(clip, &[source.frames(clip) / 2])?.remove(0))).collect::<Result<Vec<_>>>()?;
    let images = crate::encoder::preprocess::batch(&frames, size).to_device(mae.trainable_device());
    let panels = crate::objectives::mae::reconstruction_panels(mae, &images, seed);
    let mut rows = Vec::new();
    for (clip, panel) in panels.iter().enumerate() {
        let tiles = panel
            .iter()
            .map(|t| Ok(denormalise(&Vec::<f32>::try_from(t.to(tch::Device::Cpu).to_kind(tch::Kind::Float).flatten(0, -1))?, size)))
            .collect::<Result<Vec<_>>>()?;
        rows.push(Row { label: format!("clip {clip}: \"{}\"", source.caption(clip)), tiles });
    }
    let masked = format!("masked ({:.0}% of patches)", 100.0 * mae.mask_ratio());
    let headings = vec!["original".to_owned(), masked, "reconstruction".to_owned(), "reconstruction + visible".to_owned()];
    Grid { title: title.to_owned(), headings, rows, min_cell: cell }.save(out)
}

/// `egossl data inspect`: counts and caption statistics as JSON, and a contact sheet of `objective`'s augmented crops.
pub fn data_report(manifest: &Path, objective: &crate::objectives::ObjectiveConfig, sheet: Option<&Path>, items: usize, seed: u64) -> Result<()> {
    let source = crate::data::loader::open_source(crate::data::loader::format_of_manifest(manifest), manifest, 1)?;
    let stats = dataset_stats(&*source);
    println!("{}", serde_json::to_string_pretty(&stats)?);
    if let Some(sheet) = sheet {
        let spec = objective.recipe().sample_spec(&crate::models::ModelConfig::default());
        let title = format!("{} augmentations as the loader makes them: {}", objective.name(), manifest.display());
        contact_sheet(&title, source, &spec, items, seed, 96, sheet)?;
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
    let title = format!("MAE run {} at step {}: {}", recipe.run.name, loaded.meta.step, recipe.data.manifest.display());
    mae_grid(&mae, &title, &*source, items, recipe.model.img_size as u32, 128, seed, out)?;
    println!("wrote {} ({} rows: original | masked | reconstruction | reconstruction + visible)", out.display(), items.min(source.len()));
    Ok(())
}
