//! The Transformer world model (paper Section III-B, III-C; DESIGN.md §5). Built so far:
//!
//! - [`dist`]: symlog two-hot rewards, the unimix categorical latent with straight-through
//!   sampling, KL balancing with free bits (Eq. `eq:wm-loss`).
//! - [`transformer`]: the causal sequence model with DynaDreamer's AdaLN + RoPE + PreMod blocks
//!   (Eq. `eq:adaln`) and STORM's post-LN blocks, one forward for training and KV-cache stepping.
//!
//! Still to come (issue: world model): the conv tokenizer, the token stem and heads, the loss of
//! Eq. `eq:dd-loss`, imagination and the CLI.

pub mod dist;
pub mod transformer;
