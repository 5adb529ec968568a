//! Bad numeric flags and impossible devices: each is refused before the
//! command reads or writes anything, with a message naming the flag.

mod common;

use std::process::Command;

fn egossl(args: &[&str]) -> (i32, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_egossl")).args(args).env("EGOSSL_DIST_TIMEOUT_SEC", "300").output().expect("run egossl");
    (out.status.code().unwrap_or(-1), String::from_utf8_lossy(&out.stderr).into_owned())
}

#[test]
fn out_of_range_and_non_finite_flags_are_refused_before_anything_is_written() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("raw");
    let out = out.to_str().unwrap();
    let cases: [(&[&str], &str); 21] = [
        (&["synth", "--out", out, "--seconds", "nan"], "--seconds"),
        (&["synth", "--out", out, "--width", "0"], "--width"),
        (&["synth", "--out", out, "--height", "33"], "--height"),
        (&["synth", "--out", out, "--videos", "0"], "--videos"),
        (&["synth", "--out", out, "--seconds", "1e9"], "--seconds"),
        (&["synth", "--out", out, "--fps", "100000"], "--fps"),
        (&["prepare", "--raw", out, "--out", out, "--short-side", "100000"], "--short-side"),
        (&["prepare", "--raw", out, "--out", out, "--fps", "100000"], "--fps"),
        (&["probe", out, "--zoom", "nan"], "--zoom"),
        (&["embed", out, "--video", "v.mp4", "--fps", "1e300", "--out", "e.safetensors"], "--fps"),
        (&["attention", out, "--threshold", "2"], "--threshold"),
        (&["bench", "step", "r.toml", "--steps", "0"], "--steps"),
        (&["kitchen", "privileged", "--out", out, "--max-steps", "0"], "--max-steps"),
        (&["bench", "rollouts", "--lanes", "0"], "--lanes"),
        (&["bench", "rollouts", "--workers", "0"], "--workers"),
        (&["kitchen", "expert", "--episodes", "0"], "--episodes"),
        (&["kitchen", "expert", "--horizon", "0"], "--horizon"),
        (&["kitchen", "render", "--out", out, "--render-size", "100000"], "--render-size"),
        (&["prepare", "--raw", out, "--out", out, "--min-clip-sec", "nan"], "--min-clip-sec"),
        (&["prepare", "--raw", out, "--out", out, "--dedup-window-sec", "nan"], "--dedup-window-sec"),
        (&["bench", "loader", "m.jsonl", "--crop-size", "0"], "--crop-size"),
    ];
    for (args, flag) in cases {
        let (code, stderr) = egossl(args);
        assert_eq!(code, 2, "{args:?}: exit {code}, {stderr}");
        assert!(stderr.contains(flag), "{args:?}: the error does not name {flag}: {stderr}");
    }
    assert!(!dir.path().join("raw").exists(), "a refused command wrote its output");
}

#[test]
fn a_cuda_request_without_a_gpu_is_an_error_and_a_bad_dist_timeout_is_not_300_s() {
    if tch::Cuda::is_available() {
        return; // on a GPU machine `cuda` is a fine request
    }
    let dir = tempfile::tempdir().unwrap();
    let (code, stderr) = egossl(&["embed", dir.path().to_str().unwrap(), "--images", dir.path().to_str().unwrap(), "--out", "e.safetensors", "--device", "cuda"]);
    assert_ne!(code, 0);
    assert!(stderr.contains("--device") && stderr.contains("libtorch sees 0 CUDA device"), "{stderr}");
    let manifest = dir.path().join("manifest.jsonl");
    std::fs::write(&manifest, "").unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_egossl"))
        .args(["train", "recipes/demo_dino.toml", "--set", &format!("data.manifest=\"{}\"", manifest.display()), "--set", &format!("run.output_dir=\"{}\"", dir.path().display())])
        .env("EGOSSL_DIST_TIMEOUT_SEC", "abc")
        .env("WORLD_SIZE", "2")
        .env("RANK", "1")
        .env("LOCAL_RANK", "1")
        .env("MASTER_ADDR", "127.0.0.1")
        .env("MASTER_PORT", "1")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && stderr.contains("EGOSSL_DIST_TIMEOUT_SEC=`abc`"), "{stderr}");
}

