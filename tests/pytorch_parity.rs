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
    let egossl::objectives::ObjectiveConfig::Dino(cfg) = &recipe.objective else { panic!("a DINO recipe") };
    let mut dino = Dino::new(cfg, &recipe.model, tch::Device::Cpu).unwrap();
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
    let _ = optimizer.clip_gradients(clip, 0.0);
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

// ------------------------------------------------ export / import

use egossl::encoder::import::{self, PublicLayout};
use egossl::encoder::{self, embed, weights, Encoder, Pooling};
use egossl::objectives::Network;
use egossl::train::checkpoint::{self, CheckpointMeta};

fn images(size: i64) -> Tensor {
    tch::manual_seed(21);
    Tensor::randn([3, 3, size, size], (Kind::Float, tch::Device::Cpu))
}

/// A run folder with one checkpoint of `recipe`'s objective at random init,
/// every variable perturbed (so student and teacher differ and BatchNorm
/// statistics are not the identity).
fn fake_run(dir: &Path, objective_section: &str, model: &str) -> std::path::PathBuf {
    let manifest = dir.join("manifest.jsonl");
    std::fs::write(&manifest, "").unwrap();
    let text = format!(
        "[run]\nname = \"run\"\nepochs = 1\ndevice = \"cpu\"\noutput_dir = \"{}\"\n[data]\nmanifest = \"{}\"\nbatch_size = 2\n[model]\n{model}\n{objective_section}",
        dir.display(),
        manifest.display()
    );
    let recipe = Recipe::parse(Path::new("run.toml"), &text, &[]).unwrap();
    tch::manual_seed(4);
    let objective = recipe.objective.recipe().build(&recipe.model, tch::Device::Cpu).unwrap();
    tch::no_grad(|| {
        for (_, vs) in objective.stores() {
            for (name, mut t) in vs.variables() {
                let noise = t.randn_like() * 0.05;
                if name.ends_with("running_var") {
                    let _ = t.copy_(&(t.rand_like() + 0.5));
                } else {
                    let _ = t.g_add_(&noise);
                }
            }
        }
    });
    let run = dir.join("run");
    std::fs::create_dir_all(&run).unwrap();
    std::fs::write(run.join("recipe.toml"), recipe.to_toml()).unwrap();
    let meta = CheckpointMeta { step: 1, loss: 0.0, samples_seen: 0, objective: recipe.objective.name().into(), run_name: "run".into(), files: Default::default() };
    checkpoint::save(&run.join("ckpt"), &meta, checkpoint::store_tensors(&objective.stores()), objective.state()).unwrap();
    run
}

/// Embeddings of `images` from an encoder folder, computed by timm from
/// `local-dir:FOLDER` alone; checks the eval transform timm resolves from
/// the folder against egossl's preprocessing.
fn pytorch_embeddings(folder: &Path, images: &Tensor) -> Tensor {
    let out = python("encoder_embed.py", &[("images".into(), images.shallow_clone())], &[folder.display().to_string()]);
    let size = images.size()[2];
    let ints = |name: &str| Vec::<i64>::try_from(&out[name]).unwrap();
    assert_eq!(ints("resize"), [egossl::encoder::preprocess::resize_short_side(size as u32) as i64], "timm resizes to another short side than egossl");
    assert_eq!(ints("crop"), [size, size]);
    let floats = |name: &str| Vec::<f32>::try_from(&out[name]).unwrap();
    assert_eq!((floats("mean"), floats("std")), (egossl::data::augment::IMAGENET_MEAN.to_vec(), egossl::data::augment::IMAGENET_STD.to_vec()));
    out["embeddings"].shallow_clone()
}

fn max_abs_diff(a: &Tensor, b: &Tensor) -> f64 {
    assert_eq!(a.size(), b.size());
    (a - b).abs().max().double_value(&[])
}

