//! MAE and R3M pieces against values computed by hand from the papers'
//! formulas (plain f64 arithmetic in the test, not the library's code), the
//! sentence encoder against Python's transformers on the same weights, and
//! the encoders of both objectives through the eval path.

mod common;

use std::path::Path;

use egossl::config::Recipe;
use egossl::encoder::{Encoder, Pooling};
use egossl::objectives::Network;
use egossl::models::text::{locate, SentenceEncoder};
use egossl::models::vit::sincos_2d;
use egossl::objectives::mae::{gather_tokens, mae_loss, norm_pix_targets, patchify, random_masking, unpatchify};
use egossl::objectives::r3m::{language_loss, similarity, sparsity, tcn_loss, RewardModel};
use tch::nn::VarStore;
use tch::{Kind, Tensor};

fn close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol * b.abs().max(1.0)
}

fn values(t: &Tensor) -> Vec<f64> {
    Vec::<f64>::try_from(t.to_kind(Kind::Double).flatten(0, -1)).unwrap()
}

// ------------------------------------------------------------------ MAE

#[test]
fn masking_keeps_exactly_l_times_one_minus_r_patches_and_unshuffle_restores_order() {
    tch::manual_seed(1);
    let (b, l) = (5, 16);
    let keep = (16.0 * (1.0 - 0.75)) as i64; // 4
    let noise = Tensor::rand([b, l], (Kind::Float, tch::Device::Cpu));
    let (ids_keep, mask, ids_restore) = random_masking(&noise, keep);
    assert_eq!(ids_keep.size(), [b, keep]);
    for i in 0..b {
        let row = values(&mask.get(i));
        assert_eq!(row.iter().filter(|&&m| m == 0.0).count() as i64, keep);
        let kept: Vec<i64> = Vec::try_from(ids_keep.get(i)).unwrap();
        // The kept patches are the ones of smallest noise, and unmasked.
        let n = values(&noise.get(i));
        let mut order: Vec<usize> = (0..l as usize).collect();
        order.sort_by(|&x, &y| n[x].total_cmp(&n[y]));
        assert_eq!(kept, order[..keep as usize].iter().map(|&x| x as i64).collect::<Vec<_>>());
        for k in &kept {
            assert_eq!(row[*k as usize], 0.0);
        }
    }
    // Tokens numbered by position: kept tokens followed by placeholders (-1),
    // unshuffled with ids_restore, are back at their own positions.
    let positions = Tensor::arange(l, (Kind::Float, tch::Device::Cpu)).view([1, l, 1]).expand([b, l, 2], true).contiguous();
    let visible = gather_tokens(&positions, &ids_keep);
    let placeholders = Tensor::full([b, l - keep, 2], -1.0, (Kind::Float, tch::Device::Cpu));
    let restored = gather_tokens(&Tensor::cat(&[visible, placeholders], 1), &ids_restore);
    for i in 0..b {
        let r = values(&restored.get(i).select(1, 0));
        let m = values(&mask.get(i));
        for p in 0..l as usize {
            if m[p] == 0.0 {
                assert_eq!(r[p], p as f64, "kept token back in place");
            } else {
                assert_eq!(r[p], -1.0, "masked slot gets a mask token");
            }
        }
    }
}

#[test]
fn patchify_orders_patches_row_major_and_pixels_row_column_channel() {
    let p = 2;
    let (h, w) = (4, 6);
    let value = |c: i64, y: i64, x: i64| (c * 100 + y * 10 + x) as f64;
    let img: Vec<f32> = (0..3).flat_map(|c| (0..h).flat_map(move |y| (0..w).map(move |x| value(c, y, x) as f32))).collect();
    let img = Tensor::from_slice(&img).view([1, 3, h, w]);
    let patches = patchify(&img, p);
    assert_eq!(patches.size(), [1, (h / p) * (w / p), p * p * 3]);
    // Patch (row 1, column 2) is token 1 * 3 + 2; its element (i, j, c) is pixel (c, 2 + i, 4 + j).
    let token = values(&patches.get(0).get(5));
    for i in 0..p {
        for j in 0..p {
            for c in 0..3 {
                assert_eq!(token[((i * p + j) * 3 + c) as usize], value(c, p + i, 2 * p + j));
            }
        }
    }
    let back = unpatchify(&patches, p, h / p, w / p);
    assert_eq!(values(&back), values(&img));
}

