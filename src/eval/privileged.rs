//! The `privileged` control: an image encoder trained by egossl with labels
//! the simulator gives for free, to show that the probe's visual pathway
//! works at the protocol's image size. Frames come from expert episodes
//! recorded as the demos are (random placements, noise on the executed
//! commands; every 2nd step), so arm poses and door openings are those BC
//! trains on and rollouts visit, rendered from the protocol's views;
//! the encoder (ResNet-18 at 64 px, random init) with a linear head
//! regresses the standardised desk offset (3), the task's handle position (3)
//! and the hand's position relative to it (3, as the `state` control reads it)
//! with MSE (Adam; bf16 autocast where the CPU multiplies bf16 in hardware) until the validation error (the last 10% of frames, whole
//! episodes) stops falling. The result is an ordinary encoder folder
//! (`config.json` + `model.safetensors`), so `eval`, `probe`, `embed` and
//! `attention` take it like any other.

use std::path::Path;

use anyhow::Result;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tch::nn::{self, Module, OptimizerConfig};
use tch::{Device, Kind, Tensor};

use super::kitchen::expert::{run_expert_perturbed, Perturbation};
use super::kitchen::{Kitchen, View};
use super::kitchen::task::Task;
use crate::config::Precision;
use crate::models::{Arch, ModelConfig};
use crate::encoder::{Encoder, Pooling};

#[derive(Clone, Debug, serde::Serialize)]
pub struct Settings {
    pub episodes: usize,
    /// Every `frame_every`-th step of each episode is a training frame.
    pub frame_every: usize,
    /// The most optimiser steps; training stops earlier once the validation error stops falling.
    pub max_steps: usize,
    /// Validation error is measured every this many steps; `patience` measurements without a 1% improvement stop training.
    pub check_every: usize,
    pub patience: usize,
    pub batch: i64,
    pub lr: f64,
    pub arch: Arch,
    pub img_size: i64,
    /// The training step's autocast precision (CPU: bf16 where the CPU multiplies bf16 in hardware, else fp32).
    pub precision: Precision,
}

impl Default for Settings {
    fn default() -> Self {
        Self { episodes: 200, frame_every: 2, max_steps: super::protocol::DEFAULT_PRIVILEGED_STEPS, check_every: 250, patience: 3, batch: 32, lr: 1e-3, arch: Arch::Resnet18, img_size: 64, precision: Self::fastest_precision() }
    }
}

impl Settings {
    /// The default settings with protocol `p`'s step budget.
    pub fn for_protocol(p: &super::protocol::Protocol) -> Self {
        Self { max_steps: p.privileged_steps, ..Self::default() }
    }

    /// bf16 on a CPU with native bf16 (1.7x the fp32 step, as good: docs/PERFORMANCE.md, FrankaKitchen table), else fp32.
    pub fn fastest_precision() -> Precision {
        if crate::train::amp::cpu_has_native_bf16() {
            Precision::Bf16
        } else {
            Precision::Fp32
        }
    }
}

/// What the encoder regresses per frame: desk offset (3), handle position (3), hand minus handle (3).
const LABELS: usize = 9;

/// Frames and labels [N, LABELS] (desk offset, handle position, hand minus handle) from `s.episodes`
/// expert episodes recorded as the demos are (with the task's `demo_noise` on the
/// executed commands), so the frames are those BC trains on and visits.
fn dataset(env: &mut Kitchen, views: &[View], horizon: usize, s: &Settings) -> Result<(Vec<image::RgbImage>, Vec<[f64; LABELS]>)> {
    let (mut frames, mut labels) = (Vec::new(), Vec::new());
    for e in 0..s.episodes as u64 {
        let seed = super::protocol::start_seed(super::protocol::Purpose::Privileged, 0, e);
        let placement = env.placement(seed)?;
        let view = views[e as usize % views.len()];
        let noise = Perturbation { sigma: env.task.demo_noise(), seed };
        run_expert_perturbed(env, &placement, horizon, Some(noise), |env, _| {
            if env.steps % s.frame_every == 0 {
                frames.push(env.render(view)?);
                let (d, h, r) = (env.placement.desk_offset, env.site_pos(env.handle_site), env.hand_from_handle());
                labels.push([d[0], d[1], d[2], h[0], h[1], h[2], r[0], r[1], r[2]]);
            }
            Ok(())
        })?;
    }
    Ok((frames, labels))
}

