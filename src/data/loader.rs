//! The training loader: a sample spec (declared by the objective) drives a
//! parallel decode + augment pipeline that yields batched tch tensors.
//!
//! Determinism: the epoch order is a seeded shuffle of all clips, sharded
//! by rank (strided); each item's randomness comes from its own RNG seeded
//! by (seed, epoch, clip index), so batches do not depend on the number of
//! workers or on timing. Memory is bounded: one batch is decoded at a time
//! by the rayon pool and at most `prefetch` finished batches wait in the
//! channel. A clip that fails to decode is skipped, counted and replaced by
//! the next clip of the epoch order, so one bad file never stops a run.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{bail, Result};
use image::RgbImage;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// A recipe's `[data]` section: what the loader reads and how (the recipe in
/// the config module composes it and checks its ranges).
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct DataConfig {
    /// `clips` (a `prepare` manifest.jsonl) or `r3m_frames` (manifest.csv + JPEG folders).
    #[serde(default = "data_defaults::format")]
    pub format: DataFormat,
    /// The manifest file.
    pub manifest: PathBuf,
    /// Items per optimiser step per process.
    pub batch_size: usize,
    #[serde(default = "data_defaults::workers")]
    pub workers: usize,
    /// Batches decoded ahead of the trainer (bounds memory).
    #[serde(default = "data_defaults::prefetch")]
    pub prefetch: usize,
    /// FFmpeg codec threads per decoded clip.
    #[serde(default = "data_defaults::decode_threads")]
    pub decode_threads: usize,
}

mod data_defaults {
    pub fn format() -> super::DataFormat { super::DataFormat::Clips }
    pub fn workers() -> usize { 2 }
    pub fn prefetch() -> usize { 4 }
    pub fn decode_threads() -> usize { 1 }
}
use tch::{Kind, Tensor};

use super::augment::{crop_resize, normalise_into, photometric, sample_crop, CropBox, CropSpec};
use super::frames::{frame_path, read_frame_manifest, FrameClip};
use super::prepare::{read_manifest, ClipRecord};
use super::video::{FrameSize, VideoReader};

/// Which frames of a clip make one item.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub enum FrameDraw {
    /// One frame drawn uniformly.
    Single,
    /// R3M's five frames [e0, eg, s0, s1, s2] (see `r3m_indices`).
    R3m { alpha: f32 },
}

impl FrameDraw {
    pub fn count(&self) -> usize {
        match self {
            FrameDraw::Single => 1,
            FrameDraw::R3m { .. } => 5,
        }
    }

    pub fn draw(&self, rng: &mut impl Rng, len: usize) -> Result<Vec<usize>> {
        match self {
            FrameDraw::Single => Ok(vec![rng.gen_range(0..len)]),
            FrameDraw::R3m { alpha } => r3m_indices(rng, len, *alpha),
        }
    }
}

/// R3M's draw for a clip of `len` frames, returned 0-based as
/// [e0, eg, s0, s1, s2]. In R3M's 1-based terms, with T = len:
/// e0 in [1, 1 + aT), eg in [(1 - a)T - 1, T), s1 in [2, T), s0 in [1, s1),
/// s2 in [s1, T]; so s0 < s1 <= s2.
pub fn r3m_indices(rng: &mut impl Rng, len: usize, alpha: f32) -> Result<Vec<usize>> {
    if len < 3 {
        bail!("R3M needs clips of at least 3 frames, this one has {len}");
    }
    let t = len as f32;
    let start = rng.gen_range(1..1 + ((alpha * t) as usize).max(1));
    let end_lo = (((1.0 - alpha) * t) as usize).saturating_sub(1).max(1);
    let end = rng.gen_range(end_lo.min(len - 1)..len);
    let s1 = rng.gen_range(2..len);
    let s0 = rng.gen_range(1..s1);
    let s2 = rng.gen_range(s1..=len);
    Ok([start, end, s0, s1, s2].iter().map(|i| i - 1).collect())
}

