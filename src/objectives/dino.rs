//! DINO: self-distillation with no labels (Caron et al. 2021).
//!
//! Student and teacher share the architecture (backbone + DINO head). The
//! teacher sees the two global crops; its outputs are centred and
//! sharpened: q = softmax((t - c) / tau_t), with no gradient. The student
//! sees every crop: log p = log_softmax(s / tau_s). The loss is
//! sum(-q log p) averaged over all (teacher crop, student crop) pairs that
//! are not the same view. After each step the teacher is an EMA of the
//! student (momentum m: cosine 0.996 -> 1) and the centre moves towards the
//! batch mean of teacher outputs (c = 0.9 c + 0.1 mean, mean across ranks).

use std::collections::BTreeMap;

use anyhow::Result;
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

use serde::{Deserialize, Serialize};

use super::{require, term, Losses, Network, Objective, ObjectiveRecipe, Reduce, StepContext};
use crate::data::augment::CropSpec;
use crate::data::loader::{Batch, FrameDraw, SampleSpec};
use crate::models::heads::DinoHead;
use crate::models::{Backbone, ModelConfig};

/// The checkpoint prefixes of DINO's two stores and the path of the backbone
/// in each: the store layout and `encoder_prefix` both read them.
const STUDENT: &str = "student";
/// The most local crops a recipe may ask for.
pub const MAX_LOCAL_CROPS: usize = 32;
const TEACHER: &str = "teacher";
const BACKBONE: &str = "backbone";

/// DINO hyperparameters; defaults are the paper's (docs/OBJECTIVES.md).
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct DinoConfig {
    pub out_dim: i64,
    pub hidden_dim: i64,
    pub bottleneck_dim: i64,
    pub norm_last_layer: bool,
    pub teacher_temp: f64,
    pub warmup_teacher_temp: f64,
    pub warmup_teacher_temp_epochs: u32,
    pub student_temp: f64,
    pub center_momentum: f64,
    pub momentum_teacher: f64,
    pub freeze_last_layer_epochs: u32,
    pub global_crops: usize,
    pub local_crops: usize,
    pub global_size: u32,
    pub local_size: u32,
    pub global_scale: [f32; 2],
    pub local_scale: [f32; 2],
    /// Weight of the KoLeo regulariser on the student's backbone embeddings
    /// of the global crops (DINOv2's 0.1); 0, the DINO paper, switches it off.
    pub koleo_weight: f64,
}

impl Default for DinoConfig {
    fn default() -> Self {
        Self {
            out_dim: 65536,
            hidden_dim: 2048,
            bottleneck_dim: 256,
            norm_last_layer: true,
            teacher_temp: 0.04,
            warmup_teacher_temp: 0.04,
            warmup_teacher_temp_epochs: 0,
            student_temp: 0.1,
            center_momentum: 0.9,
            momentum_teacher: 0.996,
            freeze_last_layer_epochs: 1,
            global_crops: 2,
            local_crops: 8,
            global_size: 224,
            local_size: 96,
            global_scale: [0.4, 1.0],
            local_scale: [0.05, 0.4],
            koleo_weight: 0.0,
        }
    }
}

/// DINO's crops: colour jitter p 0.8, grayscale p 0.2, flip p 0.5, and the given blur and solarisation.
fn crop(size: u32, scale: [f32; 2], blur_p: f32, solarize_p: f32) -> CropSpec {
    CropSpec { flip_p: 0.5, jitter_p: 0.8, gray_p: 0.2, blur_p, solarize_p, ..CropSpec::plain(size, scale) }
}

/// DINO's first global crop: blur always.
pub fn global_crop_1(size: u32, scale: [f32; 2]) -> CropSpec {
    crop(size, scale, 1.0, 0.0)
}

/// DINO's second global crop: blur p 0.1, solarise p 0.2.
pub fn global_crop_2(size: u32, scale: [f32; 2]) -> CropSpec {
    crop(size, scale, 0.1, 0.2)
}

