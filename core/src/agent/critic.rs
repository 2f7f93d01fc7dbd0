//! The critic V_ρ(s) (DESIGN.md §6): an MLP on the state features to 255 symlog two-hot bins
//! (DreamerV3), its last layer zero-initialised so that every value starts at 0, and a slow copy
//! whose weights follow the critic with an EMA (rate 0.02 per update) and regularise it.

use candle_core::{Result, Tensor, D};

use crate::nn::{Activation, Mlp, Params};
use crate::wm::dist::TwoHot;

pub struct Critic {
    mlp: Mlp,
    pub two_hot: TwoHot,
}

impl Critic {
    pub fn new(
        p: &Params,
        inputs: usize,
        hidden: usize,
        layers: usize,
        bins: usize,
    ) -> Result<Self> {
        let mut sizes = vec![inputs];
        sizes.extend(std::iter::repeat_n(hidden, layers));
        sizes.push(bins);
        Ok(Self {
            mlp: Mlp::new(p, &sizes, Activation::Silu, true)?,
            two_hot: TwoHot::new(bins, 20.0),
        })
    }

    /// Bin logits of features (B, inputs), (B, bins).
    pub fn logits(&self, features: &Tensor) -> Result<Tensor> {
        self.mlp.forward(features)
    }

    /// V(s) of features (B, inputs), (B,).
    pub fn value(&self, features: &Tensor) -> Result<Tensor> {
        self.two_hot.decode_logits(&self.logits(features)?)
    }

    /// Σ_b w_b · CE(logits_b, two-hot(target_b)) / Σ_b w_b.
    pub fn loss(&self, logits: &Tensor, targets: &[f32], weights: &Tensor) -> Result<Tensor> {
        let encoded = self.two_hot.encode_batch(targets, logits.device())?;
        let log_probs = candle_nn::ops::log_softmax(logits, D::Minus1)?;
        let ce = (encoded * log_probs)?.sum(D::Minus1)?.neg()?;
        let total = weights.sum_all()?.to_scalar::<f32>()?.max(1e-6);
        (ce * weights)?.sum_all()? / total as f64
    }
}

/// θ_slow ← (1 − rate)·θ_slow + rate·θ for every parameter `slow_prefix…` of `params`, from its
/// counterpart `fast_prefix…` of the same name.
pub fn ema_update(params: &Params, slow_prefix: &str, fast_prefix: &str, rate: f64) -> Result<()> {
    let vars = params.vars();
    for (name, slow) in vars.iter().filter(|(n, _)| n.starts_with(slow_prefix)) {
        let fast_name = format!("{fast_prefix}{}", &name[slow_prefix.len()..]);
        let Some(fast) = vars.get(&fast_name) else {
            return Err(candle_core::Error::Msg(format!(
                "critic EMA: `{name}` has no counterpart `{fast_name}`"
            )));
        };
        let next =
            (slow.as_tensor().affine(1.0 - rate, 0.0)? + fast.as_tensor().affine(rate, 0.0)?)?;
        slow.set(&next.detach())?;
    }
    Ok(())
}
