//! Content fingerprints of the code behind cached evaluation outputs, so a
//! cache is invalidated by what changed, not by someone remembering to bump
//! a constant. The sources are embedded at compile time (`include_str!`, so
//! cargo rebuilds when one changes) and hashed with SHA-256:
//! - `environment()`: the kitchen, its meshes and renderer, the task table, the expert and the demo format — what a
//!   recorded demo depends on (besides its seed, horizon, views and size);
//! - `cells()`: everything a BC cell's outcome depends on besides its
//!   representation's weights and the protocol: the environment, shifts,
//!   rollouts, BC, the grid, the privileged control, head masking, and the
//!   encoder and model code that compute features, and the autocast they run under.
//!
//! Reports, statistics and this module read results only and are not part
//! of either; `tests/kitchen.rs` checks that every file under `src/eval/`,
//! `src/models/` and `src/encoder/` is in one list or the other here.

use sha2::{Digest, Sha256};

/// (path under `src/`, its text).
pub type Sources = &'static [(&'static str, &'static str)];

pub const ENVIRONMENT_SOURCES: Sources = &[
    ("eval/kitchen/mod.rs", include_str!("kitchen/mod.rs")),
    ("eval/kitchen/meshes.rs", include_str!("kitchen/meshes.rs")),
    ("eval/renderer.rs", include_str!("renderer.rs")),
    ("eval/kitchen/expert.rs", include_str!("kitchen/expert.rs")),
    ("eval/kitchen/task.rs", include_str!("kitchen/task.rs")),
    ("eval/demos.rs", include_str!("demos.rs")),
];

pub const CELL_SOURCES: Sources = &[
    ("eval/shifts.rs", include_str!("shifts.rs")),
    ("eval/kitchen/shifts.rs", include_str!("kitchen/shifts.rs")),
    ("eval/rollouts.rs", include_str!("rollouts.rs")),
    ("eval/bc.rs", include_str!("bc.rs")),
    ("eval/protocol.rs", include_str!("protocol.rs")),
    ("eval/privileged.rs", include_str!("privileged.rs")),
    ("eval/attention.rs", include_str!("attention.rs")),
    ("encoder/mod.rs", include_str!("../encoder/mod.rs")),
    ("encoder/preprocess.rs", include_str!("../encoder/preprocess.rs")),
    ("encoder/weights.rs", include_str!("../encoder/weights.rs")),
    ("models/mod.rs", include_str!("../models/mod.rs")),
    ("models/vit.rs", include_str!("../models/vit.rs")),
    ("kernels.rs", include_str!("../kernels.rs")),
    ("train/amp.rs", include_str!("../train/amp.rs")),
];

/// Files that cannot change a cell's outcome: they read results, export or
/// import weights (the weights' SHA-256 is in every cell key), or build
/// pretraining heads and the sentence encoder (not used by the eval).
pub const NOT_FINGERPRINTED: &[&str] = &[
    "eval/mod.rs",
    "eval/report.rs",
    "eval/stats.rs",
    "eval/fingerprint.rs",
    "eval/workers.rs",
    "eval/plan.rs",
    "eval/segscore.rs",
    "eval/kitchen/reach.rs",
    "encoder/card.rs",
    "encoder/embed.rs",
    "encoder/import.rs",
    "models/flops.rs",
    "models/heads.rs",
    "models/text.rs",
];

fn hash(groups: &[Sources]) -> String {
    let mut h = Sha256::new();
    for (path, text) in groups.iter().flat_map(|g| g.iter()) {
        h.update(path.as_bytes());
        h.update([0]);
        h.update(text.as_bytes());
        h.update([0]);
    }
    h.finalize().iter().take(8).map(|b| format!("{b:02x}")).collect()
}

/// The environment's fingerprint (16 hex digits).
pub fn environment() -> String {
    hash(&[ENVIRONMENT_SOURCES])
}

/// The evaluation code's fingerprint (16 hex digits).
pub fn cells() -> String {
    hash(&[ENVIRONMENT_SOURCES, CELL_SOURCES])
}
