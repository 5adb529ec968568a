//! Data-parallel training over torch's c10d (Gloo on 127.0.0.1), with real
//! processes: `egossl launch` and ranks started by hand as torchrun would.

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use egossl::train::{checkpoint, read_log};
use tch::Tensor;

const EGOSSL: &str = env!("CARGO_BIN_EXE_egossl");

/// A DINO recipe whose steps are a pure function of the batch (no
/// drop-path), so 2 x B and 1 x 2B must agree.
fn write_recipe(dir: &Path, manifest: &Path) -> PathBuf {
    let text = format!(
        r#"[run]
name = "dist"
seed = 5
device = "cpu"
output_dir = "{}"
epochs = 3
[data]
manifest = "{}"
batch_size = 2
workers = 1
[model]
arch = "vit_tiny"
img_size = 32
patch_size = 16
drop_path = 0.0
[objective]
kind = "dino"
out_dim = 64
hidden_dim = 64
bottleneck_dim = 32
global_size = 32
local_size = 16
local_crops = 2
[optim]
warmup_epochs = 0.0
base_lr = 0.05
[checkpoint]
every_steps = 100
[log]
every_steps = 1
images_every_steps = 0
"#,
        dir.display(),
        manifest.display()
    );
    let path = dir.join("dist.toml");
    std::fs::write(&path, text).unwrap();
    path
}

fn weights(run: &Path) -> BTreeMap<String, Tensor> {
    checkpoint::load(&checkpoint::resolve(run).unwrap()).unwrap().weights
}

fn run(args: &[&str], envs: &[(&str, String)]) -> std::process::Output {
    let mut cmd = Command::new(EGOSSL);
    cmd.args(args).env("EGOSSL_DIST_TIMEOUT_SEC", "60");
    for (k, v) in envs {
        cmd.env(k, v);
    }
    cmd.output().unwrap()
}

/// Two ranks of batch B (`two`) trained as one process of batch 2B (`one`),
/// where one process of batch B (`half`) is a different run.
fn assert_same_training(two: &BTreeMap<String, Tensor>, one: &BTreeMap<String, Tensor>, half: &BTreeMap<String, Tensor>) {
    assert_eq!(two.len(), one.len());
    // Adam moves every weight by about lr on its first steps whatever the
    // gradient's size, so entries whose gradient is float noise (a key bias
    // has zero gradient in exact arithmetic) may differ by ~lr. Compare the
    // runs as wholes: the squared distance 2 x B -> 1 x 2B must be tiny
    // next to 1 x B -> 1 x 2B, and nearly every entry must agree closely.
    let distance = |a: &BTreeMap<String, Tensor>, b: &BTreeMap<String, Tensor>| {
        a.iter().map(|(k, v)| (v - &b[k]).square().sum(tch::Kind::Double).double_value(&[])).sum::<f64>().sqrt()
    };
    let (d_same, d_other) = (distance(two, one), distance(half, one));
    assert!(d_other > 1e-3, "batch 2 vs batch 4 should differ (got {d_other:.2e})");
    assert!(d_same < 1e-2 * d_other, "2 x 2 vs 1 x 4: distance {d_same:.2e}, vs {d_other:.2e} for 1 x 2");
    let (total, far): (i64, i64) = two.iter().fold((0, 0), |(n, f), (k, v)| {
        (n + v.numel() as i64, f + (v - &one[k]).abs().gt(1e-6).sum(tch::Kind::Int64).int64_value(&[]))
    });
    assert!((far as f64) < 1e-3 * total as f64, "{far} of {total} weights differ by more than 1e-6");
}

