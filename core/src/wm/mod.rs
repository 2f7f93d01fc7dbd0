//! The Transformer world model (paper Section III-B, III-C; DESIGN.md §5). Built so far:
//!
//! - [`dist`]: symlog two-hot rewards, the unimix categorical latent with straight-through
//!   sampling, KL balancing with free bits (Eq. `eq:wm-loss`).
//! - [`model`]: the world model (stem, heads, Eq. `eq:wm-loss` with ψ detached) and its variants.
//! - [`tokenizer`]: the conv encoder to 32 × 32 categorical logits and the mirrored decoder.
//! - [`transformer`]: the causal sequence model with DynaDreamer's AdaLN + RoPE + PreMod blocks
//!   (Eq. `eq:adaln`) and STORM's post-LN blocks, one forward for training and KV-cache stepping.
//!
//! Still to come (issue: world model): the joint update of Eq. `eq:dd-loss`, batched
//! imagination with the ego-dynamics update, the presets' benchmarks and the CLI.

pub mod dist;
pub mod model;
pub mod tokenizer;
pub mod transformer;
