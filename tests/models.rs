//! Encoders and DINO maths against independently written expectations:
//! timm / torchvision key lists, attention properties, head masking, the
//! DINO loss computed by hand, centre and EMA formulas, schedules, AdamW.

use std::path::Path;

use egossl::config::Recipe;
use egossl::models::ModelConfig;
use egossl::models::{Backbone, VisionTransformer, VitConfig};
use egossl::objectives::dino::{dino_loss, koleo_loss, teacher_temp, Dino};

use egossl::util::cosine;
use egossl::objectives::{NoReduce, Objective, StepContext};
use egossl::train::optim::{decays, AdamW};
use egossl::train::schedule::Schedules;
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

fn shapes(vs: &VarStore) -> Vec<(String, Vec<i64>)> {
    let mut v: Vec<(String, Vec<i64>)> = vs.variables().into_iter().map(|(k, t)| (k, t.size())).collect();
    v.sort();
    v
}

/// timm `vit_small_patch16_224(num_classes=0)` state dict, written out by rule.
fn timm_vit_keys(d: i64, depth: i64, patch: i64, grid: i64) -> Vec<(String, Vec<i64>)> {
    let mut keys = vec![
        ("cls_token".to_string(), vec![1, 1, d]),
        ("pos_embed".to_string(), vec![1, 1 + grid * grid, d]),
        ("patch_embed.proj.weight".to_string(), vec![d, 3, patch, patch]),
        ("patch_embed.proj.bias".to_string(), vec![d]),
        ("norm.weight".to_string(), vec![d]),
        ("norm.bias".to_string(), vec![d]),
    ];
    for i in 0..depth {
        let b = |s: &str| format!("blocks.{i}.{s}");
        keys.extend([
            (b("norm1.weight"), vec![d]),
            (b("norm1.bias"), vec![d]),
            (b("attn.qkv.weight"), vec![3 * d, d]),
            (b("attn.qkv.bias"), vec![3 * d]),
            (b("attn.proj.weight"), vec![d, d]),
            (b("attn.proj.bias"), vec![d]),
            (b("norm2.weight"), vec![d]),
            (b("norm2.bias"), vec![d]),
            (b("mlp.fc1.weight"), vec![4 * d, d]),
            (b("mlp.fc1.bias"), vec![4 * d]),
            (b("mlp.fc2.weight"), vec![d, 4 * d]),
            (b("mlp.fc2.bias"), vec![d]),
        ]);
    }
    keys.sort();
    keys
}

#[test]
fn vit_small_has_timm_names_shapes_and_parameter_count() {
    let vs = VarStore::new(Device::Cpu);
    let _vit = VisionTransformer::new(&vs.root(), egossl::models::Arch::VitSmall.vit_config(16, 224).unwrap());
    assert_eq!(shapes(&vs), timm_vit_keys(384, 12, 16, 14));
    let count: i64 = vs.variables().values().map(|t| t.numel() as i64).sum();
    assert_eq!(count, 21_665_664, "timm: vit_small_patch16_224 without head");
    let vs = VarStore::new(Device::Cpu);
    let _vit = VisionTransformer::new(&vs.root(), egossl::models::Arch::VitBase.vit_config(8, 224).unwrap());
    assert_eq!(shapes(&vs), timm_vit_keys(768, 12, 8, 28));
}

/// torchvision resnet (fc removed) parameter and BN-buffer names, by rule.
fn torchvision_resnet_keys(blocks: [i64; 4], bottleneck: bool) -> Vec<(String, Vec<i64>)> {
    let mut keys = Vec::new();
    let bn = |keys: &mut Vec<(String, Vec<i64>)>, p: String, c: i64| {
        for s in ["weight", "bias", "running_mean", "running_var"] {
            keys.push((format!("{p}.{s}"), vec![c]));
        }
    };
    keys.push(("conv1.weight".to_string(), vec![64, 3, 7, 7]));
    bn(&mut keys, "bn1".into(), 64);
    let expansion = if bottleneck { 4 } else { 1 };
    let mut c_in = 64;
    for (l, &n) in blocks.iter().enumerate() {
        let width = 64 << l;
        for j in 0..n {
            let p = format!("layer{}.{j}", l + 1);
            if bottleneck {
                keys.push((format!("{p}.conv1.weight"), vec![width, c_in, 1, 1]));
                bn(&mut keys, format!("{p}.bn1"), width);
                keys.push((format!("{p}.conv2.weight"), vec![width, width, 3, 3]));
                bn(&mut keys, format!("{p}.bn2"), width);
                keys.push((format!("{p}.conv3.weight"), vec![width * 4, width, 1, 1]));
                bn(&mut keys, format!("{p}.bn3"), width * 4);
            } else {
                keys.push((format!("{p}.conv1.weight"), vec![width, c_in, 3, 3]));
                bn(&mut keys, format!("{p}.bn1"), width);
                keys.push((format!("{p}.conv2.weight"), vec![width, width, 3, 3]));
                bn(&mut keys, format!("{p}.bn2"), width);
            }
            if j == 0 && (l > 0 || bottleneck) {
                keys.push((format!("{p}.downsample.0.weight"), vec![width * expansion, c_in, 1, 1]));
                bn(&mut keys, format!("{p}.downsample.1"), width * expansion);
            }
            c_in = width * expansion;
        }
    }
    keys.sort();
    keys
}

fn model(arch: &str) -> ModelConfig {
    ModelConfig { arch: serde_json::from_value(serde_json::json!(arch)).unwrap(), patch_size: 16, img_size: 224, drop_path: 0.0, num_heads: None }
}

#[test]
fn resnets_have_torchvision_names_and_shapes() {
    for (arch, blocks, bottleneck, dim, params) in [
        ("resnet18", [2, 2, 2, 2], false, 512, 11_176_512i64),
        ("resnet50", [3, 4, 6, 3], true, 2048, 23_508_032),
    ] {
        let vs = VarStore::new(Device::Cpu);
        let net = Backbone::new(&vs.root(), &model(arch)).unwrap();
        assert_eq!(shapes(&vs), torchvision_resnet_keys(blocks, bottleneck), "{arch}");
        let trainable: i64 = vs.trainable_variables().iter().map(|t| t.numel() as i64).sum();
        assert_eq!(trainable, params, "{arch}: torchvision parameter count without fc");
        let out = net.forward(&Tensor::randn([2, 3, 64, 64], (Kind::Float, Device::Cpu)), false);
        assert_eq!(out.size(), vec![2, dim]);
    }
}

