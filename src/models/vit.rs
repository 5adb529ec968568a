//! Vision Transformer (Dosovitskiy et al. 2021) as timm's
//! `VisionTransformer` builds it, with identical state-dict names
//! (`cls_token`, `pos_embed`, `patch_embed.proj`, `blocks.{i}.norm1`,
//! `blocks.{i}.attn.qkv`, `blocks.{i}.attn.proj`, `blocks.{i}.norm2`,
//! `blocks.{i}.mlp.fc1`, `blocks.{i}.mlp.fc2`, `norm`) so weights move to
//! and from PyTorch without a mapping table.
//!
//! Pre-norm blocks, qkv bias, LayerNorm eps 1e-6, GELU MLP of ratio 4,
//! stochastic depth (drop-path) in training. Inputs of any size multiple of
//! the patch: the trained position-embedding grid is resized bicubically.
//! The last block's attention (B x heads x N x N) can be returned, and heads
//! can be masked by zeroing the q/k/v weights that feed them. Attention runs
//! on libtorch's fused kernel except where its map is returned.

use tch::nn::{self, Module};
use tch::{Kind, Tensor};

#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct VitConfig {
    pub embed_dim: i64,
    pub depth: i64,
    pub heads: i64,
    pub patch_size: i64,
    /// Input size the position-embedding grid corresponds to.
    pub img_size: i64,
    pub mlp_ratio: i64,
    pub drop_path: f64,
}

impl VitConfig {
    pub fn grid(&self) -> i64 {
        self.img_size / self.patch_size
    }
}

/// What a forward pass returns.
pub struct VitOutput {
    /// CLS token after the final norm: the embedding, [B, D].
    pub cls: Tensor,
    /// Patch tokens after the final norm, [B, N, D].
    pub patches: Tensor,
    /// Softmaxed attention of the last block, [B, heads, 1 + N, 1 + N], when asked for.
    pub last_attention: Option<Tensor>,
}

#[derive(Debug)]
struct Attention {
    qkv: nn::Linear,
    proj: nn::Linear,
    heads: i64,
}

impl Attention {
    /// softmax(q k^T / sqrt(d_head)) v per head. Written out (matmul,
    /// softmax, matmul) when the attention map is wanted; otherwise
    /// libtorch's fused `scaled_dot_product_attention`, which never
    /// materialises the map (the same result to float rounding).
    fn forward(&self, x: &Tensor, keep_attention: bool) -> (Tensor, Option<Tensor>) {
        let (b, n, d) = x.size3().expect("tokens are [B, N, D]");
        let hd = d / self.heads;
        let qkv = self.qkv.forward(x).reshape([b, n, 3, self.heads, hd]).permute([2, 0, 3, 1, 4]);
        let (q, k, v) = (qkv.get(0), qkv.get(1), qkv.get(2));
        let (out, attn) = if keep_attention {
            let attn = (q.matmul(&k.transpose(-2, -1)) * (hd as f64).powf(-0.5)).softmax(-1, Kind::Float).to_kind(v.kind());
            (attn.matmul(&v), Some(attn))
        } else {
            (Tensor::scaled_dot_product_attention(&q, &k, &v, None::<Tensor>, 0.0, false, None, false), None)
        };
        (self.proj.forward(&out.transpose(1, 2).reshape([b, n, d])), attn)
    }
}

/// A pre-norm transformer block (also MAE's decoder block).
#[derive(Debug)]
pub struct Block {
    norm1: nn::LayerNorm,
    attn: Attention,
    norm2: nn::LayerNorm,
    fc1: nn::Linear,
    fc2: nn::Linear,
    drop_path: f64,
    /// Always the written-out attention (maps of every block; the fused path's reference in tests).
    explicit_attention: bool,
}

pub fn layer_norm(p: nn::Path, dim: i64) -> nn::LayerNorm {
    nn::layer_norm(p, vec![dim], nn::LayerNormConfig { eps: 1e-6, ..Default::default() })
}

/// Linear layers start as timm does: normal std 0.02, zero bias (timm's
/// `trunc_normal_` cuts at +-2, i.e. 100 standard deviations: the same draw in practice).
fn linear(p: nn::Path, i: i64, o: i64) -> nn::Linear {
    let cfg = nn::LinearConfig {
        ws_init: nn::Init::Randn { mean: 0.0, stdev: 0.02 },
        bs_init: Some(nn::Init::Const(0.0)),
        bias: true,
    };
    nn::linear(p, i, o, cfg)
}

