//! The learning check: k-NN and linear probes of frozen embeddings on a
//! property the synthetic data controls. Two probe sets:
//! - single-object renders from `synth` (`probe_objects/`), labelled by
//!   the object's shape, colour or pattern or the table's texture, all drawn
//!   independently (with lighting), so only that property's information
//!   helps (every third image held out);
//! - one frame per prepared clip (the narrated moment), labelled by the
//!   narrated object's shape or colour or the verb; every third video held
//!   out so no near-duplicate frames cross the split (or by the video
//!   itself, every third clip held out).
//! Images are resized and centre-cropped as eval does; cosine k-NN with
//! k = 5, majority vote, and logistic regression on standardised
//! embeddings. A trained encoder should beat the same architecture at
//! random initialisation; the effective rank of the embeddings tells how
//! many directions they use.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use tch::{Device, Tensor};

use crate::data::prepare::{read_manifest, ClipRecord};
use crate::synth::tabletop::caption_object;
use crate::data::video::{FrameSize, VideoReader};
use crate::encoder::Encoder;

#[derive(Debug, serde::Serialize)]
pub struct ProbeResult {
    pub accuracy: f64,
    pub chance: f64,
    pub train_items: usize,
    pub test_items: usize,
}

/// What a probe predicts. Clips carry `shape`, `colour`, `verb` and
/// `video`; the object renders carry `shape`, `colour`, `pattern`, `table`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum ProbeLabel {
    Shape,
    Colour,
    Pattern,
    Table,
    Verb,
    Video,
    /// Kitchen renders (`probe_kitchen_fixture/`): which fixture the camera looks at.
    Fixture,
    /// Kitchen renders (`probe_kitchen_door/`): the sliding door closed, half or open.
    Door,
}

impl ProbeLabel {
    /// As the CLI and the renders' `labels.csv` write it.
    pub fn name(self) -> &'static str {
        match self {
            ProbeLabel::Shape => "shape",
            ProbeLabel::Colour => "colour",
            ProbeLabel::Pattern => "pattern",
            ProbeLabel::Table => "table",
            ProbeLabel::Verb => "verb",
            ProbeLabel::Video => "video",
            ProbeLabel::Fixture => "fixture",
            ProbeLabel::Door => "door",
        }
    }
}

/// The label a clip's caption gives: `shape` / `colour` of the narrated
/// object, the action `verb` (first word), or the `video`; None when the
/// caption names no object, or for a label only the renders have.
pub fn label(r: &ClipRecord, property: ProbeLabel) -> Option<String> {
    let object = caption_object(&r.caption)?;
    let mut words = object.split_whitespace();
    match property {
        ProbeLabel::Colour => words.next().map(str::to_owned),
        ProbeLabel::Shape => words.nth(1).map(str::to_owned),
        ProbeLabel::Verb => r.caption.split_whitespace().next().map(str::to_owned),
        ProbeLabel::Video => Some(r.video_uid.clone()),
        ProbeLabel::Pattern | ProbeLabel::Table | ProbeLabel::Fixture | ProbeLabel::Door => None,
    }
}

/// Labelled images for a k-NN probe, with a fixed train/test split.
pub struct ProbeSet {
    pub images: Vec<image::RgbImage>,
    pub labels: Vec<String>,
    pub is_test: Vec<bool>,
    /// What the labels are, for reports.
    pub description: String,
}