#[test]
fn norm_pix_targets_have_zero_mean_and_unit_variance_per_patch() {
    tch::manual_seed(2);
    let patches = Tensor::rand([2, 7, 48], (Kind::Float, tch::Device::Cpu)) * 5.0 + 3.0;
    let t = norm_pix_targets(&patches);
    for b in 0..2 {
        for k in 0..7 {
            let v = values(&t.get(b).get(k));
            let n = v.len() as f64;
            let mean = v.iter().sum::<f64>() / n;
            let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0);
            assert!(mean.abs() < 1e-5, "mean {mean}");
            assert!((var - 1.0).abs() < 1e-3, "unbiased variance {var}");
        }
    }
}

#[test]
fn mae_loss_is_the_mean_squared_error_over_masked_patches_only() {
    // 1 image, 3 patches of 2 values; patches 1 and 2 masked.
    let pred = Tensor::from_slice(&[0.0f32, 0.0, 1.0, 2.0, 3.0, 0.0]).view([1, 3, 2]);
    let target = Tensor::from_slice(&[5.0f32, 5.0, 0.0, 0.0, 1.0, 1.0]).view([1, 3, 2]);
    let mask = Tensor::from_slice(&[0.0f32, 1.0, 1.0]).view([1, 3]);
    // Patch 1: (1 + 4) / 2 = 2.5; patch 2: (4 + 1) / 2 = 2.5; mean 2.5.
    let loss = mae_loss(&pred, &target, &mask).double_value(&[]);
    assert!(close(loss, 2.5, 1e-6), "{loss}");
    // Changing the visible patch's prediction leaves the loss unchanged.
    let perturbed = pred.copy();
    let _ = perturbed.get(0).get(0).fill_(100.0);
    assert_eq!(mae_loss(&perturbed, &target, &mask).double_value(&[]), loss);
    let _ = perturbed.get(0).get(1).fill_(100.0);
    assert!(mae_loss(&perturbed, &target, &mask).double_value(&[]) > loss + 1.0);
}

#[test]
fn sincos_position_embedding_matches_the_formula() {
    // dim 8 -> quarter 2, omega = [1, 10000^-0.5] = [1, 0.01]. Token 1 + (row 1 * 2 + column 0).
    let table = sincos_2d(8, 2, true);
    assert_eq!(table.size(), [1, 5, 8]);
    assert!(values(&table.get(0).get(0)).iter().all(|v| *v == 0.0), "CLS slot is zero");
    let row = values(&table.get(0).get(3));
    let (c, r) = (0.0f64, 1.0f64);
    let expected = [(c).sin(), (c * 0.01).sin(), c.cos(), (c * 0.01).cos(), r.sin(), (r * 0.01).sin(), r.cos(), (r * 0.01).cos()];
    for (a, e) in row.iter().zip(expected) {
        assert!(close(*a, e, 1e-6), "{row:?} vs {expected:?}");
    }
}

// ------------------------------------------------------------------ R3M

/// Embeddings [B, 5, D] from plain numbers.
fn embeddings(rows: &[[[f64; 2]; 5]]) -> Tensor {
    let flat: Vec<f32> = rows.iter().flat_map(|item| item.iter().flat_map(|z| z.iter().map(|v| *v as f32))).collect();
    Tensor::from_slice(&flat).view([rows.len() as i64, 5, 2])
}

fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

const ITEMS: [[[f64; 2]; 5]; 3] = [
    [[0.0, 0.0], [1.0, 1.0], [0.1, 0.2], [0.5, 0.4], [0.9, 0.8]],
    [[1.0, 0.0], [0.0, 2.0], [0.3, -0.2], [0.2, 0.7], [0.0, 1.5]],
    [[-1.0, 0.5], [0.5, 0.5], [-0.5, 0.0], [0.0, 0.3], [0.4, 0.4]],
];

#[test]
fn tcn_loss_matches_the_formula_by_hand() {
    let z = embeddings(&ITEMS);
    let eps = 1e-8;
    let b = ITEMS.len();
    // One negative from the clip before (batch rolled by 1: item i sees item i-1).
    let mut total = 0.0;
    for i in 0..b {
        let o = (i + b - 1) % b;
        let [_, _, s0, s1, s2] = ITEMS[i];
        let s = |a, c| (-dist(a, c)).exp();
        let first = -(eps + s(s2, s1) / (eps + s(s2, s1) + s(s2, s0) + s(s2, ITEMS[o][4]))).ln();
        let second = -(eps + s(s1, s0) / (eps + s(s1, s0) + s(s1, s2) + s(s1, ITEMS[o][2]))).ln();
        total += (first + second) / 2.0;
    }
    let expected = total / b as f64;
    let got = tcn_loss(&z, 1).double_value(&[]);
    assert!(close(got, expected, 1e-5), "{got} vs {expected}");
    // The similarity is the negative L2 distance.
    let a = Tensor::from_slice(&[3.0f32, 4.0]).view([1, 2]);
    assert!(close(similarity(&a, &a.zeros_like()).double_value(&[0]), -5.0, 1e-6));
}

