//! Small shared helpers: crash-safe file and folder writes, names that may
//! become paths, and the cosine schedule every schedule uses.

use std::io::Write;
use std::path::Path;

use anyhow::{Context, Result};

/// Writes `bytes` to `path` so that a crash leaves either the old file or
/// the new one: write a temporary sibling, fsync it, rename it over, fsync
/// the folder.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let dir = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    create_dir_all(dir)?;
    let name = path.file_name().context("path has no file name")?.to_string_lossy();
    let tmp = dir.join(format!(".{name}.{}.tmp", std::process::id()));
    let result = (|| -> Result<()> {
        let mut file = std::fs::File::create(&tmp)?;
        file.write_all(bytes)?;
        file.sync_all()?;
        std::fs::rename(&tmp, path)?;
        fsync_dir(dir)
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result.with_context(|| format!("cannot write {}", path.display()))
}

pub fn fsync_file(path: &Path) -> Result<()> {
    std::fs::File::open(path)?.sync_all()?;
    Ok(())
}

pub fn fsync_dir(dir: &Path) -> Result<()> {
    std::fs::File::open(dir)?.sync_all()?;
    Ok(())
}

/// Puts the complete folder `tmp` at `dest` so that a crash leaves either
/// folder whole: an existing `dest` is first moved to `aside` (deleted once
/// the new folder is in place), never deleted before.
pub fn replace_dir(tmp: &Path, dest: &Path, aside: &Path) -> Result<()> {
    let parent = dest.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    if dest.exists() {
        if aside.exists() {
            std::fs::remove_dir_all(aside)?;
        }
        std::fs::rename(dest, aside)?;
        fsync_dir(parent)?;
        fault_point("replace");
    }
    std::fs::rename(tmp, dest)?;
    fsync_dir(parent)?;
    if aside.exists() {
        std::fs::remove_dir_all(aside)?;
    }
    Ok(())
}

/// The file in a folder that says who writes it.
pub const LOCK_FILE: &str = ".egossl.lock";

/// One writer per folder: an advisory lock on `DIR/.egossl.lock` held for as
/// long as this value lives. The OS releases it when the process dies, so a
/// requeued job never waits on a dead predecessor; while it lives, a second
/// process fails at once with the holder's host, pid and start time.
pub struct FolderLock {
    _file: std::fs::File,
}

impl FolderLock {
    /// Locks `dir` (which must exist) for `what` ("run", "study").
    pub fn acquire(dir: &Path, what: &str) -> Result<Self> {
        let path = dir.join(LOCK_FILE);
        let mut file = std::fs::OpenOptions::new().create(true).read(true).write(true).truncate(false).open(&path).with_context(|| format!("cannot open {}", path.display()))?;
        match file.try_lock() {
            Ok(()) => {}
            Err(std::fs::TryLockError::WouldBlock) => {
                let holder = std::fs::read_to_string(&path).unwrap_or_default();
                let holder = if holder.trim().is_empty() { "a process that has not written its name yet".to_owned() } else { holder.trim().to_owned() };
                anyhow::bail!("{what} {}: another process owns it ({holder}); wait for it to end or stop it — a second writer would interleave its checkpoints and log", dir.display());
            }
            Err(std::fs::TryLockError::Error(e)) => return Err(e).with_context(|| format!("cannot lock {}", path.display())),
        }
        let host = std::fs::read_to_string("/proc/sys/kernel/hostname").map(|h| h.trim().to_owned()).unwrap_or_else(|_| "unknown host".into());
        let holder = format!("host {host}, pid {}, since {}", std::process::id(), chrono::Utc::now().format("%Y-%m-%d %H:%M:%S UTC"));
        file.set_len(0)?;
        file.write_all(holder.as_bytes())?;
        file.sync_all()?;
        Ok(Self { _file: file })
    }
}

/// The value of `name` (e.g. `flags`, `cpu MHz`, `vendor_id`) for the first
/// processor in Linux's /proc/cpuinfo; None where it cannot be read.
pub fn cpuinfo_field(name: &str) -> Option<String> {
    let info = std::fs::read_to_string("/proc/cpuinfo").ok()?;
    info.lines().filter_map(|l| l.split_once(':')).find(|(key, _)| key.trim() == name).map(|(_, value)| value.trim().to_owned())
}

/// Whether /proc/cpuinfo lists `flag` among the CPU's flags (false where it cannot be read); the file is read once per process.
pub fn cpu_has_flag(flag: &str) -> bool {
    static FLAGS: std::sync::OnceLock<Vec<String>> = std::sync::OnceLock::new();
    let flags = FLAGS.get_or_init(|| cpuinfo_field("flags").map(|f| f.split_whitespace().map(str::to_owned).collect()).unwrap_or_default());
    flags.iter().any(|f| f == flag)
}

/// Crash-test hook: `EGOSSL_FAULT=<point>` aborts the process at that point
/// (as SIGKILL would); a point named `*-panic` panics there instead.
pub fn fault_point(point: &str) {
    if std::env::var("EGOSSL_FAULT").is_ok_and(|v| v == point) {
        if point.ends_with("-panic") {
            panic!("EGOSSL_FAULT={point}: panicking");
        }
        eprintln!("EGOSSL_FAULT={point}: aborting");
        std::process::abort();
    }
}

/// Makes a panic on any thread end the command: after the panic's own
/// message, a thread other than the main one exits the process (code 101,
/// as a main-thread panic does), so that no thread waits forever for work
/// a dead one was doing. Locks are the kernel's and go with the process;
/// temporary folders are cleaned by the next writer, as after a kill.
pub fn end_on_thread_panic() {
    let report = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        report(info);
        if std::thread::current().name() != Some("main") {
            eprintln!("egossl: a worker thread panicked (above); ending the command");
            std::process::exit(101);
        }
    }));
}