#[test]
fn resnet_batchnorm_updates_statistics_only_in_training() {
    let vs = VarStore::new(Device::Cpu);
    let net = Backbone::new(&vs.root(), &model("resnet18")).unwrap();
    let mean = || vs.variables()["bn1.running_mean"].copy();
    let before = mean();
    let x = Tensor::randn([2, 3, 32, 32], (Kind::Float, Device::Cpu)) + 3.0;
    let _ = net.forward(&x, false);
    assert!(mean().equal(&before), "eval mode must not touch running stats");
    let _ = net.forward(&x, true);
    assert!(!mean().equal(&before), "train mode updates running stats");
}

fn tiny_vit(vs: &VarStore) -> VisionTransformer {
    VisionTransformer::new(&vs.root(), VitConfig { embed_dim: 48, depth: 2, heads: 3, patch_size: 8, img_size: 32, mlp_ratio: 4, drop_path: 0.0 })
}

#[test]
fn vit_accepts_other_input_sizes_and_attention_rows_sum_to_one() {
    tch::manual_seed(0);
    let vs = VarStore::new(Device::Cpu);
    let vit = tiny_vit(&vs);
    for (h, w) in [(32, 32), (48, 48), (32, 64)] {
        let out = vit.forward_full(&Tensor::randn([2, 3, h, w], (Kind::Float, Device::Cpu)), false, true);
        let n = 1 + (h / 8) * (w / 8);
        assert_eq!(out.cls.size(), vec![2, 48]);
        assert_eq!(out.patches.size(), vec![2, n - 1, 48]);
        let attn = out.last_attention.unwrap();
        assert_eq!(attn.size(), vec![2, 3, n, n]);
        let row_sums = attn.sum_dim_intlist([-1i64].as_slice(), false, Kind::Float);
        assert!((row_sums - 1.0).abs().max().double_value(&[]) < 1e-5);
    }
    // At the trained size the position embedding is used as is; at another
    // size its CLS slot is kept and the grid resized.
    let pe = vit.position_embedding(6, 6);
    assert_eq!(pe.size(), vec![1, 37, 48]);
    let trained = vs.variables()["pos_embed"].copy();
    assert!(pe.narrow(1, 0, 1).equal(&trained.narrow(1, 0, 1)));
    assert!(vit.position_embedding(4, 4).equal(&trained));
}

#[test]
fn masked_heads_contribute_nothing() {
    tch::manual_seed(1);
    let x = Tensor::randn([2, 3, 32, 32], (Kind::Float, Device::Cpu));
    let masked_vs = VarStore::new(Device::Cpu);
    let masked = tiny_vit(&masked_vs);
    let mut reference_vs = VarStore::new(Device::Cpu);
    let reference = tiny_vit(&reference_vs);
    reference_vs.copy(&masked_vs).unwrap();
    masked.mask_heads(1, &[0]);
    // Reference: the same heads computed but their outputs dropped by zeroing
    // the projection columns that read heads 1 and 2 (each 16 wide).
    tch::no_grad(|| {
        let w = reference_vs.variables()["blocks.1.attn.proj.weight"].shallow_clone();
        let _ = w.narrow(1, 16, 32).fill_(0.0);
    });
    let a = masked.forward_full(&x, false, true);
    let b = reference.forward_full(&x, false, false);
    assert!((&a.cls - &b.cls).abs().max().double_value(&[]) < 1e-5);
    // q = k = 0 for a masked head: its attention is uniform.
    let attn = a.last_attention.unwrap();
    let n = attn.size()[3];
    let head2 = attn.narrow(1, 2, 1);
    assert!((head2 - 1.0 / n as f64).abs().max().double_value(&[]) < 1e-6);
    let w = masked_vs.variables()["blocks.1.attn.qkv.weight"].shallow_clone();
    for part in 0..3 {
        assert_eq!(w.narrow(0, part * 48 + 16, 32).abs().sum(Kind::Float).double_value(&[]), 0.0);
        assert!(w.narrow(0, part * 48, 16).abs().sum(Kind::Float).double_value(&[]) > 0.0);
    }
}

fn softmax(x: &[f64]) -> Vec<f64> {
    let m = x.iter().cloned().fold(f64::MIN, f64::max);
    let e: Vec<f64> = x.iter().map(|v| (v - m).exp()).collect();
    let s: f64 = e.iter().sum();
    e.iter().map(|v| v / s).collect()
}

#[test]
fn dino_loss_equals_the_formula_by_hand() {
    // Batch 1, K = 3, crops: 2 global + 1 local.
    let s = [[1.0, 0.0, -1.0], [0.5, 0.2, 0.1], [-0.3, 0.9, 0.0]];
    let t = [[2.0, 1.0, 0.0], [0.0, 0.5, 1.5]];
    let c = [0.1, -0.2, 0.3];
    let (tau_s, tau_t) = (0.1, 0.04);
    let q: Vec<Vec<f64>> = t.iter().map(|r| softmax(&[(r[0] - c[0]) / tau_t, (r[1] - c[1]) / tau_t, (r[2] - c[2]) / tau_t])).collect();
    let logp: Vec<Vec<f64>> = s.iter().map(|r| softmax(&r.map(|v| v / tau_s)).iter().map(|p| p.ln()).collect()).collect();
    let mut total = 0.0;
    let mut pairs = 0;
    for (iq, qv) in q.iter().enumerate() {
        for (v, lp) in logp.iter().enumerate() {
            if v != iq {
                total += -(0..3).map(|k| qv[k] * lp[k]).sum::<f64>();
                pairs += 1;
            }
        }
    }
    assert_eq!(pairs, 4);
    let want = total / pairs as f64;
    let flat = |rows: &[[f64; 3]]| Tensor::from_slice(&rows.concat()).view([rows.len() as i64, 3]).to_kind(Kind::Float);
    let got = dino_loss(&flat(&s), &flat(&t), &Tensor::from_slice(&c).view([1, 3]).to_kind(Kind::Float), tau_s, tau_t, 3);
    assert!((got.double_value(&[]) - want).abs() < 1e-4, "{} vs {want}", got.double_value(&[]));
}

