//! The world model (paper Eq. `eq:wm-loss`, Eq. `eq:dd-loss`; DESIGN.md §5): tokenizer,
//! token stem [z_t, a_t] → two-layer MLP with LayerNorm, the causal Transformer, and heads on
//! h_t for the prior of z_{t+1}, the reward r_t (symlog two-hot) and the continuation flag.
//! ψ enters detached (stop-gradient) where the method's switches say (`method`): through
//! AdaLN/PreMod for DynaDreamer, concatenated at the stem for `no-modulation`, into the
//! actor-critic's input only for `vd-storm`, nowhere for `storm`.
//!
//! Optionally (`privileged_weight` > 0, a deviation listed in README "Design") a head on
//! the actor's input [z_t, h_{t−1}] regresses the privileged state of step t (lateral
//! deviation, heading error, speed, yaw rate, route curvature ahead, road-wheel angle), so that
//! the representation the actor reads must hold where the lane is. Only training reads the
//! targets; acting and imagining see the BEV and ψ as before.

use candle_core::{DType, Device, Result, Tensor, D};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::dist::{
    kl_losses, masked_mean, straight_through_sample, two_hot_nll, unimix_probs, TwoHot,
};
pub use super::method::WmVariant;
use super::tokenizer::{Tokenizer, TokenizerConfig};
use super::transformer::{KvCache, Transformer, TransformerConfig};
use crate::nn::{layer_norm, silu_with, Activation, Kernels, Linear, Mlp, Params};
use crate::sim::clearance::{CLEARANCE_PRECISION, CLEARANCE_RANGE};
use crate::sim::privileged::{FEATURES, PRECISION};

/// Global-norm clip of world-model gradients (STORM and DreamerV3 use 1000 on their losses).
pub const GRAD_CLIP: f64 = 1000.0;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WmConfig {
    pub variant: WmVariant,
    pub tokenizer: TokenizerConfig,
    pub layers: usize,
    pub width: usize,
    pub heads: usize,
    /// Sequence length T of a training batch: the longest run of tokens the model is trained
    /// on, so an imagination's context plus horizon must fit in it (beyond it, RoPE meets
    /// distances it never saw and learned absolute positions have untrained rows).
    pub seq_len: usize,
    pub batch: usize,
    /// |ψ|.
    pub context: usize,
    pub unimix: f64,
    pub free_bits: f64,
    pub beta_dyn: f64,
    pub beta_rep: f64,
    pub learning_rate: f64,
    pub reward_bins: usize,
    /// Weight of the privileged-state regression from [z_t, h_{t−1}]; 0 (the paper): no head.
    #[serde(default)]
    pub privileged_weight: f64,
    /// The actor and critic read the head's reading ŝ_t (in units of its precision, detached)
    /// after [z_t, h_{t−1}]; needs `privileged_weight` > 0.
    #[serde(default)]
    pub actor_reads_privileged: bool,
    /// Imagination applies an out-of-lane rule to the privileged head's reading of each
    /// imagined state: ĉ_t is multiplied by 1[|ŝ_lat(z_{t+1}, h_t)| ≤ this], the lateral
    /// deviation in units of the simulator's limit (`sim::privileged`; 1 is the simulator's own
    /// rule, below 1 a tighter lane), as MBPO (Janner et al., 2019) applies its tasks' known
    /// termination functions to predicted states. The continuation head alone misses departures
    /// (ĉ ≈ 0.95-0.996 at them). 0: off. Needs `privileged_weight` > 0.
    #[serde(default)]
    pub imagined_lane_limit: f64,
    /// The privileged head also regresses the ego's clearance to traffic ahead
    /// (`sim::clearance`, in units of its 15 m range) as a ninth output; the replay logs it.
    /// Needs `privileged_weight` > 0.
    #[serde(default)]
    pub privileged_clearance: bool,
    /// Imagination applies a collision rule to the head's reading of each imagined state, as
    /// the lane rule does: ĉ_t is multiplied by 1[ĉl(z_{t+1}, h_t) ≥ this] with ĉl the
    /// clearance in metres (DEVIATIONS.md #21). The continuation head alone misses collisions.
    /// 0: off. Needs `privileged_clearance`.
    #[serde(default)]
    pub imagined_clearance_limit: f64,
}

