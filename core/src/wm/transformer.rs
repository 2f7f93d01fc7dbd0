//! The causal Transformer of the sequence model (paper Section III-B; DESIGN.md §5).
//!
//! Two block kinds on shared attention and FFN code:
//! - DynaDreamer (pre-norm, Eq. `eq:adaln`): every attention and FFN sub-block is wrapped by
//!   AdaLN, ũ = LN(u) ⊙ (1 + γ(ψ_t)) + b(ψ_t), u ← u + g(ψ_t) ⊙ Block(ũ), with zero-initialised
//!   projections and gate bias 0.5; RoPE rotates queries and keys by their position only; PreMod,
//!   a zero-initialised ψ-conditioned affine map k̃ = k ⊙ (1 + γ_k(ψ_t)) + β_k(ψ_t) (the same for
//!   v), is applied before RoPE and before the key and value enter the KV cache.
//! - STORM (post-norm): u ← LN(u + Attn(u)), u ← LN(u + FFN(u)), learned absolute positions
//!   added at the input; no ψ.
//!
//! One forward serves both training and imagination: it takes T new tokens, attends over the
//! cache plus these tokens with a causal mask and appends their keys and values, so the
//! parallel forward is the same call with an empty cache.

use candle_core::{Result, Tensor, D};
use serde::{Deserialize, Serialize};

use crate::nn::{layer_norm, silu_with, Init, Kernels, Linear, Params};

/// LayerNorm ε.
const LN_EPS: f64 = 1e-5;
/// RoPE base frequency.
const ROPE_BASE: f64 = 10_000.0;

/// Which block and position scheme.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum BlockKind {
    /// AdaLN + RoPE + PreMod, conditioned on ψ.
    Modulated,
    /// STORM's post-LN blocks with learned absolute positions.
    PostNorm,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TransformerConfig {
    pub layers: usize,
    pub width: usize,
    pub heads: usize,
    /// FFN hidden width.
    pub ffn: usize,
    /// Longest sequence (absolute positions only).
    pub max_len: usize,
    /// |ψ| for modulated blocks.
    pub context: usize,
    pub block: BlockKind,
}

/// Keys and values of every layer for the tokens seen so far: (batch, heads, len, head_dim).
#[derive(Clone, Debug, Default)]
pub struct KvCache {
    layers: Vec<Option<(Tensor, Tensor)>>,
}

impl KvCache {
    pub fn new() -> Self {
        Self::default()
    }

