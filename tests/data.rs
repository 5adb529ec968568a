//! The data pipeline on real inputs: FFmpeg-encoded videos, synthetic
//! Ego4D layouts, JPEG frame folders.

mod common;

use std::collections::BTreeSet;
use std::path::Path;
use std::sync::Arc;

use egossl::data::augment::{
    gaussian_blur, hsv_to_rgb, normalise_into, rgb_to_hsv, sample_crop, CropSpec, IMAGENET_MEAN, IMAGENET_STD,
};
use egossl::data::ego4d::{clip_windows, load_annotations, split_actor, Actor, NarrationRules};
use egossl::data::frames::read_frame_manifest;
use egossl::data::loader::{
    r3m_indices, ClipSource, FrameDraw, FrameFolders, Loader, LoaderConfig, PreparedClips, SampleSpec,
};
use egossl::data::prepare::{prepare, read_manifest, MANIFEST};
use egossl::data::video::{FrameSize, VideoReader, VideoWriter};
use image::{Rgb, RgbImage};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

// ---------------------------------------------------------------- video

/// A frame whose index is written as 8 binary blocks (white = 1), each
/// 16x16 pixels, so it survives lossy compression.
fn coded_frame(index: u32) -> RgbImage {
    RgbImage::from_fn(128, 32, |x, y| {
        let bit = (x / 16) as u32;
        let on = y < 16 && (index >> bit) & 1 == 1;
        let v = if on { 250 } else { 5 };
        Rgb([v, v, v])
    })
}

fn read_code(img: &RgbImage) -> u32 {
    (0..8).map(|bit| if img.get_pixel(bit * 16 + 8, 8)[0] > 128 { 1 << bit } else { 0 }).sum()
}

fn coded_video(path: &Path, frames: u32, fps: u32, gop: u32) {
    let mut w = VideoWriter::create(path, 128, 32, fps, gop).unwrap();
    for i in 0..frames {
        w.push(&coded_frame(i)).unwrap();
    }
    w.finish().unwrap();
}

#[test]
fn decodes_exact_frames_at_timestamps_after_seeking() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("coded.mp4");
    coded_video(&path, 120, 10, 30);
    let mut r = VideoReader::open(&path, 1).unwrap();
    assert_eq!(r.info().frames, 120);
    assert!((r.info().fps - 10.0).abs() < 1e-6);
    assert!((r.info().duration_sec - 12.0).abs() < 0.11, "{:?}", r.info());
    // Forward, backward and mid-GOP seeks; times between frames give the earlier frame.
    for (times, want) in [
        (vec![0.0, 0.1, 0.2], vec![0, 1, 2]),
        (vec![9.05, 9.5, 11.9], vec![90, 95, 119]),
        (vec![3.3, 3.35, 4.0], vec![33, 33, 40]),
        (vec![0.55], vec![5]),
        (vec![5.95, 7.01], vec![59, 70]),
        // Within a quarter frame of the next frame counts as that frame (timestamp rounding).
        (vec![5.99], vec![60]),
    ] {
        let frames = r.frames_at(&times, FrameSize::Native).unwrap();
        let got: Vec<u32> = frames.iter().map(read_code).collect();
        assert_eq!(got, want, "times {times:?}");
    }
    // Past the end: the last frame.
    let last = r.frames_at(&[30.0], FrameSize::Native).unwrap();
    assert_eq!(read_code(&last[0]), 119);
}

#[test]
fn sparse_frames_skip_the_gops_in_between_and_match_a_full_decode() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("gop5.mp4");
    coded_video(&path, 100, 10, 5);
    // R3M-like draws: first, last and three frames in between, one per GOP at most.
    for (times, want) in [
        (vec![0.1, 2.3, 4.4, 7.7, 9.9], vec![1, 23, 44, 77, 99]),
        (vec![0.0, 0.4, 0.5, 5.0, 5.1], vec![0, 4, 5, 50, 51]),
        (vec![3.0, 3.0, 8.45, 9.42], vec![30, 30, 84, 94]),
    ] {
        let mut r = VideoReader::open(&path, 1).unwrap();
        let got: Vec<u32> = r.frames_at(&times, FrameSize::Native).unwrap().iter().map(read_code).collect();
        assert_eq!(got, want, "times {times:?}");
        // Each wanted frame costs at most its GOP's leading frames (plus one
        // look-ahead frame that shows where the frame on screen ends).
        let bound = 2 * 5 * times.len() as u64;
        assert!(r.decoded_frames() <= bound, "{} frames decoded for {times:?}", r.decoded_frames());
    }
    let mut r = VideoReader::open(&path, 1).unwrap();
    r.frames_at(&[0.1, 9.9], FrameSize::Native).unwrap();
    assert!(r.decoded_frames() <= 8, "first and last frame decoded {} frames, not the 100 between", r.decoded_frames());
}

#[test]
fn videos_with_b_frames_give_the_frame_on_screen_dense_and_sparse() {
    // Camera and Ego4D videos reorder frames (B-frames: decode order is not
    // display order); prepare reads them densely, the loader sparsely.
    let dir = tempfile::tempdir().unwrap();
    for (bframes, gop) in [(3, 12), (2, 60)] {
        let path = dir.path().join(format!("b{bframes}_g{gop}.mp4"));
        let made = std::process::Command::new(".deps/venv/bin/python")
            .args(["tests/python/bframes_video.py", path.to_str().unwrap(), &bframes.to_string(), &gop.to_string()])
            .output()
            .unwrap();
        assert!(made.status.success(), "{}", String::from_utf8_lossy(&made.stderr));
        let dense: Vec<f64> = (0..80).map(|i| i as f64 * 3.0 / 30.0).collect();
        for (times, want) in [
            (dense.clone(), (0..80).map(|i| i * 3).collect::<Vec<u32>>()),
            (vec![0.0, 1.0, 2.5, 2.5333, 7.9], vec![0, 30, 75, 76, 237]),
            (vec![0.4, 0.45, 3.9, 4.0, 6.1], vec![12, 13, 117, 120, 183]),
        ] {
            let mut r = VideoReader::open(&path, 1).unwrap();
            let got: Vec<u32> = r.frames_at(&times, FrameSize::Native).unwrap().iter().map(read_code).collect();
            assert_eq!(got, want, "b-frames {bframes}, gop {gop}, times {:?}", &times[..times.len().min(6)]);
        }
    }
}

#[test]
fn short_side_resize_keeps_aspect_and_even_sizes() {
    assert_eq!(FrameSize::ShortSide(64).resolve(384, 288), (86, 64));
    assert_eq!(FrameSize::ShortSide(256).resolve(1920, 1080), (456, 256));
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("coded.mp4");
    coded_video(&path, 5, 10, 5);
    let mut r = VideoReader::open(&path, 1).unwrap();
    let f = r.frames_at(&[0.0], FrameSize::ShortSide(16)).unwrap();
    assert_eq!(f[0].dimensions(), (64, 16));
}

#[test]
fn truncated_and_garbage_videos_are_errors_not_crashes() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("coded.mp4");
    coded_video(&path, 60, 10, 10);
    let bytes = std::fs::read(&path).unwrap();
    let truncated = dir.path().join("truncated.mp4");
    std::fs::write(&truncated, &bytes[..bytes.len() / 3]).unwrap();
    let garbage = dir.path().join("garbage.mp4");
    std::fs::write(&garbage, (0..50_000u32).map(|i| (i * 7919 % 251) as u8).collect::<Vec<_>>()).unwrap();
    let empty = dir.path().join("empty.mp4");
    std::fs::write(&empty, b"").unwrap();
    for p in [&truncated, &garbage, &empty] {
        let result = VideoReader::open(p, 1).and_then(|mut r| r.frames_at(&[0.0, 5.5], FrameSize::Native));
        assert!(result.is_err(), "{} should fail", p.display());
    }
    assert!(VideoReader::open(&dir.path().join("missing.mp4"), 1).is_err());
}

