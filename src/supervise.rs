//! A native crash costs one piece of work, not the run. `egossl eval`,
//! `study` and `demo` run as a child of themselves: the parent only waits.
//! Before the child starts a piece that may crash inside a native library
//! (an eval cell: MuJoCo, Mesa's renderer, libtorch), it names the piece in a
//! note file (`Note`); when the child then dies of SIGSEGV, SIGBUS, SIGABRT,
//! SIGILL or SIGFPE, the parent adds the crash to the piece's record
//! (`PIECE.crashes.json`, beside the piece, so every worker sharing the folder
//! sees it), says so in one log line and starts the child again. The rerun
//! reuses everything finished (cells are saved one by one, claims of a dead
//! process on this host are taken over at once) and retries the piece; a
//! piece that crashed `MAX_ATTEMPTS` times is the caller's to give up on
//! (`crashes`). A crash outside any noted piece is retried once. Any other
//! end of the child (an exit code, SIGINT, SIGTERM, SIGKILL) is the run's.

use std::path::{Path, PathBuf};
use std::process::{Command, ExitStatus};

use anyhow::{Context, Result};

/// Set in the child: the note file's path.
pub const NOTE_ENV: &str = "EGOSSL_CRASH_NOTE";
/// Set to 1 to run without the supervising parent (a debugger, a profiler).
pub const OFF_ENV: &str = "EGOSSL_NO_SUPERVISOR";
/// Attempts a piece gets: the first and one retry.
pub const MAX_ATTEMPTS: usize = 2;
/// Crashes outside a noted piece that are retried.
const UNNOTED_RETRIES: usize = 1;
/// Planted-crash hook for tests: `EGOSSL_FAULT_SEGV=PIECE` raises SIGSEGV at
/// the start of piece PIECE (a cell's name) on every attempt, `PIECE@N` on
/// attempt N only; several, separated by commas.
pub const FAULT_ENV: &str = "EGOSSL_FAULT_SEGV";

/// The signals that mean a native crash (retried), not a stop asked for.
const CRASH_SIGNALS: [i32; 5] = [libc::SIGSEGV, libc::SIGBUS, libc::SIGABRT, libc::SIGILL, libc::SIGFPE];

/// What the child names before a piece: where its record lives and the key it runs under.
#[derive(serde::Serialize, serde::Deserialize)]
struct Noted {
    piece: PathBuf,
    key: String,
}

/// One crash of a piece.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct Crash {
    pub signal: String,
    pub host: String,
    pub pid: u32,
    pub at: String,
}

/// A piece's crashes under one key (a changed key starts the count again).
#[derive(Debug, Default, serde::Serialize, serde::Deserialize)]
pub struct Record {
    pub key: String,
    pub crashes: Vec<Crash>,
}

fn record_path(piece: &Path) -> PathBuf {
    let mut name = piece.file_name().unwrap_or_default().to_os_string();
    name.push(".crashes.json");
    piece.with_file_name(name)
}

/// The crashes of `piece` under `key` so far.
pub fn crashes(piece: &Path, key: &str) -> Vec<Crash> {
    std::fs::read_to_string(record_path(piece))
        .ok()
        .and_then(|t| serde_json::from_str::<Record>(&t).ok())
        .filter(|r| r.key == key)
        .map(|r| r.crashes)
        .unwrap_or_default()
}

/// The child's note that it is in `piece` (under `key`); cleared when dropped.
/// Outside a supervised child it does nothing.
pub struct Note {
    file: Option<PathBuf>,
}

impl Note {
    pub fn new(piece: &Path, key: &str) -> Result<Self> {
        let Some(file) = std::env::var_os(NOTE_ENV).map(PathBuf::from) else { return Ok(Self { file: None }) };
        let noted = Noted { piece: piece.to_owned(), key: key.to_owned() };
        crate::util::write_atomic(&file, &serde_json::to_vec(&noted)?)?;
        Ok(Self { file: Some(file) })
    }
}

impl Drop for Note {
    fn drop(&mut self) {
        if let Some(file) = &self.file {
            let _ = std::fs::remove_file(file);
        }
    }
}

/// The planted crash of `EGOSSL_FAULT_SEGV` for `piece`'s attempt `attempt` (1-based).
pub fn fault(piece: &str, attempt: usize) {
    let Ok(wanted) = std::env::var(FAULT_ENV) else { return };
    let this_attempt = format!("{piece}@{attempt}");
    if wanted.split(',').any(|w| w == piece || w == this_attempt) {
        eprintln!("{FAULT_ENV}={wanted}: raising SIGSEGV in {piece} (attempt {attempt})");
        // SAFETY: raising a signal in this process; its default action ends it.
        unsafe {
            libc::signal(libc::SIGSEGV, libc::SIG_DFL);
            libc::raise(libc::SIGSEGV);
        }
    }
}

