//! `prepare`: raw Ego4D layout -> one short MP4 clip per kept narration,
//! plus `manifest.jsonl` (one `ClipRecord` per line) and `prepare.json`
//! (the options used and what was skipped, and why).
//!
//! Clips are decoded with FFmpeg, resized to a short side, resampled to a
//! fixed frame rate and re-encoded with a short keyframe interval so the
//! loader can seek cheaply. Work is parallel over videos (rayon, one codec
//! thread each). A clip is written to a temporary name and renamed when
//! complete, and the manifest is written last (atomically), so a killed run
//! never references a half-written clip; a rerun with the same settings
//! reuses finished clips, one with other settings writes a new clips folder
//! beside the old one and swaps it in when complete (`clips_folder`).

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

use anyhow::{bail, Context, Result};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::ego4d::{clip_windows, load_annotations_at, Ego4dVideo, Narration, NarrationRules, SkipReport};
use super::video::{FrameSize, VideoReader, VideoWriter};
use crate::util::write_atomic;

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct PrepareOptions {
    /// Folder holding ego4d.json, narration.json and the videos.
    pub raw_root: PathBuf,
    pub out_dir: PathBuf,
    /// Where the videos are, relative to raw_root (`v2/full_scale`, `v2/video_540ss`).
    pub video_subdir: PathBuf,
    pub short_side: u32,
    pub fps: u32,
    pub min_clip_sec: f64,
    pub max_clip_sec: f64,
    /// Keyframe interval of the written clips, in frames.
    pub keyframe_interval: u32,
    pub rules: NarrationRules,
    /// The narration file, when it is not where the layout puts it (ROOT/narration.json or ROOT/v2/annotations/narration.json).
    #[serde(default)]
    pub narrations: Option<PathBuf>,
}

impl PrepareOptions {
    pub fn new(raw_root: &Path, out_dir: &Path) -> Self {
        Self {
            raw_root: raw_root.to_owned(),
            out_dir: out_dir.to_owned(),
            video_subdir: PathBuf::from("v2/full_scale"),
            short_side: 256,
            fps: 10,
            min_clip_sec: 1.0,
            max_clip_sec: 4.0,
            keyframe_interval: 5,
            rules: NarrationRules::default(),
            narrations: None,
        }
    }
}

/// One prepared clip: a manifest line.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct ClipRecord {
    /// Path relative to the manifest's folder.
    pub clip: String,
    pub video_uid: String,
    pub annotation_uid: String,
    pub start_sec: f64,
    pub end_sec: f64,
    pub narration_sec: f64,
    pub fps: f64,
    pub frames: usize,
    pub width: u32,
    pub height: u32,
    pub caption: String,
}

#[derive(Debug, Serialize, Deserialize)]
pub struct PrepareSummary {
    pub clips: usize,
    pub written: usize,
    pub reused: usize,
    /// Narrations that had no usable video (missing, unreadable, too short).
    pub skipped: SkipReport,
    /// Narrations the caption rules dropped (#unsure, empty, duplicate).
    pub dropped: SkipReport,
}

pub const MANIFEST: &str = "manifest.jsonl";

/// The most frames a manifest's clip may claim (an hour at 60 fps): a larger
/// count is a damaged record, not a clip.
pub const MAX_CLIP_FRAMES: usize = 216_000;