// ---------------------------------------------------------- annotations

#[test]
fn narration_prefixes_are_split() {
    assert_eq!(split_actor("#C C picks up the red cube"), (Actor::CameraWearer, "picks up the red cube".into()));
    assert_eq!(split_actor("#O man X opens the door."), (Actor::Other, "man X opens the door".into()));
    assert_eq!(split_actor("C cuts the onion"), (Actor::CameraWearer, "cuts the onion".into()));
    assert_eq!(split_actor("#C C looks #unsure"), (Actor::CameraWearer, "looks".into()));
    assert_eq!(split_actor("#C C "), (Actor::CameraWearer, "".into()));
    assert_eq!(split_actor("stirs the pot"), (Actor::Unspecified, "stirs the pot".into()));
}

fn write_annotations(dir: &Path, ego4d: &str, narration: &str) {
    std::fs::write(dir.join("ego4d.json"), ego4d).unwrap();
    std::fs::write(dir.join("narration.json"), narration).unwrap();
}

const EGO4D: &str = r#"{"videos": [{"video_uid": "v1", "duration_sec": 30.0, "video_metadata": {"fps": 30.0}, "extra": 1}]}"#;

#[test]
fn narrations_are_cleaned_as_documented() {
    let dir = tempfile::tempdir().unwrap();
    let n = |t: f64, text: &str, uid: &str| format!(r#"{{"timestamp_sec": {t}, "timestamp_frame": {}, "narration_text": "{text}", "annotation_uid": "{uid}"}}"#, (t * 30.0) as i64);
    let narration = format!(
        r#"{{"v1": {{"status": "complete",
            "narration_pass_1": {{"narrations": [{}, {}, {}, {}], "summaries": [{{"summary_text": "x"}}]}},
            "narration_pass_2": {{"narrations": [{}, {}, {}, {}]}} }}}}"#,
        n(1.0, "#C C picks up a cup", "a"),
        n(5.0, "#C C looks around #unsure", "b"),
        n(9.0, "#O man Y waves", "c"),
        n(12.0, "", "d"),
        n(1.4, "#C C picks up a cup", "e"),  // duplicate of a (0.4 s later)
        n(3.0, "#C C picks up a cup", "f"),  // same text, 2 s later: kept
        n(20.0, "#C C puts the cup down", "g"),
        n(25.0, "#C C opens the drawer", "a"), // a slip: a's uid again, at another time
    );
    write_annotations(dir.path(), EGO4D, &narration);
    let ann = load_annotations(dir.path(), &NarrationRules::default()).unwrap();
    let kept: Vec<(&str, f64)> = ann.narrations.iter().map(|n| (n.annotation_uid.as_str(), n.time_sec)).collect();
    assert_eq!(kept, vec![("a", 1.0), ("f", 3.0), ("c", 9.0), ("g", 20.0)]);
    assert_eq!(ann.narrations[2].actor, Actor::Other);
    assert_eq!(ann.narrations[2].caption, "man Y waves");
    assert_eq!(ann.dropped.counts["unsure"], 1);
    assert_eq!(ann.dropped.counts["empty"], 1);
    assert_eq!(ann.dropped.counts["duplicate"], 1);
    assert_eq!(ann.dropped.counts["repeated annotation_uid"], 1, "one clip per uid: the repeat would take a's frames");
    assert_eq!(ann.videos["v1"].video_metadata.as_ref().unwrap().fps, Some(30.0));

    let rules = NarrationRules { keep_unsure: true, keep_other: false, dedup_window_sec: 0.0 };
    let ann = load_annotations(dir.path(), &rules).unwrap();
    let kept: Vec<&str> = ann.narrations.iter().map(|n| n.annotation_uid.as_str()).collect();
    assert_eq!(kept, vec!["a", "e", "f", "b", "g"]);
    assert_eq!(ann.narrations[3].caption, "looks around");
}

