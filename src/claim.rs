//! Claims on shared work: how several processes (on one machine or many,
//! over a shared file system) divide a job's pieces among themselves without
//! a coordinator. A piece `BASE` is claimed by creating `BASE.claim.G`
//! exclusively (`O_EXCL`, atomic on local file systems and NFSv3+), the
//! highest existing generation `G` being the current claim. The file names
//! its holder (host, pid, start) and a heartbeat time its holder rewrites
//! every quarter lease while it works.
//!
//! A claim is *stale*, and may be taken over by creating generation `G + 1`
//! (again exclusively: of two workers that see it stale, one wins), when its
//! heartbeat is older than the lease, or at once when its holder ran on this
//! host and that process is gone. A claim file that cannot be read (being
//! written, or damaged) is judged by its modification time: stale only after
//! the lease, and never deleted by anyone but its holder. The holder removes
//! its generation and the older ones when it releases the claim (dropping
//! the `Claim`), after it has written its result; whoever takes a claim
//! checks again that the piece is still to do, so a piece finished between
//! the check and the claim is not redone. Clocks of the hosts must agree to
//! well within the lease.

use std::path::{Path, PathBuf};
use std::sync::mpsc;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use anyhow::{Context, Result};

/// Generations probed before a claim is declared broken (each takeover adds one).
const MAX_GENERATIONS: u32 = 10_000;

/// Who holds a claim, as its file says.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Holder {
    pub host: String,
    pub pid: u32,
    /// Unix seconds when the claim was taken.
    pub started: u64,
    /// Unix seconds of the holder's last heartbeat.
    pub heartbeat: u64,
    /// What the holder works on (a study's grid id): workers on other work are told apart by it.
    pub tag: String,
}

/// The current claim on a piece, as another process sees it.
#[derive(Clone, Debug)]
pub struct Seen {
    /// None: the file could not be read or parsed.
    pub holder: Option<Holder>,
    /// Time since its heartbeat (or, unreadable, since the file was last written).
    pub age: Duration,
    pub stale: bool,
    /// The claim file's generation.
    pub generation: u32,
}

/// The outcome of `Claims::try_claim`.
pub enum Attempt {
    Held(Claim),
    /// Another live process holds it.
    Busy(Seen),
}

/// How this process claims: the lease after which a silent holder is presumed dead, and its tag.
#[derive(Clone, Debug)]
pub struct Claims {
    pub lease: Duration,
    pub tag: String,
}

/// A held claim: its heartbeat runs on a thread until it is dropped, which releases it.
#[derive(Debug)]
pub struct Claim {
    base: PathBuf,
    generation: u32,
    stop: Option<mpsc::Sender<()>>,
    heartbeat: Option<std::thread::JoinHandle<()>>,
}

fn now_unix() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0)
}

/// This machine's host name.
pub fn host() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname").map(|h| h.trim().to_owned()).unwrap_or_else(|_| "unknown-host".into())
}

fn claim_file(base: &Path, generation: u32) -> PathBuf {
    let mut name = base.file_name().unwrap_or_default().to_os_string();
    name.push(format!(".claim.{generation}"));
    base.with_file_name(name)
}

/// Whether `holder` ran on this host and that process no longer runs (gone, or a zombie nobody reaped).
fn holder_is_gone(holder: &Holder) -> bool {
    if holder.host != host() || holder.pid == std::process::id() {
        return false;
    }
    let Ok(stat) = std::fs::read_to_string(Path::new("/proc").join(holder.pid.to_string()).join("stat")) else { return true };
    // The state follows the command name, which is in parentheses and may hold spaces.
    let state = stat.rsplit_once(')').and_then(|(_, rest)| rest.split_whitespace().next());
    matches!(state, Some("Z" | "X"))
}

/// The current claim on `base` (its highest generation) as `lease` judges it; None when unclaimed.
pub fn current(base: &Path, lease: Duration) -> Result<Option<Seen>> {
    let Some(generation) = (0..MAX_GENERATIONS).take_while(|&g| claim_file(base, g).exists()).last() else {
        return Ok(None);
    };
    let path = claim_file(base, generation);
    let holder = std::fs::read_to_string(&path).ok().and_then(|t| serde_json::from_str::<Holder>(&t).ok());
    let age = match &holder {
        Some(h) => Duration::from_secs(now_unix().saturating_sub(h.heartbeat)),
        None => match std::fs::metadata(&path).and_then(|m| m.modified()) {
            Ok(written) => written.elapsed().unwrap_or_default(),
            // Removed since it was seen: released; the caller looks again.
            Err(_) => Duration::ZERO,
        },
    };
    let stale = age > lease || holder.as_ref().is_some_and(holder_is_gone);
    Ok(Some(Seen { holder, age, stale, generation }))
}

impl Claims {
    pub fn new(lease: Duration, tag: impl Into<String>) -> Self {
        Self { lease, tag: tag.into() }
    }