pub fn read_manifest(path: &Path) -> Result<Vec<ClipRecord>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read manifest {}", path.display()))?;
    let dataset = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let root = dataset.canonicalize().with_context(|| format!("cannot resolve {}", dataset.display()))?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| {
            let at = || format!("{}:{}", path.display(), i + 1);
            let record: ClipRecord = serde_json::from_str(l).with_context(|| format!("{}: malformed clip record", at()))?;
            if record.frames == 0 || record.frames > MAX_CLIP_FRAMES {
                bail!("{}: field `frames`: must be between 1 and {MAX_CLIP_FRAMES} (got {})", at(), record.frames);
            }
            // The clip is read relative to the manifest's folder: a path that leaves it is refused, not followed.
            let clip = Path::new(&record.clip);
            if clip.is_absolute() || clip.components().any(|c| matches!(c, std::path::Component::ParentDir)) {
                bail!("{}: field `clip`: `{}` leaves the dataset folder (absolute or with `..`)", at(), record.clip);
            }
            // ... and so does a link inside it that points out: checked where it resolves to.
            if let Ok(real) = dataset.join(clip).canonicalize() {
                if !real.starts_with(&root) {
                    bail!("{}: field `clip`: `{}` is a link to {}, outside the dataset folder {}", at(), record.clip, real.display(), root.display());
                }
            }
            if !(record.fps > 0.0 && record.fps.is_finite()) {
                bail!("{}: field `fps`: must be positive (got {})", at(), record.fps);
            }
            Ok(record)
        })
        .collect()
}

pub fn prepare(opts: &PrepareOptions) -> Result<PrepareSummary> {
    if opts.fps == 0 || opts.short_side < 16 || opts.min_clip_sec <= 0.0 || opts.max_clip_sec < opts.min_clip_sec {
        bail!("prepare: need fps > 0, short_side >= 16 and 0 < min_clip_sec <= max_clip_sec");
    }
    let ann = load_annotations_at(&opts.raw_root, opts.narrations.as_deref(), &opts.rules)?;
    let clips = clips_folder(opts)?;

    let mut by_video: Vec<(String, Vec<Narration>)> = Vec::new();
    for n in ann.narrations {
        match by_video.last_mut() {
            Some((uid, list)) if *uid == n.video_uid => list.push(n),
            _ => by_video.push((n.video_uid.clone(), vec![n])),
        }
    }
    let total: usize = by_video.iter().map(|(_, l)| l.len()).sum();
    let bar = crate::progress::Progress::new(total as u64, "prepare", "narrations");
    let reused = AtomicUsize::new(0);
    let per_video: Vec<(Vec<ClipRecord>, SkipReport)> = by_video
        .par_iter()
        .map(|(uid, narrations)| prepare_video(opts, &clips, ann.videos.get(uid), uid, narrations, &bar, &reused))
        .collect();
    bar.finish();

    let mut records = Vec::new();
    let mut skipped = SkipReport::default();
    for (clips, skips) in per_video {
        records.extend(clips);
        skipped.merge(skips);
    }
    let mut manifest = String::new();
    for r in &records {
        manifest.push_str(&serde_json::to_string(r)?);
        manifest.push('\n');
    }
    let current = opts.out_dir.join("clips");
    if clips != current {
        crate::util::replace_dir(&clips, &current, &opts.out_dir.join("clips.old"))?;
    }
    write_atomic(&opts.out_dir.join(MANIFEST), manifest.as_bytes())?;
    let reused = reused.into_inner();
    let summary = PrepareSummary { clips: records.len(), written: records.len() - reused, reused, skipped, dropped: ann.dropped };
    let record = serde_json::json!({ "options": options_json(opts)?, "summary": &summary });
    write_atomic(&opts.out_dir.join("prepare.json"), serde_json::to_string_pretty(&record)?.as_bytes())?;
    Ok(summary)
}

/// The options as JSON. JSON holds text: a path that is not UTF-8 is
/// recorded lossily (the clips themselves are written under its bytes).
fn options_json(opts: &PrepareOptions) -> Result<serde_json::Value> {
    Ok(serde_json::to_value(opts).or_else(|_| {
        let lossy = |p: &Path| PathBuf::from(p.to_string_lossy().into_owned());
        serde_json::to_value(PrepareOptions { raw_root: lossy(&opts.raw_root), out_dir: lossy(&opts.out_dir), video_subdir: lossy(&opts.video_subdir), narrations: opts.narrations.as_deref().map(lossy), ..opts.clone() })
    })?)
}

/// The file in a clips folder naming the settings its clips were made with.
const CLIP_SETTINGS: &str = ".settings.json";