/// DINO's local crops: blur p 0.5.
pub fn local_crop(size: u32, scale: [f32; 2]) -> CropSpec {
    crop(size, scale, 0.5, 0.0)
}

/// Multi-crop: 2 global crops (blur p 1.0 / 0.1, solarise p 0 / 0.2) and
/// `local_crops` local crops (blur p 0.5), one frame per item.
pub fn sample_spec(cfg: &DinoConfig) -> SampleSpec {
    let mut crops = vec![global_crop_1(cfg.global_size, cfg.global_scale), global_crop_2(cfg.global_size, cfg.global_scale)];
    crops.extend((0..cfg.local_crops).map(|_| local_crop(cfg.local_size, cfg.local_scale)));
    SampleSpec { frames: FrameDraw::Single, crops, shared_crop: false, caption: false }
}

impl ObjectiveRecipe for DinoConfig {
    fn step_flops(&self, model: &ModelConfig, batch: usize) -> Option<f64> {
        use crate::models::flops;
        let width = model.arch.facts().width;
        let (h, b, o) = (self.hidden_dim, self.bottleneck_dim, self.out_dim);
        let head = 2.0 * (width * h + h * h + h * b + b * o) as f64;
        let crop = |size: u32| flops::forward(model, size as i64) + head;
        let globals = self.global_crops as f64 * crop(self.global_size);
        let student = globals + self.local_crops as f64 * crop(self.local_size);
        Some(batch as f64 * (3.0 * student + globals))
    }

    fn validate(&self, model: &ModelConfig, _batch_size: usize) -> Result<(), crate::util::FieldError> {
        let d = self;
        let unit_range = |r: [f32; 2]| 0.0 < r[0] && r[0] <= r[1] && r[1] <= 1.0;
        require(d.out_dim >= 2, "objective.out_dim", "must be at least 2")?;
        require(d.teacher_temp > 0.0 && d.teacher_temp <= 0.07 + 1e-12, "objective.teacher_temp", "must be in (0, 0.07]; above 0.07 DINO is unstable")?;
        require(d.warmup_teacher_temp > 0.0, "objective.warmup_teacher_temp", "must be > 0")?;
        require(d.student_temp > 0.0, "objective.student_temp", "must be > 0")?;
        require(d.koleo_weight >= 0.0, "objective.koleo_weight", "must be >= 0")?;
        require((0.0..1.0).contains(&d.center_momentum), "objective.center_momentum", "must be in [0, 1)")?;
        require((0.0..=1.0).contains(&d.momentum_teacher), "objective.momentum_teacher", "must be in [0, 1]")?;
        require(d.global_crops == 2, "objective.global_crops", "must be 2 (the teacher sees two global views)")?;
        require(unit_range(d.global_scale), "objective.global_scale", "must be [lo, hi] with 0 < lo <= hi <= 1")?;
        require(unit_range(d.local_scale), "objective.local_scale", "must be [lo, hi] with 0 < lo <= hi <= 1")?;
        require(d.global_size > 0 && d.local_size > 0, "objective.global_size", "crop sizes must be > 0")?;
        // DINO uses 2-10 local crops; each is a forward of the student per item, so a typo here would exhaust memory in the loader.
        require(d.local_crops <= MAX_LOCAL_CROPS, "objective.local_crops", format!("must be at most {MAX_LOCAL_CROPS} (got {})", d.local_crops))?;
        require(d.global_size <= 1024 && d.local_size <= 1024, "objective.global_size", "crop sizes must be at most 1024 px")?;
        let vit = model.arch.is_vit();
        require(!vit || d.global_size as i64 >= model.patch_size, "objective.global_size", format!("must be at least model.patch_size ({})", model.patch_size))?;
        require(
            !vit || d.local_crops == 0 || d.local_size as i64 >= model.patch_size,
            "objective.local_size",
            format!("must be at least model.patch_size ({}): a smaller crop has no patch", model.patch_size),
        )
    }

    fn sample_spec(&self, _model: &ModelConfig) -> SampleSpec {
        sample_spec(self)
    }

