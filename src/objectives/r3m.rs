//! R3M: reusable representations for robot manipulation (Nair et al. 2022).
//!
//! Each item is five frames of one clip, [e0, eg, s0, s1, s2] (start, end,
//! and s0 < s1 <= s2), under one shared random crop, plus its caption
//! ("#C C" already removed by `prepare`). With z = encoder(frame) and the
//! similarity S(a, b) = -||a - b||_2:
//!
//! - time-contrastive: two InfoNCE terms, averaged. Anchor s2, positive s1,
//!   against s0 and s2 of `negatives` other clips; anchor s1, positive s0,
//!   against s2 and s0 of other clips:
//!   -log(eps + exp S+ / (eps + sum over candidates of exp S)), eps 1e-8;
//! - language: a reward MLP G(z_e0, z_t, l) on the frozen sentence
//!   embedding l scores progress. Positives (e0, eg), (e0, s1), (e0, s2)
//!   against (e0, e0), (e0, s0), (e0, s1) respectively and against the
//!   same pair of `negatives` other clips scored with this clip's sentence;
//!   InfoNCE (softmax cross-entropy) over raw scores, 3 terms averaged,
//!   items with an empty caption left out;
//! - sparsity: mean L1 and mean L2 norm of the embeddings (norms, not squares).
//!
//! Total = tcn_weight tcn + lang_weight lang + l1_weight l1 + l2_weight l2;
//! each term is logged unweighted; a zero weight skips the term (and, for
//! language, loading the sentence encoder). "Other clips" are the batch
//! rolled by 1..=negatives, so every item gets distinct negatives when the
//! batch is larger than `negatives`.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::Result;
use tch::nn::{self, Module, VarStore};
use tch::{Device, Kind, Tensor};

use serde::{Deserialize, Serialize};

use super::{require, term, Losses, Network, Objective, ObjectiveRecipe, StepContext};
use crate::data::augment::CropSpec;
use crate::data::loader::{Batch, FrameDraw, SampleSpec};
use crate::models::text::{self, SentenceEncoder};
use crate::models::{Backbone, ModelConfig};

/// The checkpoint prefix of R3M's store and the path of its encoder in it.
const STORE: &str = "r3m";
const ENCODER: &str = "encoder";

const EPS: f64 = 1e-8;

/// R3M hyperparameters; defaults are the paper's (docs/OBJECTIVES.md).
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct R3mConfig {
    /// Weights of the four terms; 0 switches a term off (R3M's ablations).
    pub tcn_weight: f64,
    pub lang_weight: f64,
    pub l1_weight: f64,
    pub l2_weight: f64,
    /// Negatives drawn from other clips of the batch, per term.
    pub negatives: usize,
    /// Frame-sampling window (R3M's alpha).
    pub alpha: f32,
    /// Hidden width of the language reward MLP.
    pub lang_hidden: i64,
    /// Folder with the sentence encoder's model.safetensors, tokenizer.json
    /// and config.json (default: all-MiniLM-L6-v2 from the bootstrap's venv).
    pub sentence_encoder: Option<PathBuf>,
    /// Longest tokenised caption (sentence-transformers' max_seq_length).
    pub max_tokens: usize,
}

impl Default for R3mConfig {
    fn default() -> Self {
        Self {
            tcn_weight: 1.0,
            lang_weight: 1.0,
            l1_weight: 1e-5,
            l2_weight: 1e-5,
            negatives: 3,
            alpha: 0.2,
            lang_hidden: 1024,
            sentence_encoder: None,
            max_tokens: 256,
        }
    }
}

/// R3M's rctraj augmentation: RandomResizedCrop(scale 0.2-1), shared across the item's frames.
pub fn crop(size: u32) -> CropSpec {
    CropSpec::plain(size, [0.2, 1.0])
}

/// Five frames per item (R3M's draw), one shared crop, the caption.
pub fn sample_spec(cfg: &R3mConfig, size: u32) -> SampleSpec {
    SampleSpec { frames: FrameDraw::R3m { alpha: cfg.alpha }, crops: vec![crop(size)], shared_crop: true, caption: true }
}

impl ObjectiveRecipe for R3mConfig {
    /// The visual encoder on every drawn frame; the frozen sentence encoder and the
    /// language head are left out (under 1% of a ResNet-50 step at 224).
    fn step_flops(&self, model: &ModelConfig, batch: usize) -> Option<f64> {
        let frames = self.sample_spec(model).frames.count() as f64;
        Some(batch as f64 * frames * 3.0 * crate::models::flops::forward(model, model.img_size))
    }

