//! The trainer on tiny real runs: exact resume, NaN stop, crash-safe
//! checkpoints, ResNet + DINO, TensorBoard files read back by Python's
//! tensorboard package.

mod common;

use std::path::{Path, PathBuf};

use egossl::config::Recipe;
use egossl::train::{checkpoint, read_log, train, TrainOptions};

/// A DINO recipe small enough for CI: ViT-Tiny at 32 px, 2 local crops.
fn recipe(manifest: &Path, out: &Path, name: &str, extra: &[&str]) -> Recipe {
    let text = format!(
        r#"[run]
name = "{name}"
seed = 3
device = "cpu"
output_dir = "{}"
epochs = 4

[data]
manifest = "{}"
batch_size = 2
workers = 2

[model]
arch = "vit_tiny"
img_size = 32
patch_size = 16

[objective]
kind = "dino"
out_dim = 64
hidden_dim = 64
bottleneck_dim = 32
global_size = 32
local_size = 16
local_crops = 2
freeze_last_layer_epochs = 1

[optim]
warmup_epochs = 0.5

[checkpoint]
every_steps = 3
keep_last = 2

[log]
every_steps = 1
images_every_steps = 4
"#,
        out.display(),
        manifest.display()
    );
    let overrides: Vec<String> = extra.iter().map(|s| s.to_string()).collect();
    Recipe::parse(Path::new("test.toml"), &text, &overrides).unwrap()
}

/// torch's RNG is process-global (the trainer reseeds it every step), so
/// runs in one test process must not interleave.
static TORCH_RNG: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    TORCH_RNG.lock().unwrap_or_else(|e| e.into_inner())
}

fn quiet() -> TrainOptions {
    TrainOptions { resume: None, progress: false, stop_after: None, overwrite: false, probe: None }
}

fn losses(run: &Path) -> Vec<(u64, f64)> {
    read_log(run).unwrap().into_iter().map(|(s, v)| (s, v["loss"])).collect()
}

/// Trains straight, then again stopped half way and resumed in a new
/// `train` call: every logged loss and the final weights must agree.
fn assert_resume_is_exact(extra: &[&str]) {
    let dir = tempfile::tempdir().unwrap();
    let (manifest, _, _) = common::prepared(dir.path());
    let _serial = serial();
    let out = dir.path().join("runs");
    let straight = train(&recipe(&manifest, &out, "straight", extra), &quiet()).unwrap();
    assert!(straight.steps >= 6, "need several steps per run, got {}", straight.steps);

    let r = recipe(&manifest, &out, "resumed", extra);
    let first = train(&r, &TrainOptions { stop_after: Some(straight.steps / 2 + 1), ..quiet() }).unwrap();
    assert!(first.interrupted);
    let second = train(&r, &TrainOptions { resume: Some(first.run_dir.clone()), ..quiet() }).unwrap();
    assert_eq!(second.steps, straight.steps);
    let a = losses(&straight.run_dir);
    let b = losses(&second.run_dir);
    assert_eq!(a.len(), b.len(), "one log line per step across both processes");
    for ((sa, la), (sb, lb)) in a.iter().zip(&b) {
        assert_eq!(sa, sb);
        assert!((la - lb).abs() <= 1e-6 * la.abs().max(1.0), "step {sa}: {la} vs {lb}");
    }
    // The final weights agree too.
    let wa = checkpoint::load(&straight.final_checkpoint.unwrap()).unwrap().weights;
    let wb = checkpoint::load(second.final_checkpoint.as_ref().unwrap()).unwrap().weights;
    for (k, t) in &wa {
        let diff = (t - &wb[k]).abs().max().double_value(&[]);
        assert!(diff < 1e-5, "{k}: {diff}");
    }
    // keep_last = 2 plus the pointed-at final.
    let ckpts: Vec<PathBuf> = std::fs::read_dir(second.run_dir.join("ckpt")).unwrap().flatten().map(|e| e.path()).filter(|p| p.is_dir()).collect();
    assert!(ckpts.len() <= 3, "{ckpts:?}");
    assert!(second.run_dir.join("recipe.toml").is_file());

    // Resuming the finished run (a requeued job that always passes --resume) trains nothing and changes nothing.
    let final_meta = std::fs::read_to_string(second.final_checkpoint.as_ref().unwrap().join("meta.json")).unwrap();
    let log_before = std::fs::read_to_string(second.run_dir.join("log.jsonl")).unwrap();
    let third = train(&r, &TrainOptions { resume: Some(second.run_dir.clone()), ..quiet() }).unwrap();
    assert_eq!(third.steps, straight.steps);
    assert_eq!(third.final_checkpoint, second.final_checkpoint);
    assert_eq!(std::fs::read_to_string(third.final_checkpoint.as_ref().unwrap().join("meta.json")).unwrap(), final_meta);
    assert!(!final_meta.contains("null"), "{final_meta}");
    assert_eq!(std::fs::read_to_string(second.run_dir.join("log.jsonl")).unwrap(), log_before);
    assert!(checkpoint::load(&checkpoint::resolve(&second.run_dir).unwrap()).is_ok());
}