#[test]
fn two_ranks_of_batch_b_equal_one_process_of_batch_2b() {
    let dir = tempfile::tempdir().unwrap();
    let (manifest, _, _) = common::prepared(dir.path());
    let recipe = write_recipe(dir.path(), &manifest);
    let recipe = recipe.to_str().unwrap();
    let steps = "run.max_steps=3";
    let out = run(&["launch", "--nproc", "2", "--", "train", recipe, "--set", steps, "--set", "run.name=two"], &[]);
    assert!(out.status.success(), "launch: {}", String::from_utf8_lossy(&out.stderr));
    let out = run(&["train", recipe, "--set", steps, "--set", "run.name=one", "--set", "data.batch_size=4"], &[]);
    assert!(out.status.success(), "single: {}", String::from_utf8_lossy(&out.stderr));
    // Rank 0's data alone (batch 2) is a different run: the comparison below can fail.
    let out = run(&["train", recipe, "--set", steps, "--set", "run.name=half"], &[]);
    assert!(out.status.success(), "half: {}", String::from_utf8_lossy(&out.stderr));

    let (two, one, half) = (weights(&dir.path().join("two")), weights(&dir.path().join("one")), weights(&dir.path().join("half")));
    assert_same_training(&two, &one, &half);
    // The logged loss (averaged over ranks) is the single process's, step by step.
    let losses = |name: &str| read_log(&dir.path().join(name)).unwrap().into_iter().map(|(s, v)| (s, v["loss"])).collect::<Vec<_>>();
    let (l2, l1) = (losses("two"), losses("one"));
    assert_eq!((l2.len(), l1.len()), (3, 3));
    for ((s2, a), (s1, b)) in l2.iter().zip(&l1) {
        assert_eq!(s2, s1);
        assert!((a - b).abs() < 1e-4 * b.abs(), "step {s2}: loss {a} vs {b}");
    }
}

#[test]
fn a_killed_rank_stops_the_other_with_an_error() {
    let dir = tempfile::tempdir().unwrap();
    let (manifest, _, _) = common::prepared(dir.path());
    let recipe = write_recipe(dir.path(), &manifest);
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let spawn = |rank: usize| {
        Command::new(EGOSSL)
            .args(["train", recipe.to_str().unwrap(), "--set", "run.epochs=1000", "--set", "run.name=killed"])
            .envs([("MASTER_ADDR", "127.0.0.1".to_string()), ("MASTER_PORT", port.to_string()), ("RANK", rank.to_string()), ("WORLD_SIZE", "2".into()), ("EGOSSL_DIST_TIMEOUT_SEC", "60".into())])
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap()
    };
    let (mut rank0, mut rank1) = (spawn(0), spawn(1));
    let log = dir.path().join("killed/log.jsonl");
    let start = Instant::now();
    while std::fs::read_to_string(&log).map(|t| t.lines().count()).unwrap_or(0) < 2 {
        assert!(start.elapsed() < Duration::from_secs(120), "training never started");
        std::thread::sleep(Duration::from_millis(100));
    }
    rank1.kill().unwrap();
    rank1.wait().unwrap();
    let killed_at = Instant::now();
    let status = loop {
        if let Some(s) = rank0.try_wait().unwrap() {
            break s;
        }
        assert!(killed_at.elapsed() < Duration::from_secs(30), "rank 0 hangs after its peer died");
        std::thread::sleep(Duration::from_millis(100));
    };
    let mut stderr = String::new();
    std::io::Read::read_to_string(rank0.stderr.as_mut().unwrap(), &mut stderr).unwrap();
    assert!(!status.success());
    assert!(stderr.contains("rank 0:") && stderr.contains("peer"), "{stderr}");
}

#[test]
fn torchrun_launches_ranks_with_its_agent_store() {
    let dir = tempfile::tempdir().unwrap();
    let (manifest, _, _) = common::prepared(dir.path());
    let recipe = write_recipe(dir.path(), &manifest);
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port().to_string();
    let out = Command::new(".deps/venv/bin/torchrun")
        .args(["--nproc-per-node", "2", "--master-port", &port, "--no-python", EGOSSL, "train", recipe.to_str().unwrap(), "--set", "run.max_steps=2", "--set", "run.name=trun"])
        .env("EGOSSL_DIST_TIMEOUT_SEC", "60")
        .output()
        .unwrap();
    assert!(out.status.success(), "torchrun: {}", String::from_utf8_lossy(&out.stderr));
    assert_eq!(read_log(&dir.path().join("trun")).unwrap().len(), 2);
    assert!(checkpoint::resolve(&dir.path().join("trun")).unwrap().ends_with("step-00000002"));
}