impl ProbeSet {
    /// One frame per clip (the narrated moment), labelled by `property` of
    /// the narration; every third video is held out (for `video`, every
    /// third clip).
    pub fn from_clips(manifest: &Path, property: ProbeLabel) -> Result<Self> {
        if matches!(property, ProbeLabel::Pattern | ProbeLabel::Table | ProbeLabel::Fixture | ProbeLabel::Door) {
            bail!("`{}` is a label of the renders (--objects DIR), not of clips (clips: shape, colour, verb, video)", property.name());
        }
        let records = read_manifest(manifest)?;
        let root = manifest.parent().unwrap_or(Path::new("."));
        let labelled: Vec<(&ClipRecord, String)> = records.iter().filter_map(|r| label(r, property).map(|l| (r, l))).collect();
        if labelled.len() < 10 {
            bail!("only {} clips carry an object label; the probe needs synthetic data", labelled.len());
        }
        let mut videos: Vec<&str> = labelled.iter().map(|(r, _)| r.video_uid.as_str()).collect();
        videos.sort();
        videos.dedup();
        let mut set = Self { images: Vec::new(), labels: Vec::new(), is_test: Vec::new(), description: clip_label_description(property) };
        for (r, l) in labelled {
            let mut reader = VideoReader::open(&root.join(&r.clip), 1)?;
            let t = (r.narration_sec - r.start_sec).clamp(0.0, (r.frames.max(1) - 1) as f64 / r.fps);
            set.images.push(reader.frames_at(&[t], FrameSize::Native)?.remove(0));
            set.labels.push(l);
            let held_out = if property == ProbeLabel::Video { set.images.len() % 3 == 0 } else { videos.iter().position(|v| *v == r.video_uid).is_some_and(|i| i % 3 == 2) };
            set.is_test.push(held_out);
        }
        Ok(set)
    }

    /// The object renders `synth` writes (`labels.csv`: file, shape, colour,
    /// pattern, table), labelled by the `property` column; every third image
    /// is held out. `zoom` > 1 keeps the central 1/zoom of each render (the
    /// object is centred), so the object covers more of the encoder's patches.
    pub fn from_object_renders(dir: &Path, zoom: f32, property: &str) -> Result<Self> {
        let mut reader = csv::Reader::from_path(dir.join("labels.csv")).with_context(|| format!("no probe labels in {}", dir.display()))?;
        let headers = reader.headers()?.clone();
        let column = headers.iter().skip(1).position(|h| h == property).map(|i| i + 1).with_context(|| {
            let known: Vec<&str> = headers.iter().skip(1).collect();
            format!("{}: no label '{property}' (labels: {})", dir.join("labels.csv").display(), known.join(", "))
        })?;
        let what = match property {
            "table" => "table texture",
            "door" => "sliding door closed / half / open",
            "fixture" => "fixture in view",
            other => other,
        };
        let renders = dir.file_name().map(|n| n.to_string_lossy().to_string()).unwrap_or_default();
        let mut set = Self { images: Vec::new(), labels: Vec::new(), is_test: Vec::new(), description: format!("{what}, renders of {renders}") };
        for (i, row) in reader.records().enumerate() {
            let row = row?;
            let file = dir.join(&row[0]);
            let img = image::open(&file).with_context(|| format!("cannot read {}", file.display()))?.to_rgb8();
            set.images.push(zoom_centre(&img, zoom));
            set.labels.push(row[column].to_owned());
            set.is_test.push(i % 3 == 2);
        }
        Ok(set)
    }
}

fn clip_label_description(property: ProbeLabel) -> String {
    match property {
        ProbeLabel::Video => "video identity, clips (every third clip held out)".into(),
        ProbeLabel::Verb => "narrated verb, clips".into(),
        other => format!("narrated object {}, clips", other.name()),
    }
}

/// The central 1/zoom of an image (itself for zoom <= 1).
fn zoom_centre(img: &image::RgbImage, zoom: f32) -> image::RgbImage {
    if zoom <= 1.0 {
        return img.clone();
    }
    let (w, h) = ((img.width() as f32 / zoom).round() as u32, (img.height() as f32 / zoom).round() as u32);
    image::imageops::crop_imm(img, (img.width() - w) / 2, (img.height() - h) / 2, w, h).to_image()
}

/// Frozen embeddings (eval preprocessing at the encoder's size, its pooling),
/// L2-normalised: [N, D].
pub fn unit_embeddings(encoder: &Encoder, images: &[image::RgbImage]) -> Tensor {
    let emb = encoder.embed_images(images);
    &emb / emb.norm_scalaropt_dim(2, [1i64].as_slice(), true).clamp_min(1e-12)
}

/// The low-level baseline: each image as its normalised pixels at `size`
/// x `size` (eval crop), L2-normalised. What any useful encoder should beat.
pub fn pixel_embeddings(images: &[image::RgbImage], size: u32) -> Tensor {
    let emb = crate::encoder::preprocess::batch(images, size).view([images.len() as i64, -1]);
    &emb / emb.norm_scalaropt_dim(2, [1i64].as_slice(), true).clamp_min(1e-12)
}

