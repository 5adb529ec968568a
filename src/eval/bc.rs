//! The behaviour-cloning probe (R3M protocol): a representation of the
//! current frame (a frozen encoder's embedding, or a control), concatenated
//! with the 9 joint positions, through BatchNorm1d, an MLP 256-256 with tanh
//! and a linear output whose initial weights are scaled by 1e-2; MSE to the
//! expert's action, Adam 1e-3, batch 32. Demo-frame features are computed
//! once per (representation, demo, view); with fine-tuning the encoder runs
//! on every batch and trains with the policy.
//!
//! Randomness is the cell's own: the policy's initial weights and every
//! minibatch come from a ChaCha generator seeded by the cell, so cloning a
//! policy or an encoder (for rollout workers, for the chosen checkpoint)
//! never changes what a cell trains on.

use anyhow::Result;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tch::nn::{self, Module, ModuleT, OptimizerConfig};
use tch::{Device, Kind, Tensor};

pub use super::demos::rows;
use super::demos::Demo;
use super::kitchen::{TaskState, View, TASK_STATE_LEN};
use crate::encoder::Encoder;

/// Side of the `pixels` control's downsampled frame.
pub const PIXELS_SIDE: u32 = 16;

/// The probe's controls: representations that need no pretrained encoder.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Control {
    /// The ground truth (no rendering): desk offset, task joint and the hand minus the task's handle site (`Kitchen::task_state`). The ceiling.
    State,
    /// Nothing beside proprioception (no rendering): the floor.
    Blind,
    /// The frame itself, downsampled to 16 x 16 x 3, in [0, 1].
    Pixels,
}

impl Control {
    pub fn name(self) -> &'static str {
        match self {
            Control::State => "state",
            Control::Blind => "blind",
            Control::Pixels => "pixels",
        }
    }
}

/// A control as `eval --controls` and a study row name it: a fixed
/// representation, or the `privileged` encoder egossl trains first.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum ControlName {
    State,
    Blind,
    Pixels,
    Privileged,
}

impl ControlName {
    pub fn name(self) -> &'static str {
        match self {
            ControlName::State => "state",
            ControlName::Blind => "blind",
            ControlName::Pixels => "pixels",
            ControlName::Privileged => "privileged",
        }
    }

    /// The fixed representation it names; None for `privileged`, which is an encoder.
    pub fn fixed(self) -> Option<Control> {
        match self {
            ControlName::State => Some(Control::State),
            ControlName::Blind => Some(Control::Blind),
            ControlName::Pixels => Some(Control::Pixels),
            ControlName::Privileged => None,
        }
    }
}

/// What the BC policy reads beside proprioception.
pub enum Representation {
    Encoder(Encoder),
    Control(Control),
}

impl Representation {
    /// Whether the policy needs the rendered frame (`state` and `blind` never render).
    pub fn needs_frames(&self) -> bool {
        !matches!(self, Representation::Control(Control::State | Control::Blind))
    }

    /// An encoder at random initialisation (`Encoder::random`, untrained).
    pub fn is_random_init(&self) -> bool {
        matches!(self, Representation::Encoder(e) if e.config.source.contains_key("random_init_seed"))
    }

    pub fn try_clone(&self) -> Result<Self> {
        Ok(match self {
            Representation::Encoder(e) => Representation::Encoder(e.try_clone()?),
            Representation::Control(c) => Representation::Control(*c),
        })
    }

    pub fn encoder(&self) -> Option<&Encoder> {
        match self {
            Representation::Encoder(e) => Some(e),
            Representation::Control(_) => None,
        }
    }

    /// What identifies the representation's output, for reusing eval cells: for an encoder, its weights themselves.
    pub fn key(&self) -> serde_json::Value {
        match self {
            Representation::Encoder(e) => serde_json::json!({"source": e.config.source, "model": e.config.model, "weights_sha256": e.weights_sha256(), "precision": e.precision}),
            Representation::Control(c) => serde_json::json!({"control": c.name()}),
        }
    }

    /// Features [N, D] of N steps: their frames (empty when `needs_frames` is false) and task states.
    pub fn features(&self, frames: &[image::RgbImage], states: &[TaskState]) -> Tensor {
        match self {
            Representation::Encoder(e) => e.embed_images(frames),
            Representation::Control(Control::State) => {
                let flat: Vec<f32> = states.iter().flat_map(|s| s.iter().map(|&v| v as f32)).collect();
                Tensor::from_slice(&flat).view([states.len() as i64, TASK_STATE_LEN as i64])
            }
            Representation::Control(Control::Blind) => Tensor::zeros([states.len() as i64, 0], (Kind::Float, Device::Cpu)),
            Representation::Control(Control::Pixels) => {
                let flat: Vec<f32> = frames
                    .iter()
                    .flat_map(|f| image::imageops::resize(f, PIXELS_SIDE, PIXELS_SIDE, image::imageops::FilterType::Triangle).into_raw().into_iter().map(|v| v as f32 / 255.0))
                    .collect();
                Tensor::from_slice(&flat).view([frames.len() as i64, (PIXELS_SIDE * PIXELS_SIDE * 3) as i64])
            }
        }
    }
}

/// What the policy reads for a batch of demo rows.
pub enum Inputs<'a> {
    /// Fixed features concatenated with proprioception, [N, D + 9].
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

