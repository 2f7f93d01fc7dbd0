//! The Transformer world model (paper Section III-B, III-C; DESIGN.md §5):
//!
//! - [`dist`]: symlog two-hot rewards, the unimix categorical latent with straight-through
//!   sampling, KL balancing with free bits (Eq. `eq:wm-loss`).
//! - [`method`]: the paper's methods (DynaDreamer, STORM, VD-STORM, w/o Modulation) as the
//!   switches that route ψ.
//! - [`model`]: the world model (stem, heads, Eq. `eq:wm-loss` with ψ detached) and its variants.
//! - [`tokenizer`]: the conv encoder to 32 × 32 categorical logits and the mirrored decoder.
//! - [`transformer`]: the causal sequence model with DynaDreamer's AdaLN + RoPE + PreMod blocks
//!   (Eq. `eq:adaln`) and STORM's post-LN blocks, one forward for training and KV-cache stepping.
//!
//! The joint update of Eq. `eq:dd-loss` (world model, ego-dynamics and actor-critic steps on one
//! replay) is the training loop of `native-train` (`dynadreamer train`).

pub mod dist;
pub mod method;
pub mod model;
pub mod tokenizer;
pub mod transformer;
