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
use std::path::Path;

use anyhow::{bail, Context, Result};
use image::imageops::{self, FilterType};
use tch::{Device, Tensor};

use crate::data::augment::normalise_into;
use crate::data::prepare::{read_manifest, ClipRecord};
use crate::data::synth::caption_object;
use crate::data::video::{FrameSize, VideoReader};
use crate::export::Encoder;

#[derive(Debug, serde::Serialize)]
pub struct ProbeResult {
    pub accuracy: f64,
    pub chance: f64,
    pub train_items: usize,
    pub test_items: usize,
}

/// Resize so the short side is size * 256 / 224, centre-crop size (the R3M
/// eval protocol at any size), normalise: [3, size, size] floats.
pub fn eval_preprocess(img: &image::RgbImage, size: u32) -> Vec<f32> {
    let crop = eval_crop(img, size);
    let pixels: Vec<f32> = crop.into_raw().into_iter().map(|v| v as f32 / 255.0).collect();
    let mut out = Vec::with_capacity(pixels.len());
    normalise_into(&pixels, &mut out);
    out
}

/// The geometric part of eval preprocessing: resize the short side to
/// size * 256 / 224, centre-crop size x size.
pub fn eval_crop(img: &image::RgbImage, size: u32) -> image::RgbImage {
    let short = (size as f32 * 256.0 / 224.0).round() as u32;
    let (w, h) = img.dimensions();
    let scale = short as f32 / w.min(h) as f32;
    let (rw, rh) = (((w as f32 * scale).round() as u32).max(size), ((h as f32 * scale).round() as u32).max(size));
    let resized = imageops::resize(img, rw, rh, FilterType::CatmullRom);
    imageops::crop_imm(&resized, (rw - size) / 2, (rh - size) / 2, size, size).to_image()
}

/// The label a clip's caption gives: `shape` / `colour` of the narrated
/// object, or the action `verb` (first word).
pub fn label(r: &ClipRecord, property: &str) -> Option<String> {
    let object = caption_object(&r.caption)?;
    let mut words = object.split_whitespace();
    match property {
        "colour" => words.next().map(str::to_owned),
        "verb" => r.caption.split_whitespace().next().map(str::to_owned),
        "video" => Some(r.video_uid.clone()),
        _ => words.nth(1).map(str::to_owned),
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
    pub fn from_clips(manifest: &Path, property: &str) -> Result<Self> {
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
            let held_out = if property == "video" { set.images.len() % 3 == 0 } else { videos.iter().position(|v| *v == r.video_uid).is_some_and(|i| i % 3 == 2) };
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
        let what = if property == "table" { "table texture" } else { property };
        let mut set = Self { images: Vec::new(), labels: Vec::new(), is_test: Vec::new(), description: format!("{what}, single-object renders") };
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

fn clip_label_description(property: &str) -> String {
    match property {
        "video" => "video identity, clips (every third clip held out)".into(),
        "verb" => "narrated verb, clips".into(),
        _ => format!("narrated object {property}, clips"),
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

/// Frozen embeddings (eval preprocessing at `size`, the encoder's pooling),
/// L2-normalised: [N, D].
pub fn embed_images(encoder: &Encoder, images: &[image::RgbImage], size: u32) -> Tensor {
    let inputs: Vec<f32> = images.iter().flat_map(|img| eval_preprocess(img, size)).collect();
    let batch = Tensor::from_slice(&inputs).view([images.len() as i64, 3, size as i64, size as i64]);
    let chunks: Vec<Tensor> = batch.split(64, 0).iter().map(|b| encoder.embed(&b.to_device(encoder.device())).to(Device::Cpu)).collect();
    let emb = Tensor::cat(&chunks, 0);
    &emb / emb.norm_scalaropt_dim(2, [1i64].as_slice(), true).clamp_min(1e-12)
}

/// The low-level baseline: each image as its normalised pixels at `size`
/// x `size` (eval crop), L2-normalised. What any useful encoder should beat.
pub fn pixel_embeddings(images: &[image::RgbImage], size: u32) -> Tensor {
    let rows: Vec<f32> = images.iter().flat_map(|img| eval_preprocess(img, size)).collect();
    let emb = Tensor::from_slice(&rows).view([images.len() as i64, -1]);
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
pub fn compare(trained: (&str, &Encoder), random: &Encoder, set: &ProbeSet, size: u32) -> Result<Vec<ProbeRow>> {
    let embedded = [
        (trained.0.to_owned(), embed_images(trained.1, &set.images, size)),
        ("random init".to_owned(), embed_images(random, &set.images, size)),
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
