//! Shared fixtures: tiny real datasets made with the project's own synth
//! and FFmpeg, in temporary folders.
#![allow(dead_code)]

pub mod slurm;

use std::path::{Path, PathBuf};

use egossl::data::prepare::{prepare, PrepareOptions, PrepareSummary, MANIFEST};
use egossl::synth::tabletop::{synthesize, SynthConfig, SynthOutput};

pub fn tiny_synth() -> SynthConfig {
    SynthConfig { videos: 2, seconds: 9.0, fps: 10, width: 160, height: 120, seed: 7 }
}

pub fn synth_raw(dir: &Path) -> SynthOutput {
    synthesize(&dir.join("raw"), &tiny_synth()).expect("synth")
}

pub fn prepare_opts(dir: &Path) -> PrepareOptions {
    let mut opts = PrepareOptions::new(&dir.join("raw"), &dir.join("clips"));
    opts.short_side = 64;
    opts
}

/// Synth + prepare; returns the manifest path.
pub fn prepared(dir: &Path) -> (PathBuf, SynthOutput, PrepareSummary) {
    let synth = synth_raw(dir);
    let summary = prepare(&prepare_opts(dir)).expect("prepare");
    (dir.join("clips").join(MANIFEST), synth, summary)
}