#[test]
fn koleo_loss_equals_the_nearest_neighbour_formula_by_hand() {
    let rows = |r: &[[f64; 2]]| Tensor::from_slice(&r.concat()).view([r.len() as i64, 2]).to_kind(Kind::Float);
    // On the unit circle at 0, 90 and 180 degrees every nearest neighbour is sqrt(2) away.
    let spread = koleo_loss(&rows(&[[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]])).double_value(&[]);
    assert!((spread - -(2f64.sqrt().ln())).abs() < 1e-5, "{spread}");
    // Rows are normalised first: (2, 0), (0, 3), (1, 1) sit at 0, 90 and 45 degrees, so every
    // nearest neighbour is the chord of 45 degrees, 2 sin(22.5 deg).
    let chord = 2.0 * (std::f64::consts::PI / 8.0).sin();
    let closer = koleo_loss(&rows(&[[2.0, 0.0], [0.0, 3.0], [1.0, 1.0]])).double_value(&[]);
    assert!((closer - -chord.ln()).abs() < 1e-5, "{closer} vs {}", -chord.ln());
    // Two coinciding rows: a large loss, and gradients that stay finite.
    let x = rows(&[[1.0, 0.0], [1.0, 0.0], [0.0, 1.0]]).set_requires_grad(true);
    let loss = koleo_loss(&x);
    assert!(loss.double_value(&[]) > 5.0);
    loss.backward();
    assert!(x.grad().isfinite().all().int64_value(&[]) == 1, "{:?}", x.grad());
}

#[test]
fn schedules_hit_their_endpoints() {
    let s = Schedules { lr: 1e-3, min_lr: 1e-6, warmup_steps: 10, total_steps: 100, weight_decay: 0.04, weight_decay_end: 0.4, constant: false };
    // R3M's constant schedule: warm-up, then lr and weight decay held.
    let flat = Schedules { constant: true, ..s.clone() };
    assert!((flat.lr_at(5) - 5e-4).abs() < 1e-12);
    assert_eq!((flat.lr_at(10), flat.lr_at(99)), (1e-3, 1e-3));
    assert_eq!((flat.weight_decay_at(0), flat.weight_decay_at(99)), (0.04, 0.04));
    assert_eq!(s.lr_at(0), 0.0);
    assert!((s.lr_at(5) - 5e-4).abs() < 1e-12);
    assert_eq!(s.lr_at(10), 1e-3);
    assert!((s.lr_at(99) - 1e-6).abs() < 1e-15);
    assert!((s.lr_at(55) - (1e-6 + (1e-3 - 1e-6) * 0.5 * (1.0 + (std::f64::consts::PI * 45.0 / 89.0).cos()))).abs() < 1e-15);
    assert!((s.weight_decay_at(0) - 0.04).abs() < 1e-15);
    assert!((s.weight_decay_at(99) - 0.4).abs() < 1e-15);
    // The one cosine: start at t = 0, end at the last step t = len - 1; a third of the way,
    // 1 - 0.004 x (1 + cos(pi / 3)) / 2 = 0.997.
    assert!((cosine(0.996, 1.0, 0, 1000) - 0.996).abs() < 1e-15);
    assert!((cosine(0.996, 1.0, 333, 1000) - 0.997).abs() < 1e-12);
    assert_eq!((cosine(0.996, 1.0, 999, 1000), cosine(0.996, 1.0, 5000, 1000), cosine(0.5, 1.0, 0, 1)), (1.0, 1.0, 1.0));
    // DINO's teacher momentum follows it too: 1 at the last step, as lr and weight decay reach theirs.
    let dir = tempfile::tempdir().unwrap();
    let recipe = tiny_dino_recipe(dir.path());
    let egossl::objectives::ObjectiveConfig::Dino(dcfg) = &recipe.objective else { panic!("a DINO recipe") };
    let dino = Dino::new(dcfg, &recipe.model, Device::Cpu).unwrap();
    let momentum = |step| dino.scalars(&StepContext { step, total_steps: 100, steps_per_epoch: 10 })["momentum"];
    assert_eq!((momentum(0), momentum(99)), (0.996, 1.0));
    let cfg = egossl::objectives::dino::DinoConfig { warmup_teacher_temp: 0.04, teacher_temp: 0.07, warmup_teacher_temp_epochs: 30, ..Default::default() };
    assert_eq!(teacher_temp(&cfg, 0), 0.04);
    assert!((teacher_temp(&cfg, 15) - 0.055).abs() < 1e-12);
    assert_eq!(teacher_temp(&cfg, 30), 0.07);
    assert_eq!(teacher_temp(&cfg, 100), 0.07);
}

#[test]
fn adamw_first_step_and_groups_match_the_formula() {
    let vs = VarStore::new(Device::Cpu);
    let root = vs.root();
    let w = (&root / "layer").var("weight", &[2, 2], tch::nn::Init::Const(1.0));
    let b = (&root / "layer").var("bias", &[2], tch::nn::Init::Const(1.0));
    let mut opt = AdamW::new(&vs, [0.9, 0.999]);
    let loss = (&w * Tensor::from_slice(&[1.0f32, 2.0, 3.0, 4.0]).view([2, 2])).sum(Kind::Float) + (&b * 2.0).sum(Kind::Float);
    loss.backward();
    opt.step(0.1, 0.5);
    // Step 1: m_hat = g, v_hat = g^2, so the Adam update is sign(g) * |g| / (|g| + eps) ~ 1.
    // Decay applies to the matrix (p <- p (1 - lr wd)) and not to the bias.
    let wv: Vec<f32> = Vec::try_from(w.flatten(0, -1)).unwrap();
    for v in wv {
        assert!((v as f64 - (1.0 * (1.0 - 0.05) - 0.1)).abs() < 1e-6, "{v}");
    }
    let bv: Vec<f32> = Vec::try_from(&b).unwrap();
    assert!(bv.iter().all(|v| (*v as f64 - 0.9).abs() < 1e-6));
    assert!(decays("blocks.0.attn.qkv.weight", &Tensor::zeros([3, 3], (Kind::Float, Device::Cpu))));
    assert!(!decays("blocks.0.norm1.weight", &Tensor::zeros([3], (Kind::Float, Device::Cpu))));
    assert!(!decays("head.mlp.0.bias", &Tensor::zeros([3], (Kind::Float, Device::Cpu))));
}

