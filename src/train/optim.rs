//! AdamW (Loshchilov & Hutter) with two parameter groups: weight decay on
//! weight matrices/kernels only, none on biases and 1-D parameters (norms,
//! tokens are N-D and do decay, as in DINO's `get_params_groups`).
//! Written out (rather than tch's optimiser) because its moments must go
//! into checkpoints for exact resume. Also: per-tensor gradient clipping as
//! DINO does, and global-norm clipping.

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

    /// p <- p - lr * (wd * p + m_hat / (sqrt(v_hat) + eps)), skipping params without a gradient.
    pub fn step(&mut self, lr: f64, weight_decay: f64) {
        self.steps += 1;
        let bc1 = 1.0 - self.beta1.powi(self.steps as i32);
        let bc2 = 1.0 - self.beta2.powi(self.steps as i32);
        tch::no_grad(|| {
            for p in &mut self.params {
                let g = p.tensor.grad();
                if !g.defined() {
                    continue;
                }
                if p.decay && weight_decay > 0.0 {
                    let _ = p.tensor.g_mul_scalar_(1.0 - lr * weight_decay);
                }
                p.m.copy_(&(&p.m * self.beta1 + &g * (1.0 - self.beta1)));
                p.v.copy_(&(&p.v * self.beta2 + (&g * &g) * (1.0 - self.beta2)));
                let update = (&p.m / bc1) / ((&p.v / bc2).sqrt() + self.eps);
                let _ = p.tensor.g_sub_(&(update * lr));
            }
        });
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
        let squares = |gs: &[Tensor]| Tensor::stack(&gs.iter().map(|g| g.square().sum(Kind::Double)).collect::<Vec<_>>(), 0);
        let total = squares(&grads).sum(Kind::Double).sqrt();
        tch::no_grad(|| {
            if per_tensor > 0.0 {
                let norms = Tensor::stack(&grads.iter().map(|g| g.norm().to_kind(Kind::Double)).collect::<Vec<_>>(), 0);
                let coef = (per_tensor / (norms + 1e-6)).clamp_max(1.0);
                for (i, g) in grads.iter().enumerate() {
                    let _ = g.shallow_clone().g_mul_(&coef.get(i as i64));
                }
            }
            if global > 0.0 {
                let coef = (global / (squares(&grads).sum(Kind::Double).sqrt() + 1e-6)).clamp_max(1.0);
                for g in &grads {
                    let _ = g.shallow_clone().g_mul_(&coef);
                }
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
                p.m.copy_(get(&format!("adamw.m.{}", p.name))?);
                p.v.copy_(get(&format!("adamw.v.{}", p.name))?);
            }
            Ok(())
        })
    }
}
