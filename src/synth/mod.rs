//! The synthetic egocentric datasets egossl makes in the raw Ego4D layout,
//! so that every pipeline runs without a download: 2-D tabletop clips with a
//! cartoon hand (`tabletop.rs`) and egocentric video of the eval's own MuJoCo
//! kitchen with the arm at work (`kitchen.rs`), and the demo dataset that
//! `egossl demo` and studies use. A wing above `eval`: the kitchen clips are
//! rendered with the simulator, its expert and its shifts; `data` below only
//! reads and loads.
pub mod kitchen;
pub mod tabletop;

use anyhow::Context;

/// What `synth` renders and the demo data is made of.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Scene {
    /// 2-D coloured objects on a textured table, a cartoon hand (tabletop.rs).
    #[default]
    Tabletop,
    /// Egocentric video of the MuJoCo FrankaKitchen, the arm at work (kitchen.rs).
    Kitchen,
}

/// `egossl synth`: a raw Ego4D-layout dataset of `scene` in `out` with its
/// probe renders; the frame size defaults to the scene's own.
pub fn write_raw(out: &std::path::Path, scene: Scene, videos: usize, seconds: f32, fps: u32, (width, height): (Option<u32>, Option<u32>), seed: u64) -> anyhow::Result<tabletop::SynthOutput> {
    use tabletop::{synthesize, write_object_probe, SynthConfig, PROBE_OBJECTS, PROBE_PER_SHAPE};
    let (default_width, default_height) = match scene {
        Scene::Kitchen => (kitchen::KITCHEN_WIDTH, kitchen::KITCHEN_HEIGHT),
        Scene::Tabletop => (384, 288),
    };
    let cfg = SynthConfig { videos, seconds, fps, width: width.unwrap_or(default_width), height: height.unwrap_or(default_height), seed };
    claim_output(out, &Request { scene, videos, seconds, fps, width: cfg.width, height: cfg.height, seed })?;
    match scene {
        Scene::Kitchen => {
            let written = kitchen::synthesize_kitchen(out, &cfg)?;
            kitchen::write_kitchen_probes(out, kitchen::PROBE_KITCHEN_ITEMS, 128, seed)?;
            Ok(written)
        }
        Scene::Tabletop => {
            let written = synthesize(out, &cfg)?;
            write_object_probe(&out.join(PROBE_OBJECTS), PROBE_PER_SHAPE, 128, seed)?;
            Ok(written)
        }
    }
}

/// What `synth` was asked for, kept in `OUT/.synth/request.json`: a rerun
/// of the same request resumes (the kitchen renders only what is missing);
/// any other `synth` into a folder that is not empty is refused, since it
/// would replace some videos and orphan the rest.
#[derive(serde::Serialize)]
struct Request {
    scene: Scene,
    videos: usize,
    seconds: f32,
    fps: u32,
    width: u32,
    height: u32,
    seed: u64,
}

fn claim_output(out: &std::path::Path, request: &Request) -> anyhow::Result<()> {
    crate::util::check_output_dir(out)?;
    let file = out.join(".synth").join("request.json");
    let wanted = serde_json::to_string_pretty(request)?;
    let empty = match std::fs::read_dir(out) {
        Ok(mut entries) => entries.next().is_none(),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => true,
        Err(e) => return Err(e).with_context(|| format!("cannot read {}", out.display())),
    };
    if !empty && std::fs::read_to_string(&file).ok().as_deref() != Some(wanted.as_str()) {
        anyhow::bail!("{}: not empty, and not an unfinished synth of these same settings; synth writes a whole dataset into a new or empty folder (give another --out, or delete this one)", out.display());
    }
    crate::util::write_atomic(&file, wanted.as_bytes())
}

/// The demo dataset in `dir`: a synthetic raw Ego4D layout (`raw/`, 15
/// videos of 30 s of `scene`, plus the learning check's probe renders)
/// prepared into `clips/` at 128 px; each part is skipped when present
/// (a half-rendered kitchen set resumes). Returns the manifest.
pub fn demo_dataset(dir: &std::path::Path, scene: Scene) -> anyhow::Result<std::path::PathBuf> {
    use tabletop::{synthesize, write_object_probe, SynthConfig, PROBE_OBJECTS, PROBE_PER_SHAPE, SHAPES};
    let raw = dir.join("raw");
    if raw.join("narration.json").is_file() {
        println!("[data] synthetic raw dataset present: {}", raw.display());
    } else if scene == Scene::Kitchen {
        println!("[data] rendering an egocentric kitchen dataset in the raw Ego4D layout in {}", raw.display());
        let cfg = SynthConfig { videos: 15, seconds: 30.0, width: kitchen::KITCHEN_WIDTH, height: kitchen::KITCHEN_HEIGHT, ..SynthConfig::default() };
        let out = kitchen::synthesize_kitchen(&raw, &cfg)?;
        println!("[data] {} videos, {} narrations to keep", out.video_uids.len(), out.clean_narrations);
    } else {
        println!("[data] synthesising a raw Ego4D-layout dataset in {}", raw.display());
        let out = synthesize(&raw, &SynthConfig { videos: 15, seconds: 30.0, ..SynthConfig::default() })?;
        println!("[data] {} videos, {} narrations to keep", out.video_uids.len(), out.clean_narrations);
    }
    if scene == Scene::Kitchen {
        let labels = raw.join(kitchen::PROBE_KITCHEN_DOOR).join("labels.csv");
        if std::fs::read_to_string(&labels).map(|l| l.lines().count()).unwrap_or(0) != 1 + kitchen::PROBE_KITCHEN_ITEMS {
            let n = kitchen::write_kitchen_probes(&raw, kitchen::PROBE_KITCHEN_ITEMS, 128, 7)?;
            println!("[data] wrote {n} kitchen probe renders to {}/probe_kitchen_*", raw.display());
        }
    } else {
        let objects = raw.join(PROBE_OBJECTS);
        let labels = std::fs::read_to_string(objects.join("labels.csv")).unwrap_or_default();
        // Older probe sets lack the pattern and table labels or have fewer renders: rewrite them.
        let current = labels.lines().next().is_some_and(|h| h.ends_with(",table")) && labels.lines().count() == 1 + SHAPES.len() * PROBE_PER_SHAPE;
        if !current {
            let n = write_object_probe(&objects, PROBE_PER_SHAPE, 128, 7)?;
            println!("[data] wrote {n} single-object probe renders to {}", objects.display());
        }
    }
    let clips = dir.join("clips");
    let mut opts = crate::data::prepare::PrepareOptions::new(&raw, &clips);
    opts.short_side = 128;
    let summary = crate::data::prepare::prepare(&opts)?;
    println!("[data] prepared {} clips ({} reused) -> {}", summary.clips, summary.reused, clips.join(crate::data::prepare::MANIFEST).display());
    println!("[data] caption rules dropped {}, video problems skipped {}", summary.dropped.total(), summary.skipped.total());
    Ok(clips.join(crate::data::prepare::MANIFEST))
}
