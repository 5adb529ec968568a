//! Checkpoints: a folder per save, made crash-safe by writing everything
//! into a hidden temporary folder (each file fsynced, its SHA-256 recorded
//! in `meta.json`, written last), then renaming it into place. A step is
//! saved once: saving a step whose folder is already complete keeps that
//! folder. A folder that must be replaced (it fails verification) is moved
//! aside first and deleted only after the new one is in place; `recover`
//! puts back whichever complete folder a kill left in between. Pointer
//! files (`latest.json`, `final.json`) are written atomically
//! and name the folder they point at; keep-last-k prunes only after a save
//! succeeded and never deletes a pointed-at folder. Loading verifies every
//! recorded hash; `resolve` falls back from a missing or corrupt latest
//! checkpoint to the newest intact step, with a warning.
//!
//! ```text
//! RUN/ckpt/step-00000050/weights.safetensors   every store's variables, "student.blocks.0...", "teacher..."
//!                        state.safetensors     optimiser moments + objective state (DINO's centre)
//!                        meta.json             step, loss, samples seen, recipe name
//! RUN/ckpt/latest.json                         {"dir": "step-00000050", "step": 50}
//! ```

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use tch::nn::VarStore;
use tch::Tensor;

use crate::util::{fsync_dir, fsync_file, replace_dir, write_atomic};

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct CheckpointMeta {
    pub step: u64,
    pub loss: f64,
    pub samples_seen: u64,
    pub objective: String,
    pub run_name: String,
    /// SHA-256 (hex) of each file of the folder, verified on load (absent in checkpoints older than this field).
    #[serde(default)]
    pub files: BTreeMap<String, String>,
}

#[derive(Debug, Serialize, Deserialize)]
struct Pointer {
    dir: String,
    step: u64,
}

pub struct Loaded {
    pub dir: PathBuf,
    pub meta: CheckpointMeta,
    pub weights: BTreeMap<String, Tensor>,
    pub state: BTreeMap<String, Tensor>,
}

fn to_cpu(named: Vec<(String, Tensor)>) -> Vec<(String, Tensor)> {
    named.into_iter().map(|(n, t)| (n, t.detach().to_device(tch::Device::Cpu).contiguous())).collect()
}

/// All variables of all stores, named "prefix.variable".
pub fn store_tensors(stores: &[(&str, &VarStore)]) -> Vec<(String, Tensor)> {
    let mut out = Vec::new();
    for (prefix, vs) in stores {
        let mut vars: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        out.extend(vars.into_iter().map(|(n, t)| (format!("{prefix}.{n}"), t)));
    }
    out
}

fn step_name(step: u64) -> String {
    format!("step-{step:08}")
}

/// The files of a checkpoint folder, each with its SHA-256.
const FILES: [&str; 2] = ["weights.safetensors", "state.safetensors"];

/// Writes a checkpoint folder `ckpt_root/step-XXXXXXXX` atomically and
/// points `latest.json` at it. A step whose folder is already complete is
/// not written again. On any error the previous checkpoints are untouched
/// and the temporary folder is removed.
pub fn save(ckpt_root: &Path, meta: &CheckpointMeta, weights: Vec<(String, Tensor)>, state: Vec<(String, Tensor)>) -> Result<PathBuf> {
    crate::util::create_dir_all(ckpt_root)?;
    recover(ckpt_root)?;
    let name = step_name(meta.step);
    let dest = ckpt_root.join(&name);
    if verify(&dest).is_ok_and(|m| m.step == meta.step) {
        set_pointer(ckpt_root, "latest", &name, meta.step)?;
        return Ok(dest);
    }
    let tmp = ckpt_root.join(format!(".{name}.tmp"));
    let old = ckpt_root.join(format!(".{name}.old"));
    let result = (|| -> Result<()> {
        if tmp.exists() {
            std::fs::remove_dir_all(&tmp)?;
        }
        crate::util::create_dir_all(&tmp)?;
        let mut meta = meta.clone();
        for (file, tensors) in FILES.iter().zip([weights, state]) {
            let path = tmp.join(file);
            Tensor::write_safetensors(&to_cpu(tensors), &path)?;
            fsync_file(&path)?;
            meta.files.insert(file.to_string(), file_sha256(&path)?);
            crate::util::fault_point("save-files");
        }
        write_atomic(&tmp.join("meta.json"), serde_json::to_string_pretty(&meta)?.as_bytes())?;
        fsync_dir(&tmp)?;
        // A broken folder of the same step is moved aside, deleted once the new one is in place.
        replace_dir(&tmp, &dest, &old)?;
        crate::util::fault_point("save-pointer");
        set_pointer(ckpt_root, "latest", &name, meta.step)
    })();
    if let Err(e) = result {
        let _ = std::fs::remove_dir_all(&tmp);
        return Err(e.context(format!("saving checkpoint {} failed; earlier checkpoints are intact", dest.display())));
    }
    Ok(dest)
}