#[test]
fn a_numeric_environment_variable_that_does_not_parse_stops_the_command_naming_it() {
    // Each would otherwise fall back to its default silently (a worker count, a lease, a progress period).
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("raw");
    for (var, value) in [("EGOSSL_ROLLOUT_WORKERS", "abc"), ("EGOSSL_ROLLOUT_WORKERS", "0"), ("EGOSSL_LEASE_SECS", "nan"), ("EGOSSL_PROGRESS_SECS", "-1"), ("SLURM_CPUS_PER_TASK", "2.5")] {
        let run = Command::new(env!("CARGO_BIN_EXE_egossl")).args(["synth", "--out", out.to_str().unwrap(), "--seconds", "1"]).env(var, value).output().unwrap();
        let stderr = String::from_utf8_lossy(&run.stderr);
        assert!(!run.status.success() && stderr.contains(&format!("{var}=`{value}`")), "{var}={value}: {stderr}");
    }
    assert!(!out.exists(), "a refused command wrote its output");
}

#[test]
fn an_overwrite_with_a_bad_manifest_keeps_the_old_run() {
    // The data is checked before `--overwrite` deletes anything: a manifest that fails leaves the old checkpoints.
    let dir = tempfile::tempdir().unwrap();
    let old = dir.path().join("demo_dino/ckpt/step-5");
    std::fs::create_dir_all(&old).unwrap();
    std::fs::write(old.join("model.safetensors"), b"the old run").unwrap();
    let manifest = dir.path().join("manifest.jsonl");
    let record = r#"{"clip": "clips/a.mp4", "video_uid": "v", "annotation_uid": "a", "start_sec": 0.0, "end_sec": 1.0, "narration_sec": 0.5, "fps": 10.0, "frames": 0, "width": 64, "height": 64, "caption": "c"}"#;
    std::fs::write(&manifest, format!("{record}\n")).unwrap();
    let (manifest_set, out_set) = (format!("data.manifest=\"{}\"", manifest.display()), format!("run.output_dir=\"{}\"", dir.path().display()));
    let (code, stderr) = egossl(&["train", "recipes/demo_dino.toml", "--set", &manifest_set, "--set", &out_set, "--overwrite"]);
    assert_ne!(code, 0, "{stderr}");
    assert!(stderr.contains("frames"), "the error does not name the manifest's field: {stderr}");
    assert_eq!(std::fs::read(old.join("model.safetensors")).unwrap(), b"the old run", "the old run was deleted before the manifest was checked");
}

#[test]
fn an_output_that_is_one_of_the_inputs_is_refused_before_it_is_written() {
    // `embed ENC --out ENC/model.safetensors` used to write the embeddings over the encoder's weights.
    let dir = tempfile::tempdir().unwrap();
    let encoder = dir.path().join("enc");
    std::fs::create_dir_all(&encoder).unwrap();
    std::fs::write(encoder.join("model.safetensors"), b"weights").unwrap();
    let images = dir.path().join("images");
    std::fs::create_dir_all(&images).unwrap();
    let into_encoder = encoder.join("model.safetensors");
    let via_dots = dir.path().join("images/../enc/new.safetensors");
    for out in [&into_encoder, &via_dots] {
        let (code, stderr) = egossl(&["embed", encoder.to_str().unwrap(), "--images", images.to_str().unwrap(), "--out", out.to_str().unwrap()]);
        assert_ne!(code, 0, "{stderr}");
        assert!(stderr.contains("would overwrite this command's input"), "{out:?}: {stderr}");
    }
    assert_eq!(std::fs::read(encoder.join("model.safetensors")).unwrap(), b"weights");
    assert!(!encoder.join("new.safetensors").exists());
}