impl WmConfig {
    /// Width of the privileged head's reading: the `sim::privileged` features, then the
    /// clearance with `privileged_clearance`.
    pub fn privileged_outputs(&self) -> usize {
        FEATURES + usize::from(self.privileged_clearance)
    }

    /// STORM's sizes: 2 layers, width 512, 8 heads, 128 × 128 BEV, batch 16 × 64.
    pub fn paper() -> Self {
        crate::presets::builtin("paper", "wm")
    }

    /// 64 × 64 BEV and a smaller batch: about a second per update on this machine. T = 24 is
    /// the shortest that holds the paper's imagination, K_ctx = 8 real steps then H = 16.
    pub fn cpu() -> Self {
        crate::presets::builtin("cpu", "wm")
    }

    /// Seconds, for tests.
    pub fn smoke() -> Self {
        crate::presets::builtin("smoke", "wm")
    }

    /// Width of the actor's and critic's input ([`WorldModel::actor_features`]).
    pub fn actor_inputs(&self) -> usize {
        let psi = if self.variant.switches().actor_reads_psi {
            self.context
        } else {
            0
        };
        let privileged = if self.actor_reads_privileged {
            self.privileged_outputs()
        } else {
            0
        };
        self.tokenizer.latent() + self.width + psi + privileged
    }

    fn transformer(&self) -> TransformerConfig {
        TransformerConfig {
            layers: self.layers,
            width: self.width,
            heads: self.heads,
            ffn: 4 * self.width,
            max_len: self.seq_len.max(64),
            context: self.context,
            block: self.variant.switches().block,
        }
    }
}

/// A training batch of sequences, all f32.
#[derive(Clone)]
pub struct WmBatch {
    /// (B, T, 3, H, W) in [0, 1].
    pub images: Tensor,
    /// (B, T, 2).
    pub actions: Tensor,
    /// (B, T): reward after a_t.
    pub rewards: Vec<f32>,
    /// (B, T): 1 where the episode continues after step t.
    pub continues: Tensor,
    /// (B, T): 1 where frame t is a real observation, 0 where a sequence that outran its
    /// episode is padded (reconstruction).
    pub frame_mask: Tensor,
    /// (B, T): 1 where step t has a successor in its episode (reward, continuation, and the
    /// prior from h_t of frame t + 1); 0 at the episode's last observation and in the padding.
    pub transition_mask: Tensor,
    /// ψ_t (B, T, |ψ|), already detached; ignored by `storm` and `vd-storm`.
    pub psi: Option<Tensor>,
    /// The privileged state of each frame (B, T, 8), where the replay logged it: the targets of
    /// the privileged head (required when the model has one).
    pub privileged: Option<Tensor>,
}

impl WmBatch {
    /// Both masks all ones: every sequence of `(b, t)` lies inside its episode and does not
    /// reach its last observation.
    pub fn complete_masks(
        b: usize,
        t: usize,
        device: &candle_core::Device,
    ) -> Result<(Tensor, Tensor)> {
        Ok((
            Tensor::ones((b, t), DType::F32, device)?,
            Tensor::ones((b, t), DType::F32, device)?,
        ))
    }

    /// The first `k` steps of frames, actions and ψ: an imagination's warm-up context.
    pub fn prefix(&self, k: usize) -> Result<(Tensor, Tensor, Option<Tensor>)> {
        Ok((
            self.images.narrow(1, 0, k)?,
            self.actions.narrow(1, 0, k)?,
            self.psi.as_ref().map(|p| p.narrow(1, 0, k)).transpose()?,
        ))
    }
}

/// Forward phases of a world-model update, in order.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum WmPhase {
    /// Conv encoder, posterior and its straight-through sample.
    Encoder,
    /// Transposed-conv decoder and the reconstruction loss.
    Decoder,
    /// Stem and causal Transformer.
    Transformer,
    /// Prior, reward and continuation heads and the remaining loss terms.
    Heads,
}