#[test]
fn sparsity_terms_are_mean_l1_and_l2_norms() {
    let z = Tensor::from_slice(&[3.0f32, -4.0, 0.0, 1.0]).view([1, 2, 2]);
    let (l1, l2) = sparsity(&z);
    assert!(close(l1.double_value(&[]), (7.0 + 1.0) / 2.0, 1e-6));
    assert!(close(l2.double_value(&[]), (5.0 + 1.0) / 2.0, 1e-6));
}

#[test]
fn language_loss_matches_the_formula_by_hand() {
    // A reward model of width 1 whose weights make it linear on positive
    // inputs: score = relu(w . [e0, et, l]) through identity layers, with
    // w = (-1, -1, 2, 1, 0.5) and all embeddings positive.
    let vs = VarStore::new(tch::Device::Cpu);
    let reward = RewardModel::new(&(vs.root() / "lang"), 5, 1);
    let w = [-1.0f32, -1.0, 2.0, 1.0, 0.5];
    tch::no_grad(|| {
        for (name, mut t) in vs.variables() {
            if name == "lang.0.weight" {
                t.copy_(&Tensor::from_slice(&w).view([1, 5]));
            } else if name.ends_with("weight") {
                let _ = t.fill_(1.0);
            } else {
                let _ = t.fill_(if name == "lang.0.bias" { 10.0 } else { 0.0 });
            }
        }
    });
    let items: Vec<[[f64; 2]; 5]> = ITEMS.iter().map(|it| it.map(|z| [z[0] + 2.0, z[1] + 2.0])).collect();
    let sentence = [[0.3], [1.0], [0.6]];
    let valid = [1.0, 1.0, 0.0]; // the third caption is empty
    let score = |e0: [f64; 2], et: [f64; 2], l: f64| (10.0 + w[0] as f64 * e0[0] + w[1] as f64 * e0[1] + w[2] as f64 * et[0] + w[3] as f64 * et[1] + w[4] as f64 * l).max(0.0);
    let b = items.len();
    let mut total = 0.0;
    for i in 0..b {
        if valid[i] == 0.0 {
            continue;
        }
        let o = (i + b - 1) % b;
        let e0 = items[i][0];
        let mut per_item = 0.0;
        for (pos, neg) in [(1, 0), (3, 2), (4, 3)] {
            let l = sentence[i][0];
            let scores = [score(e0, items[i][pos], l), score(e0, items[i][neg], l), score(items[o][0], items[o][pos], l)];
            let denominator: f64 = scores.iter().map(|s| s.exp()).sum();
            per_item += -(scores[0].exp() / denominator).ln();
        }
        total += per_item / 3.0;
    }
    let expected = total / 2.0;
    let z = embeddings(&items);
    let l = Tensor::from_slice(&sentence.iter().map(|s| s[0] as f32).collect::<Vec<_>>()).view([3, 1]);
    let v = Tensor::from_slice(&valid.map(|x| x as f32));
    let got = language_loss(&reward, &z, &l, &v, 1).double_value(&[]);
    assert!(close(got, expected, 1e-5), "{got} vs {expected}");
}

// ----------------------------------------------------- sentence encoder

const SENTENCES: [&str; 5] = [
    "picks up the red cube",
    "opens the drawer",
    "a man walks past the table",
    "C puts the knife on the chopping board, then washes the cutting board and the bowl.",
    "x",
];