    /// How often a holder beats: a quarter lease, within 0.25..30 s.
    pub fn interval(&self) -> Duration {
        (self.lease / 4).clamp(Duration::from_millis(250), Duration::from_secs(30))
    }

    /// How often a waiting worker looks again: the heartbeat interval, at most 5 s.
    pub fn poll(&self) -> Duration {
        self.interval().min(Duration::from_secs(5))
    }

    fn holder(&self) -> Holder {
        let now = now_unix();
        Holder { host: host(), pid: std::process::id(), started: now, heartbeat: now, tag: self.tag.clone() }
    }

    /// Claims `base` when nobody holds it or its claim is stale; otherwise says who holds it.
    pub fn try_claim(&self, base: &Path) -> Result<Attempt> {
        let seen = current(base, self.lease)?;
        let generation = match &seen {
            None => 0,
            Some(s) if s.stale => s.generation + 1,
            Some(s) => return Ok(Attempt::Busy(s.clone())),
        };
        if let Some(dir) = base.parent() {
            crate::util::create_dir_all(dir)?;
        }
        let path = claim_file(base, generation);
        let holder = self.holder();
        match std::fs::OpenOptions::new().write(true).create_new(true).open(&path) {
            Ok(mut file) => {
                use std::io::Write;
                if let Err(e) = file.write_all(serde_json::to_string(&holder)?.as_bytes()).and_then(|_| file.sync_all()) {
                    // An empty claim would hold the piece for a whole lease: it is ours, so it goes.
                    let _ = std::fs::remove_file(&path);
                    return Err(e).with_context(|| format!("cannot write {}", path.display()));
                }
            }
            // Another worker took it (or took it over) first.
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {
                let seen = current(base, self.lease)?.unwrap_or(Seen { holder: None, age: Duration::ZERO, stale: false, generation });
                return Ok(Attempt::Busy(Seen { stale: false, ..seen }));
            }
            Err(e) => return Err(e).with_context(|| format!("cannot create the claim {}", path.display())),
        }
        if let Some(old) = seen {
            println!("[claim] took over {} ({})", base.display(), if old.holder.as_ref().is_some_and(holder_is_gone) { format!("{}: that process is gone", describe(&old)) } else { format!("{}: past the {} s lease", describe(&old), self.lease.as_secs()) });
        }
        Ok(Attempt::Held(Claim::start(base, generation, holder, self.interval())))
    }

    /// Claims `base`, waiting while another live process holds it; `what` names it in the waiting line.
    pub fn wait(&self, base: &Path, what: &str) -> Result<Claim> {
        let mut said = false;
        loop {
            match self.try_claim(base)? {
                Attempt::Held(claim) => return Ok(claim),
                Attempt::Busy(seen) => {
                    if !said {
                        println!("[claim] waiting for {what}: {}", describe(&seen));
                        said = true;
                    }
                    std::thread::sleep(self.poll());
                }
            }
        }
    }
}

/// "host h, pid p, 12 s since its heartbeat" (or that the file is unreadable).
pub fn describe(seen: &Seen) -> String {
    match &seen.holder {
        Some(h) => format!("held by host {}, pid {} for {} s, heartbeat {} s ago", h.host, h.pid, now_unix().saturating_sub(h.started), seen.age.as_secs()),
        None => format!("an unreadable claim file written {} s ago", seen.age.as_secs()),
    }
}

impl Claim {
    fn start(base: &Path, generation: u32, holder: Holder, interval: Duration) -> Self {
        let (stop, stopped) = mpsc::channel::<()>();
        let path = claim_file(base, generation);
        let heartbeat = std::thread::spawn(move || {
            let mut holder = holder;
            while let Err(mpsc::RecvTimeoutError::Timeout) = stopped.recv_timeout(interval) {
                // Released by a worker that took it over and finished: nothing to keep alive.
                if !path.exists() {
                    return;
                }
                holder.heartbeat = now_unix();
                if let Ok(text) = serde_json::to_string(&holder) {
                    let _ = crate::util::write_atomic(&path, text.as_bytes());
                }
            }
        });
        Self { base: base.to_owned(), generation, stop: Some(stop), heartbeat: Some(heartbeat) }
    }
}