/// What an objective needs from each item.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct SampleSpec {
    pub frames: FrameDraw,
    /// One output view per crop spec, each [B, frames, 3, size, size].
    pub crops: Vec<CropSpec>,
    /// One crop box per crop spec shared by all frames of the item (R3M's rctraj).
    pub shared_crop: bool,
    pub caption: bool,
}

/// A batch ready for the model.
pub struct Batch {
    /// One tensor per crop spec: [B, F, 3, S, S] float, ImageNet-normalised.
    pub views: Vec<Tensor>,
    pub captions: Vec<String>,
    pub clip_index: Vec<usize>,
    pub frame_index: Vec<Vec<usize>>,
}

/// A set of clips the loader can read frames from.
pub trait ClipSource: Send + Sync {
    fn len(&self) -> usize;
    fn is_empty(&self) -> bool {
        self.len() == 0
    }
    fn frames(&self, clip: usize) -> usize;
    fn caption(&self, clip: usize) -> &str;
    fn name(&self, clip: usize) -> String;
    /// Frames at 0-based indices (ascending or not).
    fn read(&self, clip: usize, indices: &[usize]) -> Result<Vec<RgbImage>>;
}

/// Clips written by `prepare` (manifest.jsonl + MP4s).
pub struct PreparedClips {
    pub root: PathBuf,
    pub records: Vec<ClipRecord>,
    pub decode_threads: usize,
}

impl PreparedClips {
    pub fn open(manifest: &Path, decode_threads: usize) -> Result<Self> {
        let records = read_manifest(manifest)?;
        let root = manifest.parent().unwrap_or(Path::new(".")).to_owned();
        Ok(Self { root, records, decode_threads })
    }
}

impl ClipSource for PreparedClips {
    fn len(&self) -> usize {
        self.records.len()
    }
    fn frames(&self, clip: usize) -> usize {
        self.records[clip].frames
    }
    fn caption(&self, clip: usize) -> &str {
        &self.records[clip].caption
    }
    fn name(&self, clip: usize) -> String {
        self.records[clip].clip.clone()
    }
    fn read(&self, clip: usize, indices: &[usize]) -> Result<Vec<RgbImage>> {
        let r = &self.records[clip];
        let mut reader = VideoReader::open(&self.root.join(&r.clip), self.decode_threads)?;
        let mut order: Vec<usize> = (0..indices.len()).collect();
        order.sort_by_key(|&i| indices[i]);
        let times: Vec<f64> = order.iter().map(|&i| indices[i] as f64 / r.fps).collect();
        let decoded = reader.frames_at(&times, FrameSize::Native)?;
        let mut out = vec![RgbImage::new(1, 1); indices.len()];
        for (slot, image) in order.into_iter().zip(decoded) {
            out[slot] = image;
        }
        Ok(out)
    }
}

/// R3M frame folders (manifest.csv + JPEGs).
pub struct FrameFolders {
    pub clips: Vec<FrameClip>,
}

impl FrameFolders {
    pub fn open(manifest: &Path) -> Result<Self> {
        Ok(Self { clips: read_frame_manifest(manifest)? })
    }
}

impl ClipSource for FrameFolders {
    fn len(&self) -> usize {
        self.clips.len()
    }
    fn frames(&self, clip: usize) -> usize {
        self.clips[clip].len
    }
    fn caption(&self, clip: usize) -> &str {
        &self.clips[clip].caption
    }
    fn name(&self, clip: usize) -> String {
        self.clips[clip].dir.display().to_string()
    }
    fn read(&self, clip: usize, indices: &[usize]) -> Result<Vec<RgbImage>> {
        indices
            .iter()
            .map(|&i| {
                let path = frame_path(&self.clips[clip], i);
                Ok(image::open(&path).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?.to_rgb8())
            })
            .collect()
    }
}

/// The data layouts a recipe's `data.format` names.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DataFormat {
    /// `prepare`'s manifest.jsonl and its clip files.
    Clips,
    /// An R3M frame-folder manifest.csv and its JPEG folders.
    R3mFrames,
}

/// The data format a manifest's extension implies: `.csv` is an R3M
/// frame-folder manifest, anything else a `prepare` manifest.jsonl.
pub fn format_of_manifest(manifest: &Path) -> DataFormat {
    if manifest.extension().is_some_and(|e| e == "csv") { DataFormat::R3mFrames } else { DataFormat::Clips }
}