/// A name that may become one path component: `[A-Za-z0-9_.-]+`, not `.` or `..`.
pub fn is_safe_name(name: &str) -> bool {
    !name.is_empty() && name != "." && name != ".." && name.chars().all(|c| c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '.'))
}

/// The one cosine schedule (learning rate, weight decay, DINO's teacher
/// momentum): `start` at t = 0, `end` at t = len - 1 (the last step) and
/// after; `end` when len <= 1. DINO's and MAE's reference code divide by len
/// instead, so their values stop one step short of `end`.
pub fn cosine(start: f64, end: f64, t: u64, len: u64) -> f64 {
    if len <= 1 {
        return end;
    }
    let x = t.min(len - 1) as f64 / (len - 1) as f64;
    end + (start - end) * 0.5 * (1.0 + (std::f64::consts::PI * x).cos())
}

/// The bootstrap's Python (its venv holds torch, timm, torchvision): `$EGOSSL_PYTHON` or `.deps/venv/bin/python`.
pub fn venv_python() -> std::path::PathBuf {
    std::env::var_os("EGOSSL_PYTHON").map(Into::into).unwrap_or_else(|| Path::new(".deps/venv/bin/python").to_owned())
}

/// Makes glibc keep freed memory for reuse instead of returning it to the
/// kernel: no allocation is served by its own mmap, and the heap is never
/// trimmed. A training step allocates and frees the same large activations
/// every step; with glibc's defaults each one is a fresh mmap whose pages
/// the kernel faults in and zeroes again (measured: 4.3 s of system time in
/// 4 ViT-S/16 DINO steps, 9% of the step; docs/PERFORMANCE.md). The cost is
/// that the process's resident memory stays at its peak.
pub fn keep_freed_memory() {
    // SAFETY: mallopt only changes allocator parameters; it is called before other threads start.
    unsafe {
        libc::mallopt(libc::M_MMAP_MAX, 0);
        libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
    }
}

/// The process's peak resident set (VmHWM), MiB.
pub fn peak_rss_mib() -> f64 {
    status_mib("VmHWM:")
}

/// The process's resident set now (VmRSS), MiB.
pub fn rss_mib() -> f64 {
    status_mib("VmRSS:")
}

fn status_mib(field: &str) -> f64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    status.lines().find_map(|l| l.strip_prefix(field)).and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<f64>().ok()).map_or(f64::NAN, |kb| kb / 1024.0)
}

/// Where a result came from: the commit of the checkout this binary was
/// built from (`-dirty` when tracked files differ from it; `unknown` without
/// git) and the exact command line.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Provenance {
    pub commit: String,
    pub command: String,
}

