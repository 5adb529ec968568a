//! Workers sharing one eval folder (docs/STUDY.md, "Workers"): the grid's
//! manifest, `grid.json` — the evaluation code's fingerprint, the protocol,
//! every cell's name and a hash of its key, in the grid's order — whose hash
//! tags every claim a worker takes (`crate::claim`); the check that a worker
//! joining a folder runs the same grid as the live ones there; and
//! `egossl study --status`, read from the folder alone.
//!
//! Every worker registers itself (a claim on `workers/HOST-PID`, beating
//! while it runs). A worker whose grid differs from that of a live worker
//! there (another study file, another egossl build) stops with what differs;
//! when no other worker is live, the folder is simply resumed under the new
//! grid (cells whose key changed run again), as a single process always did.

use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::{bail, Context, Result};
use sha2::{Digest, Sha256};

use crate::claim::{self, Attempt, Claim, Claims, Seen};

/// The file in the eval folder naming its grid.
pub const GRID_FILE: &str = "grid.json";

/// A grid as its workers share it.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Manifest {
    /// The evaluation code's fingerprint (`fingerprint::cells`).
    pub code: String,
    pub protocol: serde_json::Value,
    pub cells: Vec<ManifestCell>,
}

#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ManifestCell {
    pub name: String,
    /// `key_hash` of the cell's key (representation, protocol, code).
    pub key: String,
}

/// 16 hex digits of SHA-256.
fn short_hash(bytes: &[u8]) -> String {
    Sha256::digest(bytes).iter().take(8).map(|b| format!("{b:02x}")).collect()
}

/// A cell key's hash, as the manifest holds it.
pub fn key_hash(key: &serde_json::Value) -> String {
    short_hash(key.to_string().as_bytes())
}

fn cells_dir(out: &Path) -> PathBuf {
    out.join("cells")
}