/// The value a script line `export NAME="${NAME:-default}"` or `NAME="${NAME:-default}"` gives NAME when it is unset.
fn script_default(script: &str, name: &str) -> Option<String> {
    let prefix = format!("{name}=\"${{{name}:-");
    script.lines().map(|l| l.trim().trim_start_matches("export ")).find_map(|l| l.strip_prefix(prefix.as_str())?.strip_suffix("}\"").map(str::to_owned))
}

/// scripts/slurm_dino.sbatch, read as SLURM and egossl would: one task per
/// GPU, and the environment SLURM gives its last task makes the rank,
/// world size, local rank and rendezvous egossl's launcher code reads.
#[test]
fn the_sbatch_script_sets_what_egossl_reads_from_slurm() {
    let path = Path::new("scripts/slurm_dino.sbatch");
    let script = std::fs::read_to_string(path).unwrap();
    let syntax = Command::new("bash").arg("-n").arg(path).output().unwrap();
    assert!(syntax.status.success(), "bash -n: {}", String::from_utf8_lossy(&syntax.stderr));
    let sbatch: BTreeMap<&str, &str> = script.lines().filter_map(|l| l.strip_prefix("#SBATCH --")).filter_map(|o| o.split_once('=')).collect();
    let count = |key: &str| -> usize { sbatch.get(key).unwrap_or_else(|| panic!("#SBATCH --{key}")).parse().unwrap() };
    let (nodes, tasks, gpus) = (count("nodes"), count("ntasks-per-node"), count("gpus-per-node"));
    assert_eq!(tasks, gpus, "one task per GPU");
    assert!(sbatch.contains_key("requeue") || script.contains("#SBATCH --requeue"), "requeues");
    // Variables that would override SLURM's in egossl's reading must not be set.
    for overriding in ["RANK=", "WORLD_SIZE=", "LOCAL_RANK=", "MASTER_ADDR="] {
        assert!(!script.lines().any(|l| l.trim().trim_start_matches("export ").starts_with(overriding)), "the script sets {overriding}");
    }
    let port = script_default(&script, "MASTER_PORT").expect("MASTER_PORT exported");
    let slurm = BTreeMap::from([
        ("SLURM_PROCID", (nodes * tasks - 1).to_string()),
        ("SLURM_NTASKS", (nodes * tasks).to_string()),
        ("SLURM_LOCALID", (tasks - 1).to_string()),
        ("SLURM_NODELIST", "gpu[03-04]".to_owned()),
        ("MASTER_PORT", port.clone()),
    ]);
    let env = egossl::train::dist::DistEnv::from_vars(|k| slurm.get(k).cloned()).unwrap().expect("a distributed environment");
    assert_eq!((env.rank, env.world_size, env.local_rank), (nodes * tasks - 1, nodes * tasks, tasks - 1));
    assert!(env.local_rank < gpus, "the local rank names a GPU of the node");
    assert_eq!((env.master_addr.as_str(), env.master_port.to_string()), ("gpu03", port));
    // Resuming looks where the recipe's run folder is.
    let recipe = script_default(&script, "RECIPE").expect("a default recipe");
    let run_dir = script_default(&script, "RUN_DIR").expect("a default run folder").replace("$(basename \"$RECIPE\" .toml)", Path::new(&recipe).file_stem().unwrap().to_str().unwrap());
    let r = egossl::config::Recipe::load_without_data(Path::new(&recipe), &[]).unwrap();
    assert_eq!(Path::new(&run_dir), egossl::train::RunDir::of(&r).path());
    assert!(script.contains("train \"$RECIPE\" \"${resume[@]}\""), "srun runs the training with --resume when a checkpoint is there");
}

