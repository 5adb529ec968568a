//! Bad numeric flags and impossible devices: each is refused before the
//! command reads or writes anything, with a message naming the flag.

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
    let cases: [(&[&str], &str); 18] = [
        (&["synth", "--out", out, "--seconds", "nan"], "--seconds"),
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
