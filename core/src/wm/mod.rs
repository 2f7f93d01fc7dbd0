//! The Transformer world model (paper Section III-B, III-C; DESIGN.md §5). Built so far:
//!
//! - [`dist`]: symlog two-hot rewards, the unimix categorical latent with straight-through
//!   sampling, KL balancing with free bits (Eq. `eq:wm-loss`).
//! - [`tokenizer`]: the conv encoder to 32 × 32 categorical logits and the mirrored decoder.
//! - [`transformer`]: the causal sequence model with DynaDreamer's AdaLN + RoPE + PreMod blocks
//!   (Eq. `eq:adaln`) and STORM's post-LN blocks, one forward for training and KV-cache stepping.
//!
//! Still to come (issue: world model): the token stem and heads, the loss of
//! Eq. `eq:dd-loss`, imagination and the CLI.

pub mod dist;
pub mod tokenizer;
pub mod transformer;
