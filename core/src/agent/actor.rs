//! The actor π_θ(a | s) (DESIGN.md §6): an MLP on the state features
//! (`WorldModel::actor_features`: [z, h], then ψ for VD-STORM, plus the privileged head's
//! reading where enabled; DESIGN.md §5) to a bounded normal per action dimension, mean
//! tanh(m) ∈ (−1, 1) and standard
//! deviation σ = σ_min + (σ_max − σ_min)·sigmoid(s + 2) ∈ (0.1, 1). Samples are drawn from our
//! seeded stream (candle's CPU generator cannot be seeded) and clipped to [−1, 1] before they
//! reach the world model or the car; REINFORCE scores the unclipped sample.

use candle_core::{Result, Tensor, D};
use rand_chacha::ChaCha8Rng;

use crate::nn::{sigmoid, Activation, Mlp, Params};
pub use crate::util::standard_normal;

/// ln √(2π).
const HALF_LN_TWO_PI: f64 = 0.918_938_533_204_672_8;

pub struct Actor {
    mlp: Mlp,
    actions: usize,
    min_std: f64,
    max_std: f64,
}

/// A diagonal normal over actions, (B, A) mean and standard deviation.
pub struct ActionDist {
    pub mean: Tensor,
    pub std: Tensor,
}

impl Actor {
    /// `inputs` state features, `hidden` units in each of `layers` hidden layers.
    pub fn new(
        p: &Params,
        inputs: usize,
        hidden: usize,
        layers: usize,
        actions: usize,
        (min_std, max_std): (f64, f64),
    ) -> Result<Self> {
        let mut sizes = vec![inputs];
        sizes.extend(std::iter::repeat_n(hidden, layers));
        sizes.push(2 * actions);
        Ok(Self {
            mlp: Mlp::new(p, &sizes, Activation::Silu, false)?,
            actions,
            min_std,
            max_std,
        })
    }

    /// a ~ π(·|features), clipped, when exploring; else the mean (detached either way).
    pub fn act(&self, features: &Tensor, rng: &mut ChaCha8Rng, explore: bool) -> Result<Tensor> {
        let dist = self.dist(&features.detach())?;
        if explore {
            clip_action(&dist.sample(rng)?)
        } else {
            Ok(dist.mean.detach())
        }
    }

    /// The action distribution of features (B, inputs).
    pub fn dist(&self, features: &Tensor) -> Result<ActionDist> {
        let out = self.mlp.forward(features)?;
        let a = self.actions;
        let mean = crate::nn::tanh(&out.narrow(D::Minus1, 0, a)?)?;
        let raw_std = (out.narrow(D::Minus1, a, a)? + 2.0)?;
        let std = sigmoid(&raw_std)?.affine(self.max_std - self.min_std, self.min_std)?;
        Ok(ActionDist { mean, std })
    }
}

impl ActionDist {
    /// An unclipped sample μ + σ·ε, detached.
    pub fn sample(&self, rng: &mut ChaCha8Rng) -> Result<Tensor> {
        let noise: Vec<f32> = (0..self.mean.elem_count())
            .map(|_| standard_normal(rng) as f32)
            .collect();
        let noise = Tensor::from_vec(noise, self.mean.shape(), self.mean.device())?;
        (&self.mean + self.std.mul(&noise)?)?.detach().contiguous()
    }

    /// log π(x) summed over action dimensions, (B,).
    pub fn log_prob(&self, x: &Tensor) -> Result<Tensor> {
        let z = ((x - &self.mean)? / &self.std)?;
        let per_dim = ((z.sqr()? * -0.5)? - self.std.log()?)?.affine(1.0, -HALF_LN_TWO_PI)?;
        per_dim.sum(D::Minus1)
    }

    /// Differential entropy Σ ½·ln(2πe·σ²), (B,).
    pub fn entropy(&self) -> Result<Tensor> {
        self.std
            .log()?
            .affine(1.0, 0.5 + HALF_LN_TWO_PI)?
            .sum(D::Minus1)
    }
}

/// The action the world model and the car receive: a sample clipped to [−1, 1].
pub fn clip_action(sample: &Tensor) -> Result<Tensor> {
    sample.clamp(-1f32, 1f32)
}
