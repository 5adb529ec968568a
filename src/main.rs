//! The `egossl` command line: one subcommand per verb, each a thin call
//! into the library.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};

use egossl::config::Recipe;
use egossl::encoder::import::PublicLayout;
use egossl::encoder::{Encoder, Pooling};
use egossl::objectives::Network;
use egossl::data::ego4d::NarrationRules;
use egossl::objectives::ObjectiveConfig;
use egossl::train::TrainOptions;
use egossl::data::prepare::{prepare, PrepareOptions, MANIFEST};
use egossl::probe::{ProbeLabel, ProbeSource};

#[derive(Parser)]
#[command(
    name = "egossl",
    version,
    about = "Self-supervised pretraining on egocentric video, evaluated on FrankaKitchen",
    after_help = "From a checkout: `./egossl demo` runs the main job, `./egossl test` the test suite (docs/COMMANDS.md)."
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Write a small synthetic dataset in the raw Ego4D layout.
    Synth {
        /// Output folder, new or empty (gets ego4d.json, narration.json, v2/full_scale/*.mp4).
        #[arg(long)]
        out: PathBuf,
        /// tabletop (2-D objects and a hand) or kitchen (egocentric FrankaKitchen video; docs/DATA.md).
        #[arg(long, value_enum, default_value_t = egossl::synth::Scene::Tabletop)]
        scene: egossl::synth::Scene,
        /// Videos to write.
        #[arg(long, default_value_t = 6, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..=10_000))]
        videos: usize,
        /// Seconds per video.
        #[arg(long, default_value_t = 24.0, value_parser = synth_seconds)]
        seconds: f32,
        /// Frames per second of the written videos.
        #[arg(long, default_value_t = 15, value_parser = clap::value_parser!(u32).range(1..=120))]
        fps: u32,
        /// Frame width, even (default 384 tabletop, 256 kitchen).
        #[arg(long, value_parser = synth_side)]
        width: Option<u32>,
        /// Frame height, even (default 288 tabletop, 192 kitchen).
        #[arg(long, value_parser = synth_side)]
        height: Option<u32>,
        /// Seed of the scenes, their motion and their narrations.
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// Cut the raw Ego4D layout into one short clip per kept narration.
    Prepare {
        /// The Ego4D download's folder: ego4d.json (ROOT, ROOT/v2), narration.json (ROOT, ROOT/v2/annotations, ROOT/v1/annotations) and the videos.
        #[arg(long)]
        raw: PathBuf,
        /// The narration file, where it is somewhere else.
        #[arg(long)]
        narrations: Option<PathBuf>,
        /// Output folder (clips/, manifest.jsonl, prepare.json).
        #[arg(long)]
        out: PathBuf,
        /// Video folder relative to --raw.
        #[arg(long, default_value = "v2/full_scale")]
        video_subdir: PathBuf,
        /// Clips' shorter side in pixels (scaled, aspect kept).
        #[arg(long, default_value_t = 256, value_parser = clap::value_parser!(u32).range(16..=4096))]
        short_side: u32,
        /// Clips' frames per second.
        #[arg(long, default_value_t = 10, value_parser = clap::value_parser!(u32).range(1..=120))]
        fps: u32,
        /// Shortest clip in seconds (a narration's window, half way to its neighbours, is widened to it).
        #[arg(long, default_value_t = 1.0, value_parser = clip_seconds)]
        min_clip_sec: f64,
        /// Longest clip in seconds (a wider window is cut to it, around its narration).
        #[arg(long, default_value_t = 4.0, value_parser = clip_seconds)]
        max_clip_sec: f64,
        /// Frames between keyframes in the written clips (seeking cost vs size).
        #[arg(long, default_value_t = 5)]
        keyframe_interval: u32,
        /// Keep narrations tagged #unsure (dropped by default).
        #[arg(long)]
        keep_unsure: bool,
        /// Drop #O (other person) narrations (kept by default).
        #[arg(long)]
        drop_other: bool,
        /// Narrations of one video with the same text within this many seconds are kept once.
        #[arg(long, default_value_t = 1.0, value_parser = dedup_seconds)]
        dedup_window_sec: f64,
        /// Worker threads (default: all cores).
        #[arg(long)]
        workers: Option<usize>,
    },
    /// Pretrain an encoder as a recipe says; writes checkpoints/<run.name>/.
    #[command(after_help = "Examples:\n  egossl train recipes/demo_dino.toml\n  egossl train recipes/demo_mae.toml --set run.epochs=10 --set run.name=mae_short\n  egossl train recipes/demo_dino.toml --resume checkpoints/demo_dino")]
    Train {
        /// The recipe TOML (docs/RECIPES.md).
        recipe: PathBuf,
        /// Override a field: section.key=value (repeatable).
        #[arg(long = "set")]
        set: Vec<String>,
        /// Continue from a checkpoint folder or a run folder (its latest intact checkpoint).
        #[arg(long, conflicts_with = "overwrite")]
        resume: Option<PathBuf>,
        /// Start again in a run folder that already holds checkpoints: delete them and the log first.
        #[arg(long)]
        overwrite: bool,
    },
    /// MAE: a PNG grid of original / masked / reconstruction / reconstruction + visible for a few clips.
    MaeVisualize {
        /// An MAE run folder or checkpoint folder.
        run: PathBuf,
        /// The PNG to write.
        #[arg(long)]
        out: PathBuf,
        /// Clips (rows) to show.
        #[arg(long, default_value_t = 6)]
        items: usize,
        /// Masking seed.
        #[arg(long, default_value_t = 0)]
        seed: i64,
    },
    /// Learning check: k-NN probe of a run's encoder vs the same architecture at random init.
    Probe {
        /// A run folder or checkpoint folder.
        run: PathBuf,
        /// Probe on the renders in DIR with a labels.csv (synth's probe_objects/, probe_kitchen_fixture/, probe_kitchen_door/).
        #[arg(long, conflicts_with = "manifest")]
        objects: Option<PathBuf>,
        /// With --objects: keep the central 1/ZOOM of each render, so the object fills more of the frame.
        #[arg(long, default_value_t = 1.0, value_parser = zoom)]
        zoom: f32,
        /// Probe on one frame per clip of these prepared synthetic clips (default: the run recipe's data.manifest).
        #[arg(long)]
        manifest: Option<PathBuf>,
        /// What to predict: shape or colour of the (narrated) object; on object renders also pattern or table (texture); on kitchen renders (probe_kitchen_fixture/, probe_kitchen_door/) fixture or door; on clips verb or video.
        #[arg(long, value_enum, default_value_t = ProbeLabel::Shape)]
        label: ProbeLabel,
        /// ViT embedding: the CLS token (cls) or the mean of the patch tokens (mean).
        #[arg(long, value_enum, default_value_t = Pooling::Cls)]
        pooling: Pooling,
        /// DINO: which network to probe.
        #[arg(long, value_enum, default_value_t = Network::Teacher)]
        network: Network,
    },
    /// Write a run's encoder as a timm / Hugging Face hub folder: model.safetensors, config.json, README.md model card.
    #[command(after_help = "Examples:\n  egossl export checkpoints/demo_dino --out encoders/demo_dino\n  egossl export studies/study_demo/runs/dino-pre0 --out encoders/dino --results studies/study_demo/eval/results.json --row dino")]
    Export {
        /// A run folder or checkpoint folder.
        run: PathBuf,
        /// Encoder folder to write.
        #[arg(long)]
        out: PathBuf,
        /// Only `timm`: a folder `timm.create_model("local-dir:OUT", pretrained=True)` loads (ResNet weights keep torchvision's names).
        #[arg(long, value_enum, default_value_t = ExportFormat::Timm)]
        format: ExportFormat,
        /// DINO: which network (the DINO authors release the teacher).
        #[arg(long, value_enum, default_value_t = Network::Teacher)]
        network: Network,
        /// ViT embedding: CLS after the final norm, or the mean of the normed patch tokens.
        #[arg(long, value_enum, default_value_t = Pooling::Cls)]
        pooling: Pooling,
        /// An eval results.json (a study's eval/results.json or `egossl eval`'s) whose numbers the model card reports.
        #[arg(long)]
        results: Option<PathBuf>,
        /// The row of --results that is this encoder (default: the run's name).
        #[arg(long, requires = "results")]
        row: Option<String>,
        /// Replace an existing encoder folder (without it, an existing --out is an error).
        #[arg(long)]
        overwrite: bool,
    },
    /// Convert a public checkpoint (converted to safetensors, see docs/EXPORT.md) into an encoder folder.
    #[command(after_help = "Example:\n  egossl import dino dino_deitsmall16_pretrain.safetensors --out encoders/dino_vits16")]
    Import {
        /// Key layout: dino, mae, mvp (MAE's layout, MVP's 12-head ViT-S) or r3m.
        #[arg(value_enum)]
        layout: PublicLayout,
        /// The checkpoint as safetensors.
        file: PathBuf,
        /// Encoder folder to write.
        #[arg(long)]
        out: PathBuf,
        /// Replace an existing encoder folder (without it, an existing --out is an error).
        #[arg(long)]
        overwrite: bool,
    },
    /// Embeddings of images or video frames from a run, checkpoint or encoder folder.
    Embed {
        /// A run folder, checkpoint folder or encoder folder (export / import).
        source: PathBuf,
        /// Every .png / .jpg in this folder, by name.
        #[arg(long, conflicts_with = "video", required_unless_present = "video")]
        images: Option<PathBuf>,
        /// Frames of this video, sampled at --fps.
        #[arg(long)]
        video: Option<PathBuf>,
        /// With --video: frames sampled per second.
        #[arg(long, default_value_t = 1.0, value_parser = frames_per_second)]
        fps: f64,
        /// Output .safetensors (embeddings [N, D], metadata names).
        #[arg(long)]
        out: PathBuf,
        /// ViT embedding: cls or mean (default: an encoder folder's own, else cls).
        #[arg(long, value_enum)]
        pooling: Option<Pooling>,
        /// DINO: which network to embed with.
        #[arg(long, value_enum, default_value_t = Network::Teacher)]
        network: Network,
        /// Images per forward.
        #[arg(long, default_value_t = 64)]
        batch_size: usize,
        /// cpu, cuda, cuda:N or auto.
        #[arg(long, default_value = "auto")]
        device: String,
    },
    /// Run N ranks of an egossl command on this machine (torchrun's variables), e.g. `launch --nproc 2 -- train R.toml`.
    Launch {
        /// Ranks (processes) to start.
        #[arg(long, default_value_t = 2)]
        nproc: usize,
        /// MASTER_PORT (default: a free port).
        #[arg(long)]
        master_port: Option<u16>,
        /// The egossl command each rank runs.
        #[arg(last = true, required = true)]
        args: Vec<String>,
    },
    /// FrankaKitchen BC probe + shift suite on encoders (runs, checkpoints, encoder folders); docs/EVAL.md.
    #[command(after_help = "Examples:\n  egossl eval checkpoints/demo_dino --controls state blind privileged --out eval_demo\n  egossl eval encoders/dino encoders/mae --random-baseline --protocol seed_paper --out eval_paper\n  egossl eval checkpoints/demo_dino --bc-steps 400 --episodes 20 --shifts none darker wood --out eval_short")]
    Eval {
        /// Runs, checkpoints or encoder folders to compare.
        sources: Vec<PathBuf>,
        /// The probe's controls to evaluate beside them: state, blind, pixels, privileged
        /// (privileged trains its encoder into OUT/privileged first when it is not there).
        #[arg(long, num_args = 1.., value_enum)]
        controls: Vec<egossl::eval::bc::ControlName>,
        #[command(flatten)]
        protocol: egossl::eval::protocol::ProtocolArgs,
        /// Results folder (results.json, report.md, figure2.png, cells/).
        #[arg(long, default_value = "eval")]
        out: PathBuf,
        /// Cached expert demonstrations.
        #[arg(long, default_value = "datasets/kitchen_demos")]
        demos: PathBuf,
        /// Also evaluate the first encoder's architecture at random init.
        #[arg(long)]
        random_baseline: bool,
        /// Figure 3: also each ViT with only its door-attending last-block head kept (ranked on the
        /// left view of placement 0), and with one other head kept at random.
        #[arg(long)]
        head_masking: bool,
    },
    /// Per-head heat maps of a ViT's last-block CLS attention on a frame (an image, or a kitchen view with a shift).
    Attention {
        /// A run, checkpoint or encoder folder with a ViT.
        source: PathBuf,
        /// An image file; without it, a FrankaKitchen frame.
        #[arg(long)]
        image: Option<PathBuf>,
        /// Without --image: the camera.
        #[arg(long, value_enum, default_value_t = egossl::eval::kitchen::View::Left)]
        view: egossl::eval::kitchen::View,
        /// Without --image: the visual shift applied to the scene.
        #[arg(long, value_enum, default_value_t = egossl::eval::shifts::Shift::None)]
        shift: egossl::eval::shifts::Shift,
        /// The task whose fixture the heads are ranked on (and outlined).
        #[arg(long, value_enum, default_value_t = egossl::eval::kitchen::task::Task::SdoorOpen)]
        task: egossl::eval::kitchen::task::Task,
        /// Placement seed of the kitchen frame.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Show only the patches holding this fraction of each head's mass (DINO shows 0.6).
        #[arg(long, value_parser = attention_threshold)]
        threshold: Option<f64>,
        /// The PNG to write (one panel per head).
        #[arg(long)]
        out: PathBuf,
    },
    /// The seed paper's segmentation score: how well each ViT's last-block heads segment the labelled objects (Jaccard, best head per object; docs/EVAL.md).
    #[command(after_help = "Examples:\n  egossl segscore checkpoints/demo_dino --kitchen --shifts none wood\n  egossl segscore encoders/dino --voc VOCdevkit/VOC2012\n  egossl segscore encoders/dino --images my_images --labels my_label_maps")]
    Segscore {
        /// Runs, checkpoints or encoder folders with a ViT.
        #[arg(required = true)]
        encoders: Vec<PathBuf>,
        /// Folder of images (.jpg / .png), through the encoder's eval crop; those without a label map are left out.
        #[arg(long, requires = "labels", required_unless_present_any = ["kitchen", "voc"])]
        images: Option<PathBuf>,
        /// Folder of 8-bit indexed or grayscale label PNGs with the images' stems (ids; 0 background, 255 void).
        #[arg(long, requires = "images")]
        labels: Option<PathBuf>,
        /// Score on FrankaKitchen frames instead, each object (arm, kettle, the five fixtures, shown distractors) labelled by painting it in the renderer.
        #[arg(long, conflicts_with_all = ["images", "voc"])]
        kitchen: bool,
        /// Score on PASCAL VOC 2012 as the seed paper did: VOC2012's folder (ImageSets/Segmentation/val.txt's 1449 images, SegmentationClass maps), resized to 512 x 512, no crop.
        #[arg(long, conflicts_with = "images")]
        voc: Option<PathBuf>,
        /// Kitchen: the views.
        #[arg(long, value_enum, num_args = 1.., default_values_t = [egossl::eval::kitchen::View::Left, egossl::eval::kitchen::View::Right])]
        views: Vec<egossl::eval::kitchen::View>,
        /// Kitchen: the shifts (each scored apart and pooled).
        #[arg(long, value_enum, num_args = 1.., default_values_t = [egossl::eval::shifts::Shift::None])]
        shifts: Vec<egossl::eval::shifts::Shift>,
        /// Kitchen: start placements per view and shift.
        #[arg(long, default_value_t = 8, value_parser = clap::value_parser!(u64).range(1..=1000))]
        frames: u64,
        /// Kitchen: the rendered frame side (the encoder resizes to its input).
        #[arg(long, default_value_t = 128, value_parser = clap::value_parser!(u64).range(16..=1024))]
        render_size: u64,
        /// Each head's mask holds this fraction of its attention mass (the paper: 0.9).
        #[arg(long, default_value_t = 0.9, value_parser = attention_threshold)]
        threshold: f64,
        /// Results folder (segscore.json, one segscore_<encoder>.png per encoder).
        #[arg(long, default_value = "segscore")]
        out: PathBuf,
    },
    /// FrankaKitchen: render views, run the scripted expert (docs/EVAL.md).
    Kitchen {
        #[command(subcommand)]
        command: KitchenCommand,
    },
    /// Look at data: counts, caption statistics, augmented crops.
    Data {
        #[command(subcommand)]
        command: DataCommand,
    },
    /// Recipes: validate and print resolved.
    Recipe {
        #[command(subcommand)]
        command: RecipeCommand,
    },
    /// Benchmarks (numbers for docs/PERFORMANCE.md).
    Bench {
        #[command(subcommand)]
        command: BenchCommand,
    },
    /// A study: pretrain, import, evaluate and report as STUDY.toml says, reusing what exists (docs/STUDY.md).
    #[command(after_help = "Examples:\n  egossl study recipes/study_demo.toml --plan     # the grid and its time on this machine\n  egossl study recipes/study_demo.toml            # everything, resuming what exists\n  egossl study recipes/study_demo.toml --only eval # one more eval worker on the same folder\n  egossl study recipes/study_demo.toml --status   # progress from another shell")]
    Study {
        /// The study TOML (docs/STUDY.md), e.g. recipes/study_demo.toml.
        study: PathBuf,
        /// Run one stage only (each reads the previous one's outputs from the study folder).
        #[arg(long, value_enum)]
        only: Option<egossl::study::Stage>,
        /// Seconds a worker's claim outlives its last heartbeat before another worker takes it over (default `EGOSSL_LEASE_SECS`, else 600).
        #[arg(long, value_parser = parse_lease)]
        lease: Option<std::time::Duration>,
        /// Print the eval grid's progress (cells done, claimed by whom, left; cost per cell; ETA) from the study folder and exit.
        #[arg(long, conflicts_with_all = ["only", "plan"])]
        status: bool,
        /// Print the eval grid, the work it implies and its time per worker on this machine (a short calibration), and exit.
        #[arg(long, conflicts_with = "only")]
        plan: bool,
    },
    /// docs/RESULTS.md from studies' results files: one overview row per study, each row's rates, DINO's paired differences.
    #[command(after_help = "Examples:\n  egossl results docs/results --out docs/RESULTS.md\n  egossl results studies/study_demo/eval/results.json --out /tmp/results.md")]
    Results {
        /// Results files (a study's STUDY/eval/results.json, or a copy named after its study), one study each, in this
        /// order; a folder stands for its *.json files in name order.
        #[arg(required = true)]
        sources: Vec<PathBuf>,
        /// The markdown file to write (replaced whole).
        #[arg(long)]
        out: PathBuf,
    },
    /// The main job: synthesise and prepare the demo dataset, pretrain DINO on it (resuming a killed run), run the learning check, then the kitchen eval with its controls.
    Demo {
        /// Work folder for the demo's data.
        #[arg(long, default_value = "datasets/demo")]
        dir: PathBuf,
    },
}