#[test]
fn resume_continues_exactly_like_an_uninterrupted_run() {
    assert_resume_is_exact(&[]);
}

const MAE: &[&str] = &["objective.kind=mae", "objective.decoder_dim=32", "objective.decoder_depth=1", "objective.decoder_heads=2", "optim.betas=[0.9, 0.95]"];
const R3M: &[&str] = &[
    "objective.kind=r3m",
    "model.arch=resnet18",
    "data.batch_size=3",
    "objective.negatives=2",
    "objective.lang_hidden=16",
    "optim.base_lr=1e-4",
    "optim.scale_lr_with_batch=false",
    "optim.schedule=constant",
    "optim.weight_decay=0.0",
    "optim.weight_decay_end=0.0",
];

#[test]
fn dino_with_koleo_logs_the_term_and_adds_it_to_the_loss() {
    let dir = tempfile::tempdir().unwrap();
    let (manifest, _, _) = common::prepared(dir.path());
    let _serial = serial();
    let r = recipe(&manifest, &dir.path().join("runs"), "koleo", &["objective.koleo_weight=0.5", "run.max_steps=2"]);
    let run = train(&r, &quiet()).unwrap().run_dir;
    let log = read_log(&run).unwrap();
    assert_eq!(log.len(), 2);
    for (step, v) in &log {
        assert!(v["koleo"].is_finite() && v["koleo"] > -(2f64.ln()), "step {step}: koleo {}", v["koleo"]);
        let want = v["dino"] + 0.5 * v["koleo"];
        assert!((v["loss"] - want).abs() < 1e-4 * want.abs().max(1.0), "step {step}: loss {} vs dino + 0.5 koleo {want}", v["loss"]);
    }
}

#[test]
fn mae_resumes_exactly() {
    assert_resume_is_exact(MAE);
}

#[test]
fn r3m_with_the_real_sentence_encoder_resumes_exactly() {
    assert_resume_is_exact(R3M);
}

#[test]
fn a_non_finite_loss_stops_the_run_naming_step_terms_and_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let (manifest, _, _) = common::prepared(dir.path());
    let _serial = serial();
    let r = recipe(&manifest, &dir.path().join("runs"), "nan", &["optim.base_lr=1e36", "optim.warmup_epochs=0", "optim.clip_grad=0", "checkpoint.every_steps=1"]);
    let err = train(&r, &quiet()).unwrap_err().to_string();
    assert!(err.contains("non-finite loss at step"), "{err}");
    assert!(err.contains("dino"), "names the loss terms: {err}");
    assert!(err.contains("last good checkpoint"), "{err}");
}

#[test]
fn checkpoints_survive_a_kill_during_save_and_failed_saves() {
    let dir = tempfile::tempdir().unwrap();
    let (manifest, _, _) = common::prepared(dir.path());
    let _serial = serial();
    let r = recipe(&manifest, &dir.path().join("runs"), "crash", &["run.max_steps=3"]);
    let s = train(&r, &quiet()).unwrap();
    let ckpt_root = s.run_dir.join("ckpt");
    let good = checkpoint::resolve(&s.run_dir).unwrap();
    // A save killed half way leaves a temporary folder with a partial file.
    let partial = ckpt_root.join(".step-00000009.tmp");
    std::fs::create_dir_all(&partial).unwrap();
    std::fs::write(partial.join("weights.safetensors"), b"half a tensor").unwrap();
    assert_eq!(checkpoint::resolve(&s.run_dir).unwrap(), good, "latest still names the complete checkpoint");
    let loaded = checkpoint::load(&good).unwrap();
    assert_eq!(loaded.meta.step, 3);
    // A save that fails (here: its temporary path is blocked by a file) is an error and keeps the rest.
    std::fs::write(ckpt_root.join(".step-00000004.tmp"), b"blocker").unwrap();
    let meta = checkpoint::CheckpointMeta { step: 4, loss: 1.0, samples_seen: 0, objective: "dino".into(), run_name: "crash".into(), files: Default::default() };
    let err = checkpoint::save(&ckpt_root, &meta, loaded.weights.iter().map(|(k, t)| (k.clone(), t.shallow_clone())).collect(), Vec::new()).unwrap_err();
    assert!(format!("{err:#}").contains("earlier checkpoints are intact"), "{err:#}");
    assert_eq!(checkpoint::resolve(&s.run_dir).unwrap(), good);
    assert_eq!(checkpoint::load(&good).unwrap().weights.len(), loaded.weights.len());
    // Resuming works from it, and pruning clears the killed save's leftovers.
    std::fs::remove_file(ckpt_root.join(".step-00000004.tmp")).unwrap();
    let r = recipe(&manifest, &dir.path().join("runs"), "crash", &["run.max_steps=4"]);
    let s = train(&r, &TrainOptions { resume: Some(good), ..quiet() }).unwrap();
    assert_eq!(s.steps, 4);
    assert!(!partial.exists());
}

