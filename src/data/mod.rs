//! Data: Ego4D annotations, video I/O, the synthetic dataset, `prepare`,
//! R3M frame folders, augmentations and the parallel loader.
pub mod augment;
pub mod ego4d;
pub mod frames;
pub mod loader;
pub mod prepare;
pub mod synth;
pub mod synth_kitchen;
pub mod video;

/// What `synth` renders and the demo data is made of.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Scene {
    /// 2-D coloured objects on a textured table, a cartoon hand (synth.rs).
    #[default]
    Tabletop,
    /// Egocentric video of the MuJoCo FrankaKitchen, the arm at work (synth_kitchen.rs).
    Kitchen,
}

/// The demo dataset in `dir`: a synthetic raw Ego4D layout (`raw/`, 15
/// videos of 30 s of `scene`, plus the learning check's probe renders)
/// prepared into `clips/` at 128 px; each part is skipped when present
/// (a half-rendered kitchen set resumes). Returns the manifest.
pub fn demo_dataset(dir: &std::path::Path, scene: Scene) -> anyhow::Result<std::path::PathBuf> {
    use synth::{synthesize, write_object_probe, SynthConfig, PROBE_OBJECTS, PROBE_PER_SHAPE, SHAPES};
    let raw = dir.join("raw");
    if raw.join("narration.json").is_file() {
        println!("[data] synthetic raw dataset present: {}", raw.display());
    } else if scene == Scene::Kitchen {
        println!("[data] rendering an egocentric kitchen dataset in the raw Ego4D layout in {}", raw.display());
        let cfg = SynthConfig { videos: 15, seconds: 30.0, width: synth_kitchen::KITCHEN_WIDTH, height: synth_kitchen::KITCHEN_HEIGHT, ..SynthConfig::default() };
        let out = synth_kitchen::synthesize_kitchen(&raw, &cfg)?;
        println!("[data] {} videos, {} narrations to keep", out.video_uids.len(), out.clean_narrations);
    } else {
        println!("[data] synthesising a raw Ego4D-layout dataset in {}", raw.display());
        let out = synthesize(&raw, &SynthConfig { videos: 15, seconds: 30.0, ..SynthConfig::default() })?;
        println!("[data] {} videos, {} narrations to keep", out.video_uids.len(), out.clean_narrations);
    }
    if scene == Scene::Kitchen {
        let labels = raw.join(synth_kitchen::PROBE_KITCHEN_DOOR).join("labels.csv");
        if std::fs::read_to_string(&labels).map(|l| l.lines().count()).unwrap_or(0) != 1 + synth_kitchen::PROBE_KITCHEN_ITEMS {
            let n = synth_kitchen::write_kitchen_probes(&raw, synth_kitchen::PROBE_KITCHEN_ITEMS, 128, 7)?;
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
    let mut opts = prepare::PrepareOptions::new(&raw, &clips);
    opts.short_side = 128;
    let summary = prepare::prepare(&opts)?;
    println!("[data] prepared {} clips ({} reused) -> {}", summary.clips, summary.reused, clips.join(prepare::MANIFEST).display());
    println!("[data] caption rules dropped {}, video problems skipped {}", summary.dropped.total(), summary.skipped.total());
    Ok(clips.join(prepare::MANIFEST))
}