/// Named world-model losses.
pub struct WmLosses {
    pub total: Tensor,
    pub reconstruction: Tensor,
    pub reward: Tensor,
    pub continuation: Tensor,
    pub dynamics: Tensor,
    pub representation: Tensor,
    /// Mean KL(posterior ‖ prior) before free bits, for reporting.
    pub kl: Tensor,
    /// Σ_k ((ŝ_k − s_k) / precision_k)² per frame, masked mean (0 without a privileged head).
    pub privileged: Tensor,
    /// The posterior samples z (B, T, latent), detached: imagination contexts.
    pub latents: Tensor,
    /// h_t of each token (B, T, width), detached: with `latents`, the actor's features of the
    /// batch's real steps (behaviour cloning reads [z_t, h_{t−1}]).
    pub hidden: Tensor,
}

pub struct WorldModel {
    pub config: WmConfig,
    pub tokenizer: Tokenizer,
    stem_in: Linear,
    stem_out: Linear,
    pub transformer: Transformer,
    prior_head: Linear,
    reward_head: Mlp,
    continue_head: Mlp,
    privileged_head: Option<Mlp>,
    pub two_hot: TwoHot,
    kernels: Kernels,
}

impl WorldModel {
    pub fn new(p: &Params, config: WmConfig) -> Result<Self> {
        let limit = config.imagined_lane_limit;
        if !(limit >= 0.0 && limit.is_finite()) {
            return Err(candle_core::Error::Msg(format!(
                "world model: wm.imagined_lane_limit {limit} must be finite and ≥ 0"
            )));
        }
        if limit > 0.0 && config.privileged_weight <= 0.0 {
            return Err(candle_core::Error::Msg(
                "world model: wm.imagined_lane_limit reads the privileged head (wm.privileged_weight > 0)".into(),
            ));
        }
        let clearance_limit = config.imagined_clearance_limit;
        if !(0.0..CLEARANCE_RANGE).contains(&clearance_limit) {
            return Err(candle_core::Error::Msg(format!(
                "world model: wm.imagined_clearance_limit {clearance_limit} must be in [0, {CLEARANCE_RANGE}) m"
            )));
        }
        if clearance_limit > 0.0 && !config.privileged_clearance {
            return Err(candle_core::Error::Msg(
                "world model: wm.imagined_clearance_limit reads the head's clearance (wm.privileged_clearance = true)".into(),
            ));
        }
        if config.privileged_clearance && config.privileged_weight <= 0.0 {
            return Err(candle_core::Error::Msg(
                "world model: wm.privileged_clearance needs a privileged head (wm.privileged_weight > 0)".into(),
            ));
        }
        if config.actor_reads_privileged && config.privileged_weight <= 0.0 {
            return Err(candle_core::Error::Msg(
                "world model: wm.actor_reads_privileged needs a privileged head (wm.privileged_weight > 0)".into(),
            ));
        }
        let latent = config.tokenizer.latent();
        let stem_inputs = latent
            + 2
            + if config.variant.switches().psi_at_stem {
                config.context
            } else {
                0
            };
        let d = config.width;
        Ok(Self {
            tokenizer: Tokenizer::new(&p.pp("tokenizer"), config.tokenizer.clone())?,
            stem_in: Linear::new(&p.pp("stem.0"), stem_inputs, d, false)?,
            stem_out: Linear::new(&p.pp("stem.1"), d, d, false)?,
            transformer: Transformer::new(&p.pp("transformer"), config.transformer())?,
            prior_head: Linear::new(&p.pp("prior_head"), d, latent, false)?,
            reward_head: Mlp::new(
                &p.pp("reward_head"),
                &[d, d, config.reward_bins],
                Activation::Silu,
                true,
            )?,
            continue_head: Mlp::new(&p.pp("continue_head"), &[d, d, 1], Activation::Silu, false)?,
            // Made last, so that the other parameters draw the same initial values with or
            // without it.
            privileged_head: if config.privileged_weight > 0.0 {
                Some(Mlp::new(
                    &p.pp("privileged_head"),
                    &[latent + d, d, config.privileged_outputs()],
                    Activation::Silu,
                    true,
                )?)
            } else {
                None
            },
            two_hot: TwoHot::new(config.reward_bins, 20.0),
            kernels: p.kernels(),
            config,
        })
    }