/// Puts back a step folder a kill left missing mid-replacement: the new,
/// complete temporary folder if it verifies, else the folder moved aside.
pub fn recover(ckpt_root: &Path) -> Result<()> {
    let Ok(entries) = std::fs::read_dir(ckpt_root) else { return Ok(()) };
    let mut hidden: Vec<PathBuf> = entries.flatten().map(|e| e.path()).filter(|p| p.is_dir()).collect();
    // `.tmp` sorts after `.old`: try the new folder first.
    hidden.sort_by_key(|p| std::cmp::Reverse(p.to_string_lossy().ends_with(".tmp")));
    for dir in hidden {
        let name = dir.file_name().map(|n| n.to_string_lossy().to_string()).unwrap_or_default();
        let Some(step) = name.strip_prefix('.').and_then(|n| n.strip_suffix(".tmp").or_else(|| n.strip_suffix(".old"))) else { continue };
        let dest = ckpt_root.join(step);
        let complete = if name.ends_with(".tmp") { verify(&dir).is_ok_and(|m| !m.files.is_empty()) } else { true };
        if step.starts_with("step-") && !dest.exists() && complete {
            eprintln!("warning: {} was missing (a save was killed while replacing it); restored it from {}", dest.display(), dir.display());
            std::fs::rename(&dir, &dest)?;
            fsync_dir(ckpt_root)?;
        }
    }
    Ok(())
}

/// A checkpoint folder's meta, after checking every file it records against its SHA-256.
pub fn verify(dir: &Path) -> Result<CheckpointMeta> {
    let meta = read_meta(dir)?;
    for (file, expected) in &meta.files {
        let path = dir.join(file);
        let actual = file_sha256(&path)?;
        if &actual != expected {
            bail!("{} is corrupt: its SHA-256 is {actual}, meta.json recorded {expected}", path.display());
        }
    }
    if !dir.join(FILES[0]).is_file() {
        bail!("{} has no {}", dir.display(), FILES[0]);
    }
    Ok(meta)
}

fn read_meta(dir: &Path) -> Result<CheckpointMeta> {
    let path = dir.join("meta.json");
    let text = std::fs::read_to_string(&path).with_context(|| format!("{}: no meta.json", dir.display()))?;
    serde_json::from_str(&text).with_context(|| format!("{}: not a checkpoint meta.json", path.display()))
}

pub fn set_pointer(ckpt_root: &Path, pointer: &str, dir: &str, step: u64) -> Result<()> {
    let p = Pointer { dir: dir.to_owned(), step };
    write_atomic(&ckpt_root.join(format!("{pointer}.json")), serde_json::to_string(&p)?.as_bytes())
}

/// The folder a pointer names (`latest`, `final`), if it exists.
pub fn pointed(ckpt_root: &Path, pointer: &str) -> Option<PathBuf> {
    let text = std::fs::read_to_string(ckpt_root.join(format!("{pointer}.json"))).ok()?;
    let p: Pointer = serde_json::from_str(&text).ok()?;
    let dir = ckpt_root.join(step_folder(&p.dir)?);
    dir.join("meta.json").is_file().then_some(dir)
}

/// A pointer's `dir` when it names a step folder of this `ckpt/` (`step-N`):
/// never a path that leaves it (`../elsewhere`, an absolute path).
fn step_folder(dir: &str) -> Option<&str> {
    let plain = dir.strip_prefix("step-").is_some_and(|n| !n.is_empty() && n.chars().all(|c| c.is_ascii_digit()));
    plain.then_some(dir)
}

/// Deletes step folders beyond the newest `keep`, sparing pointed-at ones,
/// and leftover temporary folders.
pub fn prune(ckpt_root: &Path, keep: usize) -> Result<()> {
    let protected: Vec<PathBuf> = ["latest", "final"].iter().filter_map(|p| pointed(ckpt_root, p)).collect();
    let entries: Vec<PathBuf> = std::fs::read_dir(ckpt_root)?.flatten().map(|e| e.path()).collect();
    let named = |p: &PathBuf, f: &dyn Fn(&str) -> bool| p.file_name().is_some_and(|n| f(&n.to_string_lossy()));
    // Left by a save that was killed (`recover` has already put back any folder they were needed for).
    for tmp in entries.iter().filter(|p| p.is_dir() && named(p, &|n| n.starts_with(".step-") && (n.ends_with(".tmp") || n.ends_with(".old")))) {
        std::fs::remove_dir_all(tmp)?;
    }
    let mut steps: Vec<PathBuf> = entries.into_iter().filter(|p| named(p, &|n| n.starts_with("step-"))).collect();
    steps.sort();
    let excess = steps.len().saturating_sub(keep);
    for dir in steps.into_iter().take(excess) {
        if !protected.contains(&dir) {
            std::fs::remove_dir_all(&dir)?;
        }
    }
    Ok(())
}