    fn validate(&self, _model: &ModelConfig, batch_size: usize) -> Result<(), crate::util::FieldError> {
        let r = self;
        for (w, field) in [(r.tcn_weight, "objective.tcn_weight"), (r.lang_weight, "objective.lang_weight"), (r.l1_weight, "objective.l1_weight"), (r.l2_weight, "objective.l2_weight")] {
            require(w >= 0.0 && w.is_finite(), field, "must be >= 0 (0 switches the term off)")?;
        }
        require(r.negatives >= 1, "objective.negatives", "must be at least 1")?;
        require(batch_size > r.negatives, "data.batch_size", "must exceed objective.negatives (negatives come from other clips of the batch)")?;
        require(r.alpha > 0.0 && r.alpha < 0.5, "objective.alpha", "must be in (0, 0.5)")?;
        require(r.lang_hidden >= 1, "objective.lang_hidden", "must be at least 1")?;
        require(r.max_tokens >= 3, "objective.max_tokens", "must be at least 3 ([CLS] text [SEP])")
    }

    fn sample_spec(&self, model: &ModelConfig) -> SampleSpec {
        sample_spec(self, model.img_size as u32)
    }

    /// The encoder, whichever network is asked for (R3M has one).
    fn encoder_prefix(&self, _network: Network) -> String {
        format!("{STORE}.{ENCODER}.")
    }

    fn build(&self, model: &ModelConfig, device: Device) -> Result<Box<dyn Objective>> {
        Ok(Box::new(R3m::new(self, model, device)?))
    }
}

/// S(a, b) = -||a - b||_2 per row: [B, D] x [B, D] -> [B].
pub fn similarity(a: &Tensor, b: &Tensor) -> Tensor {
    -(a - b).norm_scalaropt_dim(2, [-1i64].as_slice(), false)
}

/// The batch seen from `k` clips away: row i becomes row (i - k) mod B.
fn other(x: &Tensor, k: usize) -> Tensor {
    x.roll([k as i64], [0])
}

/// -log(eps + exp(pos) / (eps + exp(pos) + sum exp(neg))), per row.
fn info_nce_eps(pos: &Tensor, negs: &[Tensor]) -> Tensor {
    let mut denominator = pos.exp() + EPS;
    for n in negs {
        denominator += n.exp();
    }
    -((pos.exp() / denominator) + EPS).log()
}

/// The time-contrastive loss of embeddings [B, 5, D] ordered [e0, eg, s0, s1, s2].
pub fn tcn_loss(z: &Tensor, negatives: usize) -> Tensor {
    let (s0, s1, s2) = (z.select(1, 2), z.select(1, 3), z.select(1, 4));
    let mut negs_far = vec![similarity(&s2, &s0)];
    negs_far.extend((1..=negatives).map(|k| similarity(&s2, &other(&s2, k))));
    let mut negs_near = vec![similarity(&s1, &s2)];
    negs_near.extend((1..=negatives).map(|k| similarity(&s1, &other(&s0, k))));
    let first = info_nce_eps(&similarity(&s2, &s1), &negs_far);
    let second = info_nce_eps(&similarity(&s1, &s0), &negs_near);
    ((first + second) / 2.0).mean(Kind::Float)
}

/// L1 and L2 sparsity: mean over all embeddings of ||z||_1 and ||z||_2.
pub fn sparsity(z: &Tensor) -> (Tensor, Tensor) {
    let flat = z.reshape([-1, *z.size().last().expect("embeddings")]);
    let l1 = flat.abs().sum_dim_intlist([-1i64].as_slice(), false, Kind::Float).mean(Kind::Float);
    let l2 = flat.norm_scalaropt_dim(2, [-1i64].as_slice(), false).mean(Kind::Float);
    (l1, l2)
}

/// R3M's language reward model G: (2D + L) -> h, three times ReLU + h -> h,
/// ReLU + h -> 1.
pub struct RewardModel {
    layers: Vec<nn::Linear>,
}

impl RewardModel {
    pub fn new(p: &nn::Path, input: i64, hidden: i64) -> Self {
        let mut layers = vec![nn::linear(p / "0", input, hidden, Default::default())];
        for i in 1..=3 {
            layers.push(nn::linear(p / (2 * i), hidden, hidden, Default::default()));
        }
        layers.push(nn::linear(p / 8, hidden, 1, Default::default()));
        Self { layers }
    }

