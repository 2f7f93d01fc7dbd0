//! DynaDreamer core: the platform-agnostic library shared by the training CLI and the browser
//! demo. No threads, files or clocks live here: callers pass bytes and time.
//!
//! - [`sim`]: the driving simulator (ground-truth chassis, fleet, maneuvers).
//! - [`util`]: seeded sampling and trajectory hashing shared by every module.

pub mod sim;
pub mod util;
