//! AdamW (Loshchilov & Hutter) with two parameter groups: weight decay on
//! weight matrices/kernels only, none on biases and 1-D parameters (norms,
//! tokens are N-D and do decay, as in DINO's `get_params_groups`).
//! Its own type (rather than tch's optimiser) because its moments must go
//! into checkpoints for exact resume; the arithmetic is libtorch's fused
//! AdamW kernel, one call per group (`foreach`). Also: per-tensor gradient
//! clipping as DINO does, and global-norm clipping, on `_foreach_` kernels
//! with no host read.

use std::collections::BTreeMap;

use anyhow::{anyhow, Result};
use tch::nn::VarStore;
use tch::{Kind, Tensor};

pub struct Param {
    pub name: String,
    pub tensor: Tensor,
    pub decay: bool,
    m: Tensor,
    v: Tensor,
    /// This tensor's step count, a 0-d float on its device (the fused kernel's bias correction reads it there).
    step: Tensor,
}

pub struct AdamW {
    pub params: Vec<Param>,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub steps: i64,
}

/// DINO's rule: no weight decay for biases and any parameter of rank 1.
pub fn decays(name: &str, tensor: &Tensor) -> bool {
    !(name.ends_with(".bias") || tensor.dim() <= 1)
}

impl AdamW {
    pub fn new(vs: &VarStore, betas: [f64; 2]) -> Self {
        let mut named: Vec<(String, Tensor)> = vs.variables().into_iter().filter(|(_, t)| t.requires_grad()).collect();
        named.sort_by(|a, b| a.0.cmp(&b.0));
        let params = named
            .into_iter()
            .map(|(name, tensor)| Param {
                decay: decays(&name, &tensor),
                m: tensor.zeros_like().detach(),
                v: tensor.zeros_like().detach(),
                step: Tensor::zeros([], (Kind::Float, tensor.device())),
                name,
                tensor,
            })
            .collect();
        Self { params, beta1: betas[0], beta2: betas[1], eps: 1e-8, steps: 0 }
    }

    pub fn zero_grad(&mut self) {
        for p in &mut self.params {
            let mut g = p.tensor.grad();
            if g.defined() {
                let _ = g.zero_();
            }
        }
    }

    /// p <- p (1 - lr wd) - lr m_hat / (sqrt(v_hat) + eps), skipping params
    /// without a gradient: one fused kernel call per weight-decay group.
    pub fn step(&mut self, lr: f64, weight_decay: f64) {
        self.steps += 1;
        for decay in [true, false] {
            let group: Vec<&Param> = self.params.iter().filter(|p| p.decay == decay && p.tensor.grad().defined()).collect();
            let take = |f: fn(&Param) -> Tensor| group.iter().map(|p| f(p)).collect::<Vec<Tensor>>();
            let wd = if decay { weight_decay } else { 0.0 };
            let (params, grads) = (take(|p| p.tensor.shallow_clone()), take(|p| p.tensor.grad()));
            let (m, v, steps) = (take(|p| p.m.shallow_clone()), take(|p| p.v.shallow_clone()), take(|p| p.step.shallow_clone()));
            tch::no_grad(|| crate::kernels::fused_adamw(&params, &grads, &m, &v, &steps, lr, [self.beta1, self.beta2], wd, self.eps)).expect("fused AdamW on the optimiser's own tensors");
        }
        // Every tensor's count stays the optimiser's (what checkpoints save), gradient or not.
        for p in self.params.iter_mut().filter(|p| !p.tensor.grad().defined()) {
            let _ = p.step.g_add_scalar_(1.0);
        }
    }

    fn grads(&self) -> impl Iterator<Item = (&Param, Tensor)> {
        self.params.iter().map(|p| (p, p.tensor.grad())).filter(|(_, g)| g.defined())
    }

    /// The global L2 norm of all gradients before clipping, then DINO's
    /// per-tensor clipping (each gradient scaled to norm <= `per_tensor` on
    /// its own; 0: off) and global clipping (all scaled together to norm <=
    /// `global`, measured after the per-tensor clip; 0: off). Every norm and
    /// coefficient stays on the device, the returned norm (0-d, f64) too: no
    /// host read here, none per parameter tensor.
    pub fn clip_gradients(&self, per_tensor: f64, global: f64) -> Tensor {
        let grads: Vec<Tensor> = self.grads().map(|(_, g)| g).collect();
        if grads.is_empty() {
            return Tensor::zeros([], (Kind::Double, tch::Device::Cpu));
        }
        let norms = |gs: &[Tensor]| crate::kernels::norms(gs).expect("norms of the optimiser's gradients");
        let before = norms(&grads);
        let total = before.square().sum(Kind::Double).sqrt();
        tch::no_grad(|| {
            if per_tensor > 0.0 {
                let coef = (per_tensor / (&before + 1e-6)).clamp_max(1.0);
                crate::kernels::scale(&grads, &coef).expect("scaling the optimiser's gradients");
            }
            if global > 0.0 {
                let after = if per_tensor > 0.0 { norms(&grads).square().sum(Kind::Double).sqrt() } else { total.shallow_clone() };
                let coef = (global / (after + 1e-6)).clamp_max(1.0).expand([grads.len() as i64], false);
                crate::kernels::scale(&grads, &coef).expect("scaling the optimiser's gradients");
            }
        });
        total
    }
}

impl super::Stateful for AdamW {
    /// Moments and step count, for checkpoints.
    fn state(&self) -> Vec<(String, Tensor)> {
        let mut out = vec![("adamw.steps".to_owned(), Tensor::from(self.steps))];
        for p in &self.params {
            out.push((format!("adamw.m.{}", p.name), p.m.shallow_clone()));
            out.push((format!("adamw.v.{}", p.name), p.v.shallow_clone()));
        }
        out
    }

    fn load_state(&mut self, state: &BTreeMap<String, Tensor>) -> Result<()> {
        let get = |k: &str| state.get(k).ok_or_else(|| anyhow!("checkpoint lacks optimiser state `{k}`"));
        self.steps = get("adamw.steps")?.int64_value(&[]);
        tch::no_grad(|| -> Result<()> {
            for p in &mut self.params {
                let _ = p.step.fill_(self.steps as f64);
                p.m.copy_(get(&format!("adamw.m.{}", p.name))?);
                p.v.copy_(get(&format!("adamw.v.{}", p.name))?);
            }
            Ok(())
        })
    }
}