/// Cosine k-NN (k = 5, majority vote, ties to the first label in sort order)
/// from the train split to the test split, on L2-normalised embeddings [N, D]
/// of the set's images.
pub fn knn_on_embeddings(emb: &Tensor, set: &ProbeSet) -> Result<ProbeResult> {
    let (train, test) = set.split()?;
    let sims = emb.index_select(0, &indices(&test)).matmul(&emb.index_select(0, &indices(&train)).tr());
    let k = 5.min(train.len() as i64);
    let (_, nearest) = sims.topk(k, 1, true, true);
    let mut correct = 0;
    for (row, &ti) in test.iter().enumerate() {
        let mut votes: BTreeMap<&str, usize> = BTreeMap::new();
        for j in 0..k {
            let tr = train[nearest.int64_value(&[row as i64, j]) as usize];
            *votes.entry(set.labels[tr].as_str()).or_default() += 1;
        }
        let best = votes.iter().rev().max_by_key(|(_, c)| **c).map(|(l, _)| *l).unwrap_or("");
        correct += (best == set.labels[ti]) as usize;
    }
    Ok(set.result(correct, &train, &test))
}

/// The linear probe: multinomial logistic regression on the embeddings [N, D],
/// standardised with the train split's mean and std, fitted full-batch
/// (Adam, lr 0.01, 500 steps, weight decay 1e-3, fixed seed; no tuning on
/// the test split), scored on the test split.
pub fn linear_on_embeddings(emb: &Tensor, set: &ProbeSet) -> Result<ProbeResult> {
    use tch::nn::{self, Module, OptimizerConfig};
    let (train, test) = set.split()?;
    let classes: Vec<&str> = set.labels.iter().map(String::as_str).collect::<std::collections::BTreeSet<_>>().into_iter().collect();
    let targets = |rows: &[usize]| Tensor::from_slice(&rows.iter().map(|&i| classes.iter().position(|c| *c == set.labels[i]).unwrap_or(0) as i64).collect::<Vec<_>>());
    let x_train = emb.index_select(0, &indices(&train)).to_kind(tch::Kind::Float);
    let mean = x_train.mean_dim([0i64].as_slice(), true, tch::Kind::Float);
    let std = x_train.std_dim([0i64].as_slice(), false, true).clamp_min(1e-6);
    let standardise = |x: &Tensor| (x.to_kind(tch::Kind::Float) - &mean) / &std;
    let (x_train, y_train) = (standardise(&x_train), targets(&train));
    tch::manual_seed(0);
    let vs = nn::VarStore::new(Device::Cpu);
    let layer = nn::linear(vs.root(), emb.size()[1], classes.len() as i64, Default::default());
    let mut opt = nn::Adam { wd: 1e-3, ..Default::default() }.build(&vs, 0.01)?;
    for _ in 0..500 {
        opt.backward_step(&layer.forward(&x_train).cross_entropy_for_logits(&y_train));
    }
    let predicted = tch::no_grad(|| layer.forward(&standardise(&emb.index_select(0, &indices(&test)))).argmax(1, false));
    let correct = predicted.eq_tensor(&targets(&test)).sum(tch::Kind::Int64).int64_value(&[]) as usize;
    Ok(set.result(correct, &train, &test))
}

/// How many directions the embeddings [N, D] really use: exp of the entropy
/// of the centred embeddings' variance spectrum (the normalised squared
/// singular values; Roy & Vetterli 2007). D for isotropic features, 1 when
/// all the variance lies along one direction.
pub fn effective_rank(emb: &Tensor) -> f64 {
    let emb = emb.to_kind(tch::Kind::Float);
    let centred = &emb - emb.mean_dim([0i64].as_slice(), true, tch::Kind::Float);
    let (_, singular, _) = centred.svd(true, false);
    let variance = singular.square();
    let p = &variance / variance.sum(tch::Kind::Float).clamp_min(1e-12);
    let entropy = -(&p * p.clamp_min(1e-12).log()).sum(tch::Kind::Float);
    entropy.exp().double_value(&[])
}

