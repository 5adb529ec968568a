//! The `egossl` command line: one subcommand per verb, each a thin call
//! into the library.

use std::path::PathBuf;

use anyhow::Result;
use clap::{Parser, Subcommand};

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
    }
    Ok(())
}
