//! Checkpoints: a folder per save, made crash-safe by writing everything
//! into a hidden temporary folder (each file fsynced), then renaming it into
//! place. Pointer files (`latest.json`, `best.json`, `final.json`) are
//! written atomically and name the folder they point at; keep-last-k prunes
//! only after a save succeeded and never deletes a pointed-at folder.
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

use crate::util::{fsync_dir, fsync_file, write_atomic};

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct CheckpointMeta {
    pub step: u64,
    pub loss: f64,
    pub samples_seen: u64,
    pub objective: String,
    pub run_name: String,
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

/// Writes a checkpoint folder `ckpt_root/step-XXXXXXXX` atomically and
/// points `latest.json` at it. On any error the previous checkpoints are
/// untouched and the temporary folder is removed.
pub fn save(ckpt_root: &Path, meta: &CheckpointMeta, weights: Vec<(String, Tensor)>, state: Vec<(String, Tensor)>) -> Result<PathBuf> {
    std::fs::create_dir_all(ckpt_root)?;
    let name = format!("step-{:08}", meta.step);
    let tmp = ckpt_root.join(format!(".{name}.tmp"));
    let dest = ckpt_root.join(&name);
    let result = (|| -> Result<()> {
        if tmp.exists() {
            std::fs::remove_dir_all(&tmp)?;
        }
        std::fs::create_dir_all(&tmp)?;
        let weights_path = tmp.join("weights.safetensors");
        Tensor::write_safetensors(&to_cpu(weights), &weights_path)?;
        fsync_file(&weights_path)?;
        let state_path = tmp.join("state.safetensors");
        Tensor::write_safetensors(&to_cpu(state), &state_path)?;
        fsync_file(&state_path)?;
        write_atomic(&tmp.join("meta.json"), serde_json::to_string_pretty(meta)?.as_bytes())?;
        fsync_dir(&tmp)?;
        if dest.exists() {
            std::fs::remove_dir_all(&dest)?;
        }
        std::fs::rename(&tmp, &dest)?;
        fsync_dir(ckpt_root)?;
        set_pointer(ckpt_root, "latest", &name, meta.step)
    })();
    if let Err(e) = result {
        let _ = std::fs::remove_dir_all(&tmp);
        return Err(e.context(format!("saving checkpoint {} failed; earlier checkpoints are intact", dest.display())));
    }
    Ok(dest)
}

pub fn set_pointer(ckpt_root: &Path, pointer: &str, dir: &str, step: u64) -> Result<()> {
    let p = Pointer { dir: dir.to_owned(), step };
    write_atomic(&ckpt_root.join(format!("{pointer}.json")), serde_json::to_string(&p)?.as_bytes())
}

/// The folder a pointer names (`latest`, `best`, `final`), if it exists.
pub fn pointed(ckpt_root: &Path, pointer: &str) -> Option<PathBuf> {
    let text = std::fs::read_to_string(ckpt_root.join(format!("{pointer}.json"))).ok()?;
    let p: Pointer = serde_json::from_str(&text).ok()?;
    let dir = ckpt_root.join(p.dir);
    dir.join("meta.json").is_file().then_some(dir)
}

/// Deletes step folders beyond the newest `keep`, sparing pointed-at ones,
/// and leftover temporary folders.
pub fn prune(ckpt_root: &Path, keep: usize) -> Result<()> {
    let protected: Vec<PathBuf> = ["latest", "best", "final"].iter().filter_map(|p| pointed(ckpt_root, p)).collect();
    let entries: Vec<PathBuf> = std::fs::read_dir(ckpt_root)?.flatten().map(|e| e.path()).collect();
    let named = |p: &PathBuf, f: &dyn Fn(&str) -> bool| p.file_name().is_some_and(|n| f(&n.to_string_lossy()));
    for tmp in entries.iter().filter(|p| p.is_dir() && named(p, &|n| n.starts_with(".step-") && n.ends_with(".tmp"))) {
        std::fs::remove_dir_all(tmp)?; // left by a save that was killed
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
/// ckpt folder (its `latest`).
pub fn resolve(path: &Path) -> Result<PathBuf> {
    if path.join("meta.json").is_file() {
        return Ok(path.to_owned());
    }
    for root in [path.join("ckpt"), path.to_owned()] {
        if let Some(dir) = pointed(&root, "latest") {
            return Ok(dir);
        }
    }
    bail!("{} is neither a checkpoint folder nor a run folder with ckpt/latest.json", path.display())
}

/// A run or checkpoint folder -> (the checkpoint, the run's recipe with `overrides`).
pub fn run_of(path: &Path, overrides: &[String]) -> Result<(PathBuf, crate::config::Recipe)> {
    let ckpt = resolve(path)?;
    let run_dir = ckpt.parent().and_then(|p| p.parent()).unwrap_or(path);
    let recipe = crate::config::Recipe::load_saved(&run_dir.join("recipe.toml"), overrides)?;
    Ok((ckpt, recipe))
}

/// SHA-256 (hex) of a checkpoint's `weights.safetensors`: what identifies
/// its weights, e.g. for reusing eval results only for the same weights.
pub fn weights_sha256(dir: &Path) -> Result<String> {
    use sha2::Digest;
    let path = dir.join("weights.safetensors");
    let mut file = std::fs::File::open(&path).with_context(|| format!("cannot read {}", path.display()))?;
    let mut hasher = sha2::Sha256::new();
    std::io::copy(&mut file, &mut hasher)?;
    Ok(hasher.finalize().iter().map(|b| format!("{b:02x}")).collect())
}

pub fn load(dir: &Path) -> Result<Loaded> {
    let meta: CheckpointMeta = serde_json::from_str(
        &std::fs::read_to_string(dir.join("meta.json")).with_context(|| format!("{}: no meta.json", dir.display()))?,
    )?;
    let read = |f: &str| -> Result<BTreeMap<String, Tensor>> {
        let path = dir.join(f);
        Ok(Tensor::read_safetensors(&path).with_context(|| format!("cannot read {}", path.display()))?.into_iter().collect())
    };
    Ok(Loaded { dir: dir.to_owned(), meta, weights: read("weights.safetensors")?, state: read("state.safetensors")? })
}

/// Copies checkpoint weights into the stores; every variable must be
/// present with the same shape.
pub fn restore_stores(stores: &[(&str, &VarStore)], weights: &BTreeMap<String, Tensor>) -> Result<()> {
    copy_named(store_tensors(stores), weights).context("checkpoint does not fit the model")
}

/// Copies `weights[name]` into each target variable (converting the dtype),
/// failing with every missing key and shape mismatch by name. Keys of
/// `weights` that no target asks for are ignored.
pub fn copy_named(targets: impl IntoIterator<Item = (String, Tensor)>, weights: &BTreeMap<String, Tensor>) -> Result<()> {
    let mut problems = Vec::new();
    tch::no_grad(|| {
        for (name, mut t) in targets {
            match weights.get(&name) {
                None => problems.push(format!("missing `{name}`")),
                Some(src) if src.size() != t.size() => problems.push(format!("`{name}`: source shape {:?}, model shape {:?}", src.size(), t.size())),
                Some(src) => t.copy_(&src.to_kind(t.kind())),
            }
        }
    });
    if !problems.is_empty() {
        bail!("{}", problems.join("; "));
    }
    Ok(())
}