#[test]
fn exported_vit_loads_in_timm_from_local_dir_with_the_same_embeddings() {
    let _guard = serial();
    let dir = tempfile::tempdir().unwrap();
    let dino = "[objective]\nkind = \"dino\"\nout_dim = 32\nhidden_dim = 32\nbottleneck_dim = 16\nglobal_size = 48\nlocal_size = 16\nlocal_crops = 0";
    let run = fake_run(dir.path(), dino, "arch = \"vit_tiny\"\nimg_size = 48\npatch_size = 16");
    let x = images(48);
    let mut ours = BTreeMap::new();
    for (network, pooling, name) in [(Network::Teacher, Pooling::Cls, "teacher"), (Network::Student, Pooling::Cls, "student"), (Network::Teacher, Pooling::Mean, "mean")] {
        let folder = dir.path().join(name);
        let cfg = encoder::export(&run, &folder, network, pooling, None, false).unwrap();
        assert_eq!((cfg.timm_architecture().as_str(), cfg.embed_dim), ("vit_tiny_patch16_224", 192));
        let rust = Encoder::load(&folder, tch::Device::Cpu, Network::Teacher, None).unwrap().embed(&x);
        let from_run = Encoder::load(&run, tch::Device::Cpu, network, Some(pooling)).unwrap().embed(&x);
        assert!(max_abs_diff(&rust, &from_run) < 1e-6, "{name}: the folder and the run disagree");
        let torch = pytorch_embeddings(&folder, &x);
        let d = max_abs_diff(&rust, &torch);
        assert!(d <= 1e-4, "{name}: max abs diff to timm {d:.2e}");
        ours.insert(name, rust);
    }
    assert!(max_abs_diff(&ours["teacher"], &ours["student"]) > 1e-3, "teacher and student exports are the same network");
    assert!(max_abs_diff(&ours["teacher"], &ours["mean"]) > 1e-3, "mean pooling gave the CLS embedding");
}

#[test]
fn exported_resnet_loads_in_timm_from_local_dir_with_the_same_embeddings() {
    let _guard = serial();
    let dir = tempfile::tempdir().unwrap();
    let r3m = "[objective]\nkind = \"r3m\"\nlang_weight = 0.0\nnegatives = 1";
    let run = fake_run(dir.path(), r3m, "arch = \"resnet18\"\nimg_size = 64");
    let folder = dir.path().join("export");
    let cfg = encoder::export(&run, &folder, Network::Teacher, Pooling::Cls, None, false).unwrap();
    assert_eq!((cfg.timm_architecture().as_str(), cfg.embed_dim), ("resnet18", 512));
    let x = images(64);
    let rust = Encoder::load(&folder, tch::Device::Cpu, Network::Teacher, None).unwrap().embed(&x);
    let d = max_abs_diff(&rust, &pytorch_embeddings(&folder, &x));
    assert!(d <= 1e-4, "max abs diff to timm's resnet18 {d:.2e}");
}

/// The .pth -> safetensors command of docs/EXPORT.md, run as written there.
fn convert_pth(pth: &Path, out: &Path) {
    let doc = std::fs::read_to_string("docs/EXPORT.md").unwrap();
    let line = doc.lines().find(|l| l.starts_with(".deps/venv/bin/python -c") && l.contains("save_file")).expect("the converter line in docs/EXPORT.md");
    let command = line.replace("IN.pth", pth.to_str().unwrap()).replace("OUT.safetensors", out.to_str().unwrap());
    let status = std::process::Command::new("bash").args(["-c", &command]).output().unwrap();
    assert!(status.status.success(), "converter: {}", String::from_utf8_lossy(&status.stderr));
}

