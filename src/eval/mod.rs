//! Evaluation on FrankaKitchen: the environment (`kitchen`), the scripted
//! expert and its cached demonstrations (`expert`), the behaviour-cloning
//! probe (`bc`) and the visual shifts (`shifts`). docs/EVAL.md has the protocol.

pub mod attention;
pub mod bc;
pub mod expert;
pub mod kitchen;
pub mod protocol;
pub mod report;
pub mod rollouts;
pub mod shifts;
pub mod stats;
pub mod privileged;
pub mod meshes;
