//! Returns of imagined rollouts: the λ-return of Eq. (`eq:lambda-return`),
//! G_t = r̂_t + γ·n̂_t·[(1 − λ)·V(s_{t+1}) + λ·G_{t+1}], bootstrapped with G_H = V(s_H), and the
//! return normaliser of DreamerV3 / STORM: advantages divided by max(1, P95 − P5) of the
//! λ-returns, each percentile tracked with an EMA (DESIGN.md §6).

use serde::{Deserialize, Serialize};

/// λ-returns of one batch of rollouts, time-major: `rewards[t][b]` and `continues[t][b]` for
/// t < H are r̂ and n̂ after action a_t, `values[t][b]` for t ≤ H is V(s_t). Returns G_t for t < H.
pub fn lambda_returns(
    rewards: &[Vec<f32>],
    continues: &[Vec<f32>],
    values: &[Vec<f32>],
    gamma: f32,
    lambda: f32,
) -> Vec<Vec<f32>> {
    let horizon = rewards.len();
    assert_eq!(continues.len(), horizon, "one continuation per reward");
    assert_eq!(values.len(), horizon + 1, "values of s_0 … s_H");
    let mut out = vec![Vec::new(); horizon];
    let mut next = values[horizon].clone();
    for t in (0..horizon).rev() {
        let g: Vec<f32> = (0..next.len())
            .map(|b| {
                let bootstrap = (1.0 - lambda) * values[t + 1][b] + lambda * next[b];
                rewards[t][b] + gamma * continues[t][b] * bootstrap
            })
            .collect();
        out[t] = g.clone();
        next = g;
    }
    out
}

/// The `q`-quantile (0 ≤ q ≤ 1) of `values` with linear interpolation between order statistics
/// (numpy's default and torch.quantile's).
pub fn quantile(values: &[f32], q: f32) -> f32 {
    if values.is_empty() {
        return 0.0;
    }
    let mut sorted = values.to_vec();
    sorted.sort_by(f32::total_cmp);
    let pos = q.clamp(0.0, 1.0) * (sorted.len() - 1) as f32;
    let lo = pos.floor() as usize;
    let hi = (lo + 1).min(sorted.len() - 1);
    sorted[lo] + (sorted[hi] - sorted[lo]) * (pos - lo as f32)
}

/// EMAs of the 5th and 95th percentiles of λ-returns; the scale is max(1, P95 − P5).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ReturnNormaliser {
    pub decay: f32,
    pub low: Option<f32>,
    pub high: Option<f32>,
}

impl ReturnNormaliser {
    pub fn new(decay: f32) -> Self {
        Self {
            decay,
            low: None,
            high: None,
        }
    }

    /// Folds one batch of returns in; the first batch sets the EMAs directly.
    pub fn update(&mut self, returns: &[f32]) {
        let (p5, p95) = (quantile(returns, 0.05), quantile(returns, 0.95));
        let ema = |old: Option<f32>, x: f32| match old {
            Some(o) => self.decay * o + (1.0 - self.decay) * x,
            None => x,
        };
        self.low = Some(ema(self.low, p5));
        self.high = Some(ema(self.high, p95));
    }

    /// max(1, P95 − P5) of the tracked percentiles (1 before any update).
    pub fn scale(&self) -> f32 {
        match (self.low, self.high) {
            (Some(lo), Some(hi)) => (hi - lo).max(1.0),
            _ => 1.0,
        }
    }
}