#[test]
fn malformed_annotation_files_are_errors_not_panics() {
    let narr_ok = r#"{"v1": {"narration_pass_1": {"narrations": []}}}"#;
    let cases = [
        ("{", narr_ok, "ego4d.json"),
        (r#"{"videos": [{"video_uid": "v1"}]}"#, narr_ok, "ego4d.json"),
        (r#"{"clips": []}"#, narr_ok, "ego4d.json"),
        (EGO4D, "[1, 2]", "narration.json"),
        (EGO4D, r#"{"v1": {"narration_pass_1": {"narrations": [{"timestamp_sec": "soon", "annotation_uid": "x"}]}}}"#, "narration.json"),
        (EGO4D, r##"{"v1": {"narration_pass_1": {"narrations": [{"narration_text": "#C C x"}]}}}"##, "narration.json"),
    ];
    for (ego, narr, file) in cases {
        let dir = tempfile::tempdir().unwrap();
        write_annotations(dir.path(), ego, narr);
        let e = load_annotations(dir.path(), &NarrationRules::default()).err().expect("must fail");
        assert!(format!("{e:#}").contains(file), "{e:#}");
    }
    let dir = tempfile::tempdir().unwrap();
    assert!(load_annotations(dir.path(), &NarrationRules::default()).is_err());
}

#[test]
fn clip_windows_follow_the_documented_rule() {
    // Narrations at 2, 3, 10 s in a 11 s video, min 1 s, max 4 s.
    let w = clip_windows(&[2.0, 3.0, 10.0], 11.0, 1.0, 4.0);
    // 2 s: back max/2 = 2 -> 0; forward half way to 3 -> 2.5; length 2.5.
    assert_eq!(w[0], (0.0, 2.5));
    // 3 s: back 0.5 -> 2.5, forward min(3.5, 2) -> 5.0.
    assert_eq!(w[1], (2.5, 5.0));
    // 10 s: back min(3.5, 2) -> 8; forward 2 -> clamped to the video end 11.
    assert_eq!(w[2], (8.0, 11.0));
    // Two narrations 0.4 s apart: each window grows to min_len around its narration.
    let w = clip_windows(&[5.0, 5.4], 20.0, 1.0, 4.0);
    assert!((w[0].0 - 3.0).abs() < 1e-9 && (w[0].1 - 5.2).abs() < 1e-9, "{w:?}");
    assert!((w[1].0 - 5.2).abs() < 1e-9 && (w[1].1 - 7.4).abs() < 1e-9, "{w:?}");
    let w = clip_windows(&[5.0, 5.2, 5.4], 20.0, 1.0, 4.0);
    assert!(((w[1].1 - w[1].0) - 1.0).abs() < 1e-9, "{w:?}");
}

#[test]
fn r3m_frame_manifests_parse_and_reject_bad_rows() {
    let dir = tempfile::tempdir().unwrap();
    let m = dir.path().join("manifest.csv");
    std::fs::write(&m, "path,len,txt\nclips/a,10,#C C opens the drawer\nclips/b,5,C picks a cup\nclips/c,3,\n").unwrap();
    let clips = read_frame_manifest(&m).unwrap();
    assert_eq!(clips.len(), 3);
    assert_eq!(clips[0].caption, "opens the drawer");
    assert_eq!(clips[1].caption, "picks a cup");
    assert_eq!(clips[2].caption, "");
    assert_eq!(clips[0].dir, dir.path().join("clips/a"));
    for (text, needle) in [
        ("path,txt\na,x\n", "missing column `len`"),
        ("path,len,txt\na,ten,x\n", "line 2"),
        ("path,len,txt\na,0,x\n", "at least 1"),
    ] {
        std::fs::write(&m, text).unwrap();
        let e = format!("{:#}", read_frame_manifest(&m).unwrap_err());
        assert!(e.contains(needle), "{e}");
    }
}

// -------------------------------------------------------------- prepare

#[test]
fn prepare_makes_one_clip_per_kept_narration() {
    let dir = tempfile::tempdir().unwrap();
    let (manifest, synth, summary) = common::prepared(dir.path());
    let records = read_manifest(&manifest).unwrap();
    assert_eq!(records.len(), synth.clean_narrations);
    assert_eq!(summary.skipped.total(), 0);
    // Captions and times match the narration file after cleaning.
    let ann = load_annotations(&dir.path().join("raw"), &NarrationRules::default()).unwrap();
    assert_eq!(ann.narrations.len(), records.len());
    for (n, r) in ann.narrations.iter().zip(&records) {
        assert_eq!((&n.caption, &n.annotation_uid, n.time_sec), (&r.caption, &r.annotation_uid, r.narration_sec));
        assert!(r.start_sec <= r.narration_sec && r.narration_sec <= r.end_sec, "{r:?}");
        assert!(r.end_sec - r.start_sec <= 4.0 + 1e-9, "{r:?}");
        assert_eq!(r.frames, ((r.end_sec - r.start_sec) * 10.0).floor() as usize);
        assert_eq!((r.width, r.height), (86, 64));
        let reader = VideoReader::open(&manifest.parent().unwrap().join(&r.clip), 1).unwrap();
        assert_eq!(reader.info().frames as usize, r.frames);
    }
    assert!(records.iter().any(|r| r.caption.starts_with("a man walks")), "#O narrations are kept");
}

#[test]
fn prepare_skips_missing_corrupt_and_short_videos_and_reports_why() {
    let dir = tempfile::tempdir().unwrap();
    let synth = common::synth_raw(dir.path());
    let videos = dir.path().join("raw/v2/full_scale");
    let [a, b] = [&synth.video_uids[0], &synth.video_uids[1]];
    std::fs::write(videos.join(format!("{a}.mp4")), b"not a video at all").unwrap();
    std::fs::remove_file(videos.join(format!("{b}.mp4"))).unwrap();
    // A narration of a video that is not in ego4d.json, and one past a video's end.
    let narr_path = dir.path().join("raw/narration.json");
    let mut narr: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&narr_path).unwrap()).unwrap();
    narr["ghost"] = serde_json::json!({"narration_pass_1": {"narrations": [
        {"timestamp_sec": 1.0, "narration_text": "#C C waves", "annotation_uid": "g1"}]}});
    std::fs::write(&narr_path, narr.to_string()).unwrap();
    let summary = prepare(&common::prepare_opts(dir.path())).unwrap();
    assert_eq!(summary.clips, 0);
    let per_video = synth.clean_narrations / 2;
    assert!(summary.skipped.counts["video unreadable"] >= 1);
    assert!(summary.skipped.counts["video file missing"] >= 1);
    assert_eq!(summary.skipped.counts["video unreadable"] + summary.skipped.counts["video file missing"], synth.clean_narrations, "{per_video}");
    assert_eq!(summary.skipped.counts["video not in ego4d.json"], 1);
    assert!(summary.skipped.summary().contains("ghost@1.00s"));

    // Past the end: ego4d.json says 9 s but a narration sits at 50 s.
    let dir = tempfile::tempdir().unwrap();
    let synth = common::synth_raw(dir.path());
    let mut narr: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&narr_path_in(dir.path())).unwrap()).unwrap();
    narr[&synth.video_uids[0]]["narration_pass_1"]["narrations"].as_array_mut().unwrap().push(
        serde_json::json!({"timestamp_sec": 50.0, "narration_text": "#C C leaves", "annotation_uid": "late"}));
    std::fs::write(narr_path_in(dir.path()), narr.to_string()).unwrap();
    let summary = prepare(&common::prepare_opts(dir.path())).unwrap();
    assert_eq!(summary.skipped.counts["narration past end of video"], 1);
    assert_eq!(summary.clips, synth.clean_narrations);
}

fn narr_path_in(dir: &Path) -> std::path::PathBuf {
    dir.join("raw/narration.json")
}

#[test]
fn killed_prepare_resumes_to_the_same_manifest() {
    let clean = tempfile::tempdir().unwrap();
    let (clean_manifest, _, _) = common::prepared(clean.path());
    let clean_text = std::fs::read_to_string(&clean_manifest).unwrap();

    let dir = tempfile::tempdir().unwrap();
    common::synth_raw(dir.path());
    let opts = common::prepare_opts(dir.path());
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_egossl"))
        .args(["prepare", "--short-side", "64", "--workers", "1", "--raw"])
        .arg(&opts.raw_root)
        .arg("--out")
        .arg(&opts.out_dir)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    // Kill it once the first clip is done, mid-run.
    let start = std::time::Instant::now();
    loop {
        let done = walk(&opts.out_dir.join("clips")).iter().filter(|p| p.extension().is_some_and(|e| e == "mp4") && !p.to_string_lossy().contains("partial")).count();
        if done >= 1 || start.elapsed().as_secs() > 60 {
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    let killed_early = !opts.out_dir.join(MANIFEST).exists();
    // Also leave a half-written clip where a later clip would go.
    let any_clip = walk(&opts.out_dir.join("clips")).into_iter().find(|p| p.extension().is_some_and(|e| e == "mp4")).unwrap();
    std::fs::write(any_clip.with_file_name("zzzz.partial.mp4"), b"half").unwrap();

    let summary = prepare(&opts).unwrap();
    let text = std::fs::read_to_string(opts.out_dir.join(MANIFEST)).unwrap();
    assert_eq!(text, clean_text);
    if killed_early {
        assert!(summary.reused >= 1 && summary.written >= 1, "{summary:?}");
    }
    // A second rerun reuses everything.
    let again = prepare(&opts).unwrap();
    assert_eq!((again.written, again.reused), (0, again.clips));
}

/// Reuse is keyed by everything that decides a clip: a prepare at another
/// short side into the same folder writes every clip anew (beside the old
/// ones, swapped in when all are done), so the manifest states the sizes the
/// clips have; the same settings again reuse them all.
#[test]
fn a_prepare_with_other_settings_rewrites_the_clips_instead_of_reusing_them() {
    let dir = tempfile::tempdir().unwrap();
    let (manifest, _, first) = common::prepared(dir.path());
    let mut opts = common::prepare_opts(dir.path());
    opts.short_side = 32;
    let second = prepare(&opts).unwrap();
    assert_eq!((second.written, second.reused), (second.clips, 0), "clips made at short side 64 were reused at 32");
    assert_eq!(second.clips, first.clips);
    for record in read_manifest(&manifest).unwrap() {
        let info = VideoReader::open(&opts.out_dir.join(&record.clip), 1).unwrap().info().clone();
        assert_eq!((info.width, info.height), (record.width, record.height), "{}: the manifest states another size than the clip's", record.clip);
        assert_eq!(record.width.min(record.height), 32);
    }
    for aside in ["clips.next", "clips.old"] {
        assert!(!opts.out_dir.join(aside).exists(), "{aside} left behind");
    }
    let third = prepare(&opts).unwrap();
    assert_eq!((third.written, third.reused), (0, third.clips));
}

/// A manifest's clip that is a link inside the dataset pointing out of it is
/// refused where it resolves, as a `..` path is; a link that stays inside is read.
#[test]
fn a_manifest_clip_linking_outside_the_dataset_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let (manifest, _, _) = common::prepared(dir.path());
    let records = read_manifest(&manifest).unwrap();
    let (first, second) = (dir.path().join("clips").join(&records[0].clip), dir.path().join("clips").join(&records[1].clip));
    let outside = dir.path().join("outside.mp4");
    std::fs::rename(&first, &outside).unwrap();
    std::os::unix::fs::symlink(&outside, &first).unwrap();
    let err = format!("{:#}", read_manifest(&manifest).unwrap_err());
    assert!(err.contains("outside the dataset folder") && err.contains(&records[0].clip), "{err}");
    std::fs::remove_file(&first).unwrap();
    std::os::unix::fs::symlink(&second, &first).unwrap();
    assert_eq!(read_manifest(&manifest).unwrap().len(), records.len(), "a link inside the dataset is fine");
}

fn walk(dir: &Path) -> Vec<std::path::PathBuf> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir(dir).into_iter().flatten().flatten() {
        let p = entry.path();
        if p.is_dir() {
            out.extend(walk(&p));
        } else {
            out.push(p);
        }
    }
    out
}