    /// Number of cached positions.
    pub fn len(&self) -> usize {
        self.layers
            .first()
            .and_then(|l| l.as_ref())
            .map_or(0, |(k, _)| k.dim(2).unwrap_or(0))
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// AdaLN projections of one sub-block: ψ → (γ, b, g).
struct AdaLn {
    projection: Linear,
    width: usize,
}

impl AdaLn {
    fn new(p: &Params, context: usize, width: usize) -> Result<Self> {
        let mut bias = vec![0.0f32; 3 * width];
        for g in &mut bias[2 * width..] {
            *g = 0.5;
        }
        Ok(Self {
            projection: Linear::zero_with_bias(p, context, bias)?,
            width,
        })
    }

    /// (γ, b, g), each (batch, T, width), from ψ (batch, T, context).
    fn forward(&self, psi: &Tensor) -> Result<(Tensor, Tensor, Tensor)> {
        let m = self.projection.forward(psi)?;
        let w = self.width;
        Ok((
            m.narrow(D::Minus1, 0, w)?,
            m.narrow(D::Minus1, w, w)?,
            m.narrow(D::Minus1, 2 * w, w)?,
        ))
    }
}

/// A LayerNorm with learned scale and shift (STORM blocks).
struct AffineNorm {
    weight: Tensor,
    bias: Tensor,
}

impl AffineNorm {
    fn new(p: &Params, width: usize) -> Result<Self> {
        Ok(Self {
            weight: p.get(&[width], "weight", Init::Const(1.0))?,
            bias: p.get(&[width], "bias", Init::Zeros)?,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        layer_norm(x, LN_EPS)?
            .broadcast_mul(&self.weight)?
            .broadcast_add(&self.bias)
    }
}

struct Block {
    qkv: Linear,
    out: Linear,
    ffn_in: Linear,
    ffn_out: Linear,
    // Modulated blocks.
    adaln_attn: Option<AdaLn>,
    adaln_ffn: Option<AdaLn>,
    premod: Option<Linear>,
    kernels: Kernels,
    // Post-norm blocks.
    norm_attn: Option<AffineNorm>,
    norm_ffn: Option<AffineNorm>,
}

impl Block {
    fn new(p: &Params, c: &TransformerConfig) -> Result<Self> {
        let d = c.width;
        let modulated = c.block == BlockKind::Modulated;
        Ok(Self {
            qkv: Linear::new(&p.pp("attn.qkv"), d, 3 * d, false)?,
            out: Linear::new(&p.pp("attn.out"), d, d, false)?,
            ffn_in: Linear::new(&p.pp("ffn.in"), d, c.ffn, false)?,
            ffn_out: Linear::new(&p.pp("ffn.out"), c.ffn, d, false)?,
            adaln_attn: if modulated {
                Some(AdaLn::new(&p.pp("adaln_attn"), c.context, d)?)
            } else {
                None
            },
            adaln_ffn: if modulated {
                Some(AdaLn::new(&p.pp("adaln_ffn"), c.context, d)?)
            } else {
                None
            },
            premod: if modulated {
                Some(Linear::new(&p.pp("premod"), c.context, 4 * d, true)?)
            } else {
                None
            },
            norm_attn: if modulated {
                None
            } else {
                Some(AffineNorm::new(&p.pp("norm_attn"), d)?)
            },
            norm_ffn: if modulated {
                None
            } else {
                Some(AffineNorm::new(&p.pp("norm_ffn"), d)?)
            },
            kernels: p.kernels(),
        })
    }

    fn ffn(&self, x: &Tensor) -> Result<Tensor> {
        self.ffn_out
            .forward(&silu_with(&self.ffn_in.forward(x)?, self.kernels)?)
    }
}

/// Rotary embedding of x (batch, heads, T, head_dim) at positions start..start+T, in the
/// half-split layout: (x₁, x₂) → (x₁ cos − x₂ sin, x₁ sin + x₂ cos).
pub fn rope(x: &Tensor, start: usize) -> Result<Tensor> {
    let (_b, _h, t, dh) = x.dims4()?;
    let half = dh / 2;
    let mut cos = Vec::with_capacity(t * half);
    let mut sin = Vec::with_capacity(t * half);
    for pos in start..start + t {
        for i in 0..half {
            let freq = ROPE_BASE.powf(-(2.0 * i as f64) / dh as f64);
            let angle = pos as f64 * freq;
            cos.push(libm::cos(angle) as f32);
            sin.push(libm::sin(angle) as f32);
        }
    }
    let cos = Tensor::from_vec(cos, (1, 1, t, half), x.device())?;
    let sin = Tensor::from_vec(sin, (1, 1, t, half), x.device())?;
    let x1 = x.narrow(D::Minus1, 0, half)?;
    let x2 = x.narrow(D::Minus1, half, half)?;
    Tensor::cat(
        &[
            (x1.broadcast_mul(&cos)? - x2.broadcast_mul(&sin)?)?,
            (x1.broadcast_mul(&sin)? + x2.broadcast_mul(&cos)?)?,
        ],
        D::Minus1,
    )
}

pub struct Transformer {
    pub config: TransformerConfig,
    blocks: Vec<Block>,
    positions: Option<Tensor>,
}

impl Transformer {
    pub fn new(p: &Params, config: TransformerConfig) -> Result<Self> {
        if !config.width.is_multiple_of(config.heads)
            || !(config.width / config.heads).is_multiple_of(2)
        {
            return Err(candle_core::Error::Msg(format!(
                "transformer: width {} must split into {} heads of even size",
                config.width, config.heads
            )));
        }
        let blocks = (0..config.layers)
            .map(|i| Block::new(&p.pp(&format!("blocks.{i}")), &config))
            .collect::<Result<Vec<_>>>()?;
        let positions = match config.block {
            BlockKind::PostNorm => Some(p.get(
                &[config.max_len, config.width],
                "positions",
                Init::FanIn(config.width),
            )?),
            BlockKind::Modulated => None,
        };
        Ok(Self {
            config,
            blocks,
            positions,
        })
    }

    /// Runs T new tokens x (batch, T, width) with ψ (batch, T, context; modulated blocks only)
    /// after the tokens already in `cache`, appends their keys and values, and returns the
    /// outputs (batch, T, width).
    pub fn forward(&self, x: &Tensor, psi: Option<&Tensor>, cache: &mut KvCache) -> Result<Tensor> {
        let (batch, t, d) = x.dims3()?;
        let c = &self.config;
        let (heads, dh) = (c.heads, c.width / c.heads);
        let start = cache.len();
        if cache.layers.len() != self.blocks.len() {
            cache.layers = vec![None; self.blocks.len()];
        }
        let psi = match (c.block, psi) {
            (BlockKind::Modulated, Some(p)) => Some(p),
            (BlockKind::Modulated, None) => {
                return Err(candle_core::Error::Msg(
                    "transformer: modulated blocks need ψ".into(),
                ))
            }
            (BlockKind::PostNorm, _) => None,
        };
        let mut u = x.clone();
        if let Some(table) = &self.positions {
            if start + t > c.max_len {
                return Err(candle_core::Error::Msg(format!(
                    "transformer: position {} past max_len {}",
                    start + t,
                    c.max_len
                )));
            }
            u = u.broadcast_add(&table.narrow(0, start, t)?.unsqueeze(0)?)?;
        }
        // Causal mask over cached + new positions: new token i sees positions ≤ start + i.
        let total = start + t;
        let mask: Vec<f32> = (0..t)
            .flat_map(|i| (0..total).map(move |j| if j <= start + i { 0.0 } else { -1e9 }))
            .collect();
        let mask = Tensor::from_vec(mask, (1, 1, t, total), x.device())?;
        let split = |m: &Tensor| -> Result<Tensor> {
            m.reshape((batch, t, heads, dh))?
                .transpose(1, 2)?
                .contiguous()
        };
        for (block, layer_cache) in self.blocks.iter().zip(cache.layers.iter_mut()) {
            // Attention sub-block.
            let (attn_in, gate) = match (&block.adaln_attn, psi) {
                (Some(ada), Some(psi)) => {
                    let (gamma, shift, gate) = ada.forward(psi)?;
                    let normed = layer_norm(&u, LN_EPS)?;
                    ((normed.mul(&(gamma + 1.0)?)? + shift)?, Some(gate))
                }
                _ => (u.clone(), None),
            };
            let qkv = block.qkv.forward(&attn_in)?;
            let q = qkv.narrow(D::Minus1, 0, d)?;
            let mut k = qkv.narrow(D::Minus1, d, d)?;
            let mut v = qkv.narrow(D::Minus1, 2 * d, d)?;
            if let (Some(premod), Some(psi)) = (&block.premod, psi) {
                let m = premod.forward(psi)?;
                let part = |i: usize| m.narrow(D::Minus1, i * d, d);
                k = (k.mul(&(part(0)? + 1.0)?)? + part(1)?)?;
                v = (v.mul(&(part(2)? + 1.0)?)? + part(3)?)?;
            }
            let (mut q, mut k, v) = (split(&q)?, split(&k)?, split(&v)?);
            if c.block == BlockKind::Modulated {
                q = rope(&q, start)?;
                k = rope(&k, start)?;
            }
            let (k_all, v_all) = match layer_cache.take() {
                Some((kc, vc)) => (Tensor::cat(&[&kc, &k], 2)?, Tensor::cat(&[&vc, &v], 2)?),
                None => (k, v),
            };
            let scores = (q.matmul(&k_all.t()?)? / (dh as f64).sqrt())?.broadcast_add(&mask)?;
            let weights = candle_nn::ops::softmax(&scores, D::Minus1)?;
            let attended = weights
                .matmul(&v_all)?
                .transpose(1, 2)?
                .reshape((batch, t, d))?;
            *layer_cache = Some((k_all, v_all));
            let attn_out = block.out.forward(&attended)?;
            u = match (&gate, &block.norm_attn) {
                (Some(g), _) => (u + g.mul(&attn_out)?)?,
                (None, Some(norm)) => norm.forward(&(u + attn_out)?)?,
                (None, None) => (u + attn_out)?,
            };
            // FFN sub-block.
            u = match (&block.adaln_ffn, psi, &block.norm_ffn) {
                (Some(ada), Some(psi), _) => {
                    let (gamma, shift, gate) = ada.forward(psi)?;
                    let normed = layer_norm(&u, LN_EPS)?;
                    let y = block.ffn(&(normed.mul(&(gamma + 1.0)?)? + shift)?)?;
                    (u + gate.mul(&y)?)?
                }
                (_, _, Some(norm)) => {
                    let y = block.ffn(&u)?;
                    norm.forward(&(u + y)?)?
                }
                _ => (&u + block.ffn(&u)?)?,
            };
        }
        if c.block == BlockKind::Modulated {
            u = layer_norm(&u, LN_EPS)?;
        }
        Ok(u)
    }
}