    fn encoder_prefix(&self, network: Network) -> String {
        match network {
            Network::Teacher => format!("{TEACHER}.{BACKBONE}."),
            Network::Student => format!("{STUDENT}.{BACKBONE}."),
        }
    }

    fn build(&self, model: &ModelConfig, device: Device) -> Result<Box<dyn Objective>> {
        Ok(Box::new(Dino::new(self, model, device)?))
    }
}

/// The DINO loss for student outputs of `n_crops` crops and teacher outputs
/// of the 2 global crops (rows grouped by crop, `batch` rows each).
pub fn dino_loss(student: &Tensor, teacher: &Tensor, center: &Tensor, student_temp: f64, teacher_temp: f64, n_crops: i64) -> Tensor {
    let log_p = (student / student_temp).log_softmax(-1, Kind::Float).chunk(n_crops, 0);
    let q = ((teacher - center) / teacher_temp).softmax(-1, Kind::Float).detach().chunk(2, 0);
    let mut total = Tensor::zeros([], (Kind::Float, student.device()));
    let mut pairs = 0;
    for (iq, q) in q.iter().enumerate() {
        for (v, lp) in log_p.iter().enumerate() {
            if v == iq {
                continue;
            }
            total += (-q * lp).sum_dim_intlist([-1i64].as_slice(), false, Kind::Float).mean(Kind::Float);
            pairs += 1;
        }
    }
    total / pairs as f64
}

/// The KoLeo regulariser (Sablayrolles et al. 2019, as DINOv2 uses it):
/// -mean_i log(min_{j != i} ||x_i - x_j|| + eps) over the L2-normalised rows
/// of `x` [N, D]. It grows when two rows coincide, so it spreads a batch's
/// features over the sphere and counters dimensional collapse.
pub fn koleo_loss(x: &Tensor) -> Tensor {
    let n = x.size()[0];
    let x = x / x.norm_scalaropt_dim(2, [-1i64].as_slice(), true).clamp_min(1e-8);
    let squared = (x.unsqueeze(1) - x.unsqueeze(0)).square().sum_dim_intlist([-1i64].as_slice(), false, Kind::Float);
    // The diagonal (a row's distance to itself) can never be the nearest
    // neighbour; the floor keeps sqrt's gradient finite for coinciding rows.
    let squared = squared + Tensor::eye(n, (Kind::Float, x.device())) * 1e4;
    let nearest = squared.clamp_min(1e-12).sqrt().min_dim(1, false).0;
    -(nearest + 1e-8).log().mean(Kind::Float)
}

/// Collapse monitors (DINO paper, Sec. 5.3): the mean entropy of the
/// teacher's sharpened distributions, and the entropy of their batch mean.
/// Uniform collapse: both near ln K. One-dimension collapse: both near 0.
/// Healthy: the first well below the second.
pub fn teacher_entropies(teacher: &Tensor, center: &Tensor, teacher_temp: f64) -> (Tensor, Tensor) {
    let q = ((teacher - center) / teacher_temp).softmax(-1, Kind::Float);
    let entropy = |p: &Tensor| -(p * p.clamp_min(1e-12).log()).sum_dim_intlist([-1i64].as_slice(), false, Kind::Float);
    let per_sample = entropy(&q).mean(Kind::Float);
    let of_mean = entropy(&q.mean_dim([0i64].as_slice(), false, Kind::Float));
    (per_sample, of_mean)
}

/// Teacher temperature at an epoch: linear warm-up, then constant.
pub fn teacher_temp(cfg: &DinoConfig, epoch: u64) -> f64 {
    let warm = cfg.warmup_teacher_temp_epochs as u64;
    if epoch >= warm || warm == 0 {
        return cfg.teacher_temp;
    }
    cfg.warmup_teacher_temp + (cfg.teacher_temp - cfg.warmup_teacher_temp) * epoch as f64 / warm as f64
}

/// One branch of DINO: a backbone with its head (the student or the teacher).
struct Branch {
    backbone: Backbone,
    head: DinoHead,
}