#[test]
fn per_tensor_clipping_clips_each_tensor_on_its_own() {
    let vs = VarStore::new(Device::Cpu);
    let a = vs.root().var("a", &[2], tch::nn::Init::Const(0.0));
    let b = vs.root().var("b", &[2], tch::nn::Init::Const(0.0));
    ((&a * Tensor::from_slice(&[6.0f32, 8.0])).sum(Kind::Float) + (&b * Tensor::from_slice(&[0.6f32, 0.8])).sum(Kind::Float)).backward();
    let opt = AdamW::new(&vs, [0.9, 0.999]);
    // The returned norm is taken before clipping: sqrt(6^2 + 8^2 + 0.6^2 + 0.8^2) = sqrt(101).
    assert!((opt.clip_gradients(3.0, 0.0).double_value(&[]) - (100.0f64 + 1.0).sqrt()).abs() < 1e-5);
    assert!((a.grad().norm().double_value(&[]) - 3.0).abs() < 1e-4);
    assert!((b.grad().norm().double_value(&[]) - 1.0).abs() < 1e-6, "a small gradient is left alone");
    // Global clipping after it: norms 3 and 1 -> sqrt(10), scaled together to 2.
    assert!((opt.clip_gradients(0.0, 2.0).double_value(&[]) - 10.0f64.sqrt()).abs() < 1e-4);
    let (na, nb) = (a.grad().norm().double_value(&[]), b.grad().norm().double_value(&[]));
    assert!(((na * na + nb * nb).sqrt() - 2.0).abs() < 1e-4 && (na / nb - 3.0).abs() < 1e-3, "{na} {nb}");
}

fn tiny_dino_recipe(dir: &Path) -> Recipe {
    let m = dir.join("manifest.jsonl");
    std::fs::write(&m, "").unwrap();
    let text = format!(
        "[run]\nname='t'\nepochs=1\n[data]\nmanifest='{}'\nbatch_size=2\n[model]\narch='vit_tiny'\nimg_size=32\n[objective]\nkind='dino'\nout_dim=16\nhidden_dim=32\nbottleneck_dim=8\nglobal_size=32\nlocal_size=16\nlocal_crops=2\n",
        m.display()
    );
    Recipe::parse(Path::new("t.toml"), &text, &[]).unwrap()
}

#[test]
fn centre_and_ema_follow_their_formulas() {
    let dir = tempfile::tempdir().unwrap();
    let recipe = tiny_dino_recipe(dir.path());
    let egossl::objectives::ObjectiveConfig::Dino(cfg) = &recipe.objective else { panic!("a DINO recipe") };
    let mut dino = Dino::new(cfg, &recipe.model, Device::Cpu).unwrap();
    // Teacher starts as a copy of the student.
    let s = dino.stores();
    let (sv, tv) = (s[0].1.variables(), s[1].1.variables());
    assert!(sv["backbone.cls_token"].equal(&tv["backbone.cls_token"]));
    // Centre: c = 0.9 c + 0.1 mean(teacher outputs).
    let out = Tensor::from_slice(&(0..32).map(|i| i as f32).collect::<Vec<_>>()).view([2, 16]);
    dino.update_center(&out, &NoReduce).unwrap();
    let c0: Vec<f32> = Vec::try_from(dino.center.flatten(0, -1)).unwrap();
    for (k, v) in c0.iter().enumerate() {
        assert!((*v as f64 - 0.1 * (k as f64 + (k + 16) as f64) / 2.0).abs() < 1e-5);
    }
    dino.update_center(&out, &NoReduce).unwrap();
    let c1: Vec<f32> = Vec::try_from(dino.center.flatten(0, -1)).unwrap();
    assert!((c1[3] as f64 - (0.9 * c0[3] as f64 + 0.1 * 11.0)).abs() < 1e-5);
    // EMA: t = m t + (1 - m) s.
    tch::no_grad(|| {
        let _ = sv["backbone.cls_token"].shallow_clone().fill_(2.0);
        let _ = tv["backbone.cls_token"].shallow_clone().fill_(1.0);
    });
    dino.ema_update(0.75);
    let t: Vec<f32> = Vec::try_from(tv["backbone.cls_token"].flatten(0, -1)).unwrap();
    assert!(t.iter().all(|v| (*v - 1.25).abs() < 1e-6));
    // The student's frozen weight-norm gain is not trainable; the teacher has nothing trainable.
    assert!(!sv["head.last_layer.weight_g"].requires_grad());
    assert!(tv.values().all(|t| !t.requires_grad()));
}

#[test]
fn bad_encoder_folders_and_state_dicts_are_errors_naming_the_field_not_panics() {
    use egossl::encoder::import::infer_model;
    use egossl::encoder::{Encoder, Pooling};
    let dir = tempfile::tempdir().unwrap();
    let model = ModelConfig { arch: egossl::models::Arch::VitTiny, img_size: 32, ..Default::default() };
    let folder = dir.path().join("enc");
    Encoder::random(&model, Device::Cpu, Pooling::Cls, 0).unwrap().save(&folder, None).unwrap();
    let config_path = folder.join("config.json");
    let config: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&config_path).unwrap()).unwrap();
    let edited = |edit: &dyn Fn(&mut serde_json::Value)| {
        let mut c = config.clone();
        edit(&mut c);
        std::fs::write(&config_path, c.to_string()).unwrap();
        format!("{:#}", Encoder::load(&folder, Device::Cpu, egossl::objectives::Network::Teacher, None).err().expect("a bad config.json loaded"))
    };
    let err = edited(&|c| c["egossl"]["model"]["patch_size"] = 0.into());
    assert!(err.contains("config.json") && err.contains("model.patch_size"), "{err}");
    let err = edited(&|c| c["egossl"]["model"]["img_size"] = 1_000_000.into());
    assert!(err.contains("model.img_size"), "{err}");
    let err = edited(&|c| c["egossl"]["embed_dim"] = 7.into());
    assert!(err.contains("embed_dim") && err.contains("192"), "{err}");

    // A ViT state dict with a 1-D position embedding, or a patch kernel of side 0.
    let mut weights = std::collections::BTreeMap::new();
    weights.insert("patch_embed.proj.weight".to_owned(), Tensor::zeros([192, 3, 16, 16], (Kind::Float, Device::Cpu)));
    weights.insert("pos_embed".to_owned(), Tensor::zeros([17], (Kind::Float, Device::Cpu)));
    let err = format!("{:#}", infer_model(&weights).unwrap_err());
    assert!(err.contains("pos_embed"), "{err}");
    weights.insert("pos_embed".to_owned(), Tensor::zeros([1, 17, 192], (Kind::Float, Device::Cpu)));
    weights.insert("patch_embed.proj.weight".to_owned(), Tensor::zeros([192, 3, 0, 0], (Kind::Float, Device::Cpu)));
    let err = format!("{:#}", infer_model(&weights).unwrap_err());
    assert!(err.contains("patch_size"), "{err}");
}

