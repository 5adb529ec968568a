//! The `egossl` command line: one subcommand per verb, each a thin call
//! into the library.

use std::path::PathBuf;

use anyhow::Result;
use clap::{Parser, Subcommand};

use egossl::data::ego4d::NarrationRules;
use egossl::data::prepare::{prepare, PrepareOptions, MANIFEST};
use egossl::data::synth::{synthesize, SynthConfig};

#[derive(Parser)]
#[command(name = "egossl", version, about = "Self-supervised pretraining on egocentric video, evaluated on FrankaKitchen")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Write a small synthetic dataset in the raw Ego4D layout.
    Synth {
        /// Output folder (gets ego4d.json, narration.json, v2/full_scale/*.mp4).
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 6)]
        videos: usize,
        #[arg(long, default_value_t = 24.0)]
        seconds: f32,
        #[arg(long, default_value_t = 15)]
        fps: u32,
        #[arg(long, default_value_t = 384)]
        width: u32,
        #[arg(long, default_value_t = 288)]
        height: u32,
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// Cut the raw Ego4D layout into one short clip per kept narration.
    Prepare {
        /// Folder with ego4d.json, narration.json and the videos.
        #[arg(long)]
        raw: PathBuf,
        /// Output folder (clips/, manifest.jsonl, prepare.json).
        #[arg(long)]
        out: PathBuf,
        /// Video folder relative to --raw.
        #[arg(long, default_value = "v2/full_scale")]
        video_subdir: PathBuf,
        #[arg(long, default_value_t = 256)]
        short_side: u32,
        #[arg(long, default_value_t = 10)]
        fps: u32,
        #[arg(long, default_value_t = 1.0)]
        min_clip_sec: f64,
        #[arg(long, default_value_t = 4.0)]
        max_clip_sec: f64,
        #[arg(long, default_value_t = 5)]
        keyframe_interval: u32,
        /// Keep narrations tagged #unsure (dropped by default).
        #[arg(long)]
        keep_unsure: bool,
        /// Drop #O (other person) narrations (kept by default).
        #[arg(long)]
        drop_other: bool,
        #[arg(long, default_value_t = 1.0)]
        dedup_window_sec: f64,
        /// Worker threads (default: all cores).
        #[arg(long)]
        workers: Option<usize>,
    },
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Synth { out, videos, seconds, fps, width, height, seed } => {
            let cfg = SynthConfig { videos, seconds, fps, width, height, seed };
            let t = std::time::Instant::now();
            let written = synthesize(&out, &cfg)?;
            println!(
                "wrote {} videos ({} clean narrations) to {} in {:.1}s",
                written.video_uids.len(),
                written.clean_narrations,
                out.display(),
                t.elapsed().as_secs_f64()
            );
        }
        Command::Prepare {
            raw, out, video_subdir, short_side, fps, min_clip_sec, max_clip_sec, keyframe_interval,
            keep_unsure, drop_other, dedup_window_sec, workers,
        } => {
            let mut opts = PrepareOptions::new(&raw, &out);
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
    }
    Ok(())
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