    /// Tokens e_t (B, T, width) of latents z (B, T, latent), actions (B, T, 2) and ψ.
    pub fn embed(&self, z: &Tensor, actions: &Tensor, psi: Option<&Tensor>) -> Result<Tensor> {
        let input = match (self.config.variant.switches().psi_at_stem, psi) {
            (true, Some(psi)) => Tensor::cat(&[z, actions, psi], D::Minus1)?,
            (true, None) => {
                return Err(candle_core::Error::Msg(format!(
                    "world model: {:?} reads ψ at the stem; it needs ψ",
                    self.config.variant
                )))
            }
            (false, _) => Tensor::cat(&[z, actions], D::Minus1)?,
        };
        let h = silu_with(
            &layer_norm(&self.stem_in.forward(&input)?, 1e-5)?,
            self.kernels,
        )?;
        layer_norm(&self.stem_out.forward(&h)?, 1e-5)
    }

    /// ψ as the transformer takes it (only DynaDreamer's blocks read it).
    fn block_psi<'a>(&self, psi: Option<&'a Tensor>) -> Option<&'a Tensor> {
        psi.filter(|_| self.config.variant.switches().psi_modulates_blocks)
    }

    /// Runs tokens through the transformer after `cache`.
    pub fn sequence(
        &self,
        tokens: &Tensor,
        psi: Option<&Tensor>,
        cache: &mut KvCache,
    ) -> Result<Tensor> {
        self.transformer.forward(tokens, self.block_psi(psi), cache)
    }

    /// Prior probabilities of z_{t+1} (…, groups, classes) from h_t.
    pub fn prior(&self, h: &Tensor) -> Result<Tensor> {
        let c = &self.config.tokenizer;
        let mut shape = h.dims().to_vec();
        shape.pop();
        shape.extend([c.groups, c.classes]);
        unimix_probs(
            &self.prior_head.forward(h)?.reshape(shape)?,
            self.config.unimix,
        )
    }

    /// z ~ posterior of one BEV (RGB u8, side × side × 3, as the simulator renders it), detached,
    /// (1, latent): what acting in the real world feeds the sequence model.
    pub fn posterior_sample(&self, bev: &[u8], rng: &mut ChaCha8Rng) -> Result<Tensor> {
        let c = &self.config.tokenizer;
        let side = c.image;
        let pixels: Vec<f32> = bev.iter().map(|&p| p as f32 / 255.0).collect();
        let frame = Tensor::from_vec(pixels, (1, side, side, 3), &candle_core::Device::Cpu)?
            .permute((0, 3, 1, 2))?;
        let posterior = unimix_probs(&self.tokenizer.encode(&frame)?, self.config.unimix)?;
        Ok(straight_through_sample(&posterior, rng)?
            .reshape((1, c.latent()))?
            .detach())
    }

    /// Predicted reward (symexp of the two-hot mean) and continuation probability from h.
    pub fn reward_and_continue(&self, h: &Tensor) -> Result<(Tensor, Tensor)> {
        let reward = self.two_hot.decode_logits(&self.reward_head.forward(h)?)?;
        let cont = crate::nn::sigmoid(&self.continue_head.forward(h)?.squeeze(D::Minus1)?)?;
        Ok((reward, cont))
    }

    /// The privileged state read from the actor's input [z_t, h_{t−1}] (…, latent + width) → (…, 8),
    /// in the units of `sim::privileged`; None without a privileged head.
    pub fn privileged(&self, features: &Tensor) -> Option<Result<Tensor>> {
        self.privileged_head
            .as_ref()
            .map(|head| head.forward(features))
    }

    /// 1 where the privileged head reads the state of z_t (B, latent) after h_{t−1} (B, width)
    /// as one imagination goes on from, else 0 (B): inside the lane, |lateral deviation| ≤
    /// `imagined_lane_limit` × the simulator's limit, and clear of traffic, clearance ≥
    /// `imagined_clearance_limit`; None with neither rule.
    pub fn imagined_rules(&self, z: &Tensor, h: &Tensor) -> Option<Result<Tensor>> {
        let (lane, clearance) = (
            self.config.imagined_lane_limit,
            self.config.imagined_clearance_limit,
        );
        let head = self
            .privileged_head
            .as_ref()
            .filter(|_| lane > 0.0 || clearance > 0.0)?;
        Some((|| {
            let read = head.forward(&Tensor::cat(&[z, h], D::Minus1)?)?;
            let column = |k: usize| read.narrow(D::Minus1, k, 1)?.squeeze(D::Minus1);
            let mut keep = Tensor::ones(read.dim(0)?, z.dtype(), z.device())?;
            if lane > 0.0 {
                keep = keep.mul(&column(0)?.abs()?.le(lane)?.to_dtype(z.dtype())?)?;
            }
            if clearance > 0.0 {
                let metres = column(FEATURES)?.affine(CLEARANCE_RANGE, 0.0)?;
                keep = keep.mul(&metres.ge(clearance)?.to_dtype(z.dtype())?)?;
            }
            Ok(keep)
        })())
    }

    /// The precision each output of the privileged head is wanted to, (outputs).
    fn privileged_precision(&self, device: &Device) -> Result<Tensor> {
        let mut precision = PRECISION.to_vec();
        if self.config.privileged_clearance {
            precision.push(CLEARANCE_PRECISION);
        }
        Tensor::new(precision.as_slice(), device)
    }

    /// The actor's and critic's input from z_t (…, latent), h_{t−1} (…, width) and ψ_t (…, |ψ|):
    /// [z_t, h_{t−1}], then ψ_t for methods whose actor reads it (VD-STORM), then with
    /// `actor_reads_privileged` the privileged head's reading of [z_t, h_{t−1}] divided by the
    /// features' precision, detached (the agent's losses never train the world model). ψ is
    /// ignored by the other methods and an error when missing for VD-STORM.
    pub fn actor_features(&self, z: &Tensor, h: &Tensor, psi: Option<&Tensor>) -> Result<Tensor> {
        let state = Tensor::cat(&[z, h], D::Minus1)?;
        let features = match (self.config.variant.switches().actor_reads_psi, psi) {
            (true, Some(psi)) => Tensor::cat(&[&state, &psi.detach()], D::Minus1)?,
            (true, None) => {
                return Err(candle_core::Error::Msg(format!(
                    "world model: the {:?} actor reads ψ; it needs ψ",
                    self.config.variant
                )))
            }
            (false, _) => state.clone(),
        };
        match (&self.privileged_head, self.config.actor_reads_privileged) {
            (Some(head), true) => {
                let precision = self.privileged_precision(z.device())?.to_dtype(z.dtype())?;
                let read = head.forward(&state)?.broadcast_div(&precision)?.detach();
                Tensor::cat(&[features, read], D::Minus1)
            }
            _ => Ok(features),
        }
    }

    /// Eq. `eq:wm-loss` on a batch.
    pub fn losses(&self, batch: &WmBatch, rng: &mut ChaCha8Rng) -> Result<WmLosses> {
        self.losses_marked(batch, rng, |_| {})
    }

    /// `losses`, calling `mark(phase)` as each forward phase completes (for profiling).
    pub fn losses_marked(
        &self,
        batch: &WmBatch,
        rng: &mut ChaCha8Rng,
        mut mark: impl FnMut(WmPhase),
    ) -> Result<WmLosses> {
        let (b, t, ch, hgt, wid) = batch.images.dims5()?;
        let c = &self.config.tokenizer;
        let frames = batch.images.reshape((b * t, ch, hgt, wid))?;
        let posterior = unimix_probs(&self.tokenizer.encode(&frames)?, self.config.unimix)?;
        let z = straight_through_sample(&posterior, rng)?.reshape((b * t, c.latent()))?;
        mark(WmPhase::Encoder);
        let decoded = self.tokenizer.decode(&z)?;
        let frame_mask = batch.frame_mask.flatten_all()?;
        let transition_mask = batch.transition_mask.flatten_all()?;
        let reconstruction = masked_mean(
            &self.tokenizer.reconstruction_per_frame(&decoded, &frames)?,
            &frame_mask,
        )?;
        mark(WmPhase::Decoder);
        let z = z.reshape((b, t, c.latent()))?;
        let psi = batch.psi.as_ref().map(Tensor::detach);
        let tokens = self.embed(&z, &batch.actions, psi.as_ref())?;
        let h = self.sequence(&tokens, psi.as_ref(), &mut KvCache::new())?;
        mark(WmPhase::Transformer);
        // Prior from h_t against the posterior of t + 1, where step t has a successor.
        let prior = self.prior(&h.narrow(1, 0, t - 1)?)?;
        let post_next = posterior
            .reshape((b, t, c.groups, c.classes))?
            .narrow(1, 1, t - 1)?;
        let prior_mask = batch.transition_mask.narrow(1, 0, t - 1)?;
        let (dynamics, representation, kl) =
            kl_losses(&post_next, &prior, self.config.free_bits, &prior_mask)?;
        let reward_targets = self.two_hot.encode_batch(&batch.rewards, h.device())?;
        let reward_logits = self
            .reward_head
            .forward(&h)?
            .reshape((b * t, self.config.reward_bins))?;
        let reward = masked_mean(
            &two_hot_nll(&reward_logits, &reward_targets)?,
            &transition_mask,
        )?;
        let logit = self.continue_head.forward(&h)?.squeeze(D::Minus1)?;
        // Binary cross-entropy with logits: softplus(x) − y·x, softplus(x) = relu(x) +
        // ln(1 + e^{−|x|}) so that it cannot overflow.
        let softplus = (logit.relu()? + (logit.abs()?.neg()?.exp()? + 1.0)?.log()?)?;
        let continuation = masked_mean(
            &(softplus - batch.continues.mul(&logit)?)?.flatten_all()?,
            &transition_mask,
        )?;
        let total = reconstruction.add(&reward)?.add(&continuation)?;
        let total = total.add(&dynamics.affine(self.config.beta_dyn, 0.0)?)?;
        let total = total.add(&representation.affine(self.config.beta_rep, 0.0)?)?;
        let (privileged, total) = match &self.privileged_head {
            None => (Tensor::zeros((), DType::F32, h.device())?, total),
            Some(head) => {
                let target = batch.privileged.as_ref().ok_or_else(|| {
                    candle_core::Error::Msg(
                        "world model: wm.privileged_weight > 0 needs the replay's privileged state (and its clearance with wm.privileged_clearance), and this batch has none".into(),
                    )
                })?;
                let features = Tensor::cat(&[&z, &previous_hidden(&h)?], 2)?;
                let precision = self.privileged_precision(h.device())?;
                let error = head
                    .forward(&features)?
                    .sub(&target.to_dtype(h.dtype())?)?
                    .broadcast_div(&precision)?;
                let privileged =
                    masked_mean(&error.sqr()?.sum(D::Minus1)?.flatten_all()?, &frame_mask)?;
                let total = total.add(&privileged.affine(self.config.privileged_weight, 0.0)?)?;
                (privileged, total)
            }
        };
        mark(WmPhase::Heads);
        Ok(WmLosses {
            total,
            reconstruction,
            reward,
            continuation,
            dynamics,
            representation,
            kl,
            privileged,
            latents: z.detach(),
            hidden: h.detach(),
        })
    }
}