#[test]
fn counts_and_seeds_past_every_range_are_named_errors_not_panics() {
    // 2^64 - 1 has no TOML form (the protocol's overlay is TOML) and used to panic; 10^9 BC steps would run for weeks.
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("eval");
    let out = out.to_str().unwrap();
    let cases = [("--bc-steps", "18446744073709551615", "--bc-steps"), ("--seeds", "18446744073709551615", "--seeds"), ("--bc-steps", "1000000000", "bc_steps"), ("--eval-every", "1000000000", "eval_every")];
    for (flag, value, named) in cases {
        let (code, stderr) = egossl(&["eval", "--controls", "state", flag, value, "--out", out]);
        assert_eq!(code, 1, "{flag} {value}: {stderr}");
        assert!(stderr.contains(named) && !stderr.contains("panicked"), "{flag} {value}: {stderr}");
    }
    assert!(!dir.path().join("eval").exists(), "a refused eval wrote its output");
}

#[test]
fn a_file_in_the_way_of_an_output_folder_is_named_before_any_work() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("notes.txt");
    std::fs::write(&file, b"keep").unwrap();
    let under = file.join("sub");
    for out in [&file, &under] {
        let out = out.to_str().unwrap();
        for args in [vec!["eval", "--controls", "state", "--bc-steps", "10", "--out", out], vec!["segscore", "nothing", "--kitchen", "--out", out], vec!["synth", "--out", out, "--videos", "1"]] {
            let (code, stderr) = egossl(&args);
            assert_eq!(code, 1, "{args:?}: {stderr}");
            assert!(stderr.contains(file.to_str().unwrap()) && stderr.contains("is a file"), "{args:?}: the error does not name the file in the way: {stderr}");
        }
    }
    assert_eq!(std::fs::read(&file).unwrap(), b"keep");
}

#[test]
fn synth_writes_only_into_a_new_folder_or_its_own_unfinished_one() {
    // Over an existing dataset it used to replace one video and its narration file and orphan the rest.
    let dir = tempfile::tempdir().unwrap();
    let raw = dir.path().join("raw");
    let raw_arg = raw.to_str().unwrap();
    let small = ["--videos", "1", "--seconds", "1", "--width", "64", "--height", "48"];
    let synth = |extra: &[&str]| egossl(&[&["synth", "--out", raw_arg], &small[..], extra].concat());
    assert_eq!(synth(&[]).0, 0);
    let narrations = std::fs::read(raw.join("narration.json")).unwrap();
    let (code, stderr) = synth(&[]);
    assert_eq!(code, 0, "the same request again (a resume) is refused: {stderr}");
    let (code, stderr) = synth(&["--seed", "3"]);
    assert_eq!(code, 1, "{stderr}");
    assert!(stderr.contains("not empty") && stderr.contains(raw_arg), "{stderr}");
    assert_eq!(std::fs::read(raw.join("narration.json")).unwrap(), narrations, "a refused synth changed the dataset");
    let mine = dir.path().join("mine");
    std::fs::create_dir_all(&mine).unwrap();
    std::fs::write(mine.join("thesis.tex"), b"keep").unwrap();
    let (code, stderr) = egossl(&[&["synth", "--out", mine.to_str().unwrap()], &small[..]].concat());
    assert_eq!(code, 1, "{stderr}");
    assert_eq!(std::fs::read_dir(&mine).unwrap().count(), 1, "synth wrote into a folder of someone else's files");
}