#[test]
fn public_checkpoints_import_with_their_pytorch_embeddings() {
    let _guard = serial();
    let dir = tempfile::tempdir().unwrap();
    let x = images(64);
    let input = dir.path().join("images.safetensors");
    Tensor::write_safetensors(&[("images", &x)], &input).unwrap();
    let status = std::process::Command::new(".deps/venv/bin/python")
        .args(["tests/python/public_checkpoints.py", dir.path().to_str().unwrap(), input.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(status.status.success(), "public_checkpoints.py: {}", String::from_utf8_lossy(&status.stderr));
    let reference: BTreeMap<String, Tensor> = Tensor::read_safetensors(dir.path().join("reference.safetensors")).unwrap().into_iter().collect();
    for (layout, name, arch) in [(PublicLayout::Dino, "dino", "vit_small"), (PublicLayout::Mae, "mae", "vit_small"), (PublicLayout::Mvp, "mvp", "vit_small"), (PublicLayout::R3m, "r3m", "resnet50")] {
        let file = dir.path().join(format!("{name}.safetensors"));
        convert_pth(&dir.path().join(format!("{name}.pth")), &file);
        let folder = dir.path().join(format!("{name}_encoder"));
        let cfg = import::import(layout, &file, &folder, false).unwrap();
        assert_eq!((cfg.model.arch.name(), cfg.model.img_size), (arch, if arch == "resnet50" { 224 } else { 64 }));
        let rust = Encoder::load(&folder, tch::Device::Cpu, Network::Teacher, None).unwrap().embed(&x);
        // egossl's ResNet convolves channels-last (oneDNN's NHWC kernels), PyTorch's here NCHW:
        // the same maths in another summation order, so the bound is relative to the embedding's scale.
        let d = relative_diff(&rust, &reference[name]);
        assert!(d <= 1e-5, "{name}: max abs diff to PyTorch {d:.2e} of the largest embedding entry");
    }
    // MVP's ViT-S has 12 heads: its folder says so, and the same weights read with 6 heads (the MAE layout) are another network.
    let mvp = import::import(PublicLayout::Mvp, &dir.path().join("mvp.safetensors"), &dir.path().join("mvp_again"), false).unwrap();
    assert_eq!(mvp.model.num_heads, Some(12));
    assert_eq!(mvp.timm_model_args()["num_heads"], serde_json::json!(12));
    import::import(PublicLayout::Mae, &dir.path().join("mvp.safetensors"), &dir.path().join("mvp_as_mae"), false).unwrap();
    let six = Encoder::load(&dir.path().join("mvp_as_mae"), tch::Device::Cpu, Network::Teacher, None).unwrap().embed(&x);
    assert!(relative_diff(&six, &reference["mvp"]) > 1e-3, "6 and 12 heads gave the same embeddings");
    // The wrong layout names what is missing; a stray key is named as unexpected.
    let err = format!("{:#}", import::import(PublicLayout::R3m, &dir.path().join("mae.safetensors"), &dir.path().join("x"), false).unwrap_err());
    assert!(err.contains("neither a ViT") || err.contains("missing"), "{err}");
    let mut weights = weights::read_weights(&dir.path().join("mae.safetensors")).unwrap();
    weights.remove("model.blocks.3.mlp.fc2.bias");
    weights.insert("model.blocks.0.attn.extra".into(), Tensor::zeros([2], (Kind::Float, tch::Device::Cpu)));
    let broken = dir.path().join("broken.safetensors");
    Tensor::write_safetensors(&weights.into_iter().collect::<Vec<_>>(), &broken).unwrap();
    let err = format!("{:#}", import::import(PublicLayout::Mae, &broken, &dir.path().join("y"), false).unwrap_err());
    assert!(err.contains("missing `blocks.3.mlp.fc2.bias`") && err.contains("unexpected: `blocks.0.attn.extra`"), "{err}");
}

#[test]
fn embed_writes_one_named_row_per_image() {
    let _guard = serial();
    let dir = tempfile::tempdir().unwrap();
    let dino = "[objective]\nkind = \"dino\"\nout_dim = 32\nhidden_dim = 32\nbottleneck_dim = 16\nglobal_size = 32\nlocal_size = 16\nlocal_crops = 0";
    let run = fake_run(dir.path(), dino, "arch = \"vit_tiny\"\nimg_size = 32\npatch_size = 16");
    let pics = dir.path().join("pics");
    std::fs::create_dir_all(&pics).unwrap();
    for (i, name) in ["b.png", "a.png", "c.jpg"].iter().enumerate() {
        image::RgbImage::from_fn(40, 36, |x, y| image::Rgb([(x * 6) as u8, (y * 7) as u8, (i * 100) as u8])).save(pics.join(name)).unwrap();
    }
    std::fs::write(pics.join("notes.txt"), "not an image").unwrap();
    let encoder = Encoder::load(&run, tch::Device::Cpu, Network::Teacher, None).unwrap();
    let out = dir.path().join("emb.safetensors");
    assert_eq!(embed::embed(&encoder, &embed::EmbedInput::Images(pics.clone()), &out, 2, false).unwrap(), 3);
    let emb = Tensor::read_safetensors(&out).unwrap().remove(0).1;
    assert_eq!(emb.size(), [3, 192]);
    let names: Vec<String> = serde_json::from_str(&weights::read_safetensors_metadata(&out).unwrap()["names"]).unwrap();
    assert_eq!(names, ["a.png", "b.png", "c.jpg"]);
    // Row 0 is a.png, embedded alone through eval preprocessing.
    let a = image::open(pics.join("a.png")).unwrap().to_rgb8();
    let single = Tensor::from_slice(&egossl::encoder::preprocess::eval_preprocess(&a, 32)).view([1, 3, 32, 32]);
    assert!(max_abs_diff(&emb.get(0), &encoder.embed(&single).get(0)) < 1e-5);
    assert!(max_abs_diff(&emb.get(0), &emb.get(1)) > 1e-4, "different images gave the same row");
}

#[test]
fn embed_streams_a_video_in_batches_and_rejects_a_non_positive_fps() {
    use egossl::encoder::embed::EmbedInput;
    let _guard = serial();
    let dir = tempfile::tempdir().unwrap();
    // A real MP4: one of synth's raw videos.
    let synth = egossl::synth::tabletop::synthesize(&dir.path().join("raw"), &egossl::synth::tabletop::SynthConfig { videos: 1, seconds: 2.0, fps: 10, width: 96, height: 64, seed: 4 }).unwrap();
    let video = synth.root.join("v2/full_scale").join(format!("{}.mp4", synth.video_uids[0]));
    let model = egossl::models::ModelConfig { arch: egossl::models::Arch::VitTiny, img_size: 32, ..Default::default() };
    let encoder = Encoder::random(&model, tch::Device::Cpu, Pooling::Cls, 0).unwrap();
    let out = dir.path().join("emb.safetensors");
    let n = embed::embed(&encoder, &EmbedInput::Video { file: video.clone(), fps: 4.0 }, &out, 3, false).unwrap();
    assert_eq!(n, 8, "2 s at 4 fps");
    let tensors: BTreeMap<String, Tensor> = Tensor::read_safetensors(&out).unwrap().into_iter().collect();
    assert_eq!(tensors["embeddings"].size(), [8, 192]);
    // Row 5 (t = 1.25 s, in the second batch of 3) is that frame decoded and embedded alone.
    let frame = egossl::data::video::VideoReader::open(&video, 0).unwrap().frames_at(&[1.25], egossl::data::video::FrameSize::Native).unwrap().remove(0);
    let single = Tensor::from_slice(&egossl::encoder::preprocess::eval_preprocess(&frame, 32)).view([1, 3, 32, 32]);
    assert!(max_abs_diff(&tensors["embeddings"].get(5), &encoder.embed(&single).get(0)) < 1e-5);
    for fps in [-1.0, 0.0, f64::NAN] {
        let err = format!("{:#}", embed::embed(&encoder, &EmbedInput::Video { file: video.clone(), fps }, &out, 3, false).unwrap_err());
        assert!(err.contains("--fps"), "{err}");
    }
}

#[test]
fn an_export_carries_a_model_card_with_its_run_and_the_studys_numbers() {
    use egossl::eval::protocol::{EpisodeRecord, Evaluation, Protocol, RunResult};
    use egossl::eval::{kitchen::View, shifts::Shift};
    let dir = tempfile::tempdir().unwrap();
    let dino = "[objective]\nkind = \"dino\"\nout_dim = 32\nhidden_dim = 32\nbottleneck_dim = 16\nglobal_size = 32\nlocal_size = 16\nlocal_crops = 0";
    let run = fake_run(dir.path(), dino, "arch = \"vit_tiny\"\nimg_size = 32\npatch_size = 16");
    // A results file with this run's row (3/5 unshifted, 1/4 under `wood`) and a random-init row.
    let result = |encoder: &str, shift: Shift, k: usize, n: usize| {
        let episodes = (0..n).map(|i| EpisodeRecord { start: i as u64, success: i < k, steps: 50, success_step: None, max_progress: 0.0 }).collect();
        let evaluations = vec![Evaluation { step: 10, train_loss: 0.1, val_action_error: 0.1, val_successes: 1, val_episodes: 2 }];
        RunResult { encoder: encoder.into(), pretrain_seed: None, random_init: false, task: egossl::eval::kitchen::task::Task::SdoorOpen, seed: 0, demos: 5, view: View::Left, shift, eval_view: None, chosen_step: 10, episodes, evaluations }
    };
    let results = vec![result("run", Shift::None, 3, 5), result("run", Shift::Wood, 1, 4), result("random_vit", Shift::None, 0, 5), result("random_vit", Shift::Wood, 0, 4), result("state", Shift::None, 5, 5)];
    let protocol = Protocol { shifts: vec![Shift::None, Shift::Wood], ..Protocol::quick() };
    let results_file = dir.path().join("results.json");
    egossl::eval::report::save_results(&results_file, &protocol, &results, &[]).unwrap();
    let missing = egossl::eval::report::card_evaluation(&results_file, "nope").err().expect("an absent row was accepted");
    assert!(format!("{missing:#}").contains("random_vit"), "{missing:#}");

    let evaluation = egossl::eval::report::card_evaluation(&results_file, "run").unwrap();
    let folder = dir.path().join("demo_dino");
    encoder::export(&run, &folder, Network::Teacher, Pooling::Cls, Some(&evaluation), false).unwrap();
    let card = std::fs::read_to_string(folder.join("README.md")).unwrap();
    assert!(card.starts_with("---\nlibrary_name: timm\n"), "no hub header:\n{card}");
    for needle in ["timm.create_model(\"local-dir:demo_dino\", pretrained=True)", "run `run` at step 1", "| run | 3/5 from 5 starts (60.0%", "| random_vit | 0/5 from 5 starts", "1/4 from 4 starts (25.0%", "kind = \"dino\"", "192 dims"] {
        assert!(card.contains(needle), "the card lacks `{needle}`:\n{card}");
    }
    assert!(!card.contains("| state |"), "a control's row is not this encoder's context:\n{card}");
    let names: std::collections::BTreeSet<String> = std::fs::read_dir(&folder).unwrap().flatten().map(|e| e.file_name().to_string_lossy().to_string()).collect();
    assert_eq!(names, ["README.md", "config.json", "model.safetensors"].map(String::from).into_iter().collect());
    // Re-exporting over the folder is an error without --overwrite, and leaves it as it was.
    let refused = format!("{:#}", encoder::export(&run, &folder, Network::Teacher, Pooling::Cls, None, false).unwrap_err());
    assert!(refused.contains("already exists") && refused.contains("--overwrite"), "{refused}");
    assert_eq!(std::fs::read_to_string(folder.join("README.md")).unwrap(), card);
    encoder::export(&run, &folder, Network::Teacher, Pooling::Cls, None, true).unwrap();
    assert!(std::fs::read_to_string(folder.join("README.md")).unwrap().contains("Not evaluated"));
    // A regular file as --out is an error, not hidden away as `.notes.txt.old`.
    let notes = dir.path().join("notes.txt");
    std::fs::write(&notes, "mine").unwrap();
    let refused = format!("{:#}", encoder::export(&run, &notes, Network::Teacher, Pooling::Cls, None, true).unwrap_err());
    assert!(refused.contains("is a file"), "{refused}");
    assert_eq!(std::fs::read_to_string(&notes).unwrap(), "mine");
    assert!(!dir.path().join(".notes.txt.old").exists());
    // A kill inside the replacement, after the old folder moved aside, loses nothing: the next
    // load puts it back and removes the dead writer's temporary folder.
    let before = std::fs::read(folder.join("model.safetensors")).unwrap();
    let killed = std::process::Command::new(env!("CARGO_BIN_EXE_egossl")).arg("export").arg(&run).arg("--out").arg(&folder).arg("--overwrite").env("EGOSSL_FAULT", "replace").output().unwrap();
    assert!(!killed.status.success(), "the fault point did not fire");
    assert!(!folder.exists() && dir.path().join(".demo_dino.old").is_dir(), "the kill did not land mid-replacement");
    Encoder::load(&folder, tch::Device::Cpu, Network::Teacher, None).unwrap();
    assert_eq!(std::fs::read(folder.join("model.safetensors")).unwrap(), before);
    let left: Vec<String> = std::fs::read_dir(dir.path()).unwrap().flatten().map(|e| e.file_name().to_string_lossy().to_string()).filter(|n| n.starts_with(".demo_dino")).collect();
    assert!(left.is_empty(), "left behind: {left:?}");
}

#[test]
fn an_encoder_folder_in_the_earlier_flat_layout_still_loads() {
    let dir = tempfile::tempdir().unwrap();
    let model = egossl::models::ModelConfig { arch: egossl::models::Arch::VitTiny, img_size: 32, ..Default::default() };
    let folder = dir.path().join("old");
    let original = Encoder::random(&model, tch::Device::Cpu, Pooling::Mean, 3).unwrap();
    original.save(&folder, None).unwrap();
    // config.json exactly as egossl-encoder/1 wrote it (library, model_name, model_kwargs at the top).
    let old = r#"{"format": "egossl-encoder/1", "library": "timm", "model_name": "vit_tiny_patch16_224",
        "model_kwargs": {"img_size": 32, "patch_size": 16, "embed_dim": 192, "depth": 12, "num_heads": 3, "global_pool": "avg", "fc_norm": false},
        "pooling": "mean", "embed_dim": 192, "model": {"arch": "vit_tiny", "patch_size": 16, "img_size": 32, "drop_path": 0.0},
        "mean": [0.485, 0.456, 0.406], "std": [0.229, 0.224, 0.225], "preprocess": "RGB", "source": {"random_init_seed": 3}}"#;
    std::fs::write(folder.join("config.json"), old).unwrap();
    std::fs::remove_file(folder.join("README.md")).unwrap();
    let loaded = Encoder::load(&folder, tch::Device::Cpu, Network::Teacher, None).unwrap();
    assert_eq!(loaded.config.pooling, Pooling::Mean);
    let x = images(32);
    assert!(max_abs_diff(&loaded.embed(&x), &original.embed(&x)) < 1e-6);
    // Written again, it is timm's layout.
    let new = dir.path().join("new");
    loaded.save(&new, None).unwrap();
    let config: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(new.join("config.json")).unwrap()).unwrap();
    assert_eq!((&config["architecture"], &config["egossl"]["format"]), (&serde_json::json!("vit_tiny_patch16_224"), &serde_json::json!("egossl-encoder/2")));
}

