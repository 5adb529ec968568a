//! Per-iteration schedules (DINO / MAE style): linear warm-up then cosine
//! for the learning rate; cosine for weight decay. Both reach their end
//! values exactly at the last step (`util::cosine`).

use serde::{Deserialize, Serialize};

use crate::util::cosine;

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Schedules {
    pub lr: f64,
    pub min_lr: f64,
    pub warmup_steps: u64,
    pub total_steps: u64,
    pub weight_decay: f64,
    pub weight_decay_end: f64,
    /// Hold lr (and weight decay) after the warm-up instead of the cosine.
    #[serde(default)]
    pub constant: bool,
}

impl Schedules {
    /// Learning rate at step: 0 -> lr linearly over the warm-up (lr reached
    /// at the first step after it), then cosine to min_lr at the last step.
    pub fn lr_at(&self, step: u64) -> f64 {
        if step < self.warmup_steps {
            return self.lr * step as f64 / self.warmup_steps as f64;
        }
        if self.constant {
            return self.lr;
        }
        cosine(self.lr, self.min_lr, step - self.warmup_steps, self.total_steps.saturating_sub(self.warmup_steps))
    }

    pub fn weight_decay_at(&self, step: u64) -> f64 {
        if self.constant {
            return self.weight_decay;
        }
        cosine(self.weight_decay, self.weight_decay_end, step, self.total_steps)
    }
}