/// Opens a data source of `format`.
pub fn open_source(format: DataFormat, manifest: &Path, decode_threads: usize) -> Result<Arc<dyn ClipSource>> {
    Ok(match format {
        DataFormat::Clips => Arc::new(PreparedClips::open(manifest, decode_threads)?),
        DataFormat::R3mFrames => Arc::new(FrameFolders::open(manifest)?),
    })
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct LoaderConfig {
    pub batch_size: usize,
    pub workers: usize,
    pub prefetch: usize,
    pub seed: u64,
    pub rank: usize,
    pub world_size: usize,
    /// Drop the last incomplete batch (training) or keep it (evaluation).
    pub drop_last: bool,
}

/// Counters the trainer reports (items/s, how long it waited for data).
#[derive(Default)]
pub struct LoaderStats {
    pub items: AtomicU64,
    pub skipped: AtomicU64,
    pub decode_ns: AtomicU64,
    pub wait_ns: AtomicU64,
    pub skipped_names: Mutex<Vec<String>>,
}

impl LoaderStats {
    pub fn wait(&self) -> Duration {
        Duration::from_nanos(self.wait_ns.load(Ordering::Relaxed))
    }
}

/// Which clip and frames one loaded item came from; its pixels went
/// straight into the batch's tensors.
struct ItemSource {
    clip: usize,
    frames: Vec<usize>,
}

/// Loader threads run under SCHED_IDLE (Linux schedules policies per
/// thread): they take a core only when no training thread wants it. The
/// loader needs a few percent of the cores and runs `prefetch` batches
/// ahead; at equal priority a loader thread that takes a core mid-step
/// stalls every torch thread at the next barrier of its parallel region.
/// Measured on DINO ViT-S/16, batch 8, 2 cores: the step with its loader
/// 8% slower than the step alone at equal priority, 7% at nice +10, 4% at
/// SCHED_IDLE, with the loader wait unchanged at 0.2% (docs/PERFORMANCE.md).
fn run_when_cores_are_idle() {
    // SAFETY: changes the calling thread's own policy; failure only leaves it as it was.
    unsafe {
        let param = libc::sched_param { sched_priority: 0 };
        libc::sched_setscheduler(0, libc::SCHED_IDLE, &param);
    }
}

pub struct Loader {
    source: Arc<dyn ClipSource>,
    spec: SampleSpec,
    cfg: LoaderConfig,
    pool: Arc<rayon::ThreadPool>,
    pub stats: Arc<LoaderStats>,
}

impl Loader {
    pub fn new(source: Arc<dyn ClipSource>, spec: SampleSpec, cfg: LoaderConfig) -> Result<Self> {
        if source.is_empty() {
            bail!("the data source has no clips");
        }
        if cfg.world_size == 0 || cfg.rank >= cfg.world_size || cfg.batch_size == 0 {
            bail!("loader: need batch_size >= 1 and rank < world_size");
        }
        // Batches are whole: with fewer clips per rank than a batch, an epoch would hold none and a loop over epochs never end.
        if cfg.drop_last && source.len() / cfg.world_size < cfg.batch_size {
            bail!("the data holds {} clips, {} per rank, fewer than one batch of {}: lower the batch size (data.batch_size, --batch-size) or add clips", source.len(), source.len() / cfg.world_size, cfg.batch_size);
        }
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(cfg.workers.max(1))
            .thread_name(|i| format!("egossl-loader-{i}"))
            .start_handler(|_| run_when_cores_are_idle())
            .build()?;
        Ok(Self { source, spec, cfg, pool: Arc::new(pool), stats: Arc::default() })
    }

    pub fn source(&self) -> &Arc<dyn ClipSource> {
        &self.source
    }

    pub fn spec(&self) -> &SampleSpec {
        &self.spec
    }

    /// This rank's clips for `epoch`, in order.
    pub fn epoch_order(&self, epoch: u64) -> Vec<usize> {
        let global = self.global_order(epoch);
        global.into_iter().skip(self.cfg.rank).step_by(self.cfg.world_size).collect()
    }

    fn global_order(&self, epoch: u64) -> Vec<usize> {
        let mut order: Vec<usize> = (0..self.source.len()).collect();
        let mut rng = ChaCha8Rng::seed_from_u64(mix(self.cfg.seed, epoch, u64::MAX));
        for i in (1..order.len()).rev() {
            order.swap(i, rng.gen_range(0..=i));
        }
        order
    }

    /// Batches per epoch, equal on every rank (the shortest shard decides).
    pub fn batches_per_epoch(&self) -> usize {
        let shortest = self.source.len() / self.cfg.world_size;
        if self.cfg.drop_last {
            shortest / self.cfg.batch_size
        } else {
            self.source.len().div_ceil(self.cfg.world_size).div_ceil(self.cfg.batch_size)
        }
    }

    /// Iterates the batches of `epoch` from `start_batch` on (for resuming).
    pub fn epoch(&self, epoch: u64, start_batch: usize) -> EpochIter {
        let order = self.epoch_order(epoch);
        let n_batches = self.batches_per_epoch();
        let (tx, rx) = crossbeam_channel::bounded(self.cfg.prefetch.max(1));
        let source = self.source.clone();
        let spec = self.spec.clone();
        let cfg = self.cfg.clone();
        let pool = self.pool.clone();
        let stats = self.stats.clone();
        let producer = std::thread::spawn(move || {
            run_when_cores_are_idle();
            for b in start_batch..n_batches {
                let lo = b * cfg.batch_size;
                let hi = ((b + 1) * cfg.batch_size).min(order.len());
                if lo >= hi {
                    break;
                }
                crate::util::fault_point("loader-panic");
                let t = Instant::now();
                let batch = pool.install(|| load_batch(&*source, &spec, &cfg, &order, epoch, lo..hi, &stats));
                stats.decode_ns.fetch_add(t.elapsed().as_nanos() as u64, Ordering::Relaxed);
                if tx.send(batch).is_err() {
                    break; // consumer went away
                }
            }
        });
        EpochIter { rx, stats: self.stats.clone(), _producer: producer }
    }

    /// One item exactly as the training loader makes it (for inspection).
    pub fn item_views(&self, epoch: u64, clip: usize) -> Result<(Vec<usize>, Vec<Vec<f32>>)> {
        let mut views: Vec<Vec<f32>> = self.spec.crops.iter().map(|c| vec![0.0; item_len(&self.spec, c)]).collect();
        let mut out: Vec<&mut [f32]> = views.iter_mut().map(|v| v.as_mut_slice()).collect();
        let item = load_item(&*self.source, &self.spec, self.cfg.seed, epoch, clip, &mut out)?;
        Ok((item.frames, views))
    }
}

pub struct EpochIter {
    rx: crossbeam_channel::Receiver<Result<Batch>>,
    stats: Arc<LoaderStats>,
    _producer: std::thread::JoinHandle<()>,
}

impl Iterator for EpochIter {
    type Item = Result<Batch>;
    fn next(&mut self) -> Option<Self::Item> {
        let t = Instant::now();
        let next = self.rx.recv().ok();
        self.stats.wait_ns.fetch_add(t.elapsed().as_nanos() as u64, Ordering::Relaxed);
        next
    }
}

/// SplitMix64-style mixing of (seed, epoch, index) into one RNG seed.
fn mix(seed: u64, epoch: u64, index: u64) -> u64 {
    let mut z = seed ^ epoch.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ index.wrapping_mul(0xD1B5_4A32_D192_ED03);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Loads the item at `pos` of the epoch order; on failure counts the clip
/// as skipped and tries the following clips of the order (up to 8).
fn load_with_fallback(
    source: &dyn ClipSource,
    spec: &SampleSpec,
    cfg: &LoaderConfig,
    order: &[usize],
    epoch: u64,
    pos: usize,
    stats: &LoaderStats,
    out: &mut [&mut [f32]],
) -> Result<ItemSource> {
    let mut last_error = None;
    for attempt in 0..8.min(order.len()) {
        let clip = order[(pos + attempt) % order.len()];
        match load_item(source, spec, cfg.seed, epoch, clip, out) {
            Ok(item) => {
                stats.items.fetch_add(1, Ordering::Relaxed);
                return Ok(item);
            }
            Err(e) => {
                stats.skipped.fetch_add(1, Ordering::Relaxed);
                let mut names = stats.skipped_names.lock().expect("stats lock");
                if names.len() < 100 {
                    names.push(format!("{}: {e:#}", source.name(clip)));
                }
                last_error = Some(e);
            }
        }
    }
    Err(last_error.expect("at least one attempt").context("8 clips in a row failed to load"))
}

/// Floats one item fills in one crop spec's view: F frames of 3 x S x S.
fn item_len(spec: &SampleSpec, crop: &CropSpec) -> usize {
    spec.frames.count() * 3 * (crop.size * crop.size) as usize
}

/// Decodes and augments one item into `out` (one slice per crop spec, each
/// `item_len` long).
fn load_item(source: &dyn ClipSource, spec: &SampleSpec, seed: u64, epoch: u64, clip: usize, out: &mut [&mut [f32]]) -> Result<ItemSource> {
    let mut rng = ChaCha8Rng::seed_from_u64(mix(seed, epoch, clip as u64));
    let frames = spec.frames.draw(&mut rng, source.frames(clip))?;
    let images = source.read(clip, &frames)?;
    for (crop, view) in spec.crops.iter().zip(out.iter_mut()) {
        let size = crop.size as usize;
        let shared: Option<CropBox> =
            spec.shared_crop.then(|| sample_crop(&mut rng, images[0].width(), images[0].height(), crop));
        for (image, frame_out) in images.iter().zip(view.chunks_exact_mut(3 * size * size)) {
            let b = shared.unwrap_or_else(|| sample_crop(&mut rng, image.width(), image.height(), crop));
            let mut pixels = crop_resize(image, &b, crop.size, crop.interpolation);
            photometric(&mut pixels, size, crop, &mut rng);
            normalise_into(&pixels, frame_out);
        }
    }
    Ok(ItemSource { clip, frames })
}

/// Loads the items at `positions` of the epoch order in parallel (on the
/// calling rayon pool), each written straight into its rows of the batch's
/// view tensors.
fn load_batch(
    source: &dyn ClipSource,
    spec: &SampleSpec,
    cfg: &LoaderConfig,
    order: &[usize],
    epoch: u64,
    positions: std::ops::Range<usize>,
    stats: &LoaderStats,
) -> Result<Batch> {
    let n = positions.len();
    let f = spec.frames.count() as i64;
    let views: Vec<Tensor> = spec
        .crops
        .iter()
        .map(|c| Tensor::empty([n as i64, f, 3, c.size as i64, c.size as i64], (Kind::Float, tch::Device::Cpu)))
        .collect();
    let mut rows: Vec<Vec<&mut [f32]>> = (0..n).map(|_| Vec::with_capacity(views.len())).collect();
    for (view, crop) in views.iter().zip(&spec.crops) {
        // SAFETY: a fresh contiguous CPU float tensor of n * item_len floats,
        // alive until this function returns it; nothing else reads or writes
        // it meanwhile, and the rows handed out are disjoint.
        let data = unsafe { std::slice::from_raw_parts_mut(view.data_ptr() as *mut f32, view.numel()) };
        for (row, chunk) in rows.iter_mut().zip(data.chunks_exact_mut(item_len(spec, crop))) {
            row.push(chunk);
        }
    }
    let items: Vec<ItemSource> = rows
        .into_par_iter()
        .zip(positions)
        .map(|(mut row, pos)| load_with_fallback(source, spec, cfg, order, epoch, pos, stats, &mut row))
        .collect::<Result<_>>()?;
    Ok(Batch {
        views,
        captions: if spec.caption { items.iter().map(|it| source.caption(it.clip).to_owned()).collect() } else { Vec::new() },
        clip_index: items.iter().map(|it| it.clip).collect(),
        frame_index: items.into_iter().map(|it| it.frames).collect(),
    })
}