#[test]
fn the_loaders_crop_and_resize_match_torchvisions_resized_crop_on_pil() {
    use egossl::data::augment::{crop_resize, CropBox, Interpolation};
    // A frame with edges, gradients and noise, so every filter tap matters.
    let (w, h) = (342u32, 256u32);
    let image = image::RgbImage::from_fn(w, h, |x, y| {
        let noise = (x.wrapping_mul(2654435761) ^ y.wrapping_mul(40503)) >> 24;
        image::Rgb([(x * 255 / w) as u8, if (x / 9 + y / 7) % 2 == 0 { 30 } else { 220 }, noise as u8])
    });
    // Downscales, upscales, a sliver, the whole frame; both filters.
    let boxes: [(u32, u32, u32, u32, u32, bool); 5] =
        [(10, 20, 300, 230, 224, true), (100, 50, 80, 60, 224, true), (0, 0, 342, 256, 96, true), (5, 7, 200, 40, 64, false), (40, 30, 150, 150, 224, false)];
    let rows: Vec<i64> = boxes.iter().flat_map(|&(x, y, bw, bh, s, bicubic)| [x, y, bw, bh, s, bicubic as u32].map(i64::from)).collect();
    let reference = python(
        "pil_resized_crop.py",
        &[
            ("image".into(), Tensor::from_slice(image.as_raw()).view([h as i64, w as i64, 3])),
            ("boxes".into(), Tensor::from_slice(&rows).view([boxes.len() as i64, 6])),
        ],
        &[],
    );
    for (i, &(x, y, bw, bh, size, bicubic)) in boxes.iter().enumerate() {
        let interpolation = if bicubic { Interpolation::Bicubic } else { Interpolation::Bilinear };
        let ours = Tensor::from_slice(&crop_resize(&image, &CropBox { x, y, w: bw, h: bh, flip: false }, size, interpolation));
        let theirs = reference[&format!("crop{i}")].to_kind(Kind::Float).flatten(0, -1) / 255.0;
        let diff = (&ours - &theirs).abs();
        // PIL rounds its fixed-point convolution once per pass: one level of 255 at most.
        let (max, mean) = (diff.max().double_value(&[]), diff.mean(Kind::Float).double_value(&[]));
        assert!(max <= 1.01 / 255.0 && mean < 0.1 / 255.0, "box {i}: max {:.2} levels, mean {:.4} levels", max * 255.0, mean * 255.0);
    }
}