/// h_{t−1} of each step of sequences h (B, T, width): h shifted one step later, zeros before
/// the first (the actor's h at a sequence's first step).
pub fn previous_hidden(h: &Tensor) -> Result<Tensor> {
    let (b, t, width) = h.dims3()?;
    Tensor::cat(
        &[
            Tensor::zeros((b, 1, width), h.dtype(), h.device())?,
            h.narrow(1, 0, t - 1)?,
        ],
        1,
    )
}

/// The real warm-up context an imagination starts from: the context as frames
/// (B, K_ctx, 3, H, W) or as posterior samples already drawn (B, K_ctx, latent), actions
/// (B, K_ctx, 2) and ψ (B, K_ctx, |ψ|).
#[derive(Clone, Copy)]
pub struct WarmUp<'a> {
    pub context: ContextInput<'a>,
    pub actions: &'a Tensor,
    pub psi: Option<&'a Tensor>,
}

#[derive(Clone, Copy)]
pub enum ContextInput<'a> {
    Frames(&'a Tensor),
    /// Posterior samples of a world-model update's batch: no second pass through the encoder.
    Latents(&'a Tensor),
}

/// One imagined rollout (Algorithm `alg:dd-combined`, imagination part), every tensor detached.
pub struct Imagined {
    /// h_{t−1} the actor saw at each step, (H, B, width).
    pub hidden: Vec<Tensor>,
    /// z_t sampled from the prior, (H, B, latent).
    pub latents: Vec<Tensor>,
    /// a_t, (H, B, 2).
    pub actions: Vec<Tensor>,
    /// Predicted reward and continuation after each action, (H, B).
    pub rewards: Vec<Tensor>,
    pub continues: Vec<Tensor>,
    /// ν_t of each step (1 while the sample has not been predicted to terminate), (H, B).
    pub alive: Vec<Tensor>,
    /// ψ_t the actor saw at each step, (H, B, |ψ|), and ψ_H of the final state; empty and None
    /// for methods without ψ.
    pub psi: Vec<Tensor>,
    pub final_psi: Option<Tensor>,
    /// The state after the last action, s_H = (h_H, z_H ~ prior(h_H)), for bootstrapping.
    pub final_hidden: Tensor,
    pub final_latent: Tensor,
}

/// Where an imagined rollout starts: the transformer's cache over a real context, h of its last
/// token (B, width), ψ of that token (B, |ψ|) for variants that read ψ, and that token's
/// action (B, 2), which takes the ego state one step on before the first imagined token.
#[derive(Clone)]
pub struct RolloutStart {
    pub cache: KvCache,
    pub hidden: Tensor,
    pub psi: Option<Tensor>,
    pub last_action: Tensor,
}

/// Whether a rollout predicts reward and continuation after each step (the actor-critic needs
/// them; a rollout that is only watched, as in the demo, skips both heads).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Outcomes {
    Predict,
    Skip,
}

