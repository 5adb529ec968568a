//! A real one-node SLURM cluster on loopback (`scripts/slurm_local.sh`) for
//! the tests that submit egossl's sbatch scripts. Where SLURM cannot start,
//! a test fails, unless `EGOSSL_SKIP_SLURM=1` is set on purpose: then it
//! prints why and passes without running.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::{Mutex, MutexGuard};
use std::time::{Duration, Instant};

/// One cluster at a time per test binary: they share their ports.
static ONE_AT_A_TIME: Mutex<()> = Mutex::new(());

pub struct Cluster {
    dir: tempfile::TempDir,
    conf: PathBuf,
    /// Requeued jobs (id:restarts) held by SLURM, and when the tests first saw each.
    held: Mutex<std::collections::HashMap<String, Instant>>,
    _turn: MutexGuard<'static, ()>,
}

impl Cluster {
    /// A started cluster, or `None` where SLURM cannot start and `EGOSSL_SKIP_SLURM=1`.
    pub fn start() -> Option<Cluster> {
        let turn = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
        let dir = tempfile::tempdir().unwrap();
        let out = Command::new("bash").arg("scripts/slurm_local.sh").arg("start").arg(dir.path()).output().unwrap();
        if !out.status.success() {
            let why = format!("SLURM did not start (scripts/slurm_local.sh): {}", String::from_utf8_lossy(&out.stderr));
            if std::env::var("EGOSSL_SKIP_SLURM").as_deref() == Ok("1") {
                println!("skipped, EGOSSL_SKIP_SLURM=1: {why}");
                return None;
            }
            panic!("{why}\n(set EGOSSL_SKIP_SLURM=1 to skip the SLURM tests on a machine without it)");
        }
        let conf = dir.path().join("slurm.conf");
        Some(Cluster { dir, conf, held: Mutex::default(), _turn: turn })
    }

    /// A SLURM client command (`sbatch`, `scontrol`, ...) talking to this cluster.
    pub fn command(&self, program: &str) -> Command {
        let mut cmd = Command::new(program);
        cmd.env("SLURM_CONF", &self.conf);
        cmd
    }

    /// Runs a client command; its stdout, or a panic with its stderr.
    pub fn run(&self, program: &str, args: &[&str]) -> String {
        let out = self.command(program).args(args).output().unwrap();
        assert!(out.status.success(), "{program} {}: {}", args.join(" "), String::from_utf8_lossy(&out.stderr));
        String::from_utf8_lossy(&out.stdout).into_owned()
    }

    /// `scontrol show job -o ID`: each job record (one per array task) as its fields.
    pub fn jobs(&self, id: &str) -> Vec<BTreeMap<String, String>> {
        let out = self.command("scontrol").args(["show", "job", "-o", id]).output().unwrap();
        String::from_utf8_lossy(&out.stdout)
            .lines()
            .map(|line| line.split_whitespace().filter_map(|f| f.split_once('=')).map(|(k, v)| (k.to_owned(), v.to_owned())).collect())
            .collect()
    }

    /// The one record of job `id`.
    pub fn job(&self, id: &str) -> BTreeMap<String, String> {
        self.jobs(id).into_iter().next().unwrap_or_else(|| panic!("no job {id}"))
    }

    /// SLURM holds a requeued job for two minutes (reason `BeginTime`); the
    /// tests let such a job of `id` start 5 s after they first see it held.
    /// At once is too soon: slurmd still knows the killed instance's id and
    /// refuses the launch ("Job N already killed"), and the job fails.
    pub fn release_requeued(&self, id: &str) {
        let mut held = self.held.lock().unwrap();
        for job in self.jobs(id) {
            if job.get("JobState").map(String::as_str) != Some("PENDING") || job.get("Reason").map(String::as_str) != Some("BeginTime") {
                continue;
            }
            let since = *held.entry(format!("{}:{}", job["JobId"], job["Restarts"])).or_insert_with(Instant::now);
            if since.elapsed() >= Duration::from_secs(5) {
                let _ = self.command("scontrol").args(["update", &format!("JobId={}", job["JobId"]), "StartTime=now"]).output();
            }
        }
    }

    /// Waits until every record of job `id` has ended, releasing requeued ones; the records.
    pub fn wait_ended(&self, id: &str, limit: Duration, log: &Path) -> Vec<BTreeMap<String, String>> {
        let started = Instant::now();
        loop {
            self.release_requeued(id);
            let jobs = self.jobs(id);
            let ended = |j: &BTreeMap<String, String>| matches!(j.get("JobState").map(String::as_str), Some("COMPLETED" | "FAILED" | "CANCELLED" | "TIMEOUT" | "NODE_FAIL" | "OUT_OF_MEMORY"));
            if !jobs.is_empty() && jobs.iter().all(ended) {
                return jobs;
            }
            assert!(started.elapsed() < limit, "job {id} still running after {limit:?}: {jobs:?}\n{}", read_logs(log));
            std::thread::sleep(Duration::from_millis(250));
        }
    }

    /// The job-completion log (`jobcomp/filetxt`): one line per job end, requeues included.
    pub fn completions(&self) -> String {
        std::fs::read_to_string(self.dir.path().join("log/jobcomp.txt")).unwrap_or_default()
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        let _ = Command::new("bash").arg("scripts/slurm_local.sh").arg("stop").arg(self.dir.path()).status();
    }
}

/// Every `*.out` job log in `dir`, for failure messages.
pub fn read_logs(dir: &Path) -> String {
    let mut logs: Vec<_> = std::fs::read_dir(dir).map(|d| d.flatten().map(|e| e.path()).filter(|p| p.extension().is_some_and(|e| e == "out")).collect()).unwrap_or_default();
    logs.sort();
    logs.iter().map(|p| format!("== {}\n{}", p.display(), std::fs::read_to_string(p).unwrap_or_default())).collect::<Vec<_>>().join("\n")
}
