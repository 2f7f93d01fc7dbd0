//! DynaDreamer core: the platform-agnostic library shared by the training CLI and the browser
//! demo. No threads, files or clocks live here: callers pass bytes and time.
//!
//! - [`sim`]: the driving simulator (chassis, fleet, roads, traffic, BEV, tasks, env, expert).
//! - [`egodyn`]: the ego-dynamics encoder-decoder (online chassis identification, neural ODE).
//! - [`metrics`]: the evaluation metrics of the paper's protocol.
//! - [`util`]: seeded sampling and trajectory hashing shared by every module.

pub mod egodyn;
pub mod metrics;
pub mod sim;
pub mod util;