pub struct Dino {
    cfg: DinoConfig,
    student_vs: VarStore,
    teacher_vs: VarStore,
    student: Branch,
    teacher: Branch,
    pub center: Tensor,
    /// Teacher outputs of this step's micro-batches, for the centre update after the step.
    pending_teacher_out: Vec<Tensor>,
}

impl Dino {
    pub fn new(cfg: &DinoConfig, model: &ModelConfig, device: Device) -> Result<Self> {
        let cfg = cfg.clone();
        let build = |vs: &VarStore, drop_path: f64| -> Result<Branch> {
            let root = vs.root();
            let mut model = model.clone();
            model.drop_path = drop_path;
            let backbone = Backbone::new(&(&root / BACKBONE), &model)?;
            let head = DinoHead::new(&(&root / "head"), backbone.embed_dim(), cfg.hidden_dim, cfg.bottleneck_dim, cfg.out_dim, cfg.norm_last_layer);
            Ok(Branch { backbone, head })
        };
        let student_vs = VarStore::new(device);
        let student = build(&student_vs, model.drop_path)?;
        let mut teacher_vs = VarStore::new(device);
        let teacher = build(&teacher_vs, 0.0)?;
        teacher_vs.copy(&student_vs)?;
        teacher_vs.freeze();
        let center = Tensor::zeros([1, cfg.out_dim], (Kind::Float, device));
        Ok(Self { cfg, student_vs, teacher_vs, student, teacher, center, pending_teacher_out: Vec::new() })
    }

    fn momentum(&self, ctx: &StepContext) -> f64 {
        crate::util::cosine(self.cfg.momentum_teacher, 1.0, ctx.step, ctx.total_steps)
    }

    /// Backbone over crops grouped by resolution (one pass per crop size),
    /// then the head on all: (backbone embeddings, head outputs).
    fn forward(net: &Branch, crops: &[Tensor], train: bool) -> (Tensor, Tensor) {
        let mut outputs = Vec::new();
        let mut start = 0;
        while start < crops.len() {
            let size = crops[start].size()[2];
            let end = (start..crops.len()).find(|&i| crops[i].size()[2] != size).unwrap_or(crops.len());
            outputs.push(net.backbone.forward(&Tensor::cat(&crops[start..end], 0), train));
            start = end;
        }
        let embeddings = Tensor::cat(&outputs, 0);
        let head = net.head.forward(&embeddings);
        (embeddings, head)
    }

    /// EMA update of every teacher variable (BatchNorm statistics included)
    /// from the student's of the same name: t <- m t + (1 - m) s, as one
    /// multi-tensor kernel over all pairs.
    pub fn ema_update(&mut self, momentum: f64) {
        let student = self.student_vs.variables();
        let (teacher, sources): (Vec<Tensor>, Vec<Tensor>) = self.teacher_vs.variables().into_iter().filter_map(|(name, t)| student.get(&name).map(|s| (t, s.shallow_clone()))).unzip();
        tch::no_grad(|| crate::kernels::ema(&teacher, &sources, momentum)).expect("EMA over the teacher's own tensors");
    }

    /// c <- m c + (1 - m) * mean over the batch (and ranks) of teacher outputs.
    pub fn update_center(&mut self, teacher_out: &Tensor, reduce: &dyn Reduce) -> Result<()> {
        let mut sum = teacher_out.sum_dim_intlist([0i64].as_slice(), true, Kind::Float);
        reduce.all_reduce_sum(&mut sum)?;
        let mean = sum / (teacher_out.size()[0] as f64 * reduce.world_size() as f64);
        let m = self.cfg.center_momentum;
        self.center = (&self.center * m + mean * (1.0 - m)).detach();
        Ok(())
    }
}

impl Objective for Dino {
    fn trainable(&self) -> &VarStore {
        &self.student_vs
    }

    fn stores(&self) -> Vec<(&'static str, &VarStore)> {
        vec![(STUDENT, &self.student_vs), (TEACHER, &self.teacher_vs)]
    }