#[test]
fn an_encoder_is_not_written_over_a_folder_of_other_files() {
    use egossl::encoder::{Encoder, Pooling};
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("notes.txt"), "mine").unwrap();
    let model = ModelConfig { arch: egossl::models::Arch::VitTiny, img_size: 32, ..Default::default() };
    let encoder = Encoder::random(&model, Device::Cpu, Pooling::Cls, 0).unwrap();
    let err = format!("{:#}", encoder.save(dir.path(), None).unwrap_err());
    assert!(err.contains("notes.txt"), "{err}");
    assert_eq!(std::fs::read_to_string(dir.path().join("notes.txt")).unwrap(), "mine");
    // Saving over an encoder folder replaces both files together.
    let folder = dir.path().join("enc");
    encoder.save(&folder, None).unwrap();
    Encoder::random(&model, Device::Cpu, Pooling::Mean, 1).unwrap().save(&folder, None).unwrap();
    let names: std::collections::BTreeSet<String> = std::fs::read_dir(dir.path()).unwrap().flatten().map(|e| e.file_name().to_string_lossy().to_string()).collect();
    assert_eq!(names, ["enc", "notes.txt"].map(String::from).into_iter().collect(), "temporary folders left behind");
    let loaded = Encoder::load(&folder, Device::Cpu, egossl::objectives::Network::Teacher, None).unwrap();
    assert_eq!(loaded.config.pooling, Pooling::Mean);
}

#[test]
fn an_eval_cell_key_follows_the_weights_not_the_config() {
    use egossl::eval::bc::Representation;
    use egossl::encoder::{Encoder, Pooling};
    use egossl::objectives::Network;
    let dir = tempfile::tempdir().unwrap();
    let model = ModelConfig { arch: egossl::models::Arch::VitTiny, img_size: 32, ..Default::default() };
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    Encoder::random(&model, Device::Cpu, Pooling::Cls, 0).unwrap().save(&a, None).unwrap();
    Encoder::random(&model, Device::Cpu, Pooling::Cls, 1).unwrap().save(&b, None).unwrap();
    let key = |dir: &Path| Representation::Encoder(Encoder::load(dir, Device::Cpu, Network::Teacher, None).unwrap()).key();
    let before = key(&a);
    assert_eq!(before, key(&a), "the same folder gave two keys");
    // Same config.json, other weights (an import or export replaced at the same path): a new key.
    let config = std::fs::read(a.join("config.json")).unwrap();
    std::fs::copy(b.join("model.safetensors"), a.join("model.safetensors")).unwrap();
    assert_eq!(std::fs::read(a.join("config.json")).unwrap(), config);
    assert_ne!(before, key(&a), "replacing the weights kept the eval cells' key");
}

#[test]
fn exported_vit_configs_name_the_timm_model_registered_for_their_width_and_patch() {
    use egossl::encoder::{EncoderConfig, Pooling};
    use egossl::models::Arch;
    let config = |arch, patch_size, embed_dim| {
        let model = ModelConfig { arch, patch_size, img_size: 224, drop_path: 0.0, num_heads: None };
        EncoderConfig::new(&model, embed_dim, Pooling::Cls, Default::default()).unwrap()
    };
    // timm registers vit_small_patch8_224 and vit_base_patch8_224 (DINO's), but no ViT-Tiny/8.
    let small8 = config(Arch::VitSmall, 8, 384).to_json();
    assert_eq!(small8["architecture"], "vit_small_patch8_224");
    let args = &small8["model_args"];
    assert_eq!((&args["patch_size"], &args["depth"], &args["num_heads"], &args["embed_dim"]), (&serde_json::json!(8), &serde_json::json!(12), &serde_json::json!(6), &serde_json::json!(384)));
    assert_eq!(config(Arch::VitBase, 16, 768).to_json()["architecture"], "vit_base_patch16_224");
    let tiny8 = config(Arch::VitTiny, 8, 192).to_json();
    assert_eq!((&tiny8["architecture"], &tiny8["model_args"]["patch_size"], &tiny8["model_args"]["num_heads"]), (&serde_json::json!("vit_tiny_patch16_224"), &serde_json::json!(8), &serde_json::json!(3)));
    let resnet = config(Arch::Resnet50, 16, 2048).to_json();
    assert_eq!((&resnet["architecture"], &resnet["num_features"], &resnet["pretrained_cfg"]["first_conv"]), (&serde_json::json!("resnet50"), &serde_json::json!(2048), &serde_json::json!("conv1")));
    // timm's eval transform at 224: resize 256 (224 / crop_pct), centre-crop 224; ImageNet statistics.
    let cfg = &small8["pretrained_cfg"];
    assert_eq!((&cfg["input_size"], &cfg["crop_pct"], &cfg["crop_mode"], &cfg["interpolation"]), (&serde_json::json!([3, 224, 224]), &serde_json::json!(0.875), &serde_json::json!("center"), &serde_json::json!("bicubic")));
    assert_eq!(egossl::encoder::preprocess::resize_short_side(224), 256);
}

