//! Loaders for real landmark-SLAM datasets, turning their files into the replay stream that
//! drives an [`AgentCore`](crate::AgentCore) offline (see [`crate::eval_dataset`]).
//!
//! - [`mrclam`]: UTIAS MR.CLAM (5 robots, barcoded landmarks, Vicon ground truth);
//! - [`victoria`]: Victoria Park (a car, trees as anonymous landmarks, GPS);
//! - [`common`]: where files come from ([`Disk`], or [`MemoryFiles`] for tests and fuzzing),
//!   line-numbered table parsing, the typed [`DatasetError`], pose tracks with
//!   interpolation, and the [`ReplayEvent`] stream.
//!
//! Formats and their traps are described in `shared/data/README.md` of the project; each
//! loader's module documentation lists the decisions it takes.

pub mod carmen;
pub mod common;
pub mod mrclam;
pub mod victoria;

pub use common::{DatasetError, Disk, FileSource, MemoryFiles, PoseTrack, ReplayEvent, TimedPose};