impl Drop for Claim {
    fn drop(&mut self) {
        drop(self.stop.take());
        if let Some(thread) = self.heartbeat.take() {
            let _ = thread.join();
        }
        for g in (0..=self.generation).rev() {
            let path = claim_file(&self.base, g);
            let unreadable = g < self.generation && std::fs::read_to_string(&path).ok().and_then(|t| serde_json::from_str::<Holder>(&t).ok()).is_none();
            if std::fs::remove_file(&path).is_ok() && unreadable {
                println!("[claim] removed {}, an unreadable claim this process took over after its lease", path.display());
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write_claim(base: &Path, generation: u32, holder: &Holder) {
        std::fs::write(claim_file(base, generation), serde_json::to_string(holder).unwrap()).unwrap();
    }

    fn other_host(heartbeat_age: u64) -> Holder {
        let now = now_unix();
        Holder { host: "elsewhere".into(), pid: 1, started: now - heartbeat_age, heartbeat: now - heartbeat_age, tag: "t".into() }
    }

    #[test]
    fn one_claim_at_a_time_and_released_on_drop() {
        let dir = tempfile::tempdir().unwrap();
        let base = dir.path().join("cell");
        let claims = Claims::new(Duration::from_secs(60), "t");
        let Attempt::Held(held) = claims.try_claim(&base).unwrap() else { panic!("an unclaimed piece is claimable") };
        assert!(claim_file(&base, 0).is_file());
        let Attempt::Busy(seen) = claims.try_claim(&base).unwrap() else { panic!("a live claim is exclusive") };
        assert_eq!(seen.holder.unwrap().pid, std::process::id());
        drop(held);
        assert!(!claim_file(&base, 0).exists(), "released");
        assert!(matches!(claims.try_claim(&base).unwrap(), Attempt::Held(_)));
    }

    #[test]
    fn a_silent_holder_elsewhere_is_taken_over_only_after_the_lease() {
        let dir = tempfile::tempdir().unwrap();
        let base = dir.path().join("cell");
        let claims = Claims::new(Duration::from_secs(60), "t");
        write_claim(&base, 0, &other_host(59));
        assert!(matches!(claims.try_claim(&base).unwrap(), Attempt::Busy(Seen { stale: false, .. })), "inside the lease");
        write_claim(&base, 0, &other_host(61));
        let Attempt::Held(held) = claims.try_claim(&base).unwrap() else { panic!("past the lease it is stale") };
        assert!(claim_file(&base, 1).is_file(), "taken over as the next generation");
        assert!(matches!(claims.try_claim(&base).unwrap(), Attempt::Busy(Seen { generation: 1, .. })), "the new generation is the claim");
        drop(held);
        assert!(!claim_file(&base, 0).exists() && !claim_file(&base, 1).exists(), "release removes the stale generation too");
    }

    #[test]
    fn a_dead_holder_on_this_host_is_stale_at_once() {
        let dir = tempfile::tempdir().unwrap();
        let base = dir.path().join("cell");
        let mut child = std::process::Command::new("true").spawn().unwrap();
        let pid = child.id();
        child.wait().unwrap();
        let now = now_unix();
        write_claim(&base, 0, &Holder { host: host(), pid, started: now, heartbeat: now, tag: "t".into() });
        assert!(current(&base, Duration::from_secs(600)).unwrap().unwrap().stale);
        // A live process on this host is not.
        write_claim(&base, 0, &Holder { host: host(), pid: 1, started: now, heartbeat: now, tag: "t".into() });
        assert!(!current(&base, Duration::from_secs(600)).unwrap().unwrap().stale);
    }

    #[test]
    fn an_unreadable_claim_is_judged_by_its_age_and_never_deleted() {
        let dir = tempfile::tempdir().unwrap();
        let base = dir.path().join("cell");
        std::fs::write(claim_file(&base, 0), b"{not json").unwrap();
        let claims = Claims::new(Duration::from_secs(60), "t");
        let Attempt::Busy(seen) = claims.try_claim(&base).unwrap() else { panic!("a fresh unreadable claim is busy") };
        assert!(seen.holder.is_none() && describe(&seen).contains("unreadable"));
        let old = SystemTime::now() - Duration::from_secs(120);
        std::fs::File::options().write(true).open(claim_file(&base, 0)).unwrap().set_modified(old).unwrap();
        let Attempt::Held(held) = claims.try_claim(&base).unwrap() else { panic!("an old unreadable claim is stale") };
        assert_eq!(std::fs::read(claim_file(&base, 0)).unwrap(), b"{not json", "the unreadable file is left as it was while held");
        drop(held);
    }

    #[test]
    fn the_holder_beats_while_it_works() {
        let dir = tempfile::tempdir().unwrap();
        let base = dir.path().join("cell");
        let claims = Claims::new(Duration::from_secs(1), "t");
        let Attempt::Held(_held) = claims.try_claim(&base).unwrap() else { panic!() };
        let first: Holder = serde_json::from_str(&std::fs::read_to_string(claim_file(&base, 0)).unwrap()).unwrap();
        std::thread::sleep(Duration::from_millis(2300));
        let later: Holder = serde_json::from_str(&std::fs::read_to_string(claim_file(&base, 0)).unwrap()).unwrap();
        assert!(later.heartbeat > first.heartbeat, "no heartbeat in 2.3 s with a 1 s lease");
        assert!(!current(&base, claims.lease).unwrap().unwrap().stale, "a beating holder is never stale");
    }
}