#[test]
fn minilm_embeddings_match_python_transformers() {
    let dir = locate(None).expect("the bootstrap installs all-MiniLM-L6-v2");
    let encoder = SentenceEncoder::load(&dir, 256, tch::Device::Cpu).unwrap();
    let script = r#"
import json, sys, torch
from transformers import AutoModel, AutoTokenizer
d = sys.argv[1]
tok = AutoTokenizer.from_pretrained(d)
model = AutoModel.from_pretrained(d).eval()
out = []
for s in json.loads(sys.argv[2]):
    enc = tok(s, return_tensors="pt")
    with torch.no_grad():
        h = model(**enc).last_hidden_state
    m = enc["attention_mask"].unsqueeze(-1).float()
    e = (h * m).sum(1) / m.sum(1)
    e = torch.nn.functional.normalize(e, dim=-1)
    out.append({"ids": enc["input_ids"][0].tolist(), "embedding": e[0].tolist()})
print(json.dumps(out))
"#;
    let python = Path::new(".deps/venv/bin/python");
    let output = std::process::Command::new(python)
        .args(["-c", script, dir.to_str().unwrap(), &serde_json::to_string(&SENTENCES).unwrap()])
        .output()
        .unwrap();
    assert!(output.status.success(), "python: {}", String::from_utf8_lossy(&output.stderr));
    let reference: Vec<serde_json::Value> = serde_json::from_slice(&output.stdout).unwrap();
    for (sentence, r) in SENTENCES.iter().zip(&reference) {
        let ids: Vec<u32> = serde_json::from_value(r["ids"].clone()).unwrap();
        assert_eq!(encoder.token_ids(sentence).unwrap(), ids, "{sentence}");
        let expected: Vec<f64> = serde_json::from_value(r["embedding"].clone()).unwrap();
        let got = values(&encoder.embed_uncached(sentence).unwrap());
        assert_eq!(got.len(), 384);
        let dot: f64 = got.iter().zip(&expected).map(|(a, b)| a * b).sum();
        let norms = got.iter().map(|a| a * a).sum::<f64>().sqrt() * expected.iter().map(|a| a * a).sum::<f64>().sqrt();
        assert!(dot / norms > 0.9999, "{sentence}: cosine {}", dot / norms);
        let max_diff = got.iter().zip(&expected).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
        assert!(max_diff < 1e-4, "{sentence}: max abs diff {max_diff}");
    }
}

#[test]
fn sentence_embeddings_are_cached_per_distinct_caption() {
    let mut encoder = SentenceEncoder::load(&locate(None).unwrap(), 256, tch::Device::Cpu).unwrap();
    let captions: Vec<String> = ["opens the box", "opens the box", "pushes the can", "opens the box"].map(String::from).to_vec();
    let e = encoder.embed(&captions).unwrap();
    assert_eq!(e.size(), [4, 384]);
    assert_eq!(encoder.cached(), 2);
    assert_eq!(values(&e.get(0)), values(&e.get(3)));
    assert!(values(&e.get(0)) != values(&e.get(2)));
}

// ------------------------------------------------ encoders through eval

#[test]
fn mae_and_r3m_encoders_load_from_checkpoints_in_the_eval_path() {
    let dir = tempfile::tempdir().unwrap();
    let (manifest, _, _) = common::prepared(dir.path());
    for (kind, arch, extra) in [("mae", "vit_tiny", "decoder_dim = 32\ndecoder_depth = 1\ndecoder_heads = 2\n"), ("r3m", "resnet18", "negatives = 1\nlang_hidden = 8\nlang_weight = 0.0\n")] {
        let text = format!(
            "[run]\nname = \"{kind}\"\ndevice = \"cpu\"\noutput_dir = \"{}\"\nepochs = 1\nmax_steps = 2\n[data]\nmanifest = \"{}\"\nbatch_size = 2\n[model]\narch = \"{arch}\"\nimg_size = 32\n[objective]\nkind = \"{kind}\"\n{extra}",
            dir.path().join("runs").display(),
            manifest.display()
        );
        let recipe = Recipe::parse(Path::new("t.toml"), &text, &[]).unwrap();
        let summary = egossl::train::train(&recipe, &egossl::train::TrainOptions { resume: None, progress: false, ..Default::default() }).unwrap();
        let ckpt = summary.final_checkpoint.unwrap();
        let trained = Encoder::from_checkpoint(&ckpt, &recipe, tch::Device::Cpu, Network::Teacher, Pooling::Cls).unwrap();
        let random = Encoder::random(&recipe.model, tch::Device::Cpu, Pooling::Cls, recipe.run.seed as i64).unwrap();
        let images = Tensor::ones([2, 3, 32, 32], (Kind::Float, tch::Device::Cpu));
        let a = trained.embed(&images);
        let b = random.embed(&images);
        assert_eq!(a.size()[0], 2);
        assert!((a - b).abs().max().double_value(&[]) > 1e-6, "{kind}: checkpoint weights reached the encoder");
        // Eval reuses results only for the same weights: the source names the checkpoint file's SHA-256.
        let sha256sum = std::process::Command::new("sha256sum").arg(ckpt.join("weights.safetensors")).output().unwrap();
        let expected = String::from_utf8(sha256sum.stdout).unwrap().split_whitespace().next().unwrap().to_owned();
        assert_eq!(trained.config.source["weights_sha256"], serde_json::json!(expected), "{kind}");
    }
}