// -------------------------------------------------------- augmentations

#[test]
fn crop_scales_and_ratios_stay_in_range() {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    for (spec, (w, h)) in [
        (egossl::objectives::dino::global_crop_1(224, [0.4, 1.0]), (456u32, 256u32)),
        (egossl::objectives::dino::local_crop(96, [0.05, 0.4]), (456, 256)),
        (egossl::objectives::mae::crop(224), (256, 256)),
    ] {
        let mut flips = 0;
        for _ in 0..2000 {
            let b = sample_crop(&mut rng, w, h, &spec);
            assert!(b.x + b.w <= w && b.y + b.h <= h);
            let area = b.area_fraction(w, h);
            let ratio = b.w as f32 / b.h as f32;
            // Rounding to whole pixels moves the area by at most a pixel row/column.
            let slack = (b.w + b.h + 1) as f32 / (w * h) as f32;
            let fallback = b.w == w.min((h as f32 * 4.0 / 3.0) as u32);
            assert!(
                fallback || (area >= spec.scale[0] - slack && area <= spec.scale[1] + slack),
                "area {area} outside {:?}",
                spec.scale
            );
            assert!(fallback || (ratio > 0.74 && ratio < 1.35), "ratio {ratio}");
            flips += b.flip as u32;
        }
        let expected = 2000.0 * spec.flip_p;
        assert!((flips as f32 - expected).abs() < 120.0, "flips {flips} vs {expected}");
    }
}

#[test]
fn normalisation_is_imagenet_mean_std() {
    let pixels: Vec<f32> = (0..4 * 4).flat_map(|_| [0.2f32, 0.5, 0.9]).collect();
    let mut out = vec![0.0; 48];
    normalise_into(&pixels, &mut out);
    assert_eq!(out.len(), 48);
    for c in 0..3 {
        let want = ([0.2, 0.5, 0.9][c] - IMAGENET_MEAN[c]) / IMAGENET_STD[c];
        assert!(out[c * 16..(c + 1) * 16].iter().all(|v| (v - want).abs() < 1e-6));
    }
    // CHW order: channel planes, not interleaved.
    assert!((out[0] - (0.2 - 0.485) / 0.229).abs() < 1e-6);
    assert!((out[16] - (0.5 - 0.456) / 0.224).abs() < 1e-6);
}

#[test]
fn hsv_conversion_and_blur_match_hand_values() {
    assert_eq!(rgb_to_hsv(1.0, 0.0, 0.0), (0.0, 1.0, 1.0));
    let (h, s, v) = rgb_to_hsv(0.0, 0.5, 0.0);
    assert!((h - 1.0 / 3.0).abs() < 1e-6 && s == 1.0 && v == 0.5);
    let (h, _, _) = rgb_to_hsv(0.0, 0.0, 1.0);
    assert!((h - 2.0 / 3.0).abs() < 1e-6);
    let (r, g, b) = hsv_to_rgb(0.5, 1.0, 1.0); // cyan
    assert!((r, g, b) == (0.0, 1.0, 1.0));
    // Blur keeps a constant image constant and spreads a single bright pixel
    // with Gaussian weights: the centre keeps (w0 / sum w)^2.
    let mut constant = vec![0.3f32; 9 * 9 * 3];
    gaussian_blur(&mut constant, 9, 9, 1.0);
    assert!(constant.iter().all(|v| (v - 0.3).abs() < 1e-6));
    let mut spot = vec![0.0f32; 15 * 15 * 3];
    spot[(7 * 15 + 7) * 3] = 1.0;
    gaussian_blur(&mut spot, 15, 15, 1.0);
    let norm: f32 = (-3..=3).map(|i: i32| (-(i * i) as f32 / 2.0).exp()).sum();
    assert!((spot[(7 * 15 + 7) * 3] - (1.0 / norm).powi(2)).abs() < 1e-6);
    assert!((spot.iter().sum::<f32>() - 1.0).abs() < 1e-5);
}

/// A frame-folder dataset of `clips` clips x `frames` JPEGs, each clip one
/// flat colour (so shared crops give identical frames) plus a gradient.
fn frame_folders(dir: &Path, clips: usize, frames: usize, moving: bool) -> std::path::PathBuf {
    let mut csv = String::from("path,len,txt\n");
    for c in 0..clips {
        let clip_dir = dir.join(format!("c{c}"));
        std::fs::create_dir_all(&clip_dir).unwrap();
        for f in 0..frames {
            let shift = if moving { f as u32 * 7 } else { 0 };
            let img = RgbImage::from_fn(96, 64, |x, y| Rgb([((x + shift) * 2) as u8, (y * 3) as u8, (c * 40) as u8]));
            img.save(clip_dir.join(format!("{:06}.jpg", f + 1))).unwrap();
        }
        csv.push_str(&format!("c{c},{frames},#C C does thing {c}\n"));
    }
    let m = dir.join("manifest.csv");
    std::fs::write(&m, csv).unwrap();
    m
}

fn loader(source: Arc<dyn ClipSource>, spec: SampleSpec, batch: usize, workers: usize, rank: usize, world: usize) -> Loader {
    let cfg = LoaderConfig { batch_size: batch, workers, prefetch: 2, seed: 11, rank, world_size: world, drop_last: false };
    Loader::new(source, spec, cfg).unwrap()
}

#[test]
fn rctraj_applies_one_crop_to_all_frames() {
    let dir = tempfile::tempdir().unwrap();
    let m = frame_folders(dir.path(), 4, 12, false);
    let source: Arc<dyn ClipSource> = Arc::new(FrameFolders::open(&m).unwrap());
    let crop = egossl::objectives::r3m::crop(32);
    let shared = SampleSpec { frames: FrameDraw::R3m { alpha: 0.2 }, crops: vec![crop.clone()], shared_crop: true, caption: true };
    let batch = loader(source.clone(), shared.clone(), 4, 2, 0, 1).epoch(0, 0).next().unwrap().unwrap();
    let v = &batch.views[0];
    assert_eq!(v.size(), vec![4, 5, 3, 32, 32]);
    for f in 1..5 {
        let diff = (v.narrow(1, f, 1) - v.narrow(1, 0, 1)).abs().max().double_value(&[]);
        assert!(diff < 1e-6, "frame {f} cropped differently ({diff})");
    }
    assert_eq!(batch.captions.len(), 4);
    assert!(batch.captions.iter().all(|c| c.starts_with("does thing")));
    // Without sharing, the frames of an item are cropped independently.
    let independent = SampleSpec { shared_crop: false, ..shared };
    let batch = loader(source, independent, 4, 2, 0, 1).epoch(0, 0).next().unwrap().unwrap();
    let v = &batch.views[0];
    let diff = (v.narrow(1, 1, 1) - v.narrow(1, 0, 1)).abs().max().double_value(&[]);
    assert!(diff > 0.05);
}

