//! R3M's frame-folder layout: `manifest.csv` with columns `path,len,txt`,
//! frames at `{path}/{index:06}.jpg` with 1-based indices (`path` relative
//! to the manifest's folder, or absolute). Captions drop a leading
//! "#C C " / "C ".

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use serde::Deserialize;

use super::ego4d::split_actor;

#[derive(Clone, Debug, PartialEq)]
pub struct FrameClip {
    pub dir: PathBuf,
    pub len: usize,
    pub caption: String,
}

#[derive(Deserialize)]
struct Row {
    path: String,
    len: usize,
    #[serde(default)]
    txt: String,
}

pub fn read_frame_manifest(path: &Path) -> Result<Vec<FrameClip>> {
    let base = path.parent().unwrap_or(Path::new("."));
    let mut reader = csv::Reader::from_path(path).with_context(|| format!("cannot read {}", path.display()))?;
    let headers = reader.headers().with_context(|| format!("{}: no header row", path.display()))?.clone();
    for col in ["path", "len"] {
        if !headers.iter().any(|h| h == col) {
            bail!("{}: missing column `{col}` (need path,len,txt)", path.display());
        }
    }
    let mut clips = Vec::new();
    for (i, row) in reader.deserialize::<Row>().enumerate() {
        let row = row.with_context(|| format!("{}: line {}: malformed row", path.display(), i + 2))?;
        if row.len == 0 {
            bail!("{}: line {}: len must be at least 1", path.display(), i + 2);
        }
        clips.push(FrameClip { dir: base.join(&row.path), len: row.len, caption: split_actor(&row.txt).1 });
    }
    Ok(clips)
}

/// The JPEG of 0-based frame `index` of a clip.
pub fn frame_path(clip: &FrameClip, index: usize) -> PathBuf {
    clip.dir.join(format!("{:06}.jpg", index + 1))
}