#[test]
fn resnet_backbone_trains_with_dino() {
    let dir = tempfile::tempdir().unwrap();
    let (manifest, _, _) = common::prepared(dir.path());
    let _serial = serial();
    let r = recipe(&manifest, &dir.path().join("runs"), "resnet", &["model.arch=resnet18", "run.max_steps=2"]);
    let s = train(&r, &quiet()).unwrap();
    assert_eq!(s.steps, 2);
    assert!(s.losses.iter().all(|(_, l)| l.is_finite()));
    let w = checkpoint::load(&s.final_checkpoint.unwrap()).unwrap().weights;
    assert!(w.contains_key("teacher.backbone.layer4.1.bn2.running_var"));
}

#[test]
fn tensorboard_files_read_back_with_python_tensorboard() {
    let dir = tempfile::tempdir().unwrap();
    let (manifest, _, _) = common::prepared(dir.path());
    let _serial = serial();
    let r = recipe(&manifest, &dir.path().join("runs"), "tb", &["run.max_steps=4"]);
    let s = train(&r, &quiet()).unwrap();
    let python = Path::new(env!("CARGO_MANIFEST_DIR")).join(".deps/venv/bin/python");
    let script = r#"
import json, sys
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
ea = EventAccumulator(sys.argv[1], size_guidance={"images": 0, "scalars": 0})
ea.Reload()
tags = ea.Tags()
out = {t: [[e.step, e.value] for e in ea.Scalars(t)] for t in tags["scalars"]}
out["__images__"] = {t: [[e.step, e.width, e.height] for e in ea.Images(t)] for t in tags["images"]}
print(json.dumps(out))
"#;
    let output = std::process::Command::new(&python).arg("-c").arg(script).arg(s.run_dir.join("tb")).output().unwrap();
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    let tb: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
    let log = read_log(&s.run_dir).unwrap();
    for tag in ["loss", "dino", "lr", "weight_decay", "momentum", "teacher_temp", "grad_norm", "samples_per_sec", "loader_wait_fraction"] {
        let series = tb[tag].as_array().unwrap_or_else(|| panic!("no scalar `{tag}` in {tb}"));
        assert_eq!(series.len(), 4, "{tag}");
        for ((step, values), point) in log.iter().zip(series) {
            assert_eq!(point[0].as_u64().unwrap(), *step);
            let v = point[1].as_f64().unwrap();
            assert!((v - values[tag]).abs() <= 1e-6 * values[tag].abs().max(1e-3), "{tag} at {step}: {v} vs {}", values[tag]);
        }
    }
    // The crops image: 2 global 32 px + 2 local 16 px side by side.
    let images = tb["__images__"]["input/crops"].as_array().unwrap();
    assert_eq!(images[0], serde_json::json!([1, 96, 32]));
}

#[test]
fn sigterm_writes_a_checkpoint_and_exits_cleanly() {
    let dir = tempfile::tempdir().unwrap();
    let (manifest, _, _) = common::prepared(dir.path());
    let r = recipe(&manifest, &dir.path().join("runs"), "term", &["run.epochs=200", "checkpoint.every_steps=100000"]);
    let recipe_path = dir.path().join("term.toml");
    std::fs::write(&recipe_path, r.to_toml()).unwrap();
    let child = std::process::Command::new(env!("CARGO_BIN_EXE_egossl"))
        .arg("train")
        .arg(&recipe_path)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let run_dir = dir.path().join("runs/term");
    let start = std::time::Instant::now();
    while read_log(&run_dir).map(|l| l.len()).unwrap_or(0) < 2 && start.elapsed().as_secs() < 120 {
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    let status = std::process::Command::new("kill").arg("-TERM").arg(child.id().to_string()).status().unwrap();
    assert!(status.success());
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success(), "exit status {:?}", out.status);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("training interrupted at step"), "{stdout}");
    let ckpt = checkpoint::resolve(&run_dir).unwrap();
    let meta = checkpoint::load(&ckpt).unwrap().meta;
    assert!(meta.step >= 2 && meta.step < 200 * 3, "{meta:?}");
    assert!(!run_dir.join("ckpt/final.json").exists(), "an interrupted run is not final");
}