/// What the privileged encoder is a function of: its task and settings, the protocol's views, image size and horizon, and the evaluation code.
fn training_key(task: Task, views: &[View], image_size: usize, horizon: usize, s: &Settings) -> serde_json::Value {
    serde_json::json!({"task": task, "settings": s, "views": views, "render_size": image_size, "horizon": horizon, "code": super::fingerprint::cells()})
}

/// The privileged encoder for protocol `p` in `dir`, trained there first
/// (`Settings::for_protocol`) when it is missing or was trained for another
/// configuration (views, image size, horizon, settings or evaluation code).
pub fn train_if_missing(dir: &Path, p: &super::protocol::Protocol, task: Task, lease: std::time::Duration) -> Result<()> {
    train_if_missing_with(dir, p, task, lease, &Settings::for_protocol(p)).map(|_| ())
}

/// `train_if_missing` with `s`; true when it trained (false: the encoder was there, or another worker made it meanwhile).
pub fn train_if_missing_with(dir: &Path, p: &super::protocol::Protocol, task: Task, lease: std::time::Duration, s: &Settings) -> Result<bool> {
    // One trainer per folder: workers sharing a study wait for it, then find it present.
    let _claim = crate::claim::Claims::new(lease, "privileged").wait(dir, &format!("the {task} privileged encoder another worker is training"))?;
    let key = training_key(task, &p.views, p.image_size, p.horizon, s);
    if dir.join(crate::encoder::CONFIG).is_file() {
        let saved = std::fs::read_to_string(dir.join(crate::encoder::CONFIG)).ok().and_then(|t| crate::encoder::EncoderConfig::from_json(&t).ok()).and_then(|c| c.source.get("training_key").cloned());
        if saved.as_ref() == Some(&key) {
            println!("[privileged] encoder present at {}, trained for this configuration", dir.display());
            return Ok(false);
        }
        println!("[privileged] encoder at {} was trained for another configuration; training it again", dir.display());
    }
    train(dir, task, &p.views, p.image_size, p.horizon, s)?;
    Ok(true)
}

/// `egossl kitchen privileged`: trains the encoder for `task` at protocol `p`'s views, image size and horizon into `out` (which must not exist yet).
pub fn command(out: &Path, task: Task, p: &super::protocol::Protocol, precision: Option<Precision>, max_steps: Option<usize>) -> Result<()> {
    anyhow::ensure!(!out.exists(), "--out {} exists; give a new folder", out.display());
    let d = Settings::for_protocol(p);
    let s = Settings { precision: precision.unwrap_or(d.precision), max_steps: max_steps.unwrap_or(d.max_steps), ..d };
    let started = std::time::Instant::now();
    train(out, task, &p.views, p.image_size, p.horizon, &s)?;
    println!("[privileged] {:.0} s in all ({:?})", started.elapsed().as_secs_f64(), s.precision);
    Ok(())
}

