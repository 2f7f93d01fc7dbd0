//! Distributions of the world model (STORM / DreamerV3, paper Eq. `eq:wm-loss`):
//! symlog / symexp, the symlog two-hot encoding of rewards over 255 bins, the 32 × 32
//! categorical latent with 1% unimix and straight-through sampling, and the KL terms with
//! free bits, L = max(1, KL) per sample.

use candle_core::{DType, Device, Result, Tensor, D};
use rand_chacha::ChaCha8Rng;

use crate::util::uniform;

/// symlog(x) = sign(x)·ln(1 + |x|).
pub fn symlog(x: f32) -> f32 {
    x.signum() * x.abs().ln_1p()
}

/// symexp(y) = sign(y)·(e^{|y|} − 1), the inverse of [`symlog`].
pub fn symexp(y: f32) -> f32 {
    y.signum() * y.abs().exp_m1()
}

/// Two-hot bins, uniform in symlog space.
#[derive(Clone, Debug, PartialEq)]
pub struct TwoHot {
    pub bins: Vec<f32>,
}

impl TwoHot {
    /// `count` bins from −`limit` to `limit` in symlog space (DreamerV3: 255 over ±20).
    pub fn new(count: usize, limit: f32) -> Self {
        let step = 2.0 * limit / (count - 1) as f32;
        Self {
            bins: (0..count).map(|i| -limit + step * i as f32).collect(),
        }
    }

    pub fn paper() -> Self {
        Self::new(255, 20.0)
    }

    /// The two-hot target of `value`: weights on the two bins around symlog(value), summing to 1.
    pub fn encode(&self, value: f32) -> Vec<f32> {
        let n = self.bins.len();
        let y = symlog(value).clamp(self.bins[0], self.bins[n - 1]);
        let step = self.bins[1] - self.bins[0];
        let pos = ((y - self.bins[0]) / step).clamp(0.0, (n - 1) as f32);
        let lo = (pos.floor() as usize).min(n - 2);
        let w_hi = pos - lo as f32;
        let mut out = vec![0.0; n];
        out[lo] = 1.0 - w_hi;
        out[lo + 1] += w_hi;
        out
    }

    /// Targets for a batch of values, (n, bins).
    pub fn encode_batch(&self, values: &[f32], device: &Device) -> Result<Tensor> {
        let data: Vec<f32> = values.iter().flat_map(|&v| self.encode(v)).collect();
        Tensor::from_vec(data, (values.len(), self.bins.len()), device)
    }

    /// symexp of the expected bin under `probs`.
    pub fn decode(&self, probs: &[f32]) -> f32 {
        symexp(probs.iter().zip(&self.bins).map(|(p, b)| p * b).sum())
    }

    /// Decoded values of logits (..., bins) → (...).
    pub fn decode_logits(&self, logits: &Tensor) -> Result<Tensor> {
        let probs = candle_nn::ops::softmax(logits, D::Minus1)?;
        let bins = Tensor::from_slice(&self.bins, self.bins.len(), logits.device())?;
        let y = probs.broadcast_mul(&bins)?.sum(D::Minus1)?;
        // symexp on tensors.
        let sign = y.sign()?;
        sign.mul(&(y.abs()?.exp()? - 1.0)?)
    }
}

/// Cross-entropy of logits (n, bins) against two-hot targets (n, bins), one per row: (n).
pub fn two_hot_nll(logits: &Tensor, targets: &Tensor) -> Result<Tensor> {
    let log_probs = candle_nn::ops::log_softmax(logits, D::Minus1)?;
    (targets * log_probs)?.sum(D::Minus1)?.neg()
}

/// Mean of `x` over the entries where `mask` (same shape, 0 or 1) is 1; 0 where the mask is
/// empty, so that a batch without a single valid entry adds nothing instead of NaN.
pub fn masked_mean(x: &Tensor, mask: &Tensor) -> Result<Tensor> {
    // The count stays a tensor: reading it back would stall a GPU on every loss term.
    let count = mask.sum_all()?.maximum(1f32)?;
    (x * mask)?.sum_all()?.div(&count)
}

/// Probabilities of a categorical latent with `groups` × `classes` logits (..., groups, classes),
/// mixed with a uniform share `unimix`.
pub fn unimix_probs(logits: &Tensor, unimix: f64) -> Result<Tensor> {
    let classes = logits.dim(D::Minus1)?;
    let probs = candle_nn::ops::softmax(logits, D::Minus1)?;
    probs.affine(1.0 - unimix, unimix / classes as f64)
}

/// A one-hot sample per group from `probs` (..., classes), drawn with our own seeded stream, with
/// the straight-through gradient: sample + probs − sg(probs).
pub fn straight_through_sample(probs: &Tensor, rng: &mut ChaCha8Rng) -> Result<Tensor> {
    let classes = probs.dim(D::Minus1)?;
    let flat = probs.flatten_to(D::Minus2)?.reshape(((), classes))?;
    let rows = flat.to_dtype(DType::F32)?.to_vec2::<f32>()?;
    let mut onehot = vec![0.0f32; rows.len() * classes];
    for (r, row) in rows.iter().enumerate() {
        let u = uniform(rng, 0.0, 1.0) as f32 * row.iter().sum::<f32>();
        let mut acc = 0.0;
        let mut pick = classes - 1;
        for (c, p) in row.iter().enumerate() {
            acc += p;
            if u < acc {
                pick = c;
                break;
            }
        }
        onehot[r * classes + pick] = 1.0;
    }
    let sample = Tensor::from_vec(onehot, probs.shape(), probs.device())?;
    (sample + probs)? - probs.detach()
}

/// KL(p ‖ q) summed over groups and classes for probabilities (..., groups, classes) → (...).
pub fn categorical_kl(p: &Tensor, q: &Tensor) -> Result<Tensor> {
    let eps = 1e-8;
    let log_ratio = ((p + eps)?.log()? - (q + eps)?.log()?)?;
    (p * log_ratio)?.sum(D::Minus1)?.sum(D::Minus1)
}

/// The two KL terms of Eq. `eq:wm-loss` with free bits: L_dyn = max(1, KL[sg(q) ‖ p]) and
/// L_rep = max(1, KL[q ‖ sg(p)]), per sample then averaged over the samples where `mask`
/// (the KL's shape, 0 or 1) is 1. Also returns the mean raw KL over them.
pub fn kl_losses(
    posterior: &Tensor,
    prior: &Tensor,
    free_bits: f64,
    mask: &Tensor,
) -> Result<(Tensor, Tensor, Tensor)> {
    let dyn_kl = categorical_kl(&posterior.detach(), prior)?;
    let rep_kl = categorical_kl(posterior, &prior.detach())?;
    let raw = masked_mean(&dyn_kl.detach(), mask)?;
    Ok((
        masked_mean(&dyn_kl.maximum(free_bits)?, mask)?,
        masked_mean(&rep_kl.maximum(free_bits)?, mask)?,
        raw,
    ))
}