#[test]
fn bf16_autocast_casts_matmuls_on_cpu_nests_and_restores() {
    use egossl::config::Precision;
    use egossl::train::amp::autocast;
    use tch::{Device, Kind, Tensor};
    let _serial = serial();
    let a = Tensor::randn([8, 8], (Kind::Float, Device::Cpu));
    let kind = |t: Tensor| t.kind();
    assert_eq!(autocast(Precision::Bf16, Device::Cpu, || kind(a.matmul(&a))), Kind::BFloat16);
    let (inner, after_inner) = autocast(Precision::Bf16, Device::Cpu, || {
        let inner = autocast(Precision::Bf16, Device::Cpu, || kind(a.matmul(&a)));
        (inner, kind(a.matmul(&a)))
    });
    assert_eq!((inner, after_inner), (Kind::BFloat16, Kind::BFloat16), "the outer scope must survive the inner one's exit");
    assert_eq!(kind(a.matmul(&a)), Kind::Float, "autocast must be off after the scope");
    // fp16 autocasts on CUDA only; on CPU it computes in fp32.
    assert_eq!(autocast(Precision::Fp16, Device::Cpu, || kind(a.matmul(&a))), Kind::Float);
    // CPU autocast leaves softmax in bf16; DINO's loss asks for fp32 explicitly and gets it.
    assert_eq!(autocast(Precision::Bf16, Device::Cpu, || kind(a.matmul(&a).log_softmax(-1, None))), Kind::BFloat16);
    assert_eq!(autocast(Precision::Bf16, Device::Cpu, || kind(a.matmul(&a).log_softmax(-1, Kind::Float))), Kind::Float);
}

#[test]
fn the_loss_scaler_follows_grad_scaler_rules() {
    use egossl::train::amp::LossScaler;
    use tch::Tensor;
    let mut s = LossScaler { scale: 8.0, good_steps: 0, growth_interval: 2 };
    let g = Tensor::from_slice(&[4.0f32, -2.0]);
    assert!(s.unscale(&[g.shallow_clone()]));
    assert_eq!(Vec::<f32>::try_from(&g).unwrap(), [0.5, -0.25], "gradients are divided by the scale in place");
    s.update(true);
    assert_eq!((s.scale, s.good_steps), (8.0, 1));
    s.update(true);
    assert_eq!((s.scale, s.good_steps), (16.0, 0), "doubles after growth_interval good steps");
    let overflow = Tensor::from_slice(&[1.0f32, f32::INFINITY]);
    assert!(!s.unscale(&[overflow]), "an inf gradient must skip the step");
    s.update(false);
    assert_eq!((s.scale, s.good_steps), (8.0, 0), "halves on overflow");
    assert!(!s.unscale(&[Tensor::from_slice(&[f32::NAN])]));
    let mut restored = LossScaler::default();
    egossl::train::Stateful::load_state(&mut restored, &egossl::train::Stateful::state(&s).into_iter().collect()).unwrap();
    assert_eq!(restored, LossScaler { growth_interval: 2000, ..s });
}

#[test]
fn a_bf16_run_trains_on_cpu_close_to_fp32() {
    let dir = tempfile::tempdir().unwrap();
    let (manifest, _, _) = common::prepared(dir.path());
    let _serial = serial();
    let out = dir.path().join("runs");
    let run = |name: &str, precision: &str| train(&recipe(&manifest, &out, name, &["run.max_steps=3", &format!("run.precision={precision}")]), &quiet()).unwrap().losses;
    let (full, half) = (run("fp32", "fp32"), run("bf16", "bf16"));
    assert_eq!(full.len(), 3);
    for ((_, a), (_, b)) in full.iter().zip(&half) {
        assert!(b.is_finite() && (a - b).abs() / a.abs() < 0.05, "bf16 {b} vs fp32 {a}");
    }
    assert!(full.iter().zip(&half).any(|((_, a), (_, b))| a != b), "bf16 losses equal fp32's exactly: autocast did nothing");
}

