//! The behaviour-cloning probe (R3M protocol): a frozen encoder's embedding
//! of the current frame, concatenated with the 9 joint positions, through
//! BatchNorm1d, an MLP 256-256 with tanh and a linear output whose initial
//! weights are scaled by 1e-2; MSE to the expert's action, Adam 1e-3, batch
//! 32. Demo-frame embeddings are computed once per (encoder, demo, view);
//! with fine-tuning the encoder runs on every batch and trains with the policy.

use anyhow::Result;
use tch::nn::{self, Module, ModuleT, OptimizerConfig};
use tch::{Device, Kind, Tensor};

pub use super::expert::rows;
use super::expert::{Demo, Episode};
use super::kitchen::{Kitchen, Placement, View};
use crate::export::Encoder;

/// Frames with eval preprocessing at the encoder's size: [T, 3, S, S].
pub fn preprocess_frames(encoder: &Encoder, frames: &[image::RgbImage]) -> Tensor {
    let size = encoder.config.model.img_size as u32;
    let inputs: Vec<f32> = frames.iter().flat_map(|f| crate::probe::eval_preprocess(f, size)).collect();
    Tensor::from_slice(&inputs).view([frames.len() as i64, 3, size as i64, size as i64])
}

/// Embeddings [T, D] of frames with eval preprocessing at the encoder's size.
pub fn embed_frames(encoder: &Encoder, frames: &[image::RgbImage]) -> Tensor {
    let rows: Vec<Tensor> = frames.chunks(64).map(|chunk| encoder.embed(&preprocess_frames(encoder, chunk).to_device(encoder.device())).to(Device::Cpu)).collect();
    Tensor::cat(&rows, 0)
}

/// What the policy reads for a batch of demo rows.
pub enum Inputs<'a> {
    /// Frozen encoder: embeddings concatenated with proprioception, [N, D + 9].
    Frozen(Tensor),
    /// Fine-tuning: the encoder runs on the preprocessed frames [N, 3, S, S]
    /// of each batch, with gradients, and is trained with the policy at `lr`.
    Finetune { encoder: &'a Encoder, images: Tensor, proprio: Tensor, lr: f64 },
}

impl Inputs<'_> {
    fn batch(&self, idx: &Tensor) -> Tensor {
        match self {
            Inputs::Frozen(x) => x.index_select(0, idx),
            Inputs::Finetune { encoder, images, proprio, .. } => {
                let emb = encoder.forward(&images.index_select(0, idx).to_device(encoder.device())).to(Device::Cpu);
                Tensor::cat(&[emb, proprio.index_select(0, idx)], 1)
            }
        }
    }

    fn rows(&self) -> i64 {
        match self {
            Inputs::Frozen(x) => x.size()[0],
            Inputs::Finetune { images, .. } => images.size()[0],
        }
    }

    /// Width of the policy's input.
    pub fn width(&self) -> i64 {
        match self {
            Inputs::Frozen(x) => x.size()[1],
            Inputs::Finetune { encoder, proprio, .. } => encoder.config.embed_dim + proprio.size()[1],
        }
    }
}

pub struct Policy {
    input: i64,
    vs: nn::VarStore,
    norm: nn::BatchNorm,
    layers: Vec<nn::Linear>,
}

impl Policy {
    pub fn new(input: i64, seed: i64) -> Self {
        tch::manual_seed(seed);
        let vs = nn::VarStore::new(Device::Cpu);
        let p = vs.root();
        let norm = nn::batch_norm1d(&p / "norm", input, Default::default());
        let layers = vec![
            nn::linear(&p / "fc1", input, 256, Default::default()),
            nn::linear(&p / "fc2", 256, 256, Default::default()),
            nn::linear(&p / "out", 256, 9, Default::default()),
        ];
        tch::no_grad(|| {
            let out = &layers[2];
            let _ = out.ws.shallow_clone().g_mul_scalar_(1e-2);
            if let Some(b) = &out.bs {
                let _ = b.shallow_clone().g_mul_scalar_(1e-2);
            }
        });
        Self { input, vs, norm, layers }
    }

    /// An independent copy (weights and BatchNorm statistics), e.g. for another thread.
    pub fn try_clone(&self) -> Result<Self> {
        let mut copy = Self::new(self.input, 0);
        copy.vs.copy(&self.vs)?;
        Ok(copy)
    }