impl Manifest {
    pub fn of<'a>(code: &str, protocol: &impl serde::Serialize, cells: impl IntoIterator<Item = (String, &'a serde_json::Value)>) -> Self {
        let cells = cells.into_iter().map(|(name, key)| ManifestCell { name, key: key_hash(key) }).collect();
        Self { code: code.to_owned(), protocol: serde_json::to_value(protocol).unwrap_or_default(), cells }
    }

    /// The grid's id: the hash of the whole manifest.
    pub fn id(&self) -> String {
        short_hash(serde_json::to_string(self).unwrap_or_default().as_bytes())
    }

    pub fn read(out: &Path) -> Result<Self> {
        let path = out.join(GRID_FILE);
        let text = std::fs::read_to_string(&path).with_context(|| format!("cannot read {}", path.display()))?;
        serde_json::from_str(&text).with_context(|| format!("{}: not a grid manifest of this egossl version", path.display()))
    }

    /// Registers this process as a worker of this grid on `out` (a claim on
    /// `workers/HOST-PID`, beating until dropped) and makes this the folder's
    /// grid, unless live workers of another grid are there: then what differs.
    pub fn join(&self, out: &Path, claims: &Claims) -> Result<Claim> {
        let me = match claims.try_claim(&workers_dir(out).join(format!("{}-{}", claim::host(), std::process::id())))? {
            Attempt::Held(me) => me,
            Attempt::Busy(_) => bail!("{}: this process is already registered as a worker", out.display()),
        };
        let folder = Self::read(out).ok();
        if let Some(other) = live_workers(out, claims.lease)?.into_iter().find(|s| s.holder.as_ref().is_some_and(|h| h.tag != claims.tag)) {
            let tag = other.holder.as_ref().map(|h| h.tag.clone()).unwrap_or_default();
            let what = match folder.as_ref().filter(|m| m.id() == tag) {
                Some(theirs) => theirs.differences(self).join("; "),
                None => "their grid's manifest is not in the folder".into(),
            };
            bail!("{}: a live worker runs another grid here ({}, grid {tag}; this worker's is {}); what differs: {what}. Start every worker with the same study file and egossl build, or let them finish first", out.display(), claim::describe(&other), claims.tag);
        }
        if folder.as_ref() != Some(self) {
            if let Some(old) = &folder {
                println!("[eval] {}: the grid changed since the last run ({}); cells whose key changed run again", out.display(), old.differences(self).join("; "));
            }
            crate::util::write_atomic(&out.join(GRID_FILE), serde_json::to_string_pretty(self)?.as_bytes())?;
        }
        Ok(me)
    }

    /// What differs from `other`, in words: the code, protocol fields, cells added, removed or re-keyed.
    pub fn differences(&self, other: &Manifest) -> Vec<String> {
        let mut out = Vec::new();
        if self.code != other.code {
            out.push(format!("the evaluation code (fingerprint {} there, {} here: another egossl build)", self.code, other.code));
        }
        if let (Some(a), Some(b)) = (self.protocol.as_object(), other.protocol.as_object()) {
            let fields: Vec<&str> = a.keys().chain(b.keys()).filter(|k| a.get(*k) != b.get(*k)).map(String::as_str).collect::<std::collections::BTreeSet<_>>().into_iter().collect();
            if !fields.is_empty() {
                out.push(format!("protocol field(s) {}", fields.join(", ")));
            }
        }
        let names = |m: &Manifest| m.cells.iter().map(|c| (c.name.clone(), c.key.clone())).collect::<std::collections::BTreeMap<_, _>>();
        let (there, here) = (names(self), names(other));
        let list = |v: Vec<&String>| format!("{}{}", v.iter().take(3).map(|s| s.as_str()).collect::<Vec<_>>().join(", "), if v.len() > 3 { format!(" and {} more", v.len() - 3) } else { String::new() });
        let added: Vec<&String> = here.keys().filter(|n| !there.contains_key(*n)).collect();
        let removed: Vec<&String> = there.keys().filter(|n| !here.contains_key(*n)).collect();
        let rekeyed: Vec<&String> = here.iter().filter(|(n, k)| there.get(*n).is_some_and(|t| t != *k)).map(|(n, _)| n).collect();
        if !added.is_empty() {
            out.push(format!("{} cell(s) only here ({})", added.len(), list(added)));
        }
        if !removed.is_empty() {
            out.push(format!("{} cell(s) only there ({})", removed.len(), list(removed)));
        }
        if !rekeyed.is_empty() {
            out.push(format!("{} cell(s) with another representation or protocol ({})", rekeyed.len(), list(rekeyed)));
        }
        if out.is_empty() {
            out.push("the same cells in another order".into());
        }
        out
    }
}

fn workers_dir(out: &Path) -> PathBuf {
    out.join("workers")
}

/// The registered workers whose claims are live (this process included).
pub fn live_workers(out: &Path, lease: Duration) -> Result<Vec<Seen>> {
    let Ok(entries) = std::fs::read_dir(workers_dir(out)) else { return Ok(Vec::new()) };
    let bases: std::collections::BTreeSet<PathBuf> = entries.flatten().filter_map(|e| e.file_name().to_str().and_then(|n| n.split_once(".claim.")).map(|(base, _)| workers_dir(out).join(base))).filter(|b| !b.file_name().is_some_and(|n| n.to_string_lossy().starts_with('.'))).collect();
    let mut live = Vec::new();
    for base in bases {
        live.extend(claim::current(&base, lease)?.filter(|s| !s.stale));
    }
    Ok(live)
}

/// The grid's state as `--status` prints it.
pub struct Status {
    pub cells: usize,
    pub done: usize,
    /// Live claims: the cell and who holds it.
    pub claimed: Vec<(String, Seen)>,
    /// Claims whose holder is gone or past the lease (the next worker takes them over).
    pub stale: Vec<(String, Seen)>,
    /// Registered workers with a live heartbeat.
    pub workers: usize,
    /// Wall seconds of the finished cells that recorded theirs.
    pub cell_seconds: Vec<f64>,
    /// Where the time of the finished cells that recorded it went.
    pub cell_costs: Vec<CellCost>,
}