#[test]
fn r3m_frame_indices_obey_their_inequalities() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    for len in [3usize, 4, 10, 50, 200] {
        for _ in 0..2000 {
            let i = r3m_indices(&mut rng, len, 0.2).unwrap();
            let (e0, eg, s0, s1, s2) = (i[0] + 1, i[1] + 1, i[2] + 1, i[3] + 1, i[4] + 1); // 1-based as in R3M
            let t = len as f32;
            assert!(e0 >= 1 && (e0 as f32) < (1.0 + 0.2 * t).max(2.0), "e0 {e0} len {len}");
            assert!(eg < len && (eg as f32) >= ((0.8 * t).floor() - 1.0).max(1.0).min(t - 1.0), "eg {eg} len {len}");
            assert!(s0 >= 1 && s0 < s1 && s1 <= s2 && s2 <= len, "{s0} {s1} {s2} len {len}");
            assert!(s1 >= 2);
        }
    }
    assert!(r3m_indices(&mut rng, 2, 0.2).is_err());
}

// --------------------------------------------------------------- loader

#[test]
fn every_clip_is_visited_once_per_epoch_across_ranks() {
    let dir = tempfile::tempdir().unwrap();
    let m = frame_folders(dir.path(), 11, 3, true);
    let source: Arc<dyn ClipSource> = Arc::new(FrameFolders::open(&m).unwrap());
    let spec = SampleSpec { frames: FrameDraw::Single, crops: vec![CropSpec::plain(16, [0.5, 1.0])], shared_crop: false, caption: false };
    for epoch in 0..2u64 {
        let mut seen = Vec::new();
        for rank in 0..3 {
            let l = loader(source.clone(), spec.clone(), 2, 1, rank, 3);
            for batch in l.epoch(epoch, 0) {
                seen.extend(batch.unwrap().clip_index);
            }
        }
        let unique: BTreeSet<usize> = seen.iter().copied().collect();
        assert_eq!(seen.len(), 11, "epoch {epoch}: {seen:?}");
        assert_eq!(unique.len(), 11);
    }
    let l = loader(source, spec, 2, 1, 0, 1);
    assert_ne!(l.epoch_order(0), l.epoch_order(1), "epochs are reshuffled");
}

#[test]
fn batches_are_identical_across_worker_counts_and_runs() {
    let dir = tempfile::tempdir().unwrap();
    let (manifest, _, _) = common::prepared(dir.path());
    let source: Arc<dyn ClipSource> = Arc::new(PreparedClips::open(&manifest, 1).unwrap());
    let spec = egossl::objectives::dino::sample_spec(&egossl::objectives::dino::DinoConfig {
        global_size: 32, local_size: 16, local_crops: 2, ..Default::default()
    });
    let collect = |workers: usize| {
        loader(source.clone(), spec.clone(), 3, workers, 0, 1).epoch(1, 0).take(2).map(|b| b.unwrap()).collect::<Vec<_>>()
    };
    let (a, b, c) = (collect(1), collect(2), collect(2));
    for ((x, y), z) in a.iter().zip(&b).zip(&c) {
        assert_eq!(x.clip_index, y.clip_index);
        assert_eq!(x.frame_index, y.frame_index);
        assert_eq!(x.views.len(), 4);
        for ((vx, vy), vz) in x.views.iter().zip(&y.views).zip(&z.views) {
            assert_eq!(vx.size()[0], 3);
            assert!(vx.equal(vy) && vy.equal(vz));
        }
    }
    // A different seed gives different crops.
    let cfg = LoaderConfig { batch_size: 3, workers: 1, prefetch: 1, seed: 12, rank: 0, world_size: 1, drop_last: false };
    let other = Loader::new(source, spec, cfg).unwrap().epoch(1, 0).next().unwrap().unwrap();
    assert!(!other.views[0].equal(&a[0].views[0]));
}

#[test]
fn a_corrupt_clip_is_skipped_and_counted_not_fatal() {
    let dir = tempfile::tempdir().unwrap();
    let (manifest, _, _) = common::prepared(dir.path());
    let records = read_manifest(&manifest).unwrap();
    std::fs::write(manifest.parent().unwrap().join(&records[0].clip), b"corrupt").unwrap();
    let source: Arc<dyn ClipSource> = Arc::new(PreparedClips::open(&manifest, 1).unwrap());
    let spec = SampleSpec { frames: FrameDraw::Single, crops: vec![CropSpec::plain(16, [0.5, 1.0])], shared_crop: false, caption: false };
    let l = loader(source, spec, 4, 2, 0, 1);
    let items: usize = l.epoch(0, 0).map(|b| b.unwrap().clip_index.len()).sum();
    assert_eq!(items, records.len(), "the bad clip is replaced, batch sizes kept");
    assert_eq!(l.stats.skipped.load(std::sync::atomic::Ordering::Relaxed), 1);
    assert!(l.stats.skipped_names.lock().unwrap()[0].contains(&records[0].clip));
}

#[test]
fn loader_output_matches_normalisation_statistics() {
    // Flat grey frames: every output value is (g - mean) / std exactly.
    let dir = tempfile::tempdir().unwrap();
    let clip = dir.path().join("g");
    std::fs::create_dir_all(&clip).unwrap();
    for f in 0..3 {
        RgbImage::from_pixel(40, 30, Rgb([128, 128, 128])).save(clip.join(format!("{:06}.jpg", f + 1))).unwrap();
    }
    std::fs::write(dir.path().join("manifest.csv"), "path,len,txt\ng,3,x\n").unwrap();
    let source: Arc<dyn ClipSource> = Arc::new(FrameFolders::open(&dir.path().join("manifest.csv")).unwrap());
    let spec = SampleSpec { frames: FrameDraw::Single, crops: vec![egossl::objectives::mae::crop(24)], shared_crop: false, caption: false };
    let b = loader(source, spec, 1, 1, 0, 1).epoch(0, 0).next().unwrap().unwrap();
    let v = b.views[0].view([3, 24 * 24]);
    for c in 0..3 {
        let want = (128.0 / 255.0 - IMAGENET_MEAN[c] as f64) / IMAGENET_STD[c] as f64;
        let got = v.get(c as i64);
        assert!((got.mean(tch::Kind::Float).double_value(&[]) - want).abs() < 0.02, "channel {c}");
        assert!(got.std(false).double_value(&[]) < 0.02);
    }
}

// ---------------------------------------------------------------- probes

#[test]
fn object_probe_renders_carry_every_label_and_an_unknown_label_is_named() {
    use egossl::synth::tabletop::{write_object_probe, SHAPES, TABLES};
    use egossl::probe::ProbeSet;
    let dir = tempfile::tempdir().unwrap();
    assert_eq!(write_object_probe(dir.path(), 3, 32, 1).unwrap(), 15);
    let csv = std::fs::read_to_string(dir.path().join("labels.csv")).unwrap();
    assert_eq!(csv.lines().next(), Some("file,shape,colour,pattern,table"));
    let tables = ProbeSet::from_object_renders(dir.path(), 1.0, "table").unwrap();
    assert_eq!(tables.images.len(), 15);
    assert!(tables.labels.iter().all(|l| TABLES.contains(&l.as_str())), "{:?}", tables.labels);
    assert_eq!(tables.is_test.iter().filter(|t| **t).count(), 5, "every third image is held out");
    let shapes = ProbeSet::from_object_renders(dir.path(), 2.0, "shape").unwrap();
    assert_eq!(shapes.labels.iter().collect::<BTreeSet<_>>().len(), SHAPES.len());
    assert_eq!(shapes.images[0].dimensions(), (16, 16), "zoom 2 keeps the central half");
    let err = ProbeSet::from_object_renders(dir.path(), 1.0, "material").err().unwrap().to_string();
    assert!(err.contains("no label 'material'") && err.contains("shape, colour, pattern, table"), "{err}");
    // A renders-only label asked of clips is an error, not a silent probe of shape.
    let err = ProbeSet::from_clips(&dir.path().join("manifest.jsonl"), egossl::probe::ProbeLabel::Pattern).err().unwrap().to_string();
    assert!(err.contains("`pattern`") && err.contains("--objects"), "{err}");
}