    pub fn forward(&self, x: &Tensor, train: bool) -> Tensor {
        let h = self.norm.forward_t(x, train);
        let h = self.layers[0].forward(&h).tanh();
        let h = self.layers[1].forward(&h).tanh();
        self.layers[2].forward(&h)
    }

    /// Adam on MSE for `steps` minibatches of `batch` rows (the encoder too
    /// when fine-tuning); calls `on_step(step, loss, policy)` after each.
    pub fn fit(&self, inputs: &Inputs, y: &Tensor, steps: usize, batch: i64, lr: f64, seed: i64, mut on_step: impl FnMut(usize, f64, &Self) -> Result<()>) -> Result<()> {
        let mut opt = nn::Adam::default().build(&self.vs, lr)?;
        let mut encoder_opt = match inputs {
            Inputs::Finetune { encoder, lr, .. } => Some(nn::Adam::default().build(encoder.var_store(), *lr)?),
            Inputs::Frozen(_) => None,
        };
        tch::manual_seed(seed);
        let n = inputs.rows();
        for step in 1..=steps {
            let idx = Tensor::randint(n, [batch.min(n)], (Kind::Int64, Device::Cpu));
            let pred = self.forward(&inputs.batch(&idx), true);
            let loss = (pred - y.index_select(0, &idx)).square().mean(Kind::Float);
            opt.zero_grad();
            if let Some(e) = encoder_opt.as_mut() {
                e.zero_grad();
            }
            loss.backward();
            opt.step();
            if let Some(e) = encoder_opt.as_mut() {
                e.step();
            }
            on_step(step, loss.double_value(&[]), self)?;
        }
        Ok(())
    }
}

/// Training rows of demos for one view: inputs [N, D + 9] and actions [N, 9].
pub fn training_rows(encoder: &Encoder, demos: &[Demo], view: View) -> (Tensor, Tensor) {
    let (frames, proprio, actions) = demo_rows(demos, view, |f| embed_frames(encoder, f));
    (Tensor::cat(&[frames, proprio], 1), actions)
}

/// Per demo row of one view: `frames(demo frames)` [N, ...], proprioception [N, 9], actions [N, 9].
pub fn demo_rows(demos: &[Demo], view: View, frames: impl Fn(&[image::RgbImage]) -> Tensor) -> (Tensor, Tensor, Tensor) {
    let per_demo: Vec<(Tensor, Tensor, Tensor)> = demos
        .iter()
        .map(|demo| {
            let list = &demo.frames.iter().find(|(v, _)| *v == view).expect("demo has the view").1;
            (frames(list), rows(&demo.proprio), rows(&demo.actions))
        })
        .collect();
    let cat = |pick: fn(&(Tensor, Tensor, Tensor)) -> &Tensor| Tensor::cat(&per_demo.iter().map(pick).collect::<Vec<_>>(), 0);
    (cat(|t| &t.0), cat(|t| &t.1), cat(|t| &t.2))
}

/// Closed-loop env steps taken, and wall nanoseconds of the evaluations that took them (render + encoder + policy + physics, all workers), process-wide.
pub static ROLLOUT_STEPS: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
pub static ROLLOUT_NANOS: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);

/// One closed-loop episode of the policy from `placement` (the scene's shift already applied).
pub fn rollout(env: &mut Kitchen, encoder: &Encoder, policy: &Policy, view: View, placement: &Placement, horizon: usize) -> Result<Episode> {
    env.reset(placement);
    let mut max_opening = env.door_opening();
    for _ in 0..horizon {
        let frame = env.render(view)?;
        let emb = embed_frames(encoder, std::slice::from_ref(&frame));
        let x = Tensor::cat(&[emb, rows(&[env.proprio()])], 1);
        let action = tch::no_grad(|| policy.forward(&x, false));
        let action: Vec<f32> = Vec::<f32>::try_from(action.flatten(0, -1))?;
        env.step(&action.iter().map(|&a| a as f64).collect::<Vec<_>>());
        max_opening = max_opening.max(env.door_opening());
        if env.success() {
            break;
        }
    }
    ROLLOUT_STEPS.fetch_add(env.steps as u64, std::sync::atomic::Ordering::Relaxed);
    Ok(Episode { success: env.success(), steps: env.steps, max_opening })
}