/// Where a cell's wall time went, in seconds: saved in its cell file beside
/// `seconds` (not part of results.json); `egossl study --status` prints the
/// mean over the finished cells. The rest of a cell's wall time is its start
/// (the policy, the logs) and its saving.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CellCost {
    /// Features of the demos' frames, the rows BC trains on (a frozen encoder's forwards).
    pub embed: f64,
    /// BC's optimiser steps: the fit's wall time less its validation rollouts.
    pub bc_steps: f64,
    /// Validation rollouts at the BC checkpoints.
    pub validation: f64,
    /// Test rollouts of the chosen checkpoint under every condition.
    pub test: f64,
    /// The rollouts' worker-thread seconds in each `rollouts::Part` (its order), validation and test together.
    pub rollout_parts: [f64; 5],
    /// Closed-loop env steps, validation and test together.
    pub env_steps: u64,
}

impl CellCost {
    /// The mean of `costs` (all zero for none).
    pub fn mean(costs: &[CellCost]) -> CellCost {
        let n = costs.len().max(1) as f64;
        let sum = |f: fn(&CellCost) -> f64| costs.iter().map(f).sum::<f64>() / n;
        CellCost {
            embed: sum(|c| c.embed),
            bc_steps: sum(|c| c.bc_steps),
            validation: sum(|c| c.validation),
            test: sum(|c| c.test),
            rollout_parts: std::array::from_fn(|i| costs.iter().map(|c| c.rollout_parts[i]).sum::<f64>() / n),
            env_steps: (costs.iter().map(|c| c.env_steps).sum::<u64>() as f64 / n).round() as u64,
        }
    }

    /// Two lines: the cell's stages, then its rollout worker time by part as shares.
    pub fn render(&self) -> String {
        let stages = [("embedding demos", self.embed), ("BC steps", self.bc_steps), ("validation rollouts", self.validation), ("test rollouts", self.test)];
        let stages: Vec<String> = stages.iter().map(|(name, s)| format!("{name} {}", duration(*s))).collect();
        let worker: f64 = self.rollout_parts.iter().sum();
        let parts: Vec<String> = super::rollouts::Part::ALL.iter().zip(self.rollout_parts).map(|(part, s)| format!("{} {:.0}%", part.name(), 100.0 * s / worker.max(1e-9))).collect();
        format!("  {}\n  rollouts: {} env steps, worker time {}: {}", stages.join(", "), self.env_steps, duration(worker), parts.join(", "))
    }
}

impl Status {
    pub fn read(out: &Path, lease: Duration) -> Result<Self> {
        let grid = Manifest::read(out).context("no worker has started this eval yet (`egossl study FILE --plan` prints its grid)")?;
        let mut s = Status { cells: grid.cells.len(), done: 0, claimed: Vec::new(), stale: Vec::new(), workers: live_workers(out, lease)?.len(), cell_seconds: Vec::new(), cell_costs: Vec::new() };
        for cell in &grid.cells {
            let saved: Option<serde_json::Value> = std::fs::read_to_string(cells_dir(out).join(format!("{}.json", cell.name))).ok().and_then(|t| serde_json::from_str(&t).ok());
            if let Some(saved) = saved.filter(|v| v.get("key").is_some_and(|k| key_hash(k) == cell.key)) {
                s.done += 1;
                s.cell_seconds.extend(saved.get("seconds").and_then(|v| v.as_f64()));
                s.cell_costs.extend(saved.get("cost").and_then(|v| serde_json::from_value::<CellCost>(v.clone()).ok()));
                continue;
            }
            match claim::current(&cells_dir(out).join(&cell.name), lease)? {
                Some(seen) if seen.stale => s.stale.push((cell.name.clone(), seen)),
                Some(seen) => s.claimed.push((cell.name.clone(), seen)),
                None => {}
            }
        }
        Ok(s)
    }