    /// Scores [B] for start embeddings, current embeddings and sentences.
    pub fn score(&self, e0: &Tensor, et: &Tensor, sentence: &Tensor) -> Tensor {
        let mut h = self.layers[0].forward(&Tensor::cat(&[e0, et, sentence], 1));
        for layer in &self.layers[1..] {
            h = layer.forward(&h.relu());
        }
        h.squeeze_dim(1)
    }
}

/// The language loss for embeddings [B, 5, D], sentence embeddings [B, L]
/// and a 0/1 float mask [B] of items whose caption is not empty.
pub fn language_loss(reward: &RewardModel, z: &Tensor, sentences: &Tensor, valid: &Tensor, negatives: usize) -> Tensor {
    let frame = |i| z.select(1, i);
    let e0 = frame(0);
    let mut total = Tensor::zeros([z.size()[0]], (Kind::Float, z.device()));
    for (positive, negative) in [(1, 0), (3, 2), (4, 3)] {
        let mut scores = vec![reward.score(&e0, &frame(positive), sentences), reward.score(&e0, &frame(negative), sentences)];
        scores.extend((1..=negatives).map(|k| reward.score(&other(&e0, k), &other(&frame(positive), k), sentences)));
        let scores = Tensor::stack(&scores, 1);
        total += scores.logsumexp([1i64].as_slice(), false) - scores.select(1, 0);
    }
    let per_item = total / 3.0;
    (per_item * valid).sum(Kind::Float) / valid.sum(Kind::Float).clamp_min(1.0)
}

pub struct R3m {
    cfg: R3mConfig,
    vs: VarStore,
    encoder: Backbone,
    reward: RewardModel,
    sentences: Option<SentenceEncoder>,
}

impl R3m {
    pub fn new(cfg: &R3mConfig, model: &ModelConfig, device: Device) -> Result<Self> {
        let cfg = cfg.clone();
        let vs = VarStore::new(device);
        let root = vs.root();
        let encoder = Backbone::new(&(&root / ENCODER), model)?;
        let sentences = if cfg.lang_weight > 0.0 {
            Some(SentenceEncoder::load(&text::locate(cfg.sentence_encoder.as_deref())?, cfg.max_tokens, device)?)
        } else {
            None
        };
        let lang_dim = sentences.as_ref().map(|s| s.dim()).unwrap_or(384);
        let reward = RewardModel::new(&(&root / "lang_reward"), 2 * encoder.embed_dim() + lang_dim, cfg.lang_hidden);
        Ok(Self { cfg, vs, encoder, reward, sentences })
    }

    /// Embeddings [B, 5, D] of a batch's five frames.
    fn embed(&self, frames: &Tensor, train: bool) -> Tensor {
        let (b, f) = (frames.size()[0], frames.size()[1]);
        let flat = frames.flatten(0, 1);
        self.encoder.forward(&flat, train).view([b, f, -1])
    }
}

impl Objective for R3m {
    fn trainable(&self) -> &VarStore {
        &self.vs
    }

    fn stores(&self) -> Vec<(&'static str, &VarStore)> {
        vec![(STORE, &self.vs)]
    }

    fn loss(&mut self, batch: &Batch, _ctx: &StepContext) -> Result<Losses> {
        let device = self.vs.device();
        let z = self.embed(&batch.views[0].to_device(device), true);
        let c = &self.cfg;
        let mut terms = BTreeMap::new();
        let mut total = Tensor::zeros([], (Kind::Float, device));
        if c.tcn_weight > 0.0 {
            let tcn = tcn_loss(&z, c.negatives);
            terms.insert("tcn".to_owned(), term(&tcn));
            total += tcn * c.tcn_weight;
        }
        if let Some(encoder) = self.sentences.as_mut() {
            let l = encoder.embed(&batch.captions)?.to_device(device);
            let valid: Vec<f32> = batch.captions.iter().map(|s| (!s.trim().is_empty()) as u8 as f32).collect();
            let lang = language_loss(&self.reward, &z, &l, &Tensor::from_slice(&valid).to_device(device), c.negatives);
            terms.insert("lang".to_owned(), term(&lang));
            total += lang * c.lang_weight;
        }
        let (l1, l2) = sparsity(&z);
        terms.insert("l1".to_owned(), term(&l1));
        terms.insert("l2".to_owned(), term(&l2));
        total += l1 * c.l1_weight + l2 * c.l2_weight;
        Ok(Losses { total, terms })
    }

    fn scalars(&self, _ctx: &StepContext) -> BTreeMap<String, f64> {
        let cached = self.sentences.as_ref().map(|s| s.cached()).unwrap_or(0);
        BTreeMap::from([("sentences_cached".to_owned(), cached as f64)])
    }
}