/// Every weight of two checkpoints agrees (resume is exact to float rounding).
fn assert_same_weights(a: &Path, b: &Path) {
    let (wa, wb) = (checkpoint::load(a).unwrap().weights, checkpoint::load(b).unwrap().weights);
    assert_eq!(wa.len(), wb.len());
    for (k, t) in &wa {
        let diff = (t - &wb[k]).abs().max().double_value(&[]);
        assert!(diff < 1e-5, "{k}: {diff}");
    }
}

fn egossl_train(recipe: &Path, args: &[&str], fault: Option<&str>) -> std::process::Output {
    let mut cmd = std::process::Command::new(env!("CARGO_BIN_EXE_egossl"));
    cmd.arg("train").arg(recipe).args(args);
    if let Some(point) = fault {
        cmd.env("EGOSSL_FAULT", point);
    }
    cmd.output().unwrap()
}

#[test]
fn a_corrupt_latest_checkpoint_falls_back_to_the_previous_step_and_a_killed_replacement_recovers() {
    let dir = tempfile::tempdir().unwrap();
    let (manifest, _, _) = common::prepared(dir.path());
    let _serial = serial();
    let out = dir.path().join("runs");
    // Checkpoints at steps 3 and 6 (final).
    let reference = train(&recipe(&manifest, &out, "reference", &["run.max_steps=6"]), &quiet()).unwrap();
    let run = train(&recipe(&manifest, &out, "damaged", &["run.max_steps=6"]), &quiet()).unwrap().run_dir;
    let (step3, step6) = (run.join("ckpt/step-00000003"), run.join("ckpt/step-00000006"));
    let meta = checkpoint::verify(&step6).unwrap();
    assert_eq!(meta.files.len(), 2, "every file's SHA-256 is recorded: {meta:?}");

    // One flipped bit in the middle of the latest weights: caught on load, and resume falls back to step 3.
    let weights = step6.join("weights.safetensors");
    let mut bytes = std::fs::read(&weights).unwrap();
    let middle = bytes.len() / 2;
    bytes[middle] ^= 0x10;
    std::fs::write(&weights, &bytes).unwrap();
    let err = format!("{:#}", checkpoint::load(&step6).err().expect("a bit-flipped checkpoint loaded"));
    assert!(err.contains("corrupt") && err.contains("weights.safetensors"), "{err}");
    assert_eq!(checkpoint::resolve(&run).unwrap(), step3);

    // Resuming retrains steps 4-6 and must replace the broken step-6 folder; a kill in the
    // window where the old folder is moved aside and the new one not yet in place ...
    let recipe_file = run.join("recipe.toml");
    let killed = egossl_train(&recipe_file, &["--resume", run.to_str().unwrap()], Some("replace"));
    assert!(!killed.status.success(), "the fault hook did not fire");
    let stderr = String::from_utf8_lossy(&killed.stderr);
    assert!(stderr.contains("latest.json") && stderr.contains("step-00000003"), "no warning naming the broken pointer: {stderr}");
    assert!(!step6.exists(), "the kill was meant to land between the two renames");
    // ... loses nothing: the next resume puts the complete new folder in place and finds the run finished.
    let again = egossl_train(&recipe_file, &["--resume", run.to_str().unwrap()], None);
    assert!(again.status.success(), "{}", String::from_utf8_lossy(&again.stderr));
    assert!(String::from_utf8_lossy(&again.stderr).contains("restored it from"), "{}", String::from_utf8_lossy(&again.stderr));
    assert_eq!(checkpoint::verify(&step6).unwrap().step, 6);
    assert_same_weights(&step6, reference.final_checkpoint.as_ref().unwrap());

    // A truncated latest checkpoint: the same fallback, and a resume that replaces it.
    let bytes = std::fs::read(&weights).unwrap();
    std::fs::write(&weights, &bytes[..bytes.len() / 3]).unwrap();
    assert_eq!(checkpoint::resolve(&run).unwrap(), step3);
    let resumed = train(&recipe(&manifest, &out, "damaged", &["run.max_steps=6"]), &TrainOptions { resume: Some(run.clone()), ..quiet() }).unwrap();
    assert_eq!(resumed.steps, 6);
    assert_same_weights(&step6, reference.final_checkpoint.as_ref().unwrap());
    assert!(!run.join("ckpt/.step-00000006.old").exists() && !run.join("ckpt/.step-00000006.tmp").exists());
}