    pub fn left(&self) -> usize {
        self.cells - self.done - self.claimed.len()
    }

    /// The printed report: counts, who holds what, cost per cell and the ETA at the current worker count.
    pub fn render(&self) -> String {
        let mut lines = vec![format!("cells: {} done, {} claimed, {} left of {}; {} live worker(s)", self.done, self.claimed.len(), self.left(), self.cells, self.workers)];
        lines.extend(self.claimed.iter().map(|(cell, seen)| format!("  claimed {cell}: {}", claim::describe(seen))));
        lines.extend(self.stale.iter().map(|(cell, seen)| format!("  stale   {cell}: {} (the next worker takes it over)", claim::describe(seen))));
        let measured = self.cell_seconds.len();
        if measured == 0 {
            lines.push("cost per cell: none measured yet".into());
            return lines.join("\n");
        }
        let mean = self.cell_seconds.iter().sum::<f64>() / measured as f64;
        let (lo, hi) = self.cell_seconds.iter().fold((f64::INFINITY, 0.0f64), |(lo, hi), &s| (lo.min(s), hi.max(s)));
        lines.push(format!("cost per cell: mean {} over {measured} finished cells (range {}..{})", duration(mean), duration(lo), duration(hi)));
        if !self.cell_costs.is_empty() {
            lines.push(format!("where a cell's time went (mean of {} cells):\n{}", self.cell_costs.len(), CellCost::mean(&self.cell_costs).render()));
        }
        let to_run = self.left() + self.claimed.len();
        let workers = self.workers;
        if to_run == 0 {
            lines.push("every cell is done: run the report stage".into());
        } else if workers == 0 {
            lines.push(format!("no live worker; {to_run} cells at that cost are {} of one worker's time", duration(to_run as f64 * mean)));
        } else {
            // Claimed cells count whole: an upper bound.
            lines.push(format!("ETA at {workers} worker(s): at most {} ({to_run} cells x {} / {workers})", duration((to_run as f64 / workers as f64).ceil() * mean), duration(mean)));
        }
        lines.join("\n")
    }
}

