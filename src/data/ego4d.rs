//! Ego4D annotations: `ego4d.json` (videos) and `narration.json` (two
//! narration passes per video), turned into cleaned, de-duplicated
//! narrations and one clip window per narration.
//!
//! Caption rules: `#C C ` (camera wearer) and `#O ` (other person) prefixes
//! are removed and remembered as the actor; narrations tagged `#unsure` are
//! dropped unless `keep_unsure`; empty captions are dropped; a caption equal
//! to one already kept for the same video within `dedup_window_sec` (the two
//! passes often narrate the same moment) is dropped as a duplicate.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};

#[derive(Debug, Deserialize)]
struct Ego4dFile {
    videos: Vec<Ego4dVideo>,
}

/// One entry of `ego4d.json` (only the fields egossl reads).
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
pub struct Ego4dVideo {
    pub video_uid: String,
    pub duration_sec: f64,
    #[serde(default)]
    pub video_metadata: Option<VideoMetadata>,
}

#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
pub struct VideoMetadata {
    #[serde(default)]
    pub fps: Option<f64>,
    #[serde(default)]
    pub display_resolution_width: Option<u32>,
    #[serde(default)]
    pub display_resolution_height: Option<u32>,
}

#[derive(Debug, Default, Deserialize)]
struct NarrationPasses {
    #[serde(default)]
    narration_pass_1: Option<NarrationPass>,
    #[serde(default)]
    narration_pass_2: Option<NarrationPass>,
}

#[derive(Debug, Default, Deserialize)]
struct NarrationPass {
    #[serde(default)]
    narrations: Vec<RawNarration>,
}

#[derive(Clone, Debug, Deserialize)]
struct RawNarration {
    timestamp_sec: f64,
    #[serde(default)]
    #[allow(dead_code)]
    timestamp_frame: Option<i64>,
    #[serde(default)]
    narration_text: String,
    annotation_uid: String,
}

/// Who acts in a narration.
#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum Actor {
    CameraWearer,
    Other,
    Unspecified,
}

/// A narration kept for training.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Narration {
    pub video_uid: String,
    pub annotation_uid: String,
    pub time_sec: f64,
    /// The text without its `#C C ` / `#O ` prefix.
    pub caption: String,
    pub actor: Actor,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct NarrationRules {
    pub keep_unsure: bool,
    pub keep_other: bool,
    pub dedup_window_sec: f64,
}

impl Default for NarrationRules {
    fn default() -> Self {
        Self { keep_unsure: false, keep_other: true, dedup_window_sec: 1.0 }
    }
}

/// Counts of what was dropped or skipped, by reason, with a few examples.
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct SkipReport {
    pub counts: BTreeMap<String, usize>,
    pub examples: BTreeMap<String, Vec<String>>,
}

impl SkipReport {
    pub fn add(&mut self, reason: &str, example: impl Into<String>) {
        *self.counts.entry(reason.to_owned()).or_default() += 1;
        let list = self.examples.entry(reason.to_owned()).or_default();
        if list.len() < 5 {
            list.push(example.into());
        }
    }

    pub fn merge(&mut self, other: SkipReport) {
        for (reason, n) in other.counts {
            *self.counts.entry(reason.clone()).or_default() += n;
            let list = self.examples.entry(reason.clone()).or_default();
            for e in other.examples.get(&reason).into_iter().flatten() {
                if list.len() < 5 {
                    list.push(e.clone());
                }
            }
        }
    }

    pub fn total(&self) -> usize {
        self.counts.values().sum()
    }

    /// One line per reason: `reason: N (e.g. a, b)`.
    pub fn summary(&self) -> String {
        if self.counts.is_empty() {
            return "nothing skipped".into();
        }
        self.counts
            .iter()
            .map(|(reason, n)| {
                let ex = self.examples.get(reason).map(|e| e.join(", ")).unwrap_or_default();
                format!("{reason}: {n} (e.g. {ex})")
            })
            .collect::<Vec<_>>()
            .join("\n")
    }
}

/// The annotations of one Ego4D root.
pub struct Ego4dAnnotations {
    pub videos: BTreeMap<String, Ego4dVideo>,
    pub narrations: Vec<Narration>,
    pub dropped: SkipReport,
}

/// Reads `ego4d.json` and `narration.json` from `root` and applies `rules`.
/// Narrations come out sorted by video uid, then time.
pub fn load_annotations(root: &Path, rules: &NarrationRules) -> Result<Ego4dAnnotations> {
    load_annotations_at(root, None, rules)
}

/// Where a file of the Ego4D download may be: the root (egossl's own layout,
/// `synth`'s), then where the download tool puts it (`v2/annotations/`,
/// `v1/annotations/`, `annotations/` for narrations; `v2/`, `v1/` for ego4d.json).
fn find_in_layout(root: &Path, name: &str, folders: &[&str]) -> Result<PathBuf> {
    let candidates: Vec<PathBuf> = folders.iter().map(|f| root.join(f).join(name)).collect();
    candidates.iter().find(|p| p.is_file()).cloned().ok_or_else(|| {
        anyhow::anyhow!("no {name} under {} (looked at {})", root.display(), candidates.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", "))
    })
}