#[test]
fn a_run_folder_with_checkpoints_needs_resume_or_overwrite() {
    let dir = tempfile::tempdir().unwrap();
    let (manifest, _, _) = common::prepared(dir.path());
    let _serial = serial();
    let r = recipe(&manifest, &dir.path().join("runs"), "taken", &["run.max_steps=3"]);
    let first = train(&r, &quiet()).unwrap();
    let log_before = std::fs::read_to_string(first.run_dir.join("log.jsonl")).unwrap();
    let err = train(&r, &quiet()).unwrap_err().to_string();
    assert!(err.contains("--resume") && err.contains("--overwrite"), "{err}");
    assert_eq!(std::fs::read_to_string(first.run_dir.join("log.jsonl")).unwrap(), log_before, "the refused run touched the log");
    let again = train(&r, &TrainOptions { overwrite: true, ..quiet() }).unwrap();
    assert_eq!(again.steps, 3);
    assert_eq!(read_log(&again.run_dir).unwrap().len(), 3, "the overwritten run's log holds one run");
}

#[test]
fn a_second_writer_of_a_run_fails_at_once_naming_the_owner_and_a_misfit_resume_writes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let (manifest, _, _) = common::prepared(dir.path());
    let _serial = serial();
    let r = recipe(&manifest, &dir.path().join("runs"), "owned", &["run.max_steps=3"]);
    let first = train(&r, &quiet()).unwrap();
    let files = |run: &Path| -> Vec<(String, Vec<u8>)> {
        let mut out: Vec<(String, Vec<u8>)> = walk(run).into_iter().map(|p| (p.strip_prefix(run).unwrap().display().to_string(), std::fs::read(&p).unwrap())).collect();
        out.sort();
        out
    };
    let before = files(&first.run_dir);
    // Another process owns the run: here this test holds its lock, as a running trainer would.
    let owner = egossl::util::FolderLock::acquire(&first.run_dir, "run").unwrap();
    for opts in [quiet(), TrainOptions { resume: Some(first.run_dir.clone()), ..quiet() }, TrainOptions { overwrite: true, ..quiet() }] {
        let err = format!("{:#}", train(&r, &opts).unwrap_err());
        assert!(err.contains("another process owns it") && err.contains(&format!("pid {}", std::process::id())), "{err}");
    }
    drop(owner);
    assert_eq!(files(&first.run_dir), before, "a refused writer changed the run");
    // A resume whose recipe does not fit the run fails, and leaves recipe.toml as it was.
    let recipe_before = std::fs::read(first.run_dir.join("recipe.toml")).unwrap();
    let misfit = recipe(&manifest, &dir.path().join("runs"), "owned", &["run.max_steps=6", "objective.out_dim=32"]);
    assert!(train(&misfit, &TrainOptions { resume: Some(first.run_dir.clone()), ..quiet() }).is_err());
    assert_eq!(std::fs::read(first.run_dir.join("recipe.toml")).unwrap(), recipe_before, "the misfit resume rewrote recipe.toml");
}

#[test]
fn a_latest_pointer_that_leaves_ckpt_is_not_followed() {
    let dir = tempfile::tempdir().unwrap();
    let (manifest, _, _) = common::prepared(dir.path());
    let _serial = serial();
    let r = recipe(&manifest, &dir.path().join("runs"), "pointed", &["run.max_steps=3"]);
    let run = train(&r, &quiet()).unwrap().run_dir;
    let own = checkpoint::resolve(&run).unwrap();
    // An intact checkpoint elsewhere, and a pointer that names it through `..`.
    let elsewhere = dir.path().join("elsewhere").join(own.file_name().unwrap());
    std::fs::create_dir_all(&elsewhere).unwrap();
    for f in std::fs::read_dir(&own).unwrap().flatten() {
        std::fs::copy(f.path(), elsewhere.join(f.file_name())).unwrap();
    }
    let escape = format!("../../../elsewhere/{}", own.file_name().unwrap().to_string_lossy());
    std::fs::write(run.join("ckpt/latest.json"), format!("{{\"dir\": \"{escape}\", \"step\": 3}}")).unwrap();
    let resolved = checkpoint::resolve(&run).unwrap();
    assert_eq!(resolved, own, "followed the pointer out of ckpt/");
    assert!(checkpoint::pointed(&run.join("ckpt"), "latest").is_none());
}