#[derive(Subcommand)]
enum KitchenCommand {
    /// Render each view of a placement to PNGs (OUT_{view}.png) and time rendering.
    Render {
        /// File prefix: writes OUT_{view}.png per view.
        #[arg(long)]
        out: PathBuf,
        /// Placement seed (kitchen offset + arm noise); none: the nominal scene.
        #[arg(long)]
        seed: Option<u64>,
        /// Rendered frame side in pixels.
        #[arg(long = "render-size", alias = "size", default_value_t = 224, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(8..=2048))]
        size: usize,
        /// A visual shift to apply first.
        #[arg(long, value_enum, default_value_t = egossl::eval::shifts::Shift::None)]
        shift: egossl::eval::shifts::Shift,
        /// Run this task's expert first and render where it ends (the fixture opened / switched on).
        #[arg(long, value_enum)]
        task: Option<egossl::eval::kitchen::task::Task>,
    },
    /// The scripted expert's success rate over randomised starts.
    Expert {
        /// The task whose expert runs.
        #[arg(long, value_enum, default_value_t = egossl::eval::kitchen::task::Task::SdoorOpen)]
        task: egossl::eval::kitchen::task::Task,
        /// Execute the commands with this much Gaussian noise, as demos are recorded (their sigma is 0.1).
        #[arg(long, value_parser = attention_threshold)]
        noise: Option<f64>,
        /// Seeded starts to run.
        #[arg(long, default_value_t = 100, value_parser = clap::value_parser!(u64).range(1..=100_000))]
        episodes: u64,
        /// Env steps per episode.
        #[arg(long, default_value_t = egossl::eval::kitchen::HORIZON, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..=10_000))]
        horizon: usize,
    },
    /// How close the arm can get to a task's handle by kinematics alone, per seeded desk placement and door angle (is the task within reach at all?).
    Reach {
        /// The task whose handle is the target.
        #[arg(long, value_enum, default_value_t = egossl::eval::kitchen::task::Task::LdoorOpen)]
        task: egossl::eval::kitchen::task::Task,
        /// Seeded desk placements to try (episode start seeds 0..N).
        #[arg(long, default_value_t = 20, value_parser = clap::value_parser!(u64).range(1..=10_000))]
        placements: u64,
        /// Random arm configurations IK starts from, per placement and angle.
        #[arg(long, default_value_t = 200, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..=100_000))]
        restarts: usize,
        /// Door angles (the task joint's value) to check, comma-separated (default: closed and the success band's near edge).
        #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
        angles: Option<Vec<f64>>,
    },
    /// Train a task's privileged control encoder alone (what `eval --controls privileged` does first), printing its validation error.
    Privileged {
        /// The task whose privileged encoder is trained.
        #[arg(long, value_enum, default_value_t = egossl::eval::kitchen::task::Task::SdoorOpen)]
        task: egossl::eval::kitchen::task::Task,
        /// The encoder folder to write (refused when it exists).
        #[arg(long)]
        out: PathBuf,
        #[command(flatten)]
        protocol: egossl::eval::protocol::ProtocolArgs,
        /// The training step's precision (default: bf16 where the CPU multiplies bf16 in hardware, else fp32).
        #[arg(long, value_enum)]
        precision: Option<egossl::config::Precision>,
        /// The most optimiser steps (default: the protocol's `privileged_steps`, 500 at quick, 6000 at r3m; training stops earlier once validation stops improving).
        #[arg(long, value_parser = clap::value_parser!(u64).range(1..=1_000_000))]
        max_steps: Option<u64>,
    },
}