#[test]
fn fused_attention_equals_the_written_out_attention_forward_and_backward() {
    let vs = VarStore::new(Device::Cpu);
    let cfg = VitConfig { embed_dim: 192, depth: 3, heads: 3, patch_size: 16, img_size: 64, mlp_ratio: 4, drop_path: 0.0 };
    let mut vit = VisionTransformer::new(&vs.root(), cfg);
    let images = Tensor::randn([2, 3, 64, 64], (Kind::Float, Device::Cpu));
    let qkv = vs.variables()["blocks.0.attn.qkv.weight"].shallow_clone();
    // A random linear read-out: a sum of squares after the final LayerNorm is constant, so its gradient would be rounding noise.
    let (read_cls, read_patches) = (Tensor::randn([2, 192], (Kind::Float, Device::Cpu)), Tensor::randn([2, 16, 192], (Kind::Float, Device::Cpu)));
    let mut run = |explicit: bool| {
        vit.set_explicit_attention(explicit);
        let out = vit.forward_full(&images, true, false);
        let mut g = qkv.grad();
        if g.defined() {
            let _ = g.zero_();
        }
        ((&out.patches * &read_patches).sum(Kind::Float) + (&out.cls * &read_cls).sum(Kind::Float)).backward();
        (out.cls.detach(), out.patches.detach(), qkv.grad().copy())
    };
    let (cls_e, patches_e, grad_e) = run(true);
    let (cls_f, patches_f, grad_f) = run(false);
    let diff = |a: &Tensor, b: &Tensor| (a - b).abs().max().double_value(&[]) / b.abs().max().double_value(&[]).max(1e-12);
    assert!(diff(&cls_f, &cls_e) < 1e-5 && diff(&patches_f, &patches_e) < 1e-5, "forward differs: {} {}", diff(&cls_f, &cls_e), diff(&patches_f, &patches_e));
    assert!(diff(&grad_f, &grad_e) < 1e-5, "first block's qkv gradient differs by {:.2e} of its scale", diff(&grad_f, &grad_e));
    assert!(grad_e.abs().max().double_value(&[]) > 0.0, "a real gradient");
}

#[test]
fn fused_adamw_follows_the_formula_over_several_steps() {
    let vs = VarStore::new(Device::Cpu);
    let root = vs.root();
    let w = (&root / "layer").var("weight", &[3, 4], tch::nn::Init::Randn { mean: 0.0, stdev: 1.0 });
    let b = (&root / "layer").var("bias", &[4], tch::nn::Init::Randn { mean: 0.0, stdev: 1.0 });
    let (lr, wd, betas, eps) = (0.01, 0.1, [0.9, 0.95], 1e-8);
    let mut opt = AdamW::new(&vs, betas);
    // The formula in f64, per element: p (1 - lr wd) - lr m_hat / (sqrt(v_hat) + eps), decay on the matrix only.
    let values = |t: &Tensor| Vec::<f64>::try_from(t.flatten(0, -1).to_kind(Kind::Double)).unwrap();
    let mut expected = [values(&w), values(&b)];
    let (mut m, mut v) = ([vec![0.0; 12], vec![0.0; 4]], [vec![0.0; 12], vec![0.0; 4]]);
    for step in 1..=4 {
        opt.zero_grad();
        let c = Tensor::randn([3, 4], (Kind::Float, Device::Cpu));
        ((&w * &c).sum(Kind::Float) + (&b * c.sum_dim_intlist([0i64].as_slice(), false, Kind::Float)).square().sum(Kind::Float)).backward();
        let grads = [values(&w.grad()), values(&b.grad())];
        opt.step(lr, wd);
        let (bc1, bc2) = (1.0 - betas[0].powi(step), 1.0 - betas[1].powi(step));
        for (i, decay) in [(0, wd), (1, 0.0)] {
            for j in 0..expected[i].len() {
                let g = grads[i][j];
                m[i][j] = betas[0] * m[i][j] + (1.0 - betas[0]) * g;
                v[i][j] = betas[1] * v[i][j] + (1.0 - betas[1]) * g * g;
                expected[i][j] = expected[i][j] * (1.0 - lr * decay) - lr * (m[i][j] / bc1) / ((v[i][j] / bc2).sqrt() + eps);
            }
        }
    }
    for (got, want) in [values(&w), values(&b)].iter().zip(&expected) {
        for (g, e) in got.iter().zip(want) {
            assert!((g - e).abs() < 1e-5, "{g} vs {e}");
        }
    }
}

#[test]
fn a_resnet_fed_channels_last_gives_the_default_layouts_embeddings_and_gradients() {
    tch::manual_seed(0);
    let vs = VarStore::new(Device::Cpu);
    let cfg = ModelConfig { arch: egossl::models::Arch::Resnet18, img_size: 128, ..ModelConfig::default() };
    let backbone = Backbone::new(&vs.root(), &cfg).unwrap();
    let Backbone::ResNet { net, .. } = &backbone else { panic!("a ResNet") };
    let images = Tensor::randn([3, 3, 128, 128], (Kind::Float, Device::Cpu));
    // On CPU the channels-last path starts at 128 px; 64 px keeps the default layout.
    assert!(Backbone::feeds_channels_last(&images));
    assert!(!Backbone::feeds_channels_last(&Tensor::zeros([3, 3, 64, 64], (Kind::Float, Device::Cpu))));
    let read_out = Tensor::randn([3, 512], (Kind::Float, Device::Cpu));
    let conv1 = vs.variables()["conv1.weight"].shallow_clone();
    let run = |channels_last: bool| {
        let mut g = conv1.grad();
        if g.defined() {
            let _ = g.zero_();
        }
        let z = if channels_last { backbone.forward(&images, false) } else { net.forward_t(&images, false) };
        (&z * &read_out).sum(Kind::Float).backward();
        (z.detach(), conv1.grad().copy())
    };
    let (z_default, g_default) = run(false);
    let (z_last, g_last) = run(true);
    let diff = |a: &Tensor, b: &Tensor| (a - b).abs().max().double_value(&[]) / b.abs().max().double_value(&[]).max(1e-12);
    assert!(diff(&z_last, &z_default) < 1e-5, "embeddings differ by {:.2e}", diff(&z_last, &z_default));
    // The same network in f64, default layout: the gradient both fp32 layouts approximate. It
    // cancels heavily (random signs from `read_out`), and each layout's kernels sum the pixels in
    // their own, host-dependent order: here both are about 1e-6 from the f64 gradient, yet the two
    // fp32 layouts once differed by 1.8e-3 from each other on a CI host (1e-4 on the Xeons, 1.45e-4
    // on a Zen 5). So each is held to the f64 truth at 1e-2, a hundred times under what a layout
    // mistake (a permuted filter, a transposed image) gives, which is order 1.
    let mut vs64 = VarStore::new(Device::Cpu);
    let backbone64 = Backbone::new(&vs64.root(), &cfg).unwrap();
    vs64.copy(&vs).unwrap();
    vs64.double();
    let Backbone::ResNet { net: net64, .. } = &backbone64 else { panic!("a ResNet") };
    let z64 = net64.forward_t(&images.to_kind(Kind::Double), false);
    (&z64 * read_out.to_kind(Kind::Double)).sum(Kind::Double).backward();
    let g64 = vs64.variables()["conv1.weight"].grad();
    let rel_l2 = |a: &Tensor, b: &Tensor| {
        (a.to_kind(Kind::Double) - b).norm().double_value(&[]) / b.norm().double_value(&[]).max(1e-300)
    };
    let (err_default, err_last) = (rel_l2(&g_default, &g64), rel_l2(&g_last, &g64));
    println!("conv1 gradient vs f64: default layout {err_default:.2e}, channels-last {err_last:.2e} (relative L2)");
    assert!(err_default < 1e-2, "the default layout's conv1 gradient is {err_default:.2e} from the f64 one");
    assert!(err_last < 1e-2, "channels-last's conv1 gradient is {err_last:.2e} from the f64 one");
    assert!(g_default.abs().max().double_value(&[]) > 0.0);
}