/// Resolves what `--resume` names: a checkpoint folder, or a run folder /
/// ckpt folder: its `latest` checkpoint if that is intact, else (with a
/// warning naming the broken pointer) the newest step that verifies.
pub fn resolve(path: &Path) -> Result<PathBuf> {
    if path.join("meta.json").is_file() {
        return Ok(path.to_owned());
    }
    for root in [super::RunDir::new(path).checkpoints(), path.to_owned()] {
        if let Some(dir) = newest_intact(&root) {
            return Ok(dir);
        }
    }
    bail!("{} is neither a checkpoint folder nor a run folder with an intact checkpoint in ckpt/", path.display())
}

fn newest_intact(root: &Path) -> Option<PathBuf> {
    let pointer = root.join("latest.json");
    let parsed = std::fs::read_to_string(&pointer).ok().and_then(|t| serde_json::from_str::<Pointer>(&t).ok());
    let named = parsed.as_ref().and_then(|p| step_folder(&p.dir)).map(|d| root.join(d));
    let problem = match &named {
        Some(dir) => match verify(dir) {
            Ok(_) => return Some(dir.clone()),
            Err(e) => format!("{} names {}, which is not intact ({e:#})", pointer.display(), dir.display()),
        },
        None if parsed.is_some() => format!("{} names `{}`, which is not a step folder of {} (ignored)", pointer.display(), parsed.as_ref().map(|p| p.dir.as_str()).unwrap_or_default(), root.display()),
        None if pointer.exists() => format!("{} is unreadable", pointer.display()),
        None => format!("{} is missing", pointer.display()),
    };
    let mut steps: Vec<PathBuf> = std::fs::read_dir(root).ok()?.flatten().map(|e| e.path()).filter(|p| p.is_dir() && p.file_name().is_some_and(|n| n.to_string_lossy().starts_with("step-"))).collect();
    steps.sort();
    let found = steps.into_iter().rev().find(|d| verify(d).is_ok())?;
    eprintln!("warning: {problem}; using the newest intact checkpoint, {}", found.display());
    Some(found)
}

/// A run or checkpoint folder -> (the checkpoint, the run's recipe with `overrides`).
pub fn run_of(path: &Path, overrides: &[String]) -> Result<(PathBuf, crate::config::Recipe)> {
    let ckpt = resolve(path)?;
    let run_dir = ckpt.parent().and_then(|p| p.parent()).unwrap_or(path);
    let recipe = crate::config::Recipe::load_saved(&super::RunDir::new(run_dir).recipe(), overrides)?;
    Ok((ckpt, recipe))
}

/// SHA-256 (hex) of a checkpoint's `weights.safetensors`: what identifies
/// its weights, e.g. for reusing eval results only for the same weights.
pub fn weights_sha256(dir: &Path) -> Result<String> {
    file_sha256(&dir.join(FILES[0]))
}

fn file_sha256(path: &Path) -> Result<String> {
    use sha2::Digest;
    let mut file = std::fs::File::open(path).with_context(|| format!("cannot read {}", path.display()))?;
    let mut hasher = sha2::Sha256::new();
    std::io::copy(&mut file, &mut hasher).with_context(|| format!("cannot read {}", path.display()))?;
    Ok(hasher.finalize().iter().map(|b| format!("{b:02x}")).collect())
}

/// Reads a checkpoint folder, verifying every file whose hash its meta.json records.
pub fn load(dir: &Path) -> Result<Loaded> {
    let meta = verify(dir)?;
    let read = |f: &str| -> Result<BTreeMap<String, Tensor>> {
        let path = dir.join(f);
        Ok(Tensor::read_safetensors(&path).with_context(|| format!("cannot read {}", path.display()))?.into_iter().collect())
    };
    Ok(Loaded { dir: dir.to_owned(), meta, weights: read(FILES[0])?, state: read(FILES[1])? })
}

/// Copies checkpoint weights into the stores; every variable must be
/// present with the same shape.
pub fn restore_stores(stores: &[(&str, &VarStore)], weights: &BTreeMap<String, Tensor>) -> Result<()> {
    crate::models::copy_named(store_tensors(stores), weights).context("checkpoint does not fit the model")
}

/// A run or checkpoint folder -> (the checkpoint, the run's recipe with
/// `overrides`, the device it names).
pub fn run_on_device(run: &Path, overrides: &[String]) -> Result<(PathBuf, crate::config::Recipe, tch::Device)> {
    let (ckpt, recipe) = run_of(run, overrides)?;
    let device = crate::config::parse_device(&recipe.run.device).unwrap_or(tch::Device::Cpu);
    Ok((ckpt, recipe, device))
}