/// `load_annotations` with an explicit narration file (`prepare --narrations`) instead of searching the layout.
pub fn load_annotations_at(root: &Path, narrations: Option<&Path>, rules: &NarrationRules) -> Result<Ego4dAnnotations> {
    let videos = read_videos(&find_in_layout(root, "ego4d.json", &["", "v2", "v1"])?)?;
    let path = match narrations {
        Some(file) => file.to_owned(),
        None => find_in_layout(root, "narration.json", &["", "v2/annotations", "v1/annotations", "annotations"])?,
    };
    let text = std::fs::read_to_string(&path).with_context(|| format!("cannot read {}", path.display()))?;
    let passes: BTreeMap<String, NarrationPasses> =
        serde_json::from_str(&text).with_context(|| format!("{}: not a valid narration file", path.display()))?;
    let mut dropped = SkipReport::default();
    let mut narrations = Vec::new();
    for (video_uid, passes) in passes {
        let raw = passes.narration_pass_1.into_iter().chain(passes.narration_pass_2).flat_map(|p| p.narrations);
        narrations.extend(clean_narrations(&video_uid, raw.collect(), rules, &mut dropped));
    }
    Ok(Ego4dAnnotations { videos, narrations, dropped })
}

fn read_videos(path: &Path) -> Result<BTreeMap<String, Ego4dVideo>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let file: Ego4dFile =
        serde_json::from_str(&text).with_context(|| format!("{}: not a valid ego4d.json", path.display()))?;
    Ok(file.videos.into_iter().map(|v| (v.video_uid.clone(), v)).collect())
}

fn clean_narrations(
    video_uid: &str,
    mut raw: Vec<RawNarration>,
    rules: &NarrationRules,
    dropped: &mut SkipReport,
) -> Vec<Narration> {
    raw.sort_by(|a, b| a.timestamp_sec.total_cmp(&b.timestamp_sec).then(a.annotation_uid.cmp(&b.annotation_uid)));
    let mut kept: Vec<Narration> = Vec::new();
    for r in raw {
        let example = format!("{video_uid}@{:.2}s", r.timestamp_sec);
        if !r.timestamp_sec.is_finite() || r.timestamp_sec < 0.0 {
            dropped.add("bad timestamp", example);
            continue;
        }
        let unsure = r.narration_text.contains("#unsure") || r.narration_text.contains("#Unsure");
        if unsure && !rules.keep_unsure {
            dropped.add("unsure", example);
            continue;
        }
        let (actor, caption) = split_actor(&r.narration_text);
        if actor == Actor::Other && !rules.keep_other {
            dropped.add("other person", example);
            continue;
        }
        if caption.is_empty() {
            dropped.add("empty", example);
            continue;
        }
        let duplicate = kept.iter().rev().take_while(|k| r.timestamp_sec - k.time_sec <= rules.dedup_window_sec)
            .any(|k| k.caption.eq_ignore_ascii_case(&caption));
        if duplicate {
            dropped.add("duplicate", example);
            continue;
        }
        // A clip is named after its narration's annotation_uid: a second narration with the same
        // uid would share the first one's clip, one caption on another's frames.
        if kept.iter().any(|k| k.annotation_uid == r.annotation_uid) {
            dropped.add("repeated annotation_uid", format!("{example}: {:?}", r.annotation_uid));
            continue;
        }
        kept.push(Narration {
            video_uid: video_uid.to_owned(),
            annotation_uid: r.annotation_uid,
            time_sec: r.timestamp_sec,
            caption,
            actor,
        });
    }
    kept
}

/// Splits "#C C picks up a cup" into (CameraWearer, "picks up a cup"); also
/// strips `#unsure` tags, trailing punctuation runs and extra whitespace.
pub fn split_actor(text: &str) -> (Actor, String) {
    let cleaned = text.replace("#unsure", " ").replace("#Unsure", " ");
    let words: Vec<&str> = cleaned.split_whitespace().collect();
    let (actor, rest): (Actor, &[&str]) = match words.as_slice() {
        ["#C" | "#c", "C" | "c", rest @ ..] => (Actor::CameraWearer, rest),
        ["#C" | "#c", rest @ ..] => (Actor::CameraWearer, rest),
        ["#O" | "#o", rest @ ..] => (Actor::Other, rest),
        ["C", rest @ ..] => (Actor::CameraWearer, rest),
        rest => (Actor::Unspecified, rest),
    };
    let caption = rest.join(" ").trim_end_matches(['.', ' ']).to_owned();
    (actor, caption)
}

/// Clip windows, one per narration of one video (sorted by time): from half
/// way to the previous narration to half way to the next, clamped to
/// [min_len, max_len] around the narration and to the video. Isolated
/// first/last narrations extend by max_len / 2 on the open side.
pub fn clip_windows(times: &[f64], duration: f64, min_len: f64, max_len: f64) -> Vec<(f64, f64)> {
    (0..times.len())
        .map(|i| {
            let t = times[i];
            let before = if i > 0 { (t - times[i - 1]) / 2.0 } else { max_len / 2.0 };
            let after = if i + 1 < times.len() { (times[i + 1] - t) / 2.0 } else { max_len / 2.0 };
            let mut start = t - before.min(max_len / 2.0);
            let mut end = t + after.min(max_len / 2.0);
            if end - start < min_len {
                let grow = (min_len - (end - start)) / 2.0;
                start -= grow;
                end += grow;
            }
            let start = start.max(0.0);
            let end = end.min(duration);
            (start, end.max(start))
        })
        .collect()
}