/// `egossl segscore` on a tiny folder of images and label maps it makes: the
/// JSON's numbers hold together (the best head per object is at least any one
/// head; the score is the mean of the per-image scores, inside its interval),
/// an image whose object covers the whole frame scores each head's mask area,
/// the picture is written, and bad folders and encoders are named errors.
#[test]
fn segscore_scores_a_folder_and_names_bad_inputs() {
    use egossl::encoder::{Encoder, Pooling};
    let dir = tempfile::tempdir().unwrap();
    let (images, labels) = (dir.path().join("images"), dir.path().join("labels"));
    std::fs::create_dir_all(&images).unwrap();
    std::fs::create_dir_all(&labels).unwrap();
    for i in 0..3u32 {
        let img = image::RgbImage::from_fn(40, 32, |x, y| image::Rgb([(x * 6 + i * 40) as u8, (y * 7) as u8, ((x + y) * 3) as u8]));
        img.save(images.join(format!("im{i}.png"))).unwrap();
        // A square object 1, a stripe object 2 (image 1 only), a void border.
        let map = image::GrayImage::from_fn(40, 32, |x, y| image::Luma([if x == 0 || y == 0 { 255 } else if (8..24).contains(&x) && (8..24).contains(&y) { 1 } else if i == 1 && y > 26 { 2 } else { 0 }]));
        map.save(labels.join(format!("im{i}.png"))).unwrap();
    }
    // Image 3: one object everywhere (no void): each head's Jaccard is its mask's share of the frame.
    image::RgbImage::from_pixel(32, 32, image::Rgb([90, 120, 30])).save(images.join("im3.png")).unwrap();
    image::GrayImage::from_pixel(32, 32, image::Luma([7])).save(labels.join("im3.png")).unwrap();
    let vit = dir.path().join("vit");
    let model = ModelConfig { arch: egossl::models::Arch::VitTiny, img_size: 32, patch_size: 8, ..Default::default() };
    let encoder = Encoder::random(&model, Device::Cpu, Pooling::Cls, 0).unwrap();
    encoder.save(&vit, None).unwrap();
    let out = dir.path().join("out");
    let run = |args: &[&str]| std::process::Command::new(env!("CARGO_BIN_EXE_egossl")).arg("segscore").args(args).output().unwrap();
    let ok = run(&[vit.to_str().unwrap(), "--images", images.to_str().unwrap(), "--labels", labels.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    assert!(ok.status.success(), "{}", String::from_utf8_lossy(&ok.stderr));
    let json: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("segscore.json")).unwrap()).unwrap();
    let s = &json["encoders"][0];
    let f = |v: &serde_json::Value| v.as_f64().unwrap();
    assert_eq!(s["images"], 4);
    assert_eq!(s["heads"].as_array().unwrap().len(), 3, "ViT-Tiny has 3 heads");
    let per_image: Vec<f64> = s["per_image"].as_array().unwrap().iter().map(|p| f(&p[1])).collect();
    assert!((f(&s["score"]) - per_image.iter().sum::<f64>() / 4.0).abs() < 1e-9);
    assert!(f(&s["interval"][0]) <= f(&s["score"]) && f(&s["score"]) <= f(&s["interval"][1]));
    assert!(s["heads"].as_array().unwrap().iter().all(|h| f(&h["score"]) <= f(&s["score"]) + 1e-9), "a single head beat the best head per object");
    // Image 3, by hand: the share of the 16 patches (8 px each) in each head's 90% set, best head.
    let attention = egossl::eval::attention::cls_patch_attention(&encoder, &image::RgbImage::from_pixel(32, 32, image::Rgb([90, 120, 30]))).unwrap();
    let best_share = (0..3).map(|h| {
        let mut v: Vec<f64> = Vec::<f32>::try_from(attention.get(h).flatten(0, -1)).unwrap().into_iter().map(f64::from).collect();
        let total: f64 = v.iter().sum();
        v.sort_by(|a, b| b.total_cmp(a));
        let (mut before, mut kept) = (0.0, 0);
        for x in v {
            if before / total < 0.9 { kept += 1; }
            before += x;
        }
        kept as f64 / 16.0
    }).fold(0.0, f64::max);
    assert!((per_image[3] - best_share).abs() < 1e-9, "image 3: {} vs {best_share} by hand", per_image[3]);
    assert!(out.join("segscore_vit.png").is_file());
    // An image without a label map is left out, and said so (VOC's JPEGImages holds many unlabelled images).
    std::fs::remove_file(labels.join("im2.png")).unwrap();
    let fewer = run(&[vit.to_str().unwrap(), "--images", images.to_str().unwrap(), "--labels", labels.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    assert!(fewer.status.success() && String::from_utf8_lossy(&fewer.stdout).contains("1 of 4 images"), "{}", String::from_utf8_lossy(&fewer.stderr));
    let json: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("segscore.json")).unwrap()).unwrap();
    assert_eq!(json["encoders"][0]["images"], 3);
    // Bad inputs.
    let empty = dir.path().join("no_labels");
    std::fs::create_dir_all(&empty).unwrap();
    let err = run(&[vit.to_str().unwrap(), "--images", images.to_str().unwrap(), "--labels", empty.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    assert!(!err.status.success() && String::from_utf8_lossy(&err.stderr).contains("no image has a label map"), "{}", String::from_utf8_lossy(&err.stderr));
    let resnet = dir.path().join("resnet");
    Encoder::random(&ModelConfig { arch: egossl::models::Arch::Resnet18, img_size: 32, ..Default::default() }, Device::Cpu, Pooling::Cls, 0).unwrap().save(&resnet, None).unwrap();
    let err = run(&[resnet.to_str().unwrap(), "--images", images.to_str().unwrap(), "--labels", labels.to_str().unwrap()]);
    assert!(!err.status.success() && String::from_utf8_lossy(&err.stderr).contains("give a ViT"), "{}", String::from_utf8_lossy(&err.stderr));
    let err = run(&[vit.to_str().unwrap(), "--images", "x", "--labels", "y", "--threshold", "1.5"]);
    assert_eq!(err.status.code(), Some(2));
}

/// `egossl segscore --voc` scores what the seed paper scored: the ids of
/// `ImageSets/Segmentation/val.txt` only (not every JPEGImages file), with
/// their `SegmentationClass` maps, resized to 512 x 512 without a crop (an
/// object at the very edge of a wide image still counts: a centre crop would
/// cut it away and leave that image without objects), at a 512-px input the
/// ViT was not trained at. Beside the score, the reference code's void rule.
#[test]
fn segscore_voc_scores_the_val_split_resized_without_a_crop() {
    use egossl::encoder::{Encoder, Pooling};
    let dir = tempfile::tempdir().unwrap();
    let voc = dir.path().join("VOC2012");
    for sub in ["JPEGImages", "SegmentationClass", "ImageSets/Segmentation"] {
        std::fs::create_dir_all(voc.join(sub)).unwrap();
    }
    // 96 x 32 images: object 15 (a person) only in the leftmost 12 columns, a void band beside it.
    for id in ["2008_000001", "2008_000002", "2008_000003"] {
        let seed = id.as_bytes()[10];
        image::RgbImage::from_fn(96, 32, |x, y| image::Rgb(if x < 12 { [220, 40, seed.wrapping_mul(9)] } else { [(x * 2) as u8, (y * 5) as u8, 90] })).save(voc.join("JPEGImages").join(format!("{id}.jpg"))).unwrap();
        image::GrayImage::from_fn(96, 32, |x, _| image::Luma([if x < 12 { 15 } else if x < 14 { 255 } else { 0 }])).save(voc.join("SegmentationClass").join(format!("{id}.png"))).unwrap();
    }
    // Not in the val split: never read (its label map is missing, which would be an error).
    image::RgbImage::new(96, 32).save(voc.join("JPEGImages/2008_000004.jpg")).unwrap();
    std::fs::write(voc.join("ImageSets/Segmentation/val.txt"), "2008_000001\n2008_000003\n").unwrap();
    let vit = dir.path().join("vit");
    let model = ModelConfig { arch: egossl::models::Arch::VitTiny, img_size: 32, patch_size: 16, ..Default::default() };
    Encoder::random(&model, Device::Cpu, Pooling::Cls, 0).unwrap().save(&vit, None).unwrap();
    let out = dir.path().join("out");
    let run = std::process::Command::new(env!("CARGO_BIN_EXE_egossl")).args(["segscore", vit.to_str().unwrap(), "--voc", voc.to_str().unwrap(), "--out", out.to_str().unwrap()]).output().unwrap();
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
    let json: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("segscore.json")).unwrap()).unwrap();
    let s = &json["encoders"][0];
    assert_eq!(s["images"], 2, "both val images have their edge object (no crop), the third image is not in val.txt");
    let names: Vec<&str> = s["per_image"].as_array().unwrap().iter().map(|p| p[0].as_str().unwrap()).collect();
    assert_eq!(names, ["2008_000001", "2008_000003"]);
    assert_eq!(json["source"]["side"], 512);
    let (score, void_in_union) = (s["score"].as_f64().unwrap(), s["void_in_union"].as_f64().unwrap());
    // Counting void pixels in the union only grows it: never a higher score.
    assert!(void_in_union <= score + 1e-12 && score > 0.0, "{score} vs {void_in_union}");
    std::fs::remove_file(voc.join("SegmentationClass/2008_000003.png")).unwrap();
    let missing = std::process::Command::new(env!("CARGO_BIN_EXE_egossl")).args(["segscore", vit.to_str().unwrap(), "--voc", voc.to_str().unwrap(), "--out", out.to_str().unwrap()]).output().unwrap();
    assert!(!missing.status.success() && String::from_utf8_lossy(&missing.stderr).contains("2008_000003.png"), "a val image without its map must be named");
}

