//! The behaviour-cloning probe (R3M protocol): a frozen encoder's embedding
//! of the current frame, concatenated with the 9 joint positions, through
//! BatchNorm1d, an MLP 256-256 with tanh and a linear output whose initial
//! weights are scaled by 1e-2; MSE to the expert's action, Adam 1e-3, batch
//! 32. Demo-frame embeddings are computed once per (encoder, demo, view).

use anyhow::Result;
use tch::nn::{self, Module, ModuleT, OptimizerConfig};
use tch::{Device, Kind, Tensor};

pub use super::expert::rows;
use super::expert::{Demo, Episode};
use super::kitchen::{Kitchen, Placement, View};
use crate::export::Encoder;

/// Embeddings [T, D] of frames with eval preprocessing at the encoder's size.
pub fn embed_frames(encoder: &Encoder, frames: &[image::RgbImage]) -> Tensor {
    let size = encoder.config.model.img_size as u32;
    let rows: Vec<Tensor> = frames
        .chunks(64)
        .map(|chunk| {
            let inputs: Vec<f32> = chunk.iter().flat_map(|f| crate::probe::eval_preprocess(f, size)).collect();
            let batch = Tensor::from_slice(&inputs).view([chunk.len() as i64, 3, size as i64, size as i64]).to_device(encoder.device());
            encoder.embed(&batch).to(Device::Cpu)
        })
        .collect();
    Tensor::cat(&rows, 0)
}

pub struct Policy {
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
        Self { vs, norm, layers }
    }

    pub fn forward(&self, x: &Tensor, train: bool) -> Tensor {
        let h = self.norm.forward_t(x, train);
        let h = self.layers[0].forward(&h).tanh();
        let h = self.layers[1].forward(&h).tanh();
        self.layers[2].forward(&h)
    }

    /// Adam on MSE for `steps` minibatches of `batch` rows; calls `on_step(step, loss, policy)` after each.
    pub fn fit(&self, x: &Tensor, y: &Tensor, steps: usize, batch: i64, lr: f64, seed: i64, mut on_step: impl FnMut(usize, f64, &Self) -> Result<()>) -> Result<()> {
        let mut opt = nn::Adam::default().build(&self.vs, lr)?;
        tch::manual_seed(seed);
        let n = x.size()[0];
        for step in 1..=steps {
            let idx = Tensor::randint(n, [batch.min(n)], (Kind::Int64, Device::Cpu));
            let pred = self.forward(&x.index_select(0, &idx), true);
            let loss = (pred - y.index_select(0, &idx)).square().mean(Kind::Float);
            opt.backward_step(&loss);
            on_step(step, loss.double_value(&[]), self)?;
        }
        Ok(())
    }
}

/// Training rows of demos for one view: inputs [N, D + 9] and actions [N, 9].
pub fn training_rows(encoder: &Encoder, demos: &[Demo], view: View) -> (Tensor, Tensor) {
    let mut xs = Vec::new();
    let mut ys = Vec::new();
    for demo in demos {
        let frames = &demo.frames.iter().find(|(v, _)| *v == view).expect("demo has the view").1;
        let emb = embed_frames(encoder, frames);
        let proprio = rows(&demo.proprio);
        xs.push(Tensor::cat(&[emb, proprio], 1));
        ys.push(rows(&demo.actions));
    }
    (Tensor::cat(&xs, 0), Tensor::cat(&ys, 0))
}

/// Closed-loop env steps taken and nanoseconds spent in them (render + encoder + policy + physics), process-wide.
pub static ROLLOUT_STEPS: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
pub static ROLLOUT_NANOS: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);

/// One closed-loop episode of the policy from `placement` (the scene's shift already applied).
pub fn rollout(env: &mut Kitchen, encoder: &Encoder, policy: &Policy, view: View, placement: &Placement, horizon: usize) -> Result<Episode> {
    env.reset(placement);
    let started = std::time::Instant::now();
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
    use std::sync::atomic::Ordering::Relaxed;
    ROLLOUT_STEPS.fetch_add(env.steps as u64, Relaxed);
    ROLLOUT_NANOS.fetch_add(started.elapsed().as_nanos() as u64, Relaxed);
    Ok(Episode { success: env.success(), steps: env.steps, max_opening })
}