impl WorldModel {
    /// Imagines `horizon` steps from a real warm-up context. The actor `policy(h, z)` picks each
    /// action; `next_psi(ψ_t, a_t, ν_t)` returns ψ_{t+1} (the ego-dynamics update of Eq.
    /// `eq:online-ctx`, holding ψ where ν = 0). Each step adds one token to the KV cache.
    pub fn imagine(
        &self,
        start: WarmUp<'_>,
        horizon: usize,
        rng: &mut ChaCha8Rng,
        policy: impl FnMut(&Tensor, &Tensor, Option<&Tensor>) -> Result<Tensor>,
        next_psi: impl FnMut(&Tensor, &Tensor, &Tensor) -> Result<Tensor>,
    ) -> Result<Imagined> {
        let start = self.warm_up(start, rng)?;
        self.rollout(start, horizon, Outcomes::Predict, rng, policy, next_psi)
    }

    /// The transformer over a real context in one parallel pass (frames are encoded and
    /// sampled from the posterior first).
    pub fn warm_up(&self, start: WarmUp<'_>, rng: &mut ChaCha8Rng) -> Result<RolloutStart> {
        let WarmUp {
            context,
            actions,
            psi,
        } = start;
        let c = &self.config.tokenizer;
        let z = match context {
            ContextInput::Frames(frames) => {
                let (b, k, ch, hgt, wid) = frames.dims5()?;
                let posterior = unimix_probs(
                    &self
                        .tokenizer
                        .encode(&frames.reshape((b * k, ch, hgt, wid))?)?,
                    self.config.unimix,
                )?;
                straight_through_sample(&posterior, rng)?
                    .reshape((b, k, c.latent()))?
                    .detach()
            }
            ContextInput::Latents(z) => z.detach(),
        };
        let k = z.dim(1)?;
        let mut cache = KvCache::new();
        let tokens = self.embed(&z, actions, psi)?;
        let h_all = self.sequence(&tokens, psi, &mut cache)?;
        Ok(RolloutStart {
            cache,
            hidden: h_all.narrow(1, k - 1, 1)?.squeeze(1)?.detach(),
            psi: psi
                .map(|p| p.narrow(1, k - 1, 1).and_then(|x| x.squeeze(1)))
                .transpose()?,
            last_action: actions.narrow(1, k - 1, 1)?.squeeze(1)?.detach(),
        })
    }