impl Provenance {
    pub fn of_this_process() -> Self {
        let repo = env!("CARGO_MANIFEST_DIR");
        let git = |args: &[&str]| std::process::Command::new("git").arg("-C").arg(repo).args(args).output().ok().filter(|o| o.status.success()).map(|o| String::from_utf8_lossy(&o.stdout).trim().to_owned());
        let commit = match (git(&["rev-parse", "--short=12", "HEAD"]), git(&["status", "--porcelain", "--untracked-files=no"])) {
            (Some(head), Some(status)) if !status.is_empty() => format!("{head}-dirty"),
            (Some(head), _) => head,
            _ => "unknown".into(),
        };
        let quote = |a: String| if a.chars().all(|c| c.is_ascii_alphanumeric() || "-_./=:@,".contains(c)) { a } else { format!("'{}'", a.replace('\'', "'\\''")) };
        let command = std::env::args_os().map(|a| quote(a.to_string_lossy().into_owned())).collect::<Vec<_>>().join(" ");
        Self { commit, command }
    }
}

/// That `dir` can be the folder a command writes: it is a folder, or it does
/// not exist and its nearest existing ancestor is one. Checked before any
/// work, so that a file in the way is named at once, not after the work.
pub fn check_output_dir(dir: &Path) -> Result<()> {
    for at in dir.ancestors().filter(|a| !a.as_os_str().is_empty()) {
        match std::fs::metadata(at) {
            Ok(m) if m.is_dir() => return Ok(()),
            Ok(_) if at == dir => anyhow::bail!("{}: is a file, not a folder (give a folder for the output)", dir.display()),
            Ok(_) => anyhow::bail!("{}: cannot be a folder: {} is a file", dir.display(), at.display()),
            Err(e) if matches!(e.kind(), std::io::ErrorKind::NotFound | std::io::ErrorKind::NotADirectory) => continue,
            Err(e) => return Err(e).with_context(|| format!("cannot read {}", at.display())),
        }
    }
    Ok(())
}

/// `std::fs::create_dir_all` whose error names the folder, and the file in its way.
pub fn create_dir_all(dir: impl AsRef<Path>) -> Result<()> {
    let dir = dir.as_ref();
    check_output_dir(dir)?;
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create the folder {}", dir.display()))
}

/// Refuses an output path that is, or lies inside, one of a command's inputs
/// (a file or a folder), compared after resolving links: writing it would
/// destroy what the command reads (`embed ENC --out ENC/model.safetensors`).
pub fn refuse_output_among_inputs(out: &Path, inputs: &[&Path]) -> Result<()> {
    let resolved = |p: &Path| -> std::path::PathBuf {
        // An output that does not exist yet resolves through its nearest existing ancestor.
        let mut missing = Vec::new();
        let mut at = p.to_path_buf();
        loop {
            if let Ok(real) = at.canonicalize() {
                return missing.iter().rev().fold(real, |acc, name: &std::ffi::OsString| acc.join(name));
            }
            match (at.file_name().map(|n| n.to_owned()), at.parent()) {
                (Some(name), Some(parent)) => {
                    missing.push(name);
                    at = if parent.as_os_str().is_empty() { Path::new(".").to_path_buf() } else { parent.to_path_buf() };
                }
                _ => return p.to_path_buf(),
            }
        }
    };
    let target = resolved(out);
    for input in inputs {
        let input_path = resolved(input);
        if target == input_path || target.starts_with(&input_path) {
            anyhow::bail!("{}: the output would overwrite this command's input {} (write it elsewhere)", out.display(), input.display());
        }
    }
    Ok(())
}

/// A numeric environment variable egossl reads: its range and what it gives.
pub struct EnvNumber {
    pub name: &'static str,
    pub min: f64,
    pub max: f64,
    pub whole: bool,
    pub what: &'static str,
}