/// Two classes that differ only along a low-variance axis, next to a
/// high-variance nuisance axis: cosine k-NN follows the nuisance, the
/// (standardised) linear probe finds the class axis.
#[test]
fn the_linear_probe_finds_a_low_variance_class_axis_that_knn_misses() {
    use egossl::probe::{knn_on_embeddings, linear_on_embeddings, ProbeSet};
    let n = 90;
    let labels: Vec<String> = (0..n).map(|i| if (i / 2) % 2 == 0 { "a" } else { "b" }.to_owned()).collect();
    let rows: Vec<f32> = (0..n)
        .flat_map(|i| {
            let class = if labels[i] == "a" { 1.0 } else { -1.0 };
            [10.0, 6.0 * ((i as f32) * 2.39).sin(), 0.05 * class]
        })
        .collect();
    let emb = tch::Tensor::from_slice(&rows).view([n as i64, 3]);
    let emb = &emb / emb.norm_scalaropt_dim(2, [1i64].as_slice(), true);
    let set = ProbeSet { images: Vec::new(), labels, is_test: (0..n).map(|i| i % 3 == 2).collect(), description: "hand-made".into() };
    let knn = knn_on_embeddings(&emb, &set).unwrap();
    let linear = linear_on_embeddings(&emb, &set).unwrap();
    assert_eq!((knn.test_items, knn.train_items), (30, 60));
    assert_eq!(linear.accuracy, 1.0, "linear {linear:?}");
    assert!(knn.accuracy < 0.8, "k-NN should follow the nuisance axis: {knn:?}");
}

#[test]
fn effective_rank_counts_the_directions_the_variance_uses() {
    use egossl::probe::effective_rank;
    // Four points at +-1 on two axes of a 5-d space: two directions of equal variance.
    let two = tch::Tensor::from_slice(&[1.0f32, 0., 0., 0., 0., -1., 0., 0., 0., 0., 0., 1., 0., 0., 0., 0., -1., 0., 0., 0.]).view([4, 5]);
    assert!((effective_rank(&two) - 2.0).abs() < 1e-4, "{}", effective_rank(&two));
    // A constant offset does not count (embeddings are centred); one axis only: rank 1.
    let one = tch::Tensor::from_slice(&[3.0f32, 5.0, -1.0, 5.0, 1.0, 5.0, 7.0, 5.0]).view([4, 2]);
    assert!((effective_rank(&one) - 1.0).abs() < 1e-4, "{}", effective_rank(&one));
    // Variances 4:1 on two axes: exp(-(0.8 ln 0.8 + 0.2 ln 0.2)) = 1.649.
    let skewed = tch::Tensor::from_slice(&[2.0f32, 0., -2., 0., 0., 1., 0., -1.]).view([4, 2]);
    assert!((effective_rank(&skewed) - 1.6494).abs() < 1e-3, "{}", effective_rank(&skewed));
}

#[test]
fn uids_that_would_leave_their_folders_are_skipped_and_counted() {
    let dir = tempfile::tempdir().unwrap();
    let synth = common::synth_raw(dir.path());
    let mut narr: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(narr_path_in(dir.path())).unwrap()).unwrap();
    narr["../../u"] = serde_json::json!({"narration_pass_1": {"narrations": [
        {"timestamp_sec": 1.0, "narration_text": "#C C waves", "annotation_uid": "fine"}]}});
    narr[&synth.video_uids[0]]["narration_pass_1"]["narrations"].as_array_mut().unwrap().push(
        serde_json::json!({"timestamp_sec": 2.5, "narration_text": "#C C opens the drawer", "annotation_uid": "../../../../x"}));
    std::fs::write(narr_path_in(dir.path()), narr.to_string()).unwrap();
    let opts = common::prepare_opts(dir.path());
    let summary = prepare(&opts).unwrap();
    assert_eq!(summary.skipped.counts["unsafe video_uid (not [A-Za-z0-9_.-]+)"], 1, "{:?}", summary.skipped.counts);
    assert_eq!(summary.skipped.counts["unsafe annotation_uid (not [A-Za-z0-9_.-]+)"], 1, "{:?}", summary.skipped.counts);
    assert_eq!(summary.clips, synth.clean_narrations, "the other clips are still prepared");
    // Nothing was written outside the output folder.
    let outside: Vec<_> = walk(dir.path()).into_iter().filter(|p| p.extension().is_some_and(|e| e == "mp4") && !p.starts_with(&opts.out_dir) && !p.starts_with(dir.path().join("raw"))).collect();
    assert!(outside.is_empty(), "{outside:?}");
    let escaped = opts.out_dir.join("clips").join(&synth.video_uids[0]).join("../../../../x.mp4");
    assert!(!escaped.exists(), "{} was written", escaped.display());
}

#[test]
fn manifest_records_with_no_frames_too_many_no_frame_rate_or_an_escaping_path_are_errors_naming_line_and_field() {
    let dir = tempfile::tempdir().unwrap();
    let (manifest, _, _) = common::prepared(dir.path());
    let text = std::fs::read_to_string(&manifest).unwrap();
    let cases = [
        ("frames", serde_json::json!(0)),
        ("frames", serde_json::json!(1_000_000_000_000u64)),
        ("fps", serde_json::json!(-1.0)),
        ("fps", serde_json::json!(0.0)),
        ("clip", serde_json::json!("../../outside.mp4")),
        ("clip", serde_json::json!("/etc/passwd")),
    ];
    for (field, value) in cases {
        let mut lines: Vec<serde_json::Value> = text.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
        lines[1][field] = value.clone();
        let bad = dir.path().join("bad.jsonl");
        std::fs::write(&bad, lines.iter().map(|l| l.to_string() + "\n").collect::<String>()).unwrap();
        let err = format!("{:#}", egossl::data::prepare::read_manifest(&bad).unwrap_err());
        assert!(err.contains("bad.jsonl:2") && err.contains(&format!("field `{field}`")), "{field} = {value}: {err}");
    }
}

#[test]
fn prepare_reads_the_layout_the_ego4d_download_writes() {
    // The download tool: ROOT/ego4d.json, ROOT/v2/annotations/narration.json, ROOT/v2/full_scale/*.mp4.
    let dir = tempfile::tempdir().unwrap();
    let synth = common::synth_raw(dir.path());
    let annotations = dir.path().join("raw/v2/annotations");
    std::fs::create_dir_all(&annotations).unwrap();
    std::fs::rename(narr_path_in(dir.path()), annotations.join("narration.json")).unwrap();
    let summary = prepare(&common::prepare_opts(dir.path())).unwrap();
    assert_eq!(summary.clips, synth.clean_narrations);
    // Nowhere to be found: the error says where it looked; --narrations names the file.
    let elsewhere = dir.path().join("my_narrations.json");
    std::fs::rename(annotations.join("narration.json"), &elsewhere).unwrap();
    let err = format!("{:#}", prepare(&common::prepare_opts(dir.path())).unwrap_err());
    assert!(err.contains("v2/annotations/narration.json") && err.contains("raw/narration.json"), "{err}");
    let mut opts = common::prepare_opts(dir.path());
    opts.narrations = Some(elsewhere);
    assert_eq!(prepare(&opts).unwrap().clips, synth.clean_narrations);
}