fn walk(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir(dir).unwrap().flatten() {
        let path = entry.path();
        if path.is_dir() {
            out.extend(walk(&path));
        } else if path.file_name().is_some_and(|n| n != egossl::util::LOCK_FILE) {
            out.push(path);
        }
    }
    out
}

#[test]
fn a_run_killed_at_ten_random_moments_and_resumed_each_time_ends_as_an_uninterrupted_one() {
    use rand::{Rng, SeedableRng};
    let dir = tempfile::tempdir().unwrap();
    let (manifest, _, _) = common::prepared(dir.path());
    let out = dir.path().join("runs");
    let extra = ["run.max_steps=24", "checkpoint.every_steps=3", "log.images_every_steps=0"];
    let reference = {
        let _serial = serial();
        train(&recipe(&manifest, &out, "reference", &extra), &quiet()).unwrap()
    };
    let recipe_file = dir.path().join("killed.toml");
    std::fs::write(&recipe_file, recipe(&manifest, &out, "killed", &extra).to_toml()).unwrap();
    let run = out.join("killed");
    let launch = |fault: Option<&str>| {
        let mut cmd = std::process::Command::new(env!("CARGO_BIN_EXE_egossl"));
        cmd.arg("train").arg(&recipe_file).stdout(std::process::Stdio::null()).stderr(std::process::Stdio::null());
        // As a requeued job would: resume when there is an intact checkpoint, else start.
        if checkpoint::resolve(&run).is_ok() {
            cmd.arg("--resume").arg(&run);
        }
        if let Some(point) = fault {
            cmd.env("EGOSSL_FAULT", point);
        }
        cmd.spawn().unwrap()
    };
    // Seven SIGKILLs at seeded random moments of training (steps, logging, saves), and
    // three that land inside a save for sure: after a file is written, after the folder's rename,
    // and once more after a file.
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    let faults = [None, Some("save-files"), None, None, Some("save-pointer"), None, None, Some("save-files"), None, None];
    let mut resumed_from = Vec::new();
    for fault in faults {
        resumed_from.push(checkpoint::resolve(&run).ok().and_then(|c| checkpoint::verify(&c).ok()).map_or(0, |m| m.step));
        let mut child = launch(fault);
        if fault.is_none() {
            // Once the process is training (its first new log line), a random moment within the next
            // 1.5 s — but never later than step KILL_BY, so that no kill comes after the run has
            // finished (on a fast host 24 steps take less than 1.5 s) and later faults still find saves.
            const KILL_BY: usize = 20;
            let logged = |run: &Path| read_log(run).map(|l| l.len()).unwrap_or(0);
            let running = |child: &mut std::process::Child| child.try_wait().unwrap().is_none();
            let start = std::time::Instant::now();
            while logged(&run) <= *resumed_from.last().unwrap() as usize && start.elapsed().as_secs() < 120 && running(&mut child) {
                std::thread::sleep(std::time::Duration::from_millis(2));
            }
            let deadline = std::time::Instant::now() + std::time::Duration::from_millis(rng.gen_range(0..1500));
            while std::time::Instant::now() < deadline && logged(&run) < KILL_BY && running(&mut child) {
                std::thread::sleep(std::time::Duration::from_millis(2));
            }
            let _ = child.kill(); // SIGKILL
        }
        let status = child.wait().unwrap();
        assert!(fault.is_none() || !status.success(), "the {fault:?} fault point was never reached");
        // No checkpoint on disk ever fails verification, whatever moment the kill hit.
        for entry in std::fs::read_dir(run.join("ckpt")).into_iter().flatten().flatten() {
            if entry.file_name().to_string_lossy().starts_with("step-") {
                checkpoint::verify(&entry.path()).unwrap_or_else(|e| panic!("after a kill: {e:#}"));
            }
        }
    }
    // The kills landed across the run: later processes resumed from later checkpoints, not all from scratch.
    assert!(resumed_from.iter().filter(|&&s| s > 0 && s < 24).count() >= 3, "resumed from steps {resumed_from:?}");
    let last = launch(None).wait_with_output().unwrap();
    assert!(last.status.success(), "the final resume failed");
    assert_same_weights(&checkpoint::resolve(&run).unwrap(), reference.final_checkpoint.as_ref().unwrap());
    let (a, b) = (losses(&reference.run_dir), losses(&run));
    assert_eq!(a.iter().map(|l| l.0).collect::<Vec<_>>(), b.iter().map(|l| l.0).collect::<Vec<_>>(), "the killed run's log must hold each step once");
    for ((step, la), (_, lb)) in a.iter().zip(&b) {
        assert!((la - lb).abs() <= 1e-6 * la.abs().max(1.0), "step {step}: {la} vs {lb}");
    }
}

