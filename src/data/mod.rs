//! Data: Ego4D annotations, video I/O, the synthetic dataset, `prepare`,
//! R3M frame folders, augmentations and the parallel loader.
pub mod augment;
pub mod ego4d;
pub mod frames;
pub mod loader;
pub mod prepare;
pub mod synth;
pub mod video;
