//! Projection heads. `DinoHead` is DINO's: a 3-layer MLP (GELU) to a
//! bottleneck, L2 normalisation, then a weight-normalised linear layer
//! without bias (`last_layer.weight_g` * `last_layer.weight_v` / ||v||),
//! whose gain is fixed at 1 when `norm_last_layer`. Names follow DINO's
//! checkpoints (`mlp.0`, `mlp.2`, `mlp.4`, `last_layer.weight_g/_v`).

use tch::nn::{self, Module};
use tch::Tensor;

#[derive(Debug)]
pub struct DinoHead {
    mlp: Vec<nn::Linear>,
    pub weight_g: Tensor,
    pub weight_v: Tensor,
}

impl DinoHead {
    pub fn new(p: &nn::Path, input: i64, hidden: i64, bottleneck: i64, out: i64, norm_last_layer: bool) -> Self {
        let lin = |name: &str, i, o| {
            let cfg = nn::LinearConfig {
                ws_init: nn::Init::Randn { mean: 0.0, stdev: 0.02 },
                bs_init: Some(nn::Init::Const(0.0)),
                bias: true,
            };
            nn::linear(p / "mlp" / name, i, o, cfg)
        };
        let mlp = vec![lin("0", input, hidden), lin("2", hidden, hidden), lin("4", hidden, bottleneck)];
        let last = p / "last_layer";
        let weight_v = last.var("weight_v", &[out, bottleneck], nn::Init::Randn { mean: 0.0, stdev: 0.02 });
        let weight_g = if norm_last_layer {
            last.ones_no_train("weight_g", &[out, 1])
        } else {
            last.var("weight_g", &[out, 1], nn::Init::Const(1.0))
        };
        Self { mlp, weight_g, weight_v }
    }

    pub fn forward(&self, x: &Tensor) -> Tensor {
        let mut h = x.shallow_clone();
        for (i, layer) in self.mlp.iter().enumerate() {
            h = layer.forward(&h);
            if i + 1 < self.mlp.len() {
                h = h.gelu("none");
            }
        }
        let h = l2_normalize(&h);
        let w = &self.weight_g * &self.weight_v / self.weight_v.norm_scalaropt_dim(2, [1], true);
        h.matmul(&w.tr())
    }
}

pub fn l2_normalize(x: &Tensor) -> Tensor {
    x / x.norm_scalaropt_dim(2, [-1], true).clamp_min(1e-12)
}