/// What `export` writes: model.safetensors with timm's names (a ResNet's are torchvision's too), timm's config.json, a model card.
#[derive(Clone, Copy, Debug, clap::ValueEnum)]
enum ExportFormat {
    Timm,
}

#[derive(Subcommand)]
enum DataCommand {
    /// Counts, caption stats and a contact sheet PNG of augmented crops.
    Inspect {
        /// manifest.jsonl (prepared clips) or manifest.csv (R3M frame folders).
        manifest: PathBuf,
        /// Whose augmentations the contact sheet shows: dino, mae or r3m (their default settings).
        #[arg(long, default_value = "dino", value_parser = objective_parser())]
        objective: ObjectiveConfig,
        /// Contact sheet PNG to write.
        #[arg(long)]
        sheet: Option<PathBuf>,
        /// Clips on the contact sheet.
        #[arg(long, default_value_t = 6)]
        items: usize,
        /// Sampling and augmentation seed.
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
}

#[derive(Subcommand)]
enum RecipeCommand {
    /// Validate a recipe (with overrides) and print it with every default.
    Check {
        /// The recipe TOML to check.
        recipe: PathBuf,
        /// Override a field: section.key=value (repeatable).
        #[arg(long = "set")]
        set: Vec<String>,
    },
}

#[derive(Subcommand)]
enum BenchCommand {
    /// Loader throughput: augmented items/s for an objective's sample spec.
    Loader {
        /// manifest.jsonl (prepared clips) or manifest.csv (R3M frame folders).
        manifest: PathBuf,
        /// dino, mae or r3m (their default settings).
        #[arg(long, default_value = "dino", value_parser = objective_parser())]
        objective: ObjectiveConfig,
        /// Items per batch.
        #[arg(long, default_value_t = 16, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..=4096))]
        batch_size: usize,
        /// Loader worker threads.
        #[arg(long, default_value_t = 2, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..=256))]
        workers: usize,
        /// Timed batches.
        #[arg(long, default_value_t = 10, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..=100_000))]
        batches: usize,
        /// Side of the global (DINO) or single (MAE/R3M) crops in pixels.
        #[arg(long = "crop-size", alias = "size", default_value_t = 224, value_parser = clap::value_parser!(u32).range(16..=2048))]
        size: u32,
        /// Also run the PyTorch reference loader (benches/reference/loader.py: PyAV, torchvision v2, DataLoader) on the same spec.
        #[arg(long)]
        reference: bool,
    },
    /// One training step of a recipe on synthetic batches of its exact shapes (no loader): median time, samples/s, peak memory; `--reference` runs the PyTorch reference beside it.
    Step {
        /// The recipe TOML whose step is timed.
        recipe: PathBuf,
        /// Override a field: section.key=value (repeatable).
        #[arg(long = "set")]
        set: Vec<String>,
        /// Timed steps.
        #[arg(long, default_value_t = 5, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..))]
        steps: usize,
        /// Untimed steps first.
        #[arg(long, default_value_t = 2)]
        warmup: usize,
        /// torch intra-op threads (default: torch's own choice, one per core).
        #[arg(long)]
        threads: Option<usize>,
        /// Also time the PyTorch reference (benches/reference/step.py: timm / torchvision models, the same loss, AdamW, clipping and EMA) and print the ratio.
        #[arg(long)]
        reference: bool,
    },
    /// Closed-loop FrankaKitchen env steps/s (render + representation + policy + physics) at the quick protocol's settings.
    Rollouts {
        /// A run, checkpoint or encoder folder; without it, a random-init ViT-Tiny/16 at 64 px (the demo's architecture).
        source: Option<PathBuf>,
        /// A control instead of an encoder: state, blind, pixels.
        #[arg(long, value_enum)]
        control: Option<egossl::eval::bc::Control>,
        /// Episodes to time (or, with --stress, per round).
        #[arg(long, default_value_t = 20, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..=100_000))]
        episodes: usize,
        /// Rendered frame side in pixels.
        #[arg(long = "render-size", alias = "image-size", default_value_t = 128, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(8..=2048))]
        image_size: usize,
        /// Rollout worker threads (default: one per core).
        #[arg(long, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..=4096))]
        workers: Option<usize>,
        /// Environments each worker steps in lock-step (one batched forward for all of them).
        #[arg(long, default_value_t = egossl::eval::rollouts::DEFAULT_LANES, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..=256))]
        lanes: usize,
        /// Without SOURCE: the random-init encoder's architecture and input size (default ViT-Tiny/16 at 64 px, the demo's).
        #[arg(long, value_enum, default_value = "vit-tiny")]
        arch: egossl::models::Arch,
        /// Without SOURCE: the random-init encoder's input side in pixels.
        #[arg(long, default_value_t = 64, value_parser = clap::value_parser!(i64).range(16..=1024))]
        encoder_size: i64,
        /// The encoder forward's precision (autocast), as the protocol's `encoder_precision`.
        #[arg(long, value_enum, default_value = "fp32")]
        precision: egossl::config::Precision,
        /// Stress the rendering path instead of timing it: N `pixels` episodes under every shift and view, in rounds of
        /// --episodes, each round a fresh pool of renderers after an expert episode rendered on this thread (docs/EVAL.md, "Rendering").
        #[arg(long, value_name = "N")]
        stress: Option<usize>,
    },
}

/// Flags renamed so sizes are one family (`--render-size` a rendered frame,
/// `--encoder-size` an encoder's input, `--crop-size` a loader's crop): the
/// old spellings still parse (clap aliases) for one release, with this line.
const RENAMED_FLAGS: [(&str, &str); 2] = [("--image-size", "--render-size"), ("--size", "--render-size (kitchen render) or --crop-size (bench loader)")];

fn warn_renamed_flags(args: impl Iterator<Item = String>) {
    for arg in args.take_while(|a| a != "--") {
        let flag = arg.split('=').next().unwrap_or_default();
        if let Some((old, new)) = RENAMED_FLAGS.iter().find(|(old, _)| *old == flag) {
            eprintln!("egossl: `{old}` is deprecated and goes in the next release: use {new}");
        }
    }
}

/// `--objective`: one of the objectives, listed in `--help` and checked by clap, at its default settings.
fn objective_parser() -> impl clap::builder::TypedValueParser<Value = ObjectiveConfig> {
    use clap::builder::TypedValueParser;
    clap::builder::PossibleValuesParser::new(["dino", "mae", "r3m"]).map(|kind| ObjectiveConfig::named(&kind).expect("every listed objective has defaults"))
}

/// A lease in seconds: a positive, finite number.
fn parse_lease(text: &str) -> Result<std::time::Duration, String> {
    match text.trim().parse::<f64>() {
        Ok(s) if s.is_finite() && s > 0.0 => Ok(std::time::Duration::from_secs_f64(s)),
        _ => Err(format!("`{text}`: give the lease in seconds (a positive number)")),
    }
}

fn main() -> Result<()> {
    // Mesa llvmpipe rasterises on the calling thread: rollouts run one
    // renderer per core, so extra rasteriser threads would only contend.
    // Read once, when the first EGL display starts; set before any thread.
    if std::env::var_os("LP_NUM_THREADS").is_none() {
        std::env::set_var("LP_NUM_THREADS", "0");
    }
    egossl::util::keep_freed_memory();
    // Arguments are read lossily here: a path with non-UTF-8 bytes is clap's to take as an OsString.
    warn_renamed_flags(std::env::args_os().skip(1).map(|a| a.to_string_lossy().into_owned()));
    let cli = Cli::parse();
    egossl::util::check_environment()?;
    egossl::util::end_on_thread_panic();
    // The long runs that drive native renderers run as a child of this process, so a native crash costs one cell.
    let supervised = matches!(&cli.command, Command::Demo { .. } | Command::Eval { .. } | Command::Study { status: false, plan: false, .. });
    if supervised && !egossl::supervise::is_worker() {
        std::process::exit(egossl::supervise::run()?);
    }
    match cli.command {
        Command::Synth { out, scene, videos, seconds, fps, width, height, seed } => {
            let t = std::time::Instant::now();
            let written = egossl::synth::write_raw(&out, scene, videos, seconds, fps, (width, height), seed)?;
            println!("wrote {} videos ({} clean narrations) to {} in {:.1}s", written.video_uids.len(), written.clean_narrations, out.display(), t.elapsed().as_secs_f64());
        }
        Command::Prepare {
            raw, narrations, out, video_subdir, short_side, fps, min_clip_sec, max_clip_sec, keyframe_interval,
            keep_unsure, drop_other, dedup_window_sec, workers,
        } => {
            let mut opts = PrepareOptions::new(&raw, &out);
            opts.narrations = narrations;
            opts.video_subdir = video_subdir;
            opts.short_side = short_side;
            opts.fps = fps;
            opts.min_clip_sec = min_clip_sec;
            opts.max_clip_sec = max_clip_sec;
            opts.keyframe_interval = keyframe_interval;
            opts.rules = NarrationRules { keep_unsure, keep_other: !drop_other, dedup_window_sec };
            let t = std::time::Instant::now();
            let summary = with_workers(workers, || prepare(&opts))?;
            println!(
                "{} clips in {} ({} written, {} reused) in {:.1}s",
                summary.clips,
                out.join(MANIFEST).display(),
                summary.written,
                summary.reused,
                t.elapsed().as_secs_f64()
            );
            println!("dropped by caption rules ({}):\n{}", summary.dropped.total(), indent(&summary.dropped.summary()));
            println!("skipped for their video ({}):\n{}", summary.skipped.total(), indent(&summary.skipped.summary()));
        }
        Command::Data { command: DataCommand::Inspect { manifest, objective, sheet, items, seed } } => {
            egossl::inspect::data_report(&manifest, &objective, sheet.as_deref(), items, seed)?;
        }
        Command::Recipe { command: RecipeCommand::Check { recipe, set } } => {
            let r = Recipe::load(&recipe, &set)?;
            print!("{}", r.to_toml());
            eprintln!("{}: ok", recipe.display());
        }
        Command::Bench { command: BenchCommand::Rollouts { stress: Some(total), episodes, image_size, workers, lanes, .. } } => {
            let workers = workers.map_or_else(egossl::eval::rollouts::default_workers, Ok)?;
            egossl::bench::stress(total, episodes, workers, lanes, image_size)?;
        }
        Command::Bench { command: BenchCommand::Rollouts { source, control, episodes, image_size, workers, lanes, arch, encoder_size, precision, stress: None } } => {
            use egossl::eval::bc::Representation;
            let (mut rep, name) = match (control, &source) {
                (Some(c), _) => (Representation::Control(c), c.name().to_owned()),
                (None, Some(s)) => (Representation::Encoder(Encoder::load(s, tch::Device::Cpu, Network::Teacher, None)?), egossl::eval::encoder_name(s)),
                (None, None) => {
                    let model = egossl::models::ModelConfig { arch, img_size: encoder_size, ..Default::default() };
                    model.validate().map_err(|e| anyhow::anyhow!("--arch {arch} --encoder-size {encoder_size}: {}", e.message))?;
                    (Representation::Encoder(Encoder::random(&model, tch::Device::Cpu, egossl::encoder::Pooling::Cls, 0)?), format!("random {arch} at {encoder_size} px"))
                }
            };
            if let Representation::Encoder(e) = &mut rep {
                e.precision = precision;
            }
            let name = format!("{name}, {precision:?}");
            let workers = workers.map_or_else(egossl::eval::rollouts::default_workers, Ok)?;
            egossl::bench::rollouts(rep, &name, image_size, egossl::eval::kitchen::HORIZON, episodes, workers, lanes)?;
        }
        Command::Bench { command: BenchCommand::Step { recipe, set, steps, warmup, threads, reference } } => {
            let r = Recipe::load_without_data(&recipe, &set)?;
            egossl::bench::step(&r, &egossl::bench::StepBench { steps, warmup, threads, reference })?;
        }
        Command::Bench { command: BenchCommand::Loader { manifest, objective, batch_size, workers, batches, size, reference } } => {
            egossl::bench::loader(&manifest, &objective, batch_size, workers, batches, size, reference)?;
        }
        Command::Demo { dir } => egossl::demo::run(&dir)?,
        Command::Results { sources, out } => {
            use egossl::eval::report;
            let studies = report::results_files(&sources)?.iter().map(|f| Ok((report::study_name(f), report::load(f)?))).collect::<Result<Vec<_>>>()?;
            egossl::util::write_atomic(&out, report::results_page(&studies, &report::results_command(&sources, &out)).as_bytes())?;
            println!("wrote {} ({} studies)", out.display(), studies.len());
        }
        Command::Study { study, only, lease, status, plan } => {
            let t = std::time::Instant::now();
            let lease = match lease {
                Some(lease) => lease,
                None => egossl::eval::lease_from_env()?,
            };
            let study = egossl::study::Study::load(&study)?;
            if status {
                println!("{}", study.status(lease)?);
                return Ok(());
            }
            if plan {
                println!("{}", study.plan()?);
                return Ok(());
            }
            study.run(only, lease)?;
            egossl::eval::rollouts::print_rate();
            println!("[study] took {:.0} s", t.elapsed().as_secs_f64());
        }
        Command::Eval { sources, controls, protocol, out, demos, random_baseline, head_masking } => {
            egossl::eval::command(&sources, &controls, &protocol.protocol()?, &out, &demos, random_baseline, head_masking)?;
        }
        Command::Segscore { encoders, images, labels, kitchen, voc, views, shifts, frames, render_size, threshold, out } => {
            use egossl::eval::segscore::Images;
            let source = match (kitchen, voc, images, labels) {
                (true, ..) => Images::Kitchen { views, shifts, frames, render_size: render_size as usize },
                (false, Some(root), ..) => Images::Voc { root },
                (false, None, Some(images), Some(labels)) => Images::Folder { images, labels },
                _ => anyhow::bail!("give --voc, --images and --labels, or --kitchen"),
            };
            egossl::eval::segscore::command(&encoders, &source, threshold, &out)?
        }
        Command::Attention { source, image, view, shift, task, seed, threshold, out } => egossl::eval::attention::command(&source, image.as_deref(), task, view, shift, seed, threshold, &out)?,
        Command::Kitchen { command: KitchenCommand::Render { out, seed, size, shift, task } } => egossl::bench::render(&out, seed, size, shift, task)?,
        Command::Kitchen { command: KitchenCommand::Expert { task, episodes, horizon, noise } } => egossl::eval::kitchen::expert::statistics(task, episodes, horizon, noise)?,
        Command::Kitchen { command: KitchenCommand::Reach { task, placements, restarts, angles } } => egossl::eval::kitchen::reach::command(task, placements, restarts, angles)?,
        Command::Kitchen { command: KitchenCommand::Privileged { task, out, protocol, precision, max_steps } } => {
            egossl::eval::privileged::command(&out, task, &protocol.protocol()?, precision, max_steps.map(|n| n as usize))?
        }
        Command::Launch { nproc, master_port, args } => {
            egossl::train::dist::launch(nproc, &args, master_port, std::time::Duration::from_secs(30))?
        }
        Command::Export { run, out, format, network, pooling, results, row, overwrite } => {
            let ExportFormat::Timm = format;
            let row = row.unwrap_or_else(|| egossl::train::checkpoint::run_of(&run, &[]).map(|(_, recipe)| recipe.run.name).unwrap_or_default());
            let evaluation = results.map(|file| egossl::eval::report::card_evaluation(&file, &row)).transpose()?;
            let cfg = egossl::encoder::export(&run, &out, network, pooling, evaluation.as_ref(), overwrite)?;
            println!("wrote {} (timm `{}`, {:?} embedding of {} dims, model card README.md); load it in PyTorch with:", out.display(), cfg.timm_architecture(), cfg.pooling, cfg.embed_dim);
            cfg.pytorch_snippet(&out).iter().for_each(|l| println!("    {l}"));
        }
        Command::Import { layout, file, out, overwrite } => {
            let cfg = egossl::encoder::import::import(layout, &file, &out, overwrite)?;
            println!("wrote {} ({}, {} dims) from {}", out.display(), cfg.model.arch, cfg.embed_dim, file.display());
        }
        Command::Embed { source, images, video, fps, out, pooling, network, batch_size, device } => {
            let inputs: Vec<&std::path::Path> = [Some(source.as_path()), video.as_deref()].into_iter().flatten().collect();
            egossl::util::refuse_output_among_inputs(&out, &inputs)?;
            let device = egossl::config::probe_device(&device).context("--device")?;
            let encoder = egossl::encoder::Encoder::load(&source, device, network, pooling)?;
            let input = match (images, video) {
                (Some(dir), _) => egossl::encoder::embed::EmbedInput::Images(dir),
                (None, Some(file)) => egossl::encoder::embed::EmbedInput::Video { file, fps },
                (None, None) => anyhow::bail!("give --images DIR or --video FILE"),
            };
            let n = egossl::encoder::embed::embed(&encoder, &input, &out, batch_size, true)?;
            println!("wrote {n} embeddings of {} dims to {}", encoder.config.embed_dim, out.display());
        }
        Command::MaeVisualize { run, out, items, seed } => egossl::inspect::mae_visualize(&run, &out, items, seed)?,
        Command::Probe { run, manifest, label, objects, zoom, pooling, network } => {
            let source = match objects {
                Some(dir) => ProbeSource::Objects { dir, zoom, label },
                None => ProbeSource::Clips { manifest, label },
            };
            egossl::probe::probe_run(&run, &source, pooling, network)?
        }
        Command::Train { recipe, set, resume, overwrite } => {
            let r = Recipe::load(&recipe, &set)?;
            egossl::train::train_and_report(&r, TrainOptions { resume, progress: true, stop_after: None, overwrite, probe: egossl::eval::segscore::KitchenProbe::for_recipe(&r)? })?;
        }
    }
    Ok(())
}

/// A finite number in [lo, hi] (above lo when `open_lo`): flags are bounded before anything allocates.
fn finite_in(text: &str, lo: f64, hi: f64, open_lo: bool) -> Result<f64, String> {
    let v: f64 = text.trim().parse().map_err(|_| format!("`{text}` is not a number"))?;
    let low_ok = if open_lo { v > lo } else { v >= lo };
    if !v.is_finite() || !low_ok || v > hi {
        return Err(format!("{text}: give a finite number {} {lo} and at most {hi}", if open_lo { "above" } else { "of at least" }));
    }
    Ok(v)
}

fn synth_seconds(text: &str) -> Result<f32, String> {
    finite_in(text, 0.0, 3600.0, true).map(|v| v as f32)
}

/// A synthetic video's width or height: even (the encoder's yuv420p halves it), 16 to 4096 pixels.
fn synth_side(text: &str) -> Result<u32, String> {
    let side: u32 = text.parse().map_err(|_| format!("`{text}` is not a whole number of pixels"))?;
    if !(16..=4096).contains(&side) || side % 2 == 1 {
        return Err(format!("{side} must be an even number of pixels from 16 to 4096"));
    }
    Ok(side)
}

fn zoom(text: &str) -> Result<f32, String> {
    finite_in(text, 1.0, 16.0, false).map(|v| v as f32)
}

fn frames_per_second(text: &str) -> Result<f64, String> {
    finite_in(text, 0.0, 240.0, true)
}

fn clip_seconds(text: &str) -> Result<f64, String> {
    finite_in(text, 0.0, 3600.0, true)
}

fn dedup_seconds(text: &str) -> Result<f64, String> {
    finite_in(text, 0.0, 3600.0, false)
}

fn attention_threshold(text: &str) -> Result<f64, String> {
    finite_in(text, 0.0, 1.0, true)
}

fn indent(text: &str) -> String {
    text.lines().map(|l| format!("  {l}")).collect::<Vec<_>>().join("\n")
}

/// Runs `f` on a rayon pool of `workers` threads (default: the global pool).
fn with_workers<T: Send>(workers: Option<usize>, f: impl FnOnce() -> T + Send) -> T {
    match workers {
        Some(n) => rayon::ThreadPoolBuilder::new().num_threads(n).build().expect("thread pool").install(f),
        None => f(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::CommandFactory;

    /// Every command below `cmd` (itself included), each with its path from the top.
    fn commands(cmd: &clap::Command, path: String, out: &mut Vec<(String, clap::Command)>) {
        for sub in cmd.get_subcommands() {
            commands(sub, format!("{path} {}", sub.get_name()), out);
        }
        out.push((path, cmd.clone()));
    }

    fn all_commands() -> Vec<(String, clap::Command)> {
        let mut out = Vec::new();
        let mut cli = Cli::command();
        cli.build();
        commands(&cli, "egossl".into(), &mut out);
        out
    }

    #[test]
    fn every_verb_and_argument_has_help_text() {
        let mut missing = Vec::new();
        for (path, cmd) in all_commands() {
            if cmd.get_about().is_none() {
                missing.push(path.clone());
            }
            missing.extend(cmd.get_arguments().filter(|a| a.get_help().is_none() && a.get_long_help().is_none()).map(|a| format!("{path} <{}>", a.get_id())));
        }
        assert!(missing.is_empty(), "without help text: {missing:?}");
    }

    #[test]
    fn the_help_examples_parse() {
        let mut examples = 0;
        for (path, cmd) in all_commands() {
            let Some(text) = cmd.get_after_help().map(|h| h.to_string()) else { continue };
            for line in text.lines().map(str::trim).filter(|l| l.starts_with("egossl ")) {
                let words: Vec<&str> = line.split('#').next().unwrap().split_whitespace().collect();
                if let Err(e) = Cli::try_parse_from(&words) {
                    panic!("{path}: the example `{line}` does not parse: {e}");
                }
                examples += 1;
            }
        }
        assert!(examples >= 12, "only {examples} examples found");
    }

    #[test]
    fn the_protocol_flag_lists_and_checks_the_protocols() {
        assert!(Cli::try_parse_from(["egossl", "eval", "--controls", "state", "--protocol", "seed_paper"]).is_ok());
        let Err(e) = Cli::try_parse_from(["egossl", "eval", "--controls", "state", "--protocol", "seedpaper"]) else { panic!("a misspelt protocol parsed") };
        let text = e.to_string();
        assert!(text.contains("quick") && text.contains("r3m") && text.contains("seed_paper"), "{text}");
    }

    #[test]
    fn the_old_size_flags_still_parse_as_the_new_ones() {
        let render_size = |args: &[&str]| match Cli::try_parse_from(args).unwrap().command {
            Command::Bench { command: BenchCommand::Rollouts { image_size, .. } } => image_size,
            Command::Kitchen { command: KitchenCommand::Render { size, .. } } => size,
            _ => unreachable!(),
        };
        assert_eq!(render_size(&["egossl", "bench", "rollouts", "--image-size", "96"]), 96);
        assert_eq!(render_size(&["egossl", "bench", "rollouts", "--render-size", "96"]), 96);
        assert_eq!(render_size(&["egossl", "kitchen", "render", "--out", "k", "--size", "80"]), 80);
        assert_eq!(render_size(&["egossl", "kitchen", "render", "--out", "k", "--render-size", "80"]), 80);
        let Command::Bench { command: BenchCommand::Loader { size, .. } } = Cli::try_parse_from(["egossl", "bench", "loader", "m.jsonl", "--size", "112"]).unwrap().command else { unreachable!() };
        assert_eq!(size, 112);
    }

    /// `./egossl --help` answers without a build from the verbs the script names: the binary's.
    #[test]
    fn the_scripts_verb_list_is_the_binarys() {
        let script = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/egossl")).unwrap();
        let line = script.lines().find_map(|l| l.strip_prefix("Verbs: ")).expect("the script's help lists its verbs");
        let listed: Vec<&str> = line.split_whitespace().collect();
        let verbs: Vec<String> = Cli::command().get_subcommands().map(|c| c.get_name().to_owned()).collect();
        assert_eq!(listed, verbs);
    }
}