#[test]
fn labelled_grids_scale_tiles_by_whole_factors_and_draw_their_text() {
    use egossl::figure::{wrap, Grid, Row};
    let red = image::RgbImage::from_pixel(16, 16, image::Rgb([255, 0, 0]));
    let rows = (0..2).map(|r| Row { label: format!("row {r}"), tiles: vec![red.clone(); 3] }).collect();
    let grid = Grid { title: "title".into(), headings: vec!["a".into(), "b".into(), "c".into()], rows, min_cell: 40 };
    let sheet = grid.render().unwrap();
    // 16 px tiles reach 40 px at a factor of 3: 48 px cells, 4 px apart.
    assert_eq!(sheet.width(), 4 + 3 * (48 + 4));
    let reds = sheet.pixels().filter(|p| p.0 == [255, 0, 0]).count();
    assert_eq!(reds, 6 * 48 * 48, "tiles missing, cut or blended");
    // The title, headings and row labels are drawn: dark pixels outside the tiles.
    let dark = sheet.pixels().filter(|p| p.0.iter().all(|&c| c < 100)).count();
    assert!(dark > 50, "no text drawn ({dark} dark pixels)");
    // Text that cannot fit is cut with an ellipsis; text that fits is kept whole.
    let cut = wrap("a rather long heading that cannot fit", 12, 60, 1);
    assert_eq!(cut.len(), 1);
    assert!(cut[0].ends_with('…') && cut[0].starts_with("a rather"), "{cut:?}");
    assert_eq!(wrap("short", 12, 200, 2), vec!["short".to_owned()]);
    assert_eq!(wrap("two words", 12, 40, 2).len(), 2);
}

// ---------------------------------------------------------------- kitchen corpus

fn kitchen_cfg(seed: u64) -> egossl::synth::tabletop::SynthConfig {
    egossl::synth::tabletop::SynthConfig { videos: 2, seconds: 9.0, fps: 15, width: 64, height: 48, seed }
}

/// Every frame of every video under `root`, decoded.
fn decoded_videos(root: &Path) -> Vec<Vec<RgbImage>> {
    let mut files: Vec<_> = std::fs::read_dir(root.join("v2/full_scale")).unwrap().flatten().map(|e| e.path()).collect();
    files.sort();
    files
        .iter()
        .map(|f| {
            let mut reader = VideoReader::open(f, 1).unwrap();
            let n = reader.info().frames as usize;
            let fps = reader.info().fps;
            reader.frames_at(&(0..n).map(|i| i as f64 / fps).collect::<Vec<_>>(), FrameSize::Native).unwrap()
        })
        .collect()
}

#[test]
fn the_kitchen_corpus_is_deterministic_resumable_and_its_narrations_survive_prepare() {
    use egossl::synth::kitchen::synthesize_kitchen;
    let dir = tempfile::tempdir().unwrap();
    let (a, b, c) = (dir.path().join("a"), dir.path().join("b"), dir.path().join("c"));
    let out = synthesize_kitchen(&a, &kitchen_cfg(0)).unwrap();
    synthesize_kitchen(&b, &kitchen_cfg(0)).unwrap();
    synthesize_kitchen(&c, &kitchen_cfg(1)).unwrap();
    let read = |d: &Path, f: &str| std::fs::read_to_string(d.join(f)).unwrap();
    assert_eq!(read(&a, "narration.json"), read(&b, "narration.json"));
    assert_eq!(read(&a, "ego4d.json"), read(&b, "ego4d.json"));
    let frames = decoded_videos(&a);
    assert_eq!(frames.len(), 2);
    assert!(frames.iter().all(|v| v.len() == 9 * 15 && v[0].dimensions() == (64, 48)));
    assert!(frames == decoded_videos(&b), "the same seed rendered other frames");
    assert_ne!(read(&a, "narration.json"), read(&c, "narration.json"), "another seed gave the same corpus");

    // Narrations: Ego4D's two passes; the arm's actions in the fixture vocabulary, plus the awkward cases.
    let narration: serde_json::Value = serde_json::from_str(&read(&a, "narration.json")).unwrap();
    let texts = |pass: &str| -> Vec<String> {
        narration.as_object().unwrap().values().flat_map(|v| v[pass]["narrations"].as_array().unwrap().iter().map(|n| n["narration_text"].as_str().unwrap().to_owned())).collect()
    };
    let (pass1, pass2) = (texts("narration_pass_1"), texts("narration_pass_2"));
    assert!(!pass1.is_empty() && pass1.iter().all(|t| t.starts_with("#C C ") && ["opens", "closes", "turns", "switches", "pushes", "pulls"].iter().any(|v| t[5..].starts_with(v))), "{pass1:?}");
    let duplicates = pass2.iter().filter(|t| pass1.contains(t)).count();
    assert_eq!(pass2.iter().filter(|t| t.starts_with("#O ")).count(), 2);

    // prepare keeps each action and #O narration, drops one #unsure and one empty per video and the duplicates.
    let clips = dir.path().join("clips");
    let mut opts = egossl::data::prepare::PrepareOptions::new(&a, &clips);
    opts.short_side = 48;
    let summary = prepare(&opts).unwrap();
    assert_eq!((summary.clips, out.clean_narrations), (pass1.len() + 2, pass1.len() + 2));
    assert_eq!((summary.dropped.counts["unsure"], summary.dropped.counts["empty"]), (2, 2));
    assert_eq!(summary.dropped.counts.get("duplicate").copied().unwrap_or(0), duplicates);
    assert_eq!(summary.skipped.total(), 0);

    // A killed render resumes: a missing video is rendered again, identically; the other is not touched.
    let mut videos: Vec<_> = std::fs::read_dir(a.join("v2/full_scale")).unwrap().flatten().map(|e| e.path()).collect();
    videos.sort();
    let kept_mtime = std::fs::metadata(&videos[1]).unwrap().modified().unwrap();
    std::fs::remove_file(&videos[0]).unwrap();
    synthesize_kitchen(&a, &kitchen_cfg(0)).unwrap();
    assert_eq!(std::fs::metadata(&videos[1]).unwrap().modified().unwrap(), kept_mtime, "a finished video was rendered again");
    assert!(decoded_videos(&a) == frames);
    assert_eq!(read(&a, "narration.json"), read(&b, "narration.json"));
}