/// Stochastic depth: drop the residual branch per sample with probability p.
pub fn drop_path(x: &Tensor, p: f64, train: bool) -> Tensor {
    if !train || p == 0.0 {
        return x.shallow_clone();
    }
    let keep = 1.0 - p;
    let shape: Vec<i64> = std::iter::once(x.size()[0]).chain(std::iter::repeat_n(1, x.dim() - 1)).collect();
    let mask = Tensor::empty(shape, (x.kind(), x.device())).bernoulli_float_(keep);
    x * mask / keep
}

impl Block {
    pub fn new(p: nn::Path, d: i64, heads: i64, mlp_ratio: i64, drop_path: f64) -> Self {
        let attn = Attention { qkv: linear(&p / "attn" / "qkv", d, 3 * d), proj: linear(&p / "attn" / "proj", d, d), heads };
        Self {
            norm1: layer_norm(&p / "norm1", d),
            attn,
            norm2: layer_norm(&p / "norm2", d),
            fc1: linear(&p / "mlp" / "fc1", d, mlp_ratio * d),
            fc2: linear(&p / "mlp" / "fc2", mlp_ratio * d, d),
            drop_path,
            explicit_attention: false,
        }
    }

    pub fn forward(&self, x: &Tensor, train: bool, keep_attention: bool) -> (Tensor, Option<Tensor>) {
        let (a, attn) = self.attn.forward(&self.norm1.forward(x), keep_attention || self.explicit_attention);
        let attn = attn.filter(|_| keep_attention);
        let x = x + drop_path(&a, self.drop_path, train);
        let m = self.fc2.forward(&self.fc1.forward(&self.norm2.forward(&x)).gelu("none"));
        (&x + drop_path(&m, self.drop_path, train), attn)
    }
}

/// MAE's fixed 2-D sin-cos position embedding, [1, (cls) + grid^2, dim]:
/// the first dim/2 channels encode the patch column, the rest its row, each
/// as [sin(pos * w_k), cos(pos * w_k)] with w_k = 10000^(-k / (dim/4));
/// the CLS slot is zero.
pub fn sincos_2d(dim: i64, grid: i64, cls: bool) -> Tensor {
    assert!(dim % 4 == 0, "sin-cos position embedding needs dim divisible by 4");
    let quarter = dim / 4;
    let omega: Vec<f64> = (0..quarter).map(|k| 1.0 / 10000f64.powf(k as f64 / quarter as f64)).collect();
    let mut rows = Vec::with_capacity(((grid * grid + 1) * dim) as usize);
    if cls {
        rows.extend(std::iter::repeat_n(0f32, dim as usize));
    }
    for r in 0..grid {
        for c in 0..grid {
            for pos in [c, r] {
                rows.extend(omega.iter().map(|w| (pos as f64 * w).sin() as f32));
                rows.extend(omega.iter().map(|w| (pos as f64 * w).cos() as f32));
            }
        }
    }
    let n = grid * grid + cls as i64;
    Tensor::from_slice(&rows).view([1, n, dim])
}

#[derive(Debug)]
pub struct VisionTransformer {
    pub cfg: VitConfig,
    cls_token: Tensor,
    pos_embed: Tensor,
    patch_embed: nn::Conv2D,
    blocks: Vec<Block>,
    norm: nn::LayerNorm,
}

impl VisionTransformer {
    pub fn new(p: &nn::Path, cfg: VitConfig) -> Self {
        let d = cfg.embed_dim;
        let n = cfg.grid() * cfg.grid();
        let conv = nn::ConvConfig { stride: cfg.patch_size, ..Default::default() };
        let patch_embed = nn::conv2d(p / "patch_embed" / "proj", 3, d, cfg.patch_size, conv);
        let cls_token = p.var("cls_token", &[1, 1, d], nn::Init::Randn { mean: 0.0, stdev: 1e-6 });
        let pos_embed = p.var("pos_embed", &[1, 1 + n, d], nn::Init::Randn { mean: 0.0, stdev: 0.02 });
        let blocks = (0..cfg.depth)
            .map(|i| {
                // Drop-path rate grows linearly with depth, as in timm and DINO.
                let rate = if cfg.depth > 1 { cfg.drop_path * i as f64 / (cfg.depth - 1) as f64 } else { cfg.drop_path };
                Block::new(p / "blocks" / i, cfg.embed_dim, cfg.heads, cfg.mlp_ratio, rate)
            })
            .collect();
        let norm = layer_norm(p / "norm", d);
        Self { cfg, cls_token, pos_embed, patch_embed, blocks, norm }
    }

