//! egossl against PyTorch on identical weights and inputs. The references
//! are independent implementations (timm's VisionTransformer, the paper's
//! DINO head and loss written in PyTorch, torch.optim.AdamW) run in the
//! cached venv by the scripts in tests/python/.

use std::collections::BTreeMap;
use std::path::Path;

use egossl::config::Recipe;
use egossl::data::loader::Batch;
use egossl::objectives::dino::Dino;
use egossl::objectives::{NoReduce, Objective, StepContext};
use egossl::train::optim::AdamW;
use tch::{Kind, Tensor};

static TORCH_RNG: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    TORCH_RNG.lock().unwrap_or_else(|e| e.into_inner())
}

/// Runs `tests/python/<script>` with the venv's Python; returns its output tensors.
fn python(script: &str, inputs: &[(String, Tensor)], args: &[String]) -> BTreeMap<String, Tensor> {
    let dir = tempfile::tempdir().unwrap();
    let (input, output) = (dir.path().join("in.safetensors"), dir.path().join("out.safetensors"));
    Tensor::write_safetensors(inputs, &input).unwrap();
    let status = std::process::Command::new(".deps/venv/bin/python")
        .arg(Path::new("tests/python").join(script))
        .arg(&input)
        .arg(&output)
        .args(args)
        .output()
        .unwrap();
    assert!(status.status.success(), "{script}: {}", String::from_utf8_lossy(&status.stderr));
    Tensor::read_safetensors(&output).unwrap().into_iter().collect()
}

/// Largest |a - b| over the tensor, relative to the largest |b| (so the
/// bound means the same for gradients of any scale).
fn relative_diff(a: &Tensor, b: &Tensor) -> f64 {
    assert_eq!(a.size(), b.size());
    let scale = b.abs().max().double_value(&[]).max(1e-12);
    (a - b).abs().max().double_value(&[]) / scale
}

fn dino_recipe(manifest: &Path) -> Recipe {
    let text = format!(
        r#"
[run]
name = "parity"
epochs = 1
device = "cpu"
[data]
manifest = "{}"
batch_size = 3
[model]
arch = "vit_tiny"
img_size = 32
patch_size = 16
drop_path = 0.0
[objective]
kind = "dino"
[dino]
out_dim = 96
hidden_dim = 64
bottleneck_dim = 32
global_size = 32
local_size = 32
local_crops = 2
teacher_temp = 0.04
warmup_teacher_temp_epochs = 0
momentum_teacher = 0.9
"#,
        manifest.display()
    );
    Recipe::parse(Path::new("parity.toml"), &text, &[]).unwrap()
}

/// One full DINO step (loss, gradients, per-tensor clip, AdamW with DINO's
/// groups, teacher EMA, centre) equals PyTorch's on the same weights/crops.
#[test]
fn dino_step_matches_pytorch() {
    let _guard = serial();
    tch::manual_seed(11);
    let dir = tempfile::tempdir().unwrap();
    let manifest = dir.path().join("manifest.jsonl");
    std::fs::write(&manifest, "").unwrap();
    let recipe = dino_recipe(&manifest);
    let cfg = recipe.dino();
    let mut dino = Dino::new(&recipe, tch::Device::Cpu).unwrap();
    dino.center = Tensor::randn([1, cfg.out_dim], (Kind::Float, tch::Device::Cpu)) * 0.1;
    let n_crops = 2 + cfg.local_crops as i64;
    let views: Vec<Tensor> = (0..n_crops).map(|_| Tensor::randn([3, 1, 3, 32, 32], (Kind::Float, tch::Device::Cpu))).collect();

    let mut inputs: Vec<(String, Tensor)> = dino.trainable().variables().into_iter().map(|(k, v)| (k, v.detach().copy())).collect();
    inputs.extend(views.iter().enumerate().map(|(i, v)| (format!("crop.{i}"), v.select(1, 0).contiguous())));
    inputs.push(("center".into(), dino.center.copy()));
    let before: BTreeMap<String, Tensor> = inputs.iter().map(|(k, v)| (k.clone(), v.shallow_clone())).collect();

    let (lr, wd, clip, momentum) = (1e-3, 0.04, 0.5, 0.9);
    let ctx = StepContext { step: 0, total_steps: 10, steps_per_epoch: 1 };
    let batch = Batch { views, captions: vec![], clip_index: vec![0, 1, 2], frame_index: vec![] };
    let mut optimizer = AdamW::new(dino.trainable(), [0.9, 0.999]);
    optimizer.zero_grad();
    let loss = dino.loss(&batch, &ctx).unwrap().total;
    loss.backward();
    let grads: BTreeMap<String, Tensor> = optimizer.params.iter().map(|p| (p.name.clone(), p.tensor.grad().copy())).collect();
    optimizer.clip_per_tensor(clip);
    optimizer.step(lr, wd);
    dino.after_step(&ctx, &NoReduce).unwrap();

    let hp = serde_json::json!({
        "timm_name": "vit_tiny_patch16_224", "img_size": 32, "n_crops": n_crops,
        "teacher_temp": cfg.teacher_temp, "student_temp": cfg.student_temp,
        "norm_last_layer": cfg.norm_last_layer, "clip_grad": clip, "lr": lr, "weight_decay": wd,
        "momentum": momentum, "center_momentum": cfg.center_momentum,
    });
    let reference = python("dino_step.py", &inputs, &[hp.to_string()]);

    let expected_loss = reference["loss"].double_value(&[0]);
    assert!((loss.double_value(&[]) - expected_loss).abs() < 1e-5 * expected_loss, "loss {} vs {expected_loss}", loss.double_value(&[]));
    assert!(relative_diff(&dino.center, &reference["center"]) < 1e-4, "centre");
    let teacher: BTreeMap<String, Tensor> = dino.stores()[1].1.variables().into_iter().collect();
    for (name, grad) in &grads {
        let g = relative_diff(grad, &reference[&format!("grad.{name}")]);
        assert!(g < 1e-3, "{name}: gradient differs by {g:.2e} of its scale");
        // Adam's first step moves each weight by ~lr whatever its gradient's
        // size, so entries whose gradient is float noise (the key bias has a
        // zero gradient in exact arithmetic) are compared only where the
        // gradient is real. Allow 1% of lr.
        let real = reference[&format!("grad.{name}")].abs().gt(1e-3 * grad.abs().max().double_value(&[]));
        let student = &optimizer.params.iter().find(|p| &p.name == name).unwrap().tensor;
        let masked_diff = |a: &Tensor, b: &Tensor| ((a - b).abs() * &real).max().double_value(&[]);
        let moved = masked_diff(student, &reference[&format!("student.{name}")]);
        assert!(moved < 1e-2 * lr, "{name}: weights after the step differ by {moved:.2e}");
        let t = masked_diff(&teacher[name], &reference[&format!("teacher.{name}")]);
        assert!(t < 1e-2 * lr, "{name}: teacher after EMA differs by {t:.2e}");
        assert!((&before[name] - student).abs().max().double_value(&[]) > 0.5 * lr, "{name} did not move");
    }
}