/// Everything that decides a clip's frames: every option but the output
/// folder, the input paths resolved (so `raw` and `/abs/raw` agree).
fn clip_settings(opts: &PrepareOptions) -> Result<String> {
    let resolved = |p: &Path| p.canonicalize().unwrap_or_else(|_| p.to_owned());
    let settings = PrepareOptions { raw_root: resolved(&opts.raw_root), out_dir: PathBuf::new(), narrations: opts.narrations.as_deref().map(resolved), ..opts.clone() };
    Ok(serde_json::to_string_pretty(&options_json(&settings)?)?)
}

/// The folder this run writes its clips into. `OUT/clips` when its clips
/// were made with these same settings (or, from before the settings were
/// recorded, say nothing): those are reused. Otherwise `OUT/clips.next`,
/// swapped in for `clips` only when every clip is written, so the old
/// dataset stays whole until the new one can take its place; a killed
/// rewrite resumes there.
fn clips_folder(opts: &PrepareOptions) -> Result<PathBuf> {
    let settings = clip_settings(opts)?;
    let recorded = |dir: &Path| std::fs::read_to_string(dir.join(CLIP_SETTINGS)).ok();
    let current = opts.out_dir.join("clips");
    let name = match recorded(&current) {
        Some(earlier) if earlier != settings => "clips.next",
        _ => "clips",
    };
    if let Some(link) = symlink_in(&opts.out_dir, name) {
        bail!("{}: a symbolic link; prepare writes only inside --out {} (remove the link, or give the real folder as --out)", link.display(), opts.out_dir.display());
    }
    let dir = opts.out_dir.join(name);
    if dir != current {
        println!("[prepare] the clips in {} were made with other settings: writing new ones into {}, swapped in when all are written", current.display(), dir.display());
        if dir.exists() && recorded(&dir).as_deref() != Some(settings.as_str()) {
            std::fs::remove_dir_all(&dir).with_context(|| format!("cannot remove the unfinished rewrite {}", dir.display()))?;
        }
    }
    crate::util::create_dir_all(&dir)?;
    write_atomic(&dir.join(CLIP_SETTINGS), settings.as_bytes())?;
    Ok(dir)
}

fn prepare_video(
    opts: &PrepareOptions,
    clips: &Path,
    meta: Option<&Ego4dVideo>,
    uid: &str,
    narrations: &[Narration],
    bar: &crate::progress::Progress,
    reused: &AtomicUsize,
) -> (Vec<ClipRecord>, SkipReport) {
    let mut skips = SkipReport::default();
    let skip_all = |skips: &mut SkipReport, reason: &str| {
        for n in narrations {
            skips.add(reason, format!("{uid}@{:.2}s", n.time_sec));
        }
        bar.inc(narrations.len() as u64);
        (Vec::new(), std::mem::take(skips))
    };
    // uids become paths: one that could leave its folder is skipped, never joined.
    if !crate::util::is_safe_name(uid) {
        return skip_all(&mut skips, "unsafe video_uid (not [A-Za-z0-9_.-]+)");
    }
    let Some(meta) = meta else { return skip_all(&mut skips, "video not in ego4d.json") };
    // A link planted where the video's clip folder goes would make its clips land outside --out.
    if symlink_in(clips, uid).is_some() {
        return skip_all(&mut skips, "clip folder is a symbolic link (refused: it leaves --out)");
    }
    let path = opts.raw_root.join(&opts.video_subdir).join(format!("{uid}.mp4"));
    if !path.is_file() {
        return skip_all(&mut skips, "video file missing");
    }
    let mut reader = match VideoReader::open(&path, 1) {
        Ok(r) => r,
        Err(_) => return skip_all(&mut skips, "video unreadable"),
    };
    // The file is the truth when it disagrees with ego4d.json.
    let duration = match (reader.info().duration_sec, meta.duration_sec) {
        (file, listed) if file > 0.0 && listed > 0.0 => file.min(listed),
        (file, _) if file > 0.0 => file,
        (_, listed) => listed,
    };
    let (kept, too_late): (Vec<&Narration>, Vec<&Narration>) = narrations.iter().partition(|n| n.time_sec < duration);
    for n in &too_late {
        skips.add("narration past end of video", format!("{uid}@{:.2}s", n.time_sec));
    }
    bar.inc(too_late.len() as u64);
    let times: Vec<f64> = kept.iter().map(|n| n.time_sec).collect();
    let windows = clip_windows(&times, duration, opts.min_clip_sec, opts.max_clip_sec);
    let mut records = Vec::new();
    for (n, (start, end)) in kept.into_iter().zip(windows) {
        if !crate::util::is_safe_name(&n.annotation_uid) {
            skips.add("unsafe annotation_uid (not [A-Za-z0-9_.-]+)", format!("{uid}@{:.2}s: {:?}", n.time_sec, n.annotation_uid));
            bar.inc(1);
            continue;
        }
        match prepare_clip(opts, clips, &mut reader, n, start, end) {
            Ok((record, was_reused)) => {
                if was_reused {
                    reused.fetch_add(1, Ordering::Relaxed);
                }
                records.push(record);
            }
            Err(e) => skips.add("clip decode failed", format!("{uid}@{:.2}s: {e:#}", n.time_sec)),
        }
        bar.inc(1);
    }
    (records, skips)
}

