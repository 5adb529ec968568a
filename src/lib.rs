//! egossl: self-supervised visual pretraining on egocentric video (DINO,
//! MAE, R3M) and its evaluation on FrankaKitchen under visual shift.
pub mod bench;
pub mod claim;
pub mod config;
pub mod data;
pub mod demo;
pub mod eval;
pub mod figure;
pub mod encoder;
pub mod inspect;
pub mod kernels;
pub mod models;
pub mod objectives;
pub mod probe;
pub mod progress;
pub mod study;
pub mod supervise;
pub mod synth;
pub mod toml_lines;
pub mod train;
pub mod util;