    fn loss(&mut self, batch: &Batch, ctx: &StepContext) -> Result<Losses> {
        let device = self.student_vs.device();
        let crops: Vec<Tensor> = batch.views.iter().map(|v| v.select(1, 0).to_device(device)).collect();
        let (student_emb, student_out) = Self::forward(&self.student, &crops, true);
        // Train mode as in DINO: BatchNorm (ResNet) uses batch statistics; the teacher has no drop-path.
        let (_, teacher_out) = tch::no_grad(|| Self::forward(&self.teacher, &crops[..2], true));
        let tau_t = teacher_temp(&self.cfg, ctx.epoch());
        let mut loss = dino_loss(&student_out, &teacher_out, &self.center, self.cfg.student_temp, tau_t, crops.len() as i64);
        let (entropy, mean_entropy) = teacher_entropies(&teacher_out, &self.center, tau_t);
        self.pending_teacher_out.push(teacher_out);
        let mut terms = BTreeMap::new();
        terms.insert("dino".to_owned(), term(&loss));
        if self.cfg.koleo_weight > 0.0 {
            // DINOv2: on the student's backbone embeddings, per global crop.
            let per_crop: Vec<Tensor> = student_emb.narrow(0, 0, 2 * crops[0].size()[0]).chunk(2, 0).iter().map(koleo_loss).collect();
            let koleo = Tensor::stack(&per_crop, 0).mean(Kind::Float);
            terms.insert("koleo".to_owned(), term(&koleo));
            loss = loss + koleo * self.cfg.koleo_weight;
        }
        terms.insert("teacher_entropy".to_owned(), term(&entropy));
        terms.insert("teacher_mean_entropy".to_owned(), term(&mean_entropy));
        Ok(Losses { total: loss, terms })
    }

    fn before_step(&mut self, ctx: &StepContext) {
        if ctx.epoch() < self.cfg.freeze_last_layer_epochs as u64 {
            for (name, t) in self.student_vs.variables() {
                if name.starts_with("head.last_layer") {
                    let mut g = t.grad();
                    if g.defined() {
                        let _ = g.zero_();
                    }
                }
            }
        }
    }

    fn after_step(&mut self, ctx: &StepContext, reduce: &dyn Reduce) -> Result<()> {
        let m = self.momentum(ctx);
        self.ema_update(m);
        if !self.pending_teacher_out.is_empty() {
            let outputs = Tensor::cat(&std::mem::take(&mut self.pending_teacher_out), 0);
            self.update_center(&outputs, reduce)?;
        }
        Ok(())
    }

    fn scalars(&self, ctx: &StepContext) -> BTreeMap<String, f64> {
        BTreeMap::from([
            ("momentum".to_owned(), self.momentum(ctx)),
            ("teacher_temp".to_owned(), teacher_temp(&self.cfg, ctx.epoch())),
        ])
    }

    fn state(&self) -> Vec<(String, Tensor)> {
        vec![("dino.center".to_owned(), self.center.shallow_clone())]
    }

    fn load_state(&mut self, state: &BTreeMap<String, Tensor>) -> Result<()> {
        let c = state.get("dino.center").ok_or_else(|| anyhow::anyhow!("checkpoint has no dino.center"))?;
        self.center = c.to_device(self.student_vs.device());
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::{teacher_temp, DinoConfig};

    #[test]
    fn the_teacher_temperature_warms_up_linearly_then_holds() {
        // DINO's defaults: 0.04 -> 0.07 over 30 epochs.
        let cfg = DinoConfig { warmup_teacher_temp: 0.04, teacher_temp: 0.07, warmup_teacher_temp_epochs: 30, ..DinoConfig::default() };
        for (epoch, want) in [(0, 0.04), (15, 0.055), (29, 0.069), (30, 0.07), (100, 0.07)] {
            assert!((teacher_temp(&cfg, epoch) - want).abs() < 1e-12, "epoch {epoch}: {}", teacher_temp(&cfg, epoch));
        }
        let none = DinoConfig { warmup_teacher_temp_epochs: 0, teacher_temp: 0.02, ..DinoConfig::default() };
        assert_eq!(teacher_temp(&none, 0), 0.02);
    }
}