/// True in the process that does the work (a supervised child, or a run with the supervisor off).
pub fn is_worker() -> bool {
    std::env::var_os(NOTE_ENV).is_some() || std::env::var_os(OFF_ENV).is_some_and(|v| v == "1")
}

fn signal_name(signal: i32) -> String {
    match signal {
        libc::SIGSEGV => "SIGSEGV".into(),
        libc::SIGBUS => "SIGBUS".into(),
        libc::SIGABRT => "SIGABRT".into(),
        libc::SIGILL => "SIGILL".into(),
        libc::SIGFPE => "SIGFPE".into(),
        libc::SIGKILL => "SIGKILL".into(),
        libc::SIGTERM => "SIGTERM".into(),
        libc::SIGINT => "SIGINT".into(),
        s => format!("signal {s}"),
    }
}

/// Adds a crash to the noted piece's record; returns the piece and its crash count.
fn record_crash(noted: &Noted, signal: i32, pid: u32) -> Result<usize> {
    let mut crashes = crashes(&noted.piece, &noted.key);
    crashes.push(Crash { signal: signal_name(signal), host: crate::claim::host(), pid, at: chrono::Local::now().to_rfc3339() });
    let record = Record { key: noted.key.clone(), crashes };
    crate::util::write_atomic(&record_path(&noted.piece), serde_json::to_string_pretty(&record)?.as_bytes())?;
    Ok(record.crashes.len())
}

/// Runs this process's own command line as a child until it ends other than
/// by a crash that can be retried; returns the exit code to end with.
pub fn run() -> Result<i32> {
    let exe = std::env::current_exe().context("the supervisor cannot find its own binary")?;
    let note = std::env::temp_dir().join(format!("egossl-crash-note-{}", std::process::id()));
    let child_pid = std::sync::Arc::new(std::sync::atomic::AtomicI32::new(0));
    // Ctrl-C reaches the child too (same process group); a SIGTERM to the parent alone is passed on.
    let forward = child_pid.clone();
    let _ = ctrlc::set_handler(move || {
        let pid = forward.load(std::sync::atomic::Ordering::SeqCst);
        if pid > 0 {
            // SAFETY: signalling our own child.
            unsafe { libc::kill(pid, libc::SIGTERM) };
        }
    });
    let mut unnoted = 0;
    loop {
        let _ = std::fs::remove_file(&note);
        let mut command = Command::new(&exe);
        command.args(std::env::args_os().skip(1)).env(NOTE_ENV, &note);
        // SAFETY: prctl is async-signal-safe; a killed supervisor takes its worker with it.
        unsafe {
            use std::os::unix::process::CommandExt;
            command.pre_exec(|| {
                libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL);
                Ok(())
            });
        }
        let mut child = command.spawn().context("cannot start the worker process")?;
        child_pid.store(child.id() as i32, std::sync::atomic::Ordering::SeqCst);
        let status: ExitStatus = child.wait()?;
        child_pid.store(0, std::sync::atomic::Ordering::SeqCst);
        use std::os::unix::process::ExitStatusExt;
        let Some(signal) = status.signal() else { return Ok(status.code().unwrap_or(1)) };
        let noted = std::fs::read(&note).ok().and_then(|b| serde_json::from_slice::<Noted>(&b).ok());
        let _ = std::fs::remove_file(&note);
        if !CRASH_SIGNALS.contains(&signal) {
            eprintln!("[supervisor] the worker (pid {}) ended by {}", child.id(), signal_name(signal));
            return Ok(128 + signal);
        }
        match noted {
            Some(noted) => {
                let n = record_crash(&noted, signal, child.id())?;
                let piece = noted.piece.display();
                if n > MAX_ATTEMPTS {
                    eprintln!("[supervisor] the worker (pid {}) died of {} in {piece} after it had crashed {MAX_ATTEMPTS} times already: giving up", child.id(), signal_name(signal));
                    return Ok(128 + signal);
                }
                let next = if n < MAX_ATTEMPTS { format!("retrying it (attempt {} of {MAX_ATTEMPTS})", n + 1) } else { format!("it has crashed {n} times and is left out as failed") };
                eprintln!("[supervisor] the worker (pid {}) died of {} in {piece}; restarting the worker, {next}", child.id(), signal_name(signal));
            }
            None if unnoted < UNNOTED_RETRIES => {
                unnoted += 1;
                eprintln!("[supervisor] the worker (pid {}) died of {} outside any eval cell; restarting it once", child.id(), signal_name(signal));
            }
            None => {
                eprintln!("[supervisor] the worker (pid {}) died of {} outside any eval cell again: giving up", child.id(), signal_name(signal));
                return Ok(128 + signal);
            }
        }
    }
}