/// One row of a probe comparison: what was embedded, its 5-NN and linear
/// results and the embeddings' effective rank.
#[derive(Debug)]
pub struct ProbeRow {
    pub name: String,
    pub knn: ProbeResult,
    pub linear: ProbeResult,
    pub effective_rank: f64,
}

/// The learning check on `set`: the trained encoder, the same architecture
/// at random init and raw pixels (16 x 16), in that order.
pub fn compare(trained: (&str, &Encoder), random: &Encoder, set: &ProbeSet) -> Result<Vec<ProbeRow>> {
    let embedded = [
        (trained.0.to_owned(), unit_embeddings(trained.1, &set.images)),
        ("random init".to_owned(), unit_embeddings(random, &set.images)),
        ("raw pixels (16 x 16)".to_owned(), pixel_embeddings(&set.images, 16)),
    ];
    let mut rows = Vec::new();
    for (name, emb) in embedded {
        rows.push(ProbeRow { knn: knn_on_embeddings(&emb, set)?, linear: linear_on_embeddings(&emb, set)?, effective_rank: effective_rank(&emb), name });
    }
    Ok(rows)
}

fn indices(rows: &[usize]) -> Tensor {
    Tensor::from_slice(&rows.iter().map(|&i| i as i64).collect::<Vec<_>>())
}

impl ProbeSet {
    /// (train rows, test rows).
    fn split(&self) -> Result<(Vec<usize>, Vec<usize>)> {
        let (test, train): (Vec<usize>, Vec<usize>) = (0..self.labels.len()).partition(|&i| self.is_test[i]);
        if test.is_empty() || train.is_empty() {
            bail!("the probe needs both train and test items");
        }
        Ok((train, test))
    }

    /// Accuracy of `correct` test predictions; chance is the majority class of the test split.
    fn result(&self, correct: usize, train: &[usize], test: &[usize]) -> ProbeResult {
        let mut counts: BTreeMap<&str, usize> = BTreeMap::new();
        for &i in test {
            *counts.entry(self.labels[i].as_str()).or_default() += 1;
        }
        let chance = *counts.values().max().unwrap_or(&0) as f64 / test.len() as f64;
        ProbeResult { accuracy: correct as f64 / test.len() as f64, chance, train_items: train.len(), test_items: test.len() }
    }
}

/// What `egossl probe` embeds: the object renders in a folder, or one frame per clip.
pub enum ProbeSource {
    Objects { dir: PathBuf, zoom: f32, label: ProbeLabel },
    Clips { manifest: Option<PathBuf>, label: ProbeLabel },
}

/// `egossl probe`: the learning check of a run on `source`, printed as a table.
pub fn probe_run(run: &Path, source: &ProbeSource, pooling: crate::encoder::Pooling, network: crate::objectives::Network) -> Result<()> {
    let mut set = Vec::new();
    if let ProbeSource::Clips { manifest: Some(m), .. } = source {
        set.push(format!("data.manifest={}", m.display()));
    }
    let (ckpt, recipe, device) = crate::train::checkpoint::run_on_device(run, &set)?;
    let probe_set = match source {
        ProbeSource::Objects { dir, zoom, label } => ProbeSet::from_object_renders(dir, *zoom, label.name())?,
        ProbeSource::Clips { label, .. } => ProbeSet::from_clips(&recipe.data.manifest, *label)?,
    };
    let trained = crate::encoder::Encoder::from_checkpoint(&ckpt, &recipe, device, network, pooling)?;
    let random = crate::encoder::Encoder::random(&recipe.model, device, pooling, recipe.run.seed as i64)?;
    let net = if recipe.objective.has_two_networks() { format!(" ({network:?})").to_lowercase() } else { String::new() };
    let name = format!("trained {}{net}", ckpt.display());
    let rows = compare((&name, &trained), &random, &probe_set)?;
    let first = &rows[0].knn;
    println!("probe ({}, {pooling:?} pooling, {} train / {} test, chance {:.1}%): 5-NN | linear | effective rank", probe_set.description, first.train_items, first.test_items, 100.0 * first.chance);
    for r in &rows {
        println!("  {}: {:.1}% | {:.1}% | {:.1}", r.name, 100.0 * r.knn.accuracy, 100.0 * r.linear.accuracy, r.effective_rank);
    }
    Ok(())
}