#[test]
fn nccl_is_compiled_when_the_wheel_carries_its_headers_and_fails_clearly_without_a_gpu() {
    use egossl::train::dist::{nccl_compiled, Backend, DistEnv, ProcessGroup};
    let nvidia = std::path::Path::new(".deps/venv/lib/python3.11/site-packages/nvidia");
    let headers = nvidia.join("nccl/include/nccl.h").is_file() && nvidia.join("cu13/include/crt/host_config.h").is_file() && nvidia.join("cu13/include/cccl/nv/target").is_file();
    assert_eq!(nccl_compiled(), headers && std::path::Path::new(".deps/libtorch/lib/libtorch_cuda.so").exists(), "build.rs gated NCCL on something else");
    // CPU tensors keep Gloo; CUDA picks NCCL exactly when it is compiled.
    assert_eq!(Backend::for_device(tch::Device::Cpu), Backend::Gloo);
    assert_eq!(Backend::for_device(tch::Device::Cuda(0)), if nccl_compiled() { Backend::Nccl } else { Backend::Gloo });
    if tch::Cuda::is_available() {
        return;
    }
    // Without a GPU an NCCL group is an error with NCCL's reason, not a crash.
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let env = DistEnv { rank: 0, world_size: 1, local_rank: 0, master_addr: "127.0.0.1".into(), master_port: port, agent_store_prefix: None };
    let err = ProcessGroup::init(&env, std::time::Duration::from_secs(20), Backend::Nccl).err().expect("an NCCL group without a GPU");
    let text = format!("{err:#}");
    assert!(text.contains("process group") && (text.to_lowercase().contains("gpu") || text.contains("NCCL") || text.to_lowercase().contains("cuda")), "{text}");
}

/// scripts/slurm_study_eval.sbatch, run by bash as SLURM would run it, with
/// `sbatch`, `srun` and `scontrol` stand-ins that record their arguments: an
/// array of workers of `--only eval` on the default study, its CPUs the
/// rollout threads egossl reads, `--submit N` chaining the report on the
/// array with `afterok`, and a requeue only when a worker is killed.
#[test]
fn the_study_eval_array_runs_workers_then_the_report() {
    let path = Path::new("scripts/slurm_study_eval.sbatch");
    let script = std::fs::read_to_string(path).unwrap();
    let syntax = Command::new("bash").arg("-n").arg(path).output().unwrap();
    assert!(syntax.status.success(), "bash -n: {}", String::from_utf8_lossy(&syntax.stderr));
    let sbatch: BTreeMap<&str, &str> = script.lines().filter_map(|l| l.strip_prefix("#SBATCH --")).filter_map(|o| o.split_once('=')).collect();
    assert!(sbatch.get("array").is_some_and(|a| a.starts_with("0-")), "a job array");
    assert!(script.contains("#SBATCH --requeue"), "requeues");
    let cpus: usize = sbatch["cpus-per-task"].parse().unwrap();
    assert_eq!(egossl::eval::rollouts::workers_from(|k| (k == "SLURM_CPUS_PER_TASK").then(|| cpus.to_string())).unwrap(), cpus, "one rollout thread per CPU SLURM gives the task");
    let study = script_default(&script, "STUDY").expect("a default study");
    egossl::study::Study::load(Path::new(&study)).unwrap();

    // Stand-ins for SLURM's commands: each appends its arguments to calls.txt.
    let bin = tempfile::tempdir().unwrap();
    let calls = bin.path().join("calls.txt");
    let stub = |name: &str, body: &str| {
        let file = bin.path().join(name);
        std::fs::write(&file, format!("#!/usr/bin/env bash\necho \"{name} $*\" >> {}\n{body}\n", calls.display())).unwrap();
        Command::new("chmod").arg("+x").arg(&file).status().unwrap();
    };
    let run = |args: &[&str], srun_exit: i32| -> (bool, String) {
        let _ = std::fs::remove_file(&calls);
        stub("sbatch", "case \"$*\" in *--array*) echo 4242;; *) echo 4343;; esac");
        stub("srun", &format!("exit {srun_exit}"));
        stub("scontrol", "exit 0");
        let path_var = format!("{}:{}", bin.path().display(), std::env::var("PATH").unwrap());
        let out = Command::new("bash").arg(path).args(args).env("PATH", path_var).env("SLURM_JOB_ID", "4242_3").env("SLURM_ARRAY_TASK_ID", "3").output().unwrap();
        (out.status.success(), std::fs::read_to_string(&calls).unwrap_or_default())
    };
    let (ok, calls_made) = run(&[], 0);
    assert!(ok, "{calls_made}");
    assert_eq!(calls_made.trim(), format!("srun --kill-on-bad-exit=1 target/release/egossl study {study} --only eval"));
    // Killed (SIGTERM: 128 + 15): requeued. An error: not.
    let (_, calls_made) = run(&[], 143);
    assert!(calls_made.contains("scontrol requeue 4242_3"), "{calls_made}");
    let (ok, calls_made) = run(&[], 1);
    assert!(!ok && !calls_made.contains("scontrol"), "{calls_made}");
    // --submit 16: the array, then the report after it.
    let (ok, calls_made) = run(&["--submit", "16"], 0);
    assert!(ok, "{calls_made}");
    let lines: Vec<&str> = calls_made.lines().collect();
    assert!(lines[0].starts_with("sbatch --parsable --array=0-15 ") && lines[0].ends_with("slurm_study_eval.sbatch"), "{calls_made}");
    assert!(lines[1].contains("--dependency=afterok:4242") && lines[1].contains(&format!("study {study} --only report")), "{calls_made}");
}