/// The eval's `encoder_precision`: bf16 autocast changes the forward (so it
/// ran in bf16: bf16 keeps 8 significant bits) yet stays close to fp32, and
/// the features BC reads are fp32 either way.
#[test]
fn bf16_encoder_features_are_fp32_and_close_to_the_fp32_forward() {
    let model = ModelConfig { arch: egossl::models::Arch::VitTiny, img_size: 32, ..ModelConfig::default() };
    let mut encoder = egossl::encoder::Encoder::random(&model, Device::Cpu, egossl::encoder::Pooling::Cls, 3).unwrap();
    let frames: Vec<image::RgbImage> = (0..3u8).map(|i| image::RgbImage::from_fn(40, 40, |x, y| image::Rgb([(x as u8).wrapping_mul(5 + i), (y as u8).wrapping_mul(7), 40 * i]))).collect();
    let full = encoder.embed_images(&frames);
    encoder.precision = egossl::config::Precision::Bf16;
    let half = encoder.embed_images(&frames);
    assert_eq!(half.kind(), Kind::Float);
    let rel = f64::try_from((&half - &full).norm() / full.norm()).unwrap();
    assert!(rel > 1e-5, "bf16 autocast left the forward bit-identical to fp32 (relative L2 {rel:.1e}): it did not run in bf16");
    assert!(rel < 5e-2, "bf16 features {rel:.1e} (relative L2) from fp32's");
}