fn prepare_clip(
    opts: &PrepareOptions,
    clips: &Path,
    reader: &mut VideoReader,
    n: &Narration,
    start: f64,
    end: f64,
) -> Result<(ClipRecord, bool)> {
    let rel = format!("clips/{}/{}.mp4", n.video_uid, n.annotation_uid);
    let path = clips.join(&n.video_uid).join(format!("{}.mp4", n.annotation_uid));
    let frames = (((end - start) * opts.fps as f64).floor() as usize).max(1);
    let (width, height) = FrameSize::ShortSide(opts.short_side).resolve(reader.info().width, reader.info().height);
    let record = ClipRecord {
        clip: rel,
        video_uid: n.video_uid.clone(),
        annotation_uid: n.annotation_uid.clone(),
        start_sec: start,
        end_sec: end,
        narration_sec: n.time_sec,
        fps: opts.fps as f64,
        frames,
        width,
        height,
        caption: n.caption.clone(),
    };
    if is_complete_clip(&path, frames, (width, height)) {
        return Ok((record, true));
    }
    let times: Vec<f64> = (0..frames).map(|k| start + k as f64 / opts.fps as f64).collect();
    let images = reader.frames_at(&times, FrameSize::Exact(width, height))?;
    crate::util::create_dir_all(path.parent().expect("clip has a parent"))?;
    let tmp = path.with_extension("partial.mp4");
    // A leftover partial file, or a link planted in its place, is removed, never written through.
    if std::fs::symlink_metadata(&tmp).is_ok() {
        std::fs::remove_file(&tmp)?;
    }
    let mut writer = VideoWriter::create(&tmp, width, height, opts.fps, opts.keyframe_interval)?;
    for image in &images {
        writer.push(image)?;
    }
    writer.finish()?;
    crate::util::fsync_file(&tmp)?;
    std::fs::rename(&tmp, &path)?;
    Ok((record, false))
}

/// `dir/name` when it is a symbolic link.
fn symlink_in(dir: &Path, name: &str) -> Option<std::path::PathBuf> {
    let path = dir.join(name);
    std::fs::symlink_metadata(&path).is_ok_and(|m| m.file_type().is_symlink()).then_some(path)
}

/// A clip from an earlier run (made with these settings, `clips_folder`)
/// counts as done when it opens and holds the expected frames at the expected size.
fn is_complete_clip(path: &Path, frames: usize, (width, height): (u32, u32)) -> bool {
    let fits = |r: VideoReader| r.info().frames as usize == frames && (r.info().width, r.info().height) == (width, height);
    std::fs::symlink_metadata(path).is_ok_and(|m| m.is_file()) && VideoReader::open(path, 1).is_ok_and(fits)
}