    /// Patch embedding + CLS + position embedding (resized for the input grid).
    pub fn embed(&self, images: &Tensor) -> Tensor {
        let (cls, patches) = self.embed_parts(images);
        Tensor::cat(&[cls, patches], 1)
    }

    /// The CLS token [B, 1, D] and the patch tokens [B, hw, D] (row-major
    /// over the patch grid), each with its position embedding added; MAE
    /// masks the patch tokens before joining them.
    pub fn embed_parts(&self, images: &Tensor) -> (Tensor, Tensor) {
        let x = self.patch_embed.forward(images); // [B, D, h, w]
        let (b, d, h, w) = x.size4().expect("NCHW");
        let x = x.flatten(2, 3).transpose(1, 2); // [B, hw, D]
        let pos = self.position_embedding(h, w);
        let cls = (&self.cls_token + pos.narrow(1, 0, 1)).expand([b, 1, d], true);
        (cls, x + pos.narrow(1, 1, h * w))
    }

    /// Replaces the learned position embedding by MAE's fixed 2-D sin-cos
    /// table (not trained; still saved under `pos_embed`).
    pub fn use_fixed_sincos_position_embedding(&mut self) {
        let table = sincos_2d(self.cfg.embed_dim, self.cfg.grid(), true).to_device(self.pos_embed.device());
        tch::no_grad(|| self.pos_embed.copy_(&table));
        let _ = self.pos_embed.set_requires_grad(false);
    }

    /// The position embedding for an h x w patch grid: bicubic resize of the
    /// trained grid when it differs.
    pub fn position_embedding(&self, h: i64, w: i64) -> Tensor {
        let g = self.cfg.grid();
        if h == g && w == g {
            return self.pos_embed.shallow_clone();
        }
        let d = self.cfg.embed_dim;
        let cls = self.pos_embed.narrow(1, 0, 1);
        let grid = self.pos_embed.narrow(1, 1, g * g).reshape([1, g, g, d]).permute([0, 3, 1, 2]);
        let resized = grid.upsample_bicubic2d([h, w], false, None, None);
        let patches = resized.permute([0, 2, 3, 1]).reshape([1, h * w, d]);
        Tensor::cat(&[cls, patches], 1)
    }

    /// Runs the blocks on embedded tokens (MAE feeds visible tokens only).
    pub fn forward_tokens(&self, mut x: Tensor, train: bool, keep_attention: bool) -> (Tensor, Option<Tensor>) {
        let mut last = None;
        let n_blocks = self.blocks.len();
        for (i, block) in self.blocks.iter().enumerate() {
            let (y, attn) = block.forward(&x, train, keep_attention && i + 1 == n_blocks);
            x = y;
            last = attn.or(last);
        }
        (self.norm.forward(&x), last)
    }

    pub fn forward_full(&self, images: &Tensor, train: bool, keep_attention: bool) -> VitOutput {
        let (x, last_attention) = self.forward_tokens(self.embed(images), train, keep_attention);
        let n = x.size()[1];
        VitOutput { cls: x.select(1, 0), patches: x.narrow(1, 1, n - 1), last_attention }
    }

    /// Every block computes attention written out (matmul, softmax, matmul)
    /// instead of the fused kernel: slower, the same result to rounding.
    pub fn set_explicit_attention(&mut self, explicit: bool) {
        for block in &mut self.blocks {
            block.explicit_attention = explicit;
        }
    }

    pub fn num_blocks(&self) -> usize {
        self.blocks.len()
    }

    /// Zeroes the query, key and value weights (and biases) of every head of
    /// block `block` not in `keep`, as the seed paper masks heads: those heads
    /// then attend uniformly to zero values and contribute nothing.
    pub fn mask_heads(&self, block: usize, keep: &[i64]) {
        let attn = &self.blocks[block].attn;
        let d = self.cfg.embed_dim;
        let hd = d / self.cfg.heads;
        tch::no_grad(|| {
            for head in (0..self.cfg.heads).filter(|h| !keep.contains(h)) {
                for part in 0..3 {
                    let start = part * d + head * hd;
                    let _ = attn.qkv.ws.narrow(0, start, hd).fill_(0.0);
                    if let Some(bs) = &attn.qkv.bs {
                        let _ = bs.narrow(0, start, hd).fill_(0.0);
                    }
                }
            }
        });
    }
}
