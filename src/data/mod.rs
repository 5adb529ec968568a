//! Data: reading and loading it: Ego4D annotations, video I/O, `prepare`,
//! R3M frame folders, augmentations and the parallel loader. The synthetic
//! datasets that stand in for Ego4D are made by the synth wing above eval.
pub mod augment;
pub mod ego4d;
pub mod frames;
pub mod loader;
pub mod prepare;
pub mod video;