/// A GPU stalls on every read of a device value; a step may make one (its
/// loss, terms and gradient norm together), never one per tensor.
#[test]
fn a_training_step_reads_device_values_once_not_per_tensor() {
    use egossl::kernels::count_host_reads;
    use egossl::train::{step_reads, StepParts};
    let dir = tempfile::tempdir().unwrap();
    let manifest = dir.path().join("manifest.jsonl");
    std::fs::write(&manifest, "").unwrap();
    // The counter sees item() reads: one here.
    let (reads, _) = count_host_reads(|| tch::Tensor::from(2.5f64).double_value(&[]));
    assert_eq!(reads, 1, "the hook counts an item() read");
    let _serial = serial();
    for objective in ["dino", "mae"] {
        let r = recipe(&manifest, dir.path(), objective, &[&format!("objective.kind={objective}"), "optim.clip_grad=1.0", "optim.clip_grad_global=2.0"]);
        let mut parts = StepParts::new(&r, tch::Device::Cpu).unwrap();
        let before = step_reads();
        for step in 0..2 {
            let ctx = egossl::objectives::StepContext { step, total_steps: 10, steps_per_epoch: 5 };
            let mut batches = std::iter::repeat_with(|| Ok(egossl::bench::synthetic_batch(&r.objective.recipe().sample_spec(&r.model), 2))).take(1);
            let (item_reads, outcome) = count_host_reads(|| parts.step(&mut batches, ctx, 1e-3, 0.04, None));
            outcome.unwrap();
            assert_eq!(item_reads, 0, "{objective}: item() reads during step {step}");
        }
        assert_eq!(step_reads() - before, 2, "{objective}: one transfer per step");
    }
}

/// `log.segscore_every_steps`: the kitchen segmentation score of the network
/// being trained goes to the JSONL log and TensorBoard every N steps and at
/// the last, and the last value is what scoring the final checkpoint's
/// teacher on the same frames gives; a ResNet recipe asking for it is refused.
#[test]
fn the_segmentation_score_is_logged_while_pretraining_and_matches_the_final_checkpoint() {
    use egossl::eval::kitchen::View;
    use egossl::eval::segscore::{kitchen_samples, score, KitchenProbe};
    let dir = tempfile::tempdir().unwrap();
    let (manifest, _, _) = common::prepared(dir.path());
    let _serial = serial();
    let r = recipe(&manifest, &dir.path().join("runs"), "seg", &["run.max_steps=3", "log.segscore_every_steps=2", "log.segscore_frames=1", "log.images_every_steps=0"]);
    let probe = KitchenProbe::for_recipe(&r).unwrap();
    assert!(probe.is_some());
    let summary = train(&r, &TrainOptions { probe, ..quiet() }).unwrap();
    let log = read_log(&summary.run_dir).unwrap();
    let logged: Vec<(u64, f64)> = log.iter().filter_map(|(s, v)| v.get("segscore/kitchen").map(|x| (*s, *x))).collect();
    assert_eq!(logged.iter().map(|(s, _)| *s).collect::<Vec<_>>(), [2, 3], "every 2 steps and at the last");
    assert!(logged.iter().all(|(_, x)| (0.0..=1.0).contains(x)));
    let events: Vec<u8> = std::fs::read_dir(summary.run_dir.join("tb")).unwrap().flatten().flat_map(|e| std::fs::read(e.path()).unwrap()).collect();
    assert!(events.windows(16).any(|w| w == b"segscore/kitchen"), "no segscore/kitchen in the TensorBoard events");
    let encoder = egossl::encoder::Encoder::load(&summary.run_dir, tch::Device::Cpu, egossl::objectives::Network::Teacher, None).unwrap();
    let samples: Vec<_> = kitchen_samples(&[View::Left, View::Right], &[egossl::eval::shifts::Shift::None], 1, 128, 32).unwrap().into_iter().flat_map(|(_, s)| s).collect();
    let offline = score("seg", &encoder, &samples, 0.9).unwrap().score;
    assert!((offline - logged[1].1).abs() < 1e-9, "logged {} at the last step, the final checkpoint scores {offline}", logged[1].1);
    let resnet = Recipe::load_without_data(Path::new("recipes/demo_r3m.toml"), &["log.segscore_every_steps=10".into()]);
    let err = format!("{}", resnet.err().expect("a ResNet recipe with the segmentation score"));
    assert!(err.contains("log.segscore_every_steps"), "{err}");
}