/// Every numeric environment variable egossl reads, in one table: each use
/// reads it through `env_number`, and `check_environment` refuses a bad value
/// at start-up, before any work, instead of falling back silently.
pub const ENV_NUMBERS: [EnvNumber; 5] = [
    EnvNumber { name: "EGOSSL_LEASE_SECS", min: 1e-3, max: 1e7, whole: false, what: "a claim's lease in seconds" },
    EnvNumber { name: "EGOSSL_DIST_TIMEOUT_SEC", min: 1.0, max: 86_400.0, whole: true, what: "the collectives' timeout in whole seconds" },
    EnvNumber { name: "EGOSSL_PROGRESS_SECS", min: 1e-3, max: 1e7, whole: false, what: "seconds between progress lines" },
    EnvNumber { name: "EGOSSL_ROLLOUT_WORKERS", min: 1.0, max: 4096.0, whole: true, what: "rollout worker threads" },
    EnvNumber { name: "SLURM_CPUS_PER_TASK", min: 1.0, max: 1e6, whole: true, what: "the CPUs SLURM gives a task" },
];

/// `value` of the variable `name` (an `ENV_NUMBERS` entry) read by `lookup`: None when unset, an error naming the variable when it is not a number in its range.
pub fn env_number_from(name: &str, lookup: impl Fn(&str) -> Option<String>) -> Result<Option<f64>> {
    let spec = ENV_NUMBERS.iter().find(|e| e.name == name).unwrap_or_else(|| panic!("{name} is not in util::ENV_NUMBERS"));
    let Some(raw) = lookup(name) else { return Ok(None) };
    match raw.trim().parse::<f64>() {
        Ok(v) if v >= spec.min && v <= spec.max && (!spec.whole || v.fract() == 0.0) => Ok(Some(v)),
        _ => {
            let kind = if spec.whole { "a whole number" } else { "a number" };
            anyhow::bail!("{name}=`{raw}`: give {} as {kind} from {} to {}", spec.what, spec.min, spec.max)
        }
    }
}

/// `env_number_from` on the process environment (a variable set to something other than UTF-8 is an error too).
pub fn env_number(name: &str) -> Result<Option<f64>> {
    if let Some(raw) = std::env::var_os(name) {
        anyhow::ensure!(raw.to_str().is_some(), "{name}: its value is not UTF-8 text");
    }
    env_number_from(name, |k| std::env::var(k).ok())
}

/// Every `ENV_NUMBERS` variable that is set, checked (at start-up).
pub fn check_environment() -> Result<()> {
    ENV_NUMBERS.iter().try_for_each(|e| env_number(e.name).map(|_| ()))
}

/// A configuration field that does not fit (a recipe's, a model's, an
/// objective's, a protocol's, a study encoder's): which field, and why.
/// Callers branch on `field` to point at the line that set it.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[error("field `{field}`: {message}")]
pub struct FieldError {
    pub field: String,
    pub message: String,
}

impl FieldError {
    pub fn new(field: &str, message: impl std::fmt::Display) -> Self {
        Self { field: field.to_owned(), message: message.to_string() }
    }
}

#[cfg(test)]
mod tests {
    use super::cosine;

    #[test]
    fn cosine_starts_at_start_and_ends_at_end_on_the_last_step() {
        // len 5: x = t / 4; 0.5 (1 + cos(pi / 4)) = 0.853553390593...
        let values: Vec<f64> = (0..6).map(|t| cosine(1.0, 0.0, t, 5)).collect();
        let hand = [1.0, 0.853_553_390_593_273_8, 0.5, 0.146_446_609_406_726_2, 0.0, 0.0];
        values.iter().zip(hand).for_each(|(v, h)| assert!((v - h).abs() < 1e-12, "{values:?}"));
        assert_eq!(cosine(3.0, 7.0, 0, 1), 7.0);
    }

    #[test]
    fn cpuinfo_fields_are_matched_by_their_whole_key() {
        // Every Linux x86 cpuinfo starts "processor\t: 0"; `cpu` alone is no key, a prefix of many.
        assert_eq!(super::cpuinfo_field("processor").as_deref(), Some("0"));
        assert_eq!(super::cpuinfo_field("cpu"), None);
        let flags = std::fs::read_to_string("/proc/cpuinfo").unwrap().lines().find(|l| l.starts_with("flags")).unwrap().to_owned();
        let first = flags.split_once(':').unwrap().1.split_whitespace().next().unwrap().to_owned();
        assert!(super::cpu_has_flag(&first), "{first}");
        assert!(!super::cpu_has_flag("no_such_flag"));
    }
}