/// "1 h 05 min", "4 min 10 s", "12 s".
pub fn duration(seconds: f64) -> String {
    let s = seconds.max(0.0).round() as u64;
    match s {
        0..=59 => format!("{s} s"),
        60..=3599 => format!("{} min {:02} s", s / 60, s % 60),
        _ => format!("{} h {:02} min", s / 3600, (s % 3600) / 60),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid(code: &str, cells: &[(&str, i64)]) -> Manifest {
        let keys: Vec<(String, serde_json::Value)> = cells.iter().map(|(n, k)| (n.to_string(), serde_json::json!({"k": k}))).collect();
        Manifest::of(code, &serde_json::json!({"bc_steps": 10, "episodes": 5}), keys.iter().map(|(n, k)| (n.clone(), k)))
    }

    #[test]
    fn differences_name_the_code_the_fields_and_the_cells() {
        let a = grid("c1", &[("x", 1), ("y", 2), ("z", 3)]);
        let mut b = grid("c2", &[("x", 1), ("y", 9), ("w", 4)]);
        b.protocol["episodes"] = serde_json::json!(6);
        let d = a.differences(&b).join("; ");
        assert!(d.contains("fingerprint c1 there, c2 here"), "{d}");
        assert!(d.contains("protocol field(s) episodes") && !d.contains("bc_steps"), "{d}");
        assert!(d.contains("1 cell(s) only here (w)") && d.contains("1 cell(s) only there (z)") && d.contains("another representation or protocol (y)"), "{d}");
        assert_ne!(a.id(), b.id());
        assert_eq!(a.id(), grid("c1", &[("x", 1), ("y", 2), ("z", 3)]).id(), "the id is the content's");
    }

    #[test]
    fn a_changed_grid_is_adopted_when_no_other_worker_is_live_and_refused_while_one_is() {
        let dir = tempfile::tempdir().unwrap();
        let lease = Duration::from_secs(60);
        let claims = |m: &Manifest| Claims::new(lease, m.id());
        let old = grid("c1", &[("x", 1)]);
        drop(old.join(dir.path(), &claims(&old)).unwrap());
        let new = grid("c2", &[("x", 1)]);
        let me = new.join(dir.path(), &claims(&new)).unwrap();
        assert_eq!(Manifest::read(dir.path()).unwrap(), new, "no live worker: adopted");
        assert_eq!(live_workers(dir.path(), lease).unwrap().len(), 1, "this process is registered while it works");
        drop(me);
        // A live worker of the folder's grid on another host.
        let now = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_secs();
        let holder = claim::Holder { host: "node7".into(), pid: 42, started: now, heartbeat: now, tag: new.id() };
        std::fs::write(dir.path().join("workers/node7-42.claim.0"), serde_json::to_string(&holder).unwrap()).unwrap();
        let err = old.join(dir.path(), &claims(&old)).unwrap_err().to_string();
        assert!(err.contains("host node7, pid 42") && err.contains("fingerprint c2 there, c1 here"), "{err}");
        assert_eq!(Manifest::read(dir.path()).unwrap(), new, "the live grid is kept");
        // The same grid joins beside it.
        drop(new.join(dir.path(), &claims(&new)).unwrap());
    }

    #[test]
    fn status_counts_and_estimates() {
        let s = Status { cells: 10, done: 4, claimed: vec![("a".into(), Seen { holder: Some(claim::Holder { host: "h".into(), pid: 1, started: 0, heartbeat: 0, tag: String::new() }), age: Duration::ZERO, stale: false, generation: 0 })], stale: vec![], workers: 1, cell_seconds: vec![100.0, 300.0], cell_costs: vec![] };
        let text = s.render();
        assert!(text.starts_with("cells: 4 done, 1 claimed, 5 left of 10; 1 live worker(s)"), "{text}");
        // 6 cells to run at 200 s with one worker.
        assert!(text.contains("mean 3 min 20 s over 2") && text.contains("at 1 worker(s): at most 20 min 00 s"), "{text}");
        assert_eq!(duration(3725.0), "1 h 02 min");
        assert!(!text.contains("where a cell's time went"), "no cell recorded its cost: {text}");
    }

    #[test]
    fn the_status_shows_the_mean_cost_of_the_cells_that_recorded_one() {
        let a = CellCost { embed: 10.0, bc_steps: 50.0, validation: 100.0, test: 300.0, rollout_parts: [10.0, 50.0, 2.0, 36.0, 2.0], env_steps: 1000 };
        let b = CellCost { embed: 30.0, bc_steps: 70.0, validation: 140.0, test: 500.0, rollout_parts: [30.0, 150.0, 6.0, 108.0, 6.0], env_steps: 3000 };
        let s = Status { cells: 2, done: 2, claimed: vec![], stale: vec![], workers: 0, cell_seconds: vec![470.0, 750.0], cell_costs: vec![a, b] };
        let text = s.render();
        // Means worked by hand: embed 20 s, BC 60 s, validation 120 s, test 400 s; 2000 env steps; parts 20/100/4/72/4 of 200 s.
        assert!(text.contains("(mean of 2 cells):\n  embedding demos 20 s, BC steps 1 min 00 s, validation rollouts 2 min 00 s, test rollouts 6 min 40 s"), "{text}");
        assert!(text.contains("rollouts: 2000 env steps, worker time 3 min 20 s: physics 10%, render 50%, preprocess 2%, encoder forward 36%, policy 2%"), "{text}");
    }
}
