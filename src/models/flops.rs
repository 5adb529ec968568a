//! Floating-point operations of a forward pass, counted from an
//! architecture's shapes: 2 per multiply-add of every matmul and
//! convolution. Norms, activations, softmax, pooling and biases are left out
//! (a few per cent at these sizes), as the usual "GFLOPs" of a model card
//! leave them out. `egossl bench step` divides a step's count by its time
//! for the utilisation it prints (docs/PERFORMANCE.md).

use super::{Arch, Family, ModelConfig};

/// A convolution's multiply-adds x 2: `k` x `k` kernel, `out` x `out` output.
fn conv(cin: i64, cout: i64, k: i64, out: i64) -> f64 {
    2.0 * (cin * cout * k * k) as f64 * (out * out) as f64
}

/// Output side of a stride-2 layer that keeps the side at stride 1 (3 x 3 pad 1, 1 x 1, max pool 3 pad 1).
fn halved(side: i64) -> i64 {
    (side - 1) / 2 + 1
}

/// `depth` transformer blocks of `width` on `tokens` tokens, MLP `mlp_ratio` x
/// wide: per block the qkv and output projections (4 d²), the MLP (2 r d²)
/// per token, and the attention scores and their weighted sum (2 T² d).
pub fn transformer_blocks(width: i64, depth: i64, tokens: i64, mlp_ratio: i64) -> f64 {
    let (d, t) = (width as f64, tokens as f64);
    depth as f64 * 2.0 * ((4 + 2 * mlp_ratio) as f64 * t * d * d + 2.0 * t * t * d)
}

/// A ViT's patch embedding of `patches` patches of `patch` x `patch` pixels into `width`.
pub fn patch_embedding(width: i64, patch: i64, patches: i64) -> f64 {
    2.0 * (patches * 3 * patch * patch * width) as f64
}

/// A ResNet's forward at `img` x `img` (torchvision's v1.5: the stride on the 3 x 3 convolution).
fn resnet(layer3_blocks: usize, bottleneck: bool, img: i64) -> f64 {
    let blocks = if layer3_blocks == 2 { [2, 2, 2, 2] } else { [3, 4, 6, 3] };
    let mut side = halved(halved(img)); // the 7 x 7 stride-2 stem, then the stride-2 max pool
    let mut flops = conv(3, 64, 7, halved(img));
    let mut cin = 64;
    for (stage, &n) in blocks.iter().enumerate() {
        let width = 64 << stage;
        for b in 0..n {
            let out = if b == 0 && stage > 0 { halved(side) } else { side };
            let cout = if bottleneck { 4 * width } else { width };
            flops += if bottleneck { conv(cin, width, 1, side) + conv(width, width, 3, out) + conv(width, cout, 1, out) } else { conv(cin, width, 3, out) + conv(width, width, 3, out) };
            if b == 0 && (out != side || cin != cout) {
                flops += conv(cin, cout, 1, out);
            }
            (cin, side) = (cout, out);
        }
    }
    flops
}

/// The backbone's forward on one `img` x `img` image (a ViT at another size
/// than its own interpolates its positions, so only the token count changes).
pub fn forward(model: &ModelConfig, img: i64) -> f64 {
    let facts = model.arch.facts();
    match facts.family {
        Family::Vit => {
            let patches = (img / model.patch_size).pow(2);
            patch_embedding(facts.width, model.patch_size, patches) + transformer_blocks(facts.width, facts.depth, patches + 1, 4)
        }
        Family::ResNet { layer3_blocks, bottleneck } => resnet(layer3_blocks, bottleneck, img),
    }
}

/// The backbone's forward at its own input size.
pub fn forward_at_own_size(arch: Arch, patch_size: i64, img_size: i64) -> f64 {
    forward(&ModelConfig { arch, patch_size, img_size, ..Default::default() }, img_size)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Multiply-adds in billions, as model cards print "GFLOPs".
    fn gmacs(arch: Arch, patch: i64, img: i64) -> f64 {
        forward_at_own_size(arch, patch, img) / 2e9
    }

    #[test]
    fn counts_match_the_published_model_card_numbers() {
        // Multiply-adds in G as published: torchvision's weights (`_ops`) resnet18 1.81, resnet34 3.66,
        // resnet50 4.09, vit_b_16 17.56; the DeiT paper's ViT-Ti/16 1.3 and ViT-S/16 4.6 (one decimal).
        // Their counts include the classifier and a few small layers this one leaves out: within 2%,
        // plus half the last published digit.
        for (arch, published, digit) in [(Arch::Resnet18, 1.81, 0.01), (Arch::Resnet34, 3.66, 0.01), (Arch::Resnet50, 4.09, 0.01), (Arch::VitBase, 17.56, 0.01), (Arch::VitSmall, 4.6, 0.1), (Arch::VitTiny, 1.3, 0.1)] {
            let ours = gmacs(arch, 16, 224);
            assert!((ours - published).abs() <= 0.02 * published + digit / 2.0, "{arch}: {ours:.3} GMACs, published {published}");
        }
    }

    #[test]
    fn a_transformer_block_is_counted_by_hand() {
        // T = 2 tokens of width 3, MLP ratio 4: projections 4 * 2 * 9 = 72 and MLP 8 * 2 * 9 = 144 multiply-adds,
        // scores and weighted sum 2 * 4 * 3 = 24: 240 multiply-adds, 480 FLOPs.
        assert_eq!(transformer_blocks(3, 1, 2, 4), 480.0);
        assert_eq!(transformer_blocks(3, 5, 2, 4), 5.0 * 480.0);
    }
}