    /// `horizon` imagined steps after `start`, each adding one token to its cache; with
    /// `Outcomes::Skip`, `rewards` and `continues` stay empty and every sample stays alive.
    pub fn rollout(
        &self,
        start: RolloutStart,
        horizon: usize,
        outcomes: Outcomes,
        rng: &mut ChaCha8Rng,
        mut policy: impl FnMut(&Tensor, &Tensor, Option<&Tensor>) -> Result<Tensor>,
        mut next_psi: impl FnMut(&Tensor, &Tensor, &Tensor) -> Result<Tensor>,
    ) -> Result<Imagined> {
        let RolloutStart {
            mut cache,
            hidden: mut h,
            psi: mut psi_t,
            last_action,
        } = start;
        let c = &self.config.tokenizer;
        let b = h.dim(0)?;
        let device = h.device().clone();
        let mut alive = Tensor::ones(b, candle_core::DType::F32, &device)?;
        // The token of step t carries ψ_t, made from the ego state that a_{t−1} led to: for the
        // first imagined step the context's last action, then each imagined one.
        let mut previous_action = last_action;
        // ν before the previous step's continuation: a sample's ψ is still refreshed for the
        // step its predicted termination leads into, and held from then on.
        let mut previous_alive = alive.clone();
        let mut out = Imagined {
            hidden: Vec::new(),
            latents: Vec::new(),
            actions: Vec::new(),
            rewards: Vec::new(),
            continues: Vec::new(),
            alive: Vec::new(),
            psi: Vec::new(),
            final_psi: None,
            final_hidden: h.clone(),
            final_latent: Tensor::zeros((b, c.latent()), candle_core::DType::F32, &device)?,
        };
        let sample_prior = |h: &Tensor, rng: &mut ChaCha8Rng| -> Result<Tensor> {
            Ok(straight_through_sample(&self.prior(h)?, rng)?
                .reshape((b, c.latent()))?
                .detach())
        };
        let mut z = sample_prior(&h, rng)?;
        for _ in 0..horizon {
            if let Some(p) = &psi_t {
                psi_t =
                    Some(next_psi(p, &previous_action, &previous_alive.unsqueeze(1)?)?.detach());
            }
            let action = policy(&h, &z, psi_t.as_ref())?.detach();
            if let Some(p) = &psi_t {
                out.psi.push(p.clone());
            }
            out.hidden.push(h.clone());
            out.latents.push(z.clone());
            out.actions.push(action.clone());
            out.alive.push(alive.clone());
            let token_psi = psi_t.as_ref().map(|p| p.unsqueeze(1)).transpose()?;
            let token = self.embed(&z.unsqueeze(1)?, &action.unsqueeze(1)?, token_psi.as_ref())?;
            h = self
                .sequence(&token, token_psi.as_ref(), &mut cache)?
                .squeeze(1)?
                .detach();
            // z_{t+1} is drawn here rather than at the next step's top (the same draws in the
            // same order), so the lane rule can read the state the action leads into.
            let z_next = sample_prior(&h, rng)?;
            let cont = match outcomes {
                Outcomes::Predict => {
                    let (reward, mut cont) = self.reward_and_continue(&h)?;
                    if let Some(keep) = self.imagined_rules(&z_next, &h) {
                        cont = cont.mul(&keep?)?;
                    }
                    out.rewards.push(reward.detach());
                    out.continues.push(cont.detach());
                    Some(cont)
                }
                Outcomes::Skip => None,
            };
            previous_action = action;
            previous_alive = alive.clone();
            // ν_{t+1} = ν_t · 1[ĉ_{t+1} ≥ ½].
            if let Some(cont) = cont {
                alive = alive.mul(&cont.ge(0.5)?.to_dtype(candle_core::DType::F32)?)?;
            }
            z = z_next;
        }
        // ψ_H of the final state, for an actor-critic that reads it (its value bootstraps).
        if let (Some(p), true) = (&psi_t, self.config.variant.switches().actor_reads_psi) {
            out.final_psi =
                Some(next_psi(p, &previous_action, &previous_alive.unsqueeze(1)?)?.detach());
        }
        out.final_latent = z;
        out.final_hidden = h;
        Ok(out)
    }
}
