//! DynaDreamer core: the platform-agnostic library shared by the training CLI and the browser
//! demo. No threads, files or clocks live here: callers pass bytes and time.
//!
//! - [`sim`]: the driving simulator (chassis, fleet, roads, traffic, BEV, tasks, env, expert).
//! - [`egodyn`]: the ego-dynamics encoder-decoder (online chassis identification, neural ODE).
//! - [`metrics`]: the evaluation metrics of the paper's protocol.
//! - [`replay`]: logged driving (the agent's replay, the identifier's data) and the world model's
//!   sequence sampler.
//! - [`nn`]: seeded parameters and layers that keep their gradients on candle's CPU backend.
//! - [`wm`]: the Transformer world model (tokenizer, AdaLN/RoPE/PreMod blocks, heads, imagination).
//! - [`agent`]: the actor-critic, the perfect-model check and the pilot that acts in the world.
//! - [`demo`]: the browser demo's episode loop, platform-agnostic.
//! - [`util`]: seeded sampling and trajectory hashing shared by every module.

pub mod agent;
pub mod demo;
pub mod egodyn;
pub mod kernels;
pub mod metrics;
pub mod nn;
pub mod optim;
pub mod presets;
pub mod quant;
pub mod replay;
pub mod sim;
pub mod util;
pub mod wm;