/// U(-1/sqrt(fan_in), 1/sqrt(fan_in)) values for a tensor of `shape` (PyTorch's nn.Linear initialisation), from `rng`.
fn uniform_init(rng: &mut ChaCha8Rng, shape: &[i64], fan_in: i64) -> Tensor {
    let bound = 1.0 / (fan_in as f64).sqrt();
    let n: i64 = shape.iter().product();
    let v: Vec<f32> = (0..n).map(|_| rng.gen_range(-bound..bound) as f32).collect();
    Tensor::from_slice(&v).view(shape)
}

impl Policy {
    /// The architecture with zero weights (no randomness used).
    fn zeros(input: i64) -> Self {
        let vs = nn::VarStore::new(Device::Cpu);
        let p = vs.root();
        // PyTorch's BatchNorm1d starts at weight 1, bias 0 (tch's default draws the weight from torch's global generator).
        let norm = nn::batch_norm1d(&p / "norm", input, nn::BatchNormConfig { ws_init: nn::Init::Const(1.0), ..Default::default() });
        let zero = nn::LinearConfig { ws_init: nn::Init::Const(0.0), bs_init: Some(nn::Init::Const(0.0)), bias: true };
        let layers = vec![nn::linear(&p / "fc1", input, 256, zero), nn::linear(&p / "fc2", 256, 256, zero), nn::linear(&p / "out", 256, 9, zero)];
        Self { input, vs, norm, layers }
    }

    /// A fresh policy whose initial weights come from `seed` alone; the output layer scaled by 1e-2.
    pub fn new(input: i64, seed: u64) -> Self {
        let policy = Self::zeros(input);
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x706f_6c69_6379);
        tch::no_grad(|| {
            for (i, layer) in policy.layers.iter().enumerate() {
                let (out, fan_in) = (layer.ws.size()[0], layer.ws.size()[1]);
                let scale = if i == 2 { 1e-2 } else { 1.0 };
                layer.ws.shallow_clone().copy_(&(uniform_init(&mut rng, &[out, fan_in], fan_in) * scale));
                if let Some(b) = &layer.bs {
                    b.shallow_clone().copy_(&(uniform_init(&mut rng, &[out], fan_in) * scale));
                }
            }
        });
        policy
    }

    /// An independent copy (weights and BatchNorm statistics), e.g. for another thread.
    pub fn try_clone(&self) -> Result<Self> {
        let mut copy = Self::zeros(self.input);
        copy.vs.copy(&self.vs)?;
        Ok(copy)
    }

    pub fn forward(&self, x: &Tensor, train: bool) -> Tensor {
        let h = self.norm.forward_t(x, train);
        let h = self.layers[0].forward(&h).tanh();
        let h = self.layers[1].forward(&h).tanh();
        self.layers[2].forward(&h)
    }

    /// Mean squared action error on rows `x` (eval mode, no gradients).
    pub fn action_error(&self, x: &Tensor, y: &Tensor) -> f64 {
        tch::no_grad(|| (self.forward(x, false) - y).square().mean(Kind::Float).double_value(&[]))
    }

    /// Adam on MSE for `steps` minibatches of `batch` rows drawn by the
    /// cell's own generator (`seed`); the encoder too when fine-tuning.
    /// Calls `on_step(step, loss, policy)` after each.
    pub fn fit(&self, inputs: &Inputs, y: &Tensor, steps: usize, batch: i64, lr: f64, seed: u64, mut on_step: impl FnMut(usize, f64, &Self) -> Result<()>) -> Result<()> {
        let mut opt = nn::Adam::default().build(&self.vs, lr)?;
        let mut encoder_opt = match inputs {
            Inputs::Finetune { encoder, lr, .. } => Some(nn::Adam::default().build(encoder.var_store(), *lr)?),
            Inputs::Frozen(_) => None,
        };
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x6d69_6e69_6261_7463);
        let n = inputs.rows();
        for step in 1..=steps {
            let picks: Vec<i64> = (0..batch.min(n)).map(|_| rng.gen_range(0..n)).collect();
            let idx = Tensor::from_slice(&picks);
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

/// Per demo row of one view: `frames(demo frames, task states)` [N, ...], proprioception [N, 9], actions [N, 9].
pub fn demo_rows(demos: &[Demo], view: View, frames: impl Fn(&[image::RgbImage], &[TaskState]) -> Tensor) -> (Tensor, Tensor, Tensor) {
    let per_demo: Vec<(Tensor, Tensor, Tensor)> = demos
        .iter()
        .map(|demo| {
            let list = demo.frames.iter().find(|(v, _)| *v == view).map(|(_, f)| f.as_slice()).unwrap_or(&[]);
            (frames(list, &demo.states), rows(&demo.proprio), rows(&demo.actions))
        })
        .collect();
    let cat = |pick: fn(&(Tensor, Tensor, Tensor)) -> &Tensor| Tensor::cat(&per_demo.iter().map(pick).collect::<Vec<_>>(), 0);
    (cat(|t| &t.0), cat(|t| &t.1), cat(|t| &t.2))
}

/// Training rows of demos for one view: inputs [N, D + 9] and actions [N, 9].
pub fn training_rows(rep: &Representation, demos: &[Demo], view: View) -> (Tensor, Tensor) {
    let (features, proprio, actions) = demo_rows(demos, view, |f, s| rep.features(f, s));
    (Tensor::cat(&[features, proprio], 1), actions)
}