#[test]
fn two_imports_racing_for_one_new_folder_leave_one_winner() {
    // Both used to report success while the folder held one of them.
    let dir = tempfile::tempdir().unwrap();
    let source = dir.path().join("enc");
    let model = egossl::models::ModelConfig { arch: egossl::models::Arch::VitTiny, img_size: 32, ..Default::default() };
    egossl::encoder::Encoder::random(&model, tch::Device::Cpu, egossl::encoder::Pooling::Cls, 0).unwrap().save(&source, None).unwrap();
    let weights = source.join("model.safetensors");
    let out = dir.path().join("imported");
    for round in 0..3 {
        let start = || Command::new(env!("CARGO_BIN_EXE_egossl")).args(["import", "dino", weights.to_str().unwrap(), "--out", out.to_str().unwrap()]).stdout(std::process::Stdio::null()).stderr(std::process::Stdio::piped()).spawn().unwrap();
        let (a, b) = (start(), start());
        let ends = [a.wait_with_output().unwrap(), b.wait_with_output().unwrap()];
        let winners = ends.iter().filter(|e| e.status.success()).count();
        let loser = ends.iter().find(|e| !e.status.success()).map(|e| String::from_utf8_lossy(&e.stderr).into_owned()).unwrap_or_default();
        assert_eq!(winners, 1, "round {round}: {winners} imports reported success; {loser}");
        assert!(loser.contains("already exists") || loser.contains("written by someone else"), "round {round}: {loser}");
        assert!(out.join("config.json").is_file());
        std::fs::remove_dir_all(&out).unwrap();
    }
}

#[test]
fn a_panic_on_a_loader_thread_ends_the_command_with_its_message() {
    // The loader's producer thread used to die alone, leaving the main thread waiting for its batches.
    let dir = tempfile::tempdir().unwrap();
    let (manifest, _, summary) = common::prepared(dir.path());
    let run = |batch: &str, fault: &str| {
        let mut child = Command::new(env!("CARGO_BIN_EXE_egossl")).args(["bench", "loader", manifest.to_str().unwrap(), "--batches", "2", "--batch-size", batch, "--crop-size", "32"]).env("EGOSSL_FAULT", fault).env("RUST_BACKTRACE", "0").stdout(std::process::Stdio::null()).stderr(std::process::Stdio::piped()).spawn().unwrap();
        let started = std::time::Instant::now();
        while child.try_wait().unwrap().is_none() {
            if started.elapsed().as_secs() > 120 {
                child.kill().unwrap();
                panic!("bench loader (batch {batch}, fault `{fault}`) still runs after 120 s");
            }
            std::thread::sleep(std::time::Duration::from_millis(50));
        }
        let out = child.wait_with_output().unwrap();
        (out.status.code().unwrap_or(-1), String::from_utf8_lossy(&out.stderr).into_owned())
    };
    let (code, stderr) = run("2", "loader-panic");
    assert_eq!(code, 101, "{stderr}");
    assert!(stderr.contains("EGOSSL_FAULT=loader-panic") && stderr.contains("worker thread panicked"), "{stderr}");
    // More items per batch than clips: an epoch holds no batch, and a loop over epochs would never end.
    let too_many = (summary.clips + 1).to_string();
    let (code, stderr) = run(&too_many, "");
    assert_eq!(code, 1, "{stderr}");
    assert!(stderr.contains("fewer than one batch"), "{stderr}");
}

#[test]
fn a_non_utf8_argument_is_an_error_or_works_never_a_panic() {
    // Linux paths may hold any bytes: egossl read its arguments as UTF-8 to look for renamed flags, and panicked.
    use std::os::unix::ffi::OsStrExt;
    let dir = tempfile::tempdir().unwrap();
    let raw = dir.path().join(std::ffi::OsStr::from_bytes(b"raw\xff\xfe"));
    let run = Command::new(env!("CARGO_BIN_EXE_egossl")).arg("prepare").arg("--raw").arg(&raw).arg("--out").arg(dir.path().join("p")).env("RUST_BACKTRACE", "0").output().unwrap();
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert_eq!(run.status.code(), Some(1), "{stderr}");
    assert!(!stderr.contains("panicked") && stderr.contains("raw"), "{stderr}");
}