/// A free port on loopback for a rendezvous.
fn free_port() -> String {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port().to_string()
}

/// scripts/slurm_dino.sbatch submitted to the local cluster as a user
/// would, with the cluster's own sizes on the command line (one node, 2
/// tasks, no GPUs); `args` go to `egossl train`. The job id.
fn submit_dino(cluster: &common::slurm::Cluster, dir: &Path, recipe: &str, name: &str, args: &[&str]) -> String {
    let out = cluster
        .command("sbatch")
        .args(["--parsable", "--nodes=1", "--ntasks-per-node=2", "--cpus-per-task=1", "--gpus-per-node=0", "--time=10"])
        .arg(format!("--output={}/%x-%j.out", dir.display()))
        .arg("scripts/slurm_dino.sbatch")
        .args(["--set", &format!("run.name={name}")])
        .args(args)
        .envs([("RECIPE", recipe.to_owned()), ("RUN_DIR", dir.join(name).display().to_string()), ("MASTER_PORT", free_port()), ("EGOSSL", EGOSSL.to_owned()), ("EGOSSL_DIST_TIMEOUT_SEC", "60".to_owned())])
        .output()
        .unwrap();
    assert!(out.status.success(), "sbatch: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stdout).trim().to_owned()
}

/// A local SLURM cluster and a folder with the tiny dataset and the recipe above (its path).
fn on_slurm() -> Option<(common::slurm::Cluster, tempfile::TempDir, String)> {
    let cluster = common::slurm::Cluster::start()?;
    let dir = tempfile::tempdir().unwrap();
    let (manifest, _, _) = common::prepared(dir.path());
    let recipe = write_recipe(dir.path(), &manifest).display().to_string();
    Some((cluster, dir, recipe))
}

/// scripts/slurm_dino.sbatch on a real SLURM cluster (one node, 2 tasks):
/// both ranks join c10d from SLURM's environment, and the run equals one
/// process of the same global batch as `egossl launch` does.
#[test]
fn the_dino_sbatch_script_trains_two_ranks_on_slurm_like_one_process() {
    let Some((cluster, dir, recipe)) = on_slurm() else { return };
    let recipe = recipe.as_str();
    let job = submit_dino(&cluster, dir.path(), recipe, "slurm", &["--set", "run.max_steps=3"]);
    let record = cluster.wait_ended(&job, Duration::from_secs(300), dir.path()).remove(0);
    println!("job {job}: {} exit {} restarts {}", record["JobState"], record["ExitCode"], record["Restarts"]);
    assert_eq!((record["JobState"].as_str(), record["ExitCode"].as_str(), record["NumTasks"].as_str()), ("COMPLETED", "0:0", "2"), "{}", common::slurm::read_logs(dir.path()));
    let final_ckpt = checkpoint::resolve(&dir.path().join("slurm")).unwrap();
    assert_eq!(checkpoint::load(&final_ckpt).unwrap().meta.samples_seen, 3 * 4, "3 steps of 2 ranks x 2 samples");
    for (name, batch) in [("one", "4"), ("half", "2")] {
        let out = run(&["train", recipe, "--set", "run.max_steps=3", "--set", &format!("run.name={name}"), "--set", &format!("data.batch_size={batch}")], &[]);
        assert!(out.status.success(), "{name}: {}", String::from_utf8_lossy(&out.stderr));
    }
    let [two, one, half] = ["slurm", "one", "half"].map(|n| weights(&dir.path().join(n)));
    assert_same_training(&two, &one, &half);
}

/// The same job signalled as SLURM does before a time limit (SIGTERM to its
/// tasks, `scancel --signal=TERM`) mid-run: egossl saves a checkpoint, the
/// script requeues the job, SLURM starts it again, it resumes from that
/// checkpoint and ends with the weights of the same job uninterrupted.
#[test]
fn a_slurm_job_signalled_mid_run_requeues_resumes_and_ends_like_an_uninterrupted_run() {
    let Some((cluster, dir, recipe)) = on_slurm() else { return };
    let recipe = recipe.as_str();
    let schedule = ["--set", "run.epochs=10", "--set", "checkpoint.every_steps=2"];
    // The uninterrupted run is a job of the same script on the same node (the same
    // threads per rank, so the same float arithmetic); SLURM runs it first.
    let straight = submit_dino(&cluster, dir.path(), recipe, "straight", &schedule);
    let job = submit_dino(&cluster, dir.path(), recipe, "requeued", &schedule);
    let ckpt = dir.path().join("requeued/ckpt");
    let started = Instant::now();
    while !ckpt.join("latest.json").is_file() {
        assert!(started.elapsed() < Duration::from_secs(300), "no checkpoint after 5 minutes: {}", common::slurm::read_logs(dir.path()));
        std::thread::sleep(Duration::from_millis(100));
    }
    assert!(!ckpt.join("final.json").exists(), "the run ended before the signal: the test proves nothing");
    cluster.run("scancel", &["--signal=TERM", &job]);
    let record = cluster.wait_ended(&job, Duration::from_secs(300), dir.path()).remove(0);
    println!("job {job}: {} exit {} restarts {}\n{}", record["JobState"], record["ExitCode"], record["Restarts"], cluster.completions());
    let log = common::slurm::read_logs(dir.path());
    assert_eq!((record["JobState"].as_str(), record["ExitCode"].as_str(), record["Restarts"].as_str()), ("COMPLETED", "0:0", "1"), "{log}");
    assert!(log.contains("training interrupted at step") && log.contains("run not finished: requeueing job") && log.contains("resumed from"), "{log}");

    let record = cluster.wait_ended(&straight, Duration::from_secs(60), dir.path()).remove(0);
    assert_eq!((record["JobState"].as_str(), record["Restarts"].as_str()), ("COMPLETED", "0"), "{log}");
    let (requeued, straight) = (weights(&dir.path().join("requeued")), weights(&dir.path().join("straight")));
    assert_eq!(requeued.len(), straight.len());
    for (k, v) in &straight {
        assert!(v.equal(&requeued[k]), "{k} differs between the requeued and the uninterrupted run");
    }
}