#[test]
fn kitchen_looks_never_take_a_shifts_door_texture_or_lighting() {
    use egossl::synth::kitchen::{angle_deg, look_for, scene_light_dirs, SHIFT_MARGIN_DEG};
    use egossl::eval::kitchen::Kitchen;
    use egossl::eval::kitchen::shifts::{apply, Baseline};
    use egossl::eval::shifts::Shift;
    let mut env = Kitchen::new(16).unwrap();
    let base = Baseline::of(&env);
    let scene_dirs = scene_light_dirs(&env);
    let texture = |env: &Kitchen, mat: usize| env.model().mat_texid()[mat];
    // What each shift sets, read off the scene after the real shift code ran.
    let mut shifted_dirs: Vec<(Shift, usize, [f64; 3])> = Vec::new();
    let mut shift_doors: Vec<(Shift, i32, Vec<i32>)> = Vec::new();
    let mut switched_off: Vec<(Shift, usize)> = Vec::new();
    for shift in Shift::ALL.into_iter().filter(|s| *s != Shift::None) {
        apply(&mut env, &base, shift).unwrap();
        let m = env.model();
        for (i, d) in m.light_dir().iter().enumerate() {
            if angle_deg(*d, scene_dirs[i]) > 1e-6 {
                shifted_dirs.push((shift, i, *d));
            }
            if !m.light_active()[i] {
                switched_off.push((shift, i));
            }
        }
        if shift.is_texture() {
            let mat = m.geom_matid()[env.door_geom];
            shift_doors.push((shift, mat, texture(&env, mat as usize).to_vec()));
        }
    }
    apply(&mut env, &base, Shift::None).unwrap();
    assert_eq!(shift_doors.len(), 3, "wood, metal and tile retexture the door");
    assert!(shifted_dirs.iter().any(|(s, _, _)| *s == Shift::Darker) && shifted_dirs.iter().any(|(s, _, _)| *s == Shift::CastLeft));
    let mut closest = f64::MAX;
    let mut materials = BTreeSet::new();
    for seed in 0..500 {
        let look = look_for(seed, &scene_dirs);
        let door = env.material(&look.door_material).unwrap() as i32;
        materials.insert(look.door_material.clone());
        for (shift, mat, tex) in &shift_doors {
            assert_ne!(door, *mat, "seed {seed}: the door got {shift:?}'s material");
            let own = texture(&env, door as usize);
            assert!(tex.iter().all(|t| *t < 0 || !own.contains(t)), "seed {seed}: the door's material carries {shift:?}'s texture");
        }
        for (shift, light, dir) in &shifted_dirs {
            let angle = angle_deg(look.light_dirs[*light], *dir);
            closest = closest.min(angle);
            assert!(angle > SHIFT_MARGIN_DEG, "seed {seed}: light {light} within {angle:.1} deg of {shift:?}");
        }
        assert!(look.light_dirs.iter().zip(&scene_dirs).all(|(d, s)| angle_deg(*d, *s) <= egossl::synth::kitchen::LIGHT_TILT_MAX_DEG + 1e-9));
    }
    assert!(materials.len() >= 4, "the door pool is not drawn from: {materials:?}");
    // `darker` switches a light off; a kitchen never does.
    assert!(!switched_off.is_empty());
    for seed in 0..20 {
        let mut kitchen = Kitchen::new(16).unwrap();
        look_for(seed, &scene_dirs).apply(&mut kitchen).unwrap();
        assert!(kitchen.model().light_active().iter().all(|a| *a), "seed {seed}: a light was switched off");
    }
    assert!(closest < 60.0, "no look came near any shift ({closest:.1} deg): the check checks nothing");
}

#[test]
fn kitchen_probe_renders_carry_every_class() {
    let dir = tempfile::tempdir().unwrap();
    egossl::synth::kitchen::write_kitchen_probes(dir.path(), 30, 32, 0).unwrap();
    for (folder, label, classes) in [("probe_kitchen_door", "door", 3), ("probe_kitchen_fixture", "fixture", 4)] {
        let set = egossl::probe::ProbeSet::from_object_renders(&dir.path().join(folder), 1.0, label).unwrap();
        assert_eq!(set.images.len(), 30);
        assert!(set.images.iter().all(|i| i.dimensions() == (32, 32)));
        let seen: BTreeSet<&String> = set.labels.iter().collect();
        assert!(seen.len() >= classes, "{folder}: classes {seen:?}");
    }
}

#[test]
fn the_pytorch_reference_loader_reads_the_same_clips_in_the_specs_shapes() {
    // benches/reference/loader.py asserts every batch's shapes against the
    // spec egossl hands it; a wrong spec reading fails the command.
    let dir = tempfile::tempdir().unwrap();
    let (manifest, _, _) = common::prepared(dir.path());
    for kind in ["r3m", "dino"] {
        let objective = egossl::objectives::ObjectiveConfig::named(kind).unwrap();
        let (ours, theirs) = egossl::bench::loader(&manifest, &objective, 2, 1, 2, 32, true).unwrap();
        assert!(ours > 0.0 && theirs.is_some_and(|r| r > 0.0), "{kind}: {ours} vs {theirs:?}");
    }
}

/// The kitchen corpus never shows a distractor: every kitchen look leaves the
/// distractor geoms in the hidden group, and a synth frame is the same
/// picture whether or not the distractors exist in the model.
#[test]
fn kitchen_looks_never_draw_a_distractor() {
    use egossl::eval::kitchen::{Kitchen, HIDDEN_GROUP};
    use egossl::synth::kitchen::{look_for, scene_light_dirs};
    let mut env = Kitchen::new(32).unwrap();
    let scene_dirs = scene_light_dirs(&env);
    assert_eq!(env.distractor_geoms.len(), egossl::eval::kitchen::DISTRACTORS.len());
    for seed in 0..50 {
        look_for(seed, &scene_dirs).apply(&mut env).unwrap();
        for &g in &env.distractor_geoms {
            assert_eq!(env.model().geom_group()[g], HIDDEN_GROUP, "look {seed}: distractor geom {g} is drawn");
        }
    }
}

/// Links planted under `--out` are never written through: a linked `clips/`
/// is an error, a linked video folder is skipped and counted, a link in a
/// partial clip's place is replaced; nothing lands in the link targets.
#[test]
fn links_planted_under_the_output_folder_are_not_written_through() {
    let dir = tempfile::tempdir().unwrap();
    let synth = common::synth_raw(dir.path());
    let opts = common::prepare_opts(dir.path());
    let elsewhere = dir.path().join("elsewhere");
    std::fs::create_dir_all(&elsewhere).unwrap();
    std::fs::create_dir_all(&opts.out_dir).unwrap();
    std::os::unix::fs::symlink(&elsewhere, opts.out_dir.join("clips")).unwrap();
    let err = format!("{:#}", prepare(&opts).unwrap_err());
    assert!(err.contains("symbolic link") && err.contains("clips"), "{err}");
    std::fs::remove_file(opts.out_dir.join("clips")).unwrap();
    std::fs::create_dir_all(opts.out_dir.join("clips")).unwrap();
    std::os::unix::fs::symlink(&elsewhere, opts.out_dir.join("clips").join(&synth.video_uids[0])).unwrap();
    let summary = prepare(&opts).unwrap();
    assert!(summary.skipped.counts.get("clip folder is a symbolic link (refused: it leaves --out)").is_some_and(|&n| n > 0), "{:?}", summary.skipped.counts);
    assert!(summary.clips > 0, "the other video is still prepared");
    assert_eq!(std::fs::read_dir(&elsewhere).unwrap().count(), 0, "a clip was written through the link");
    // A link in place of a clip's partial file: removed, the clip written in the dataset.
    let second = opts.out_dir.join("clips").join(&synth.video_uids[1]);
    let first_clip = std::fs::read_dir(&second).unwrap().flatten().map(|e| e.path()).find(|p| p.extension().is_some_and(|e| e == "mp4")).unwrap();
    std::fs::remove_file(&first_clip).unwrap();
    let target = elsewhere.join("victim.txt");
    std::fs::write(&target, b"keep").unwrap();
    std::os::unix::fs::symlink(&target, first_clip.with_extension("partial.mp4")).unwrap();
    prepare(&opts).unwrap();
    assert_eq!(std::fs::read(&target).unwrap(), b"keep", "the link's target was written");
    assert!(std::fs::symlink_metadata(&first_clip).unwrap().is_file(), "the clip is a real file in the dataset");
}

/// A non-UTF-8 output folder (Linux allows any bytes but `/` and NUL) is prepared, not a panic.
#[test]
fn a_non_utf8_output_folder_is_handled_as_bytes() {
    use std::os::unix::ffi::OsStrExt;
    let dir = tempfile::tempdir().unwrap();
    common::synth_raw(dir.path());
    let mut opts = common::prepare_opts(dir.path());
    opts.out_dir = dir.path().join(std::ffi::OsStr::from_bytes(b"clips-\xff\xfe"));
    let summary = prepare(&opts).unwrap();
    assert!(summary.clips > 0);
    let records = egossl::data::prepare::read_manifest(&opts.out_dir.join(egossl::data::prepare::MANIFEST)).unwrap();
    let reader = egossl::data::video::VideoReader::open(&opts.out_dir.join(&records[0].clip), 1).unwrap();
    assert_eq!(reader.info().frames as usize, records[0].frames);
}