/// Trains the privileged encoder for `task` on renders at `image_size` from `views` and writes it to `out`; returns the final validation MSE (standardised units).
pub fn train(out: &Path, task: Task, views: &[View], image_size: usize, horizon: usize, s: &Settings) -> Result<f64> {
    let mut env = Kitchen::new(image_size)?;
    env.set_task(task)?;
    println!("[privileged] rendering {} expert episodes of {task} from views {:?}", s.episodes, views.iter().map(|v| v.name()).collect::<Vec<_>>());
    let (frames, labels) = dataset(&mut env, views, horizon, s)?;
    let model = ModelConfig { arch: s.arch, img_size: s.img_size, ..ModelConfig::default() };
    let encoder = Encoder::random(&model, Device::Cpu, Pooling::Cls, 0)?;
    let images = crate::encoder::preprocess::batch(&frames, encoder.config.model.img_size as u32);
    let y = super::bc::rows(&labels);
    let (mean, std) = (y.mean_dim([0i64].as_slice(), true, Kind::Float), y.std_dim([0i64].as_slice(), true, true) + 1e-6);
    let y = (y - &mean) / &std;
    // The last 10% of the frames (whole episodes) are the validation split.
    let n = frames.len() as i64;
    let n_train = n * 9 / 10;
    let head_vs = nn::VarStore::new(Device::Cpu);
    let head = nn::linear(head_vs.root() / "head", encoder.config.embed_dim, LABELS as i64, Default::default());
    let mut opt = nn::Adam::default().build(encoder.var_store(), s.lr)?;
    let mut head_opt = nn::Adam::default().build(&head_vs, s.lr)?;
    let mut rng = ChaCha8Rng::seed_from_u64(0x7072_6976);
    let val = Tensor::arange_start(n_train, n, (Kind::Int64, Device::Cpu));
    let val_mse = |encoder: &Encoder| tch::no_grad(|| (head.forward(&encoder.embed(&images.index_select(0, &val))) - y.index_select(0, &val)).square().mean(Kind::Float).double_value(&[]));
    let bar = crate::progress::Progress::new(s.max_steps as u64, "privileged", "steps");
    let (mut best, mut since_best, mut steps) = (f64::INFINITY, 0, 0);
    for step in 1..=s.max_steps {
        let idx: Vec<i64> = (0..s.batch.min(n_train)).map(|_| rng.gen_range(0..n_train)).collect();
        let idx = Tensor::from_slice(&idx);
        let pred = crate::train::amp::autocast(s.precision, Device::Cpu, || head.forward(&encoder.forward_train(&images.index_select(0, &idx))));
        let loss = (pred.to_kind(Kind::Float) - y.index_select(0, &idx)).square().mean(Kind::Float);
        opt.zero_grad();
        head_opt.zero_grad();
        loss.backward();
        opt.step();
        head_opt.step();
        bar.inc(1);
        steps = step;
        if step % s.check_every != 0 {
            continue;
        }
        let v = val_mse(&encoder);
        bar.set_message(format!("loss {:.3}, validation {v:.3}", loss.double_value(&[])));
        if v < 0.99 * best {
            (best, since_best) = (v, 0);
        } else {
            since_best += 1;
        }
        if since_best >= s.patience {
            break;
        }
    }
    bar.finish();
    let val_mse = val_mse(&encoder);
    let source = [
        ("control".to_owned(), serde_json::json!("privileged")),
        ("task".to_owned(), serde_json::json!(task)),
        ("labels".to_owned(), serde_json::json!(format!("desk offset (3) + {} position (3) + hand minus it (3), standardised", task.site()))),
        ("settings".to_owned(), serde_json::to_value(s)?),
        ("views".to_owned(), serde_json::to_value(views)?),
        ("render_size".to_owned(), serde_json::json!(image_size)),
        ("frames".to_owned(), serde_json::json!(n)),
        ("val_mse".to_owned(), serde_json::json!(val_mse)),
        ("steps".to_owned(), serde_json::json!(steps)),
        ("training_key".to_owned(), training_key(task, views, image_size, horizon, s)),
    ];
    let mut encoder = encoder;
    encoder.config.source = source.into_iter().collect();
    encoder.save(out, None)?;
    println!("[privileged] {} frames, {steps} steps, validation MSE {val_mse:.3} (standardised; 1.0 = predicting the mean) -> {}", n, out.display());
    Ok(val_mse)
}

#[cfg(test)]
mod tests {
    use super::Settings;
    use crate::eval::kitchen::{Kitchen, View};
    use crate::eval::protocol::Protocol;

    /// The labels hold what the module says: the desk offset, the handle where the
    /// scene puts it, and the hand relative to it, which the expert closes to a few cm.
    #[test]
    fn the_labels_follow_the_desk_the_handle_and_the_hand_reaching_it() {
        let mut env = Kitchen::new(16).unwrap();
        let s = Settings { episodes: 1, frame_every: 1, ..Settings::default() };
        let (frames, labels) = super::dataset(&mut env, &[View::Left], 50, &s).unwrap();
        assert_eq!(frames.len(), labels.len());
        let first = labels[0];
        assert!(labels.iter().all(|l| l[..3] == first[..3]), "the desk does not move within an episode");
        assert!(first[..3].iter().all(|d| d.abs() <= 0.1), "desk offset {:?}", &first[..3]);
        let distance = |l: &[f64; super::LABELS]| (l[6] * l[6] + l[7] * l[7] + l[8] * l[8]).sqrt();
        assert!(distance(&first) > 0.2, "the hand starts far from the handle: {:.3} m", distance(&first));
        let closest = labels.iter().map(distance).fold(f64::INFINITY, f64::min);
        assert!(closest < 0.1, "the expert's hand came no closer than {closest:.3} m to the handle");
        // The sliding door's handle moves along +x as the expert opens it, at one height.
        let last = labels[labels.len() - 1];
        assert!(last[3] - first[3] > 0.3 && (last[5] - first[5]).abs() < 0.01, "handle from {:?} to {:?}", &first[3..6], &last[3..6]);
    }

    #[test]
    fn the_step_budget_is_the_protocols() {
        assert_eq!(Settings::for_protocol(&Protocol::quick()).max_steps, 500);
        assert_eq!(Settings::for_protocol(&Protocol::r3m()).max_steps, 6000);
        assert_eq!(Settings::default().max_steps, 6000);
    }
}
