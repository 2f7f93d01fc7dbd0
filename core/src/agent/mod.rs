//! The actor-critic of DESIGN.md §6, trained only on imagined rollouts (Algorithm
//! `alg:dd-combined`, last line): actor and critic on the detached state [z, h], λ-returns of
//! Eq. (`eq:lambda-return`) bootstrapped from the critic, REINFORCE with the advantage scaled by
//! max(1, P95 − P5) of the returns and an entropy bonus 3e-4, a two-hot critic regressed on the
//! λ-returns and regularised towards the λ-returns of its slow EMA copy, each with its own Adam.

pub mod actor;
pub mod critic;
pub mod perfect;
pub mod pilot;
pub mod returns;

use candle_core::{Result, Tensor};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use self::actor::{clip_action, Actor};
use self::critic::{ema_update, Critic};
use self::returns::{lambda_returns, ReturnNormaliser};
use crate::nn::Params;
use crate::optim::{clip_scale, grad_norm, Adam};
use crate::wm::model::{WarmUp, WorldModel};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AgentConfig {
    /// Hidden units per MLP layer and hidden layers, actor and critic alike.
    pub hidden: usize,
    pub layers: usize,
    /// γ and λ of Eq. (`eq:lambda-return`).
    pub gamma: f64,
    pub lambda: f64,
    /// η of the entropy bonus.
    pub entropy: f64,
    pub learning_rate: f64,
    /// Global-norm clip of each module's gradient.
    pub grad_clip: f64,
    /// EMA rate of the slow critic per update.
    pub slow_rate: f64,
    /// EMA decay of the return percentiles.
    pub return_decay: f64,
    pub min_std: f64,
    pub max_std: f64,
    pub bins: usize,
    pub actions: usize,
    /// How each imagined step's actor and critic loss is weighted (configs written before the
    /// option read as `alive`).
    #[serde(default)]
    pub imagination_weights: ImaginationWeights,
}

/// Weights of the imagined steps in the actor and critic losses.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ImaginationWeights {
    /// ν_t: 1 until the continuation head first predicts ĉ < 0.5, then 0.
    #[default]
    Alive,
    /// DreamerV3's w_0 = 1, w_t = w_{t−1}·γ·ĉ_{t−1}: a step after a likely termination
    /// counts for as little as the termination is likely.
    Continuation,
}

impl AgentConfig {
    /// The paper's hyperparameters (Table of hyperparameters; DreamerV3 sizes).
    pub fn paper() -> Self {
        crate::presets::builtin("paper", "agent")
    }

    /// Narrower MLPs for this machine.
    pub fn cpu() -> Self {
        crate::presets::builtin("cpu", "agent")
    }

    /// Seconds, for tests.
    pub fn smoke() -> Self {
        crate::presets::builtin("smoke", "agent")
    }
}

/// DreamerV3's loss weights of imagined steps, time-major and flattened: w_0 = 1 and
/// w_t = w_{t−1}·γ·ĉ_{t−1} for each of the batch's rollouts (`continues[t][b]` is ĉ after a_t).
pub fn continuation_weights(continues: &[Vec<f32>], gamma: f32) -> Vec<f32> {
    let batch = continues.first().map_or(0, Vec::len);
    let mut w = vec![1f32; batch];
    let mut out = Vec::with_capacity(continues.len() * batch);
    for step in continues {
        out.extend_from_slice(&w);
        for (w, c) in w.iter_mut().zip(step) {
            *w *= gamma * c;
        }
    }
    out
}

/// One batch of imagined rollouts as the agent learns from it; every tensor detached.
pub struct Rollout {
    /// s_0 … s_H as actor/critic features (B, F), H + 1 of them.
    pub features: Vec<Tensor>,
    /// The unclipped action samples a_0 … a_{H−1} (B, A).
    pub samples: Vec<Tensor>,
    /// r̂ and n̂ after each action (B,).
    pub rewards: Vec<Tensor>,
    pub continues: Vec<Tensor>,
    /// ν_t: 1 while the sample has not been predicted to terminate before step t (B,).
    pub alive: Vec<Tensor>,
}

/// Expert-labelled real states for behaviour cloning (MoDem's policy pretraining, and its
/// decaying term during online training): the actor's features [z_t, h_{t−1}] (N, F) and the
/// expert's actions (N, A), weighed by `weight` against the imagination loss.
pub struct Demonstrations<'a> {
    pub features: &'a Tensor,
    pub actions: &'a Tensor,
    pub weight: f64,
}

/// What one agent update reports, by name.
#[derive(Clone, Debug, Default, Serialize)]
pub struct AgentLosses {
    pub actor: f32,
    pub critic: f32,
    pub entropy: f32,
    pub return_mean: f32,
    pub value_mean: f32,
    pub return_scale: f32,
    pub actor_grad_norm: f64,
    pub critic_grad_norm: f64,
    /// −log π(a_expert | s) per demonstration, when the update had demonstrations.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub behaviour_cloning: Option<f32>,
}

pub struct Agent {
    pub config: AgentConfig,
    /// Actor under `actor.`, critic under `critic.`, the slow critic under `slow_critic.`.
    pub params: Params,
    actor: Actor,
    critic: Critic,
    slow_critic: Critic,
    actor_opt: Adam,
    critic_opt: Adam,
    actor_vars: Vec<candle_core::Var>,
    critic_vars: Vec<candle_core::Var>,
    pub normaliser: ReturnNormaliser,
    pub updates: usize,
}

fn vars_under(params: &Params, prefix: &str) -> Vec<candle_core::Var> {
    params
        .vars()
        .into_iter()
        .filter(|(name, _)| name.starts_with(prefix))
        .map(|(_, v)| v)
        .collect()
}

impl Agent {
    /// A fresh agent on `inputs` state features (`WmConfig::actor_inputs`).
    pub fn new(params: Params, config: AgentConfig, inputs: usize) -> Result<Self> {
        let agent = Self::build(params, config, inputs)?;
        // The slow copy starts as the critic.
        ema_update(&agent.params, "slow_critic.", "critic.", 1.0)?;
        Ok(agent)
    }

    /// An agent on loaded parameters (the slow critic keeps its saved weights).
    pub fn from_loaded(params: Params, config: AgentConfig, inputs: usize) -> Result<Self> {
        Self::build(params, config, inputs)
    }

    fn build(params: Params, config: AgentConfig, inputs: usize) -> Result<Self> {
        let c = &config;
        let actor = Actor::new(
            &params.pp("actor"),
            inputs,
            c.hidden,
            c.layers,
            c.actions,
            (c.min_std, c.max_std),
        )?;
        let critic = Critic::new(&params.pp("critic"), inputs, c.hidden, c.layers, c.bins)?;
        let slow_critic = Critic::new(
            &params.pp("slow_critic"),
            inputs,
            c.hidden,
            c.layers,
            c.bins,
        )?;
        let actor_vars = vars_under(&params, "actor.");
        let critic_vars = vars_under(&params, "critic.");
        Ok(Self {
            actor_opt: Adam::new(actor_vars.clone(), c.learning_rate)?,
            critic_opt: Adam::new(critic_vars.clone(), c.learning_rate)?,
            normaliser: ReturnNormaliser::new(c.return_decay as f32),
            config,
            params,
            actor,
            critic,
            slow_critic,
            actor_vars,
            critic_vars,
            updates: 0,
        })
    }

    /// The actor's and the critic's optimiser states, for checkpoints.
    pub fn optimiser_states(&self) -> [&crate::optim::AdamState; 2] {
        [self.actor_opt.state(), self.critic_opt.state()]
    }

    /// Restores what `optimiser_states` returned.
    pub fn load_optimiser_states(
        &mut self,
        [actor, critic]: [crate::optim::AdamState; 2],
    ) -> Result<()> {
        self.actor_opt.load_state(actor)?;
        self.critic_opt.load_state(critic)
    }

    /// The actor (acting goes through `pilot::Pilot`).
    pub fn actor(&self) -> &Actor {
        &self.actor
    }

    /// V(s) of features (B, F), detached.
    pub fn value(&self, features: &Tensor) -> Result<Tensor> {
        Ok(self.critic.value(&features.detach())?.detach())
    }

    /// Imagines `horizon` steps from `start` with the actor (Algorithm `alg:dd-combined`):
    /// `next_psi` is the ego-dynamics update of ψ, as `WorldModel::imagine` takes it.
    pub fn imagine(
        &self,
        wm: &WorldModel,
        start: WarmUp<'_>,
        horizon: usize,
        wm_rng: &mut ChaCha8Rng,
        actor_rng: &mut ChaCha8Rng,
        next_psi: impl FnMut(&Tensor, &Tensor, &Tensor) -> Result<Tensor>,
    ) -> Result<Rollout> {
        let mut samples = Vec::with_capacity(horizon);
        let imagined = wm.imagine(
            start,
            horizon,
            wm_rng,
            |h, z, psi| {
                let features = wm.actor_features(z, h, psi)?;
                let sample = self.actor.dist(&features)?.sample(actor_rng)?;
                samples.push(sample.clone());
                clip_action(&sample)
            },
            next_psi,
        )?;
        let mut features = Vec::with_capacity(horizon + 1);
        for (i, (z, h)) in imagined.latents.iter().zip(&imagined.hidden).enumerate() {
            features.push(wm.actor_features(z, h, imagined.psi.get(i))?);
        }
        features.push(wm.actor_features(
            &imagined.final_latent,
            &imagined.final_hidden,
            imagined.final_psi.as_ref(),
        )?);
        Ok(Rollout {
            features,
            samples,
            rewards: imagined.rewards,
            continues: imagined.continues,
            alive: imagined.alive,
        })
    }

    /// Mean −log π(a | s) of demonstrations: the behaviour-cloning loss.
    pub fn behaviour_cloning_loss(&self, demos: &Demonstrations<'_>) -> Result<Tensor> {
        let dist = self.actor.dist(&demos.features.detach())?;
        dist.log_prob(&demos.actions.detach())?.mean_all()?.neg()
    }

    /// One Adam step of the actor on the behaviour-cloning loss alone (`demos.weight` scales
    /// it); the critic is untouched. Returns the loss before the step.
    pub fn clone_step(&mut self, demos: &Demonstrations<'_>) -> Result<f32> {
        let loss = self.behaviour_cloning_loss(demos)?;
        let grads = loss.affine(demos.weight, 0.0)?.backward()?;
        let norm = grad_norm(&self.actor_vars, &grads)?;
        self.actor_opt
            .step_scaled(&grads, clip_scale(norm, self.config.grad_clip))?;
        loss.to_scalar()
    }

    /// One actor and one critic update on `rollout`, then the slow critic's EMA step.
    pub fn update(&mut self, rollout: &Rollout) -> Result<AgentLosses> {
        self.update_with(rollout, None)
    }

    /// `update`, the actor's loss plus `weight` × the behaviour-cloning loss of `demos`.
    pub fn update_with(
        &mut self,
        rollout: &Rollout,
        demos: Option<&Demonstrations<'_>>,
    ) -> Result<AgentLosses> {
        let horizon = rollout.samples.len();
        if horizon == 0 || rollout.features.len() != horizon + 1 {
            return Err(candle_core::Error::Msg(format!(
                "agent: {} feature steps for {horizon} actions (expected one more)",
                rollout.features.len()
            )));
        }
        let batch = rollout.samples[0].dim(0)?;
        let c = self.config.clone();
        let all = Tensor::cat(&rollout.features, 0)?.detach();
        let rows = |t: &Tensor| -> Result<Vec<Vec<f32>>> {
            t.reshape((horizon + 1, batch))?.to_vec2::<f32>()
        };
        let logits = self.critic.logits(&all)?;
        let values = rows(&self.critic.two_hot.decode_logits(&logits)?.detach())?;
        let slow_values = rows(&self.slow_critic.value(&all)?.detach())?;
        let to_rows = |v: &[Tensor]| -> Result<Vec<Vec<f32>>> {
            v.iter().map(|t| t.to_vec1::<f32>()).collect()
        };
        let (rewards, continues) = (to_rows(&rollout.rewards)?, to_rows(&rollout.continues)?);
        let (gamma, lambda) = (c.gamma as f32, c.lambda as f32);
        let returns = lambda_returns(&rewards, &continues, &values, gamma, lambda);
        let slow_returns = lambda_returns(&rewards, &continues, &slow_values, gamma, lambda);
        let flat: Vec<f32> = returns.concat();
        self.normaliser.update(&flat);
        let scale = self.normaliser.scale();
        let advantages: Vec<f32> = returns
            .iter()
            .zip(&values)
            .flat_map(|(g, v)| g.iter().zip(v).map(|(g, v)| (g - v) / scale))
            .collect();
        let device = all.device();
        let advantages = Tensor::from_vec(advantages, horizon * batch, device)?;
        let weights = match c.imagination_weights {
            ImaginationWeights::Alive => Tensor::cat(&rollout.alive, 0)?.detach(),
            ImaginationWeights::Continuation => Tensor::from_vec(
                continuation_weights(&continues, gamma),
                horizon * batch,
                device,
            )?,
        };
        let weight_sum = weights.sum_all()?.to_scalar::<f32>()?.max(1e-6) as f64;

        let states = all.narrow(0, 0, horizon * batch)?;
        let dist = self.actor.dist(&states)?;
        let samples = Tensor::cat(&rollout.samples, 0)?.detach();
        let log_prob = dist.log_prob(&samples)?;
        let entropy = dist.entropy()?;
        let reinforce = (log_prob * &advantages)?.mul(&weights)?.sum_all()?;
        let bonus = entropy.mul(&weights)?.sum_all()?;
        let actor_loss = ((reinforce + bonus.affine(c.entropy, 0.0)?)?.neg()? / weight_sum)?;
        let cloning = demos
            .map(|d| Ok::<_, candle_core::Error>((self.behaviour_cloning_loss(d)?, d.weight)))
            .transpose()?;
        let actor_loss = match &cloning {
            Some((bc, weight)) => (&actor_loss + bc.affine(*weight, 0.0)?)?,
            None => actor_loss,
        };

        let step_logits = logits.narrow(0, 0, horizon * batch)?;
        let critic_loss = (self.critic.loss(&step_logits, &flat, &weights)?
            + self
                .critic
                .loss(&step_logits, &slow_returns.concat(), &weights)?)?;

        let grads = (&actor_loss + &critic_loss)?.backward()?;
        let actor_norm = grad_norm(&self.actor_vars, &grads)?;
        let critic_norm = grad_norm(&self.critic_vars, &grads)?;
        self.actor_opt
            .step_scaled(&grads, clip_scale(actor_norm, c.grad_clip))?;
        self.critic_opt
            .step_scaled(&grads, clip_scale(critic_norm, c.grad_clip))?;
        ema_update(&self.params, "slow_critic.", "critic.", c.slow_rate)?;
        self.updates += 1;
        let mean = |v: &[f32]| v.iter().sum::<f32>() / v.len().max(1) as f32;
        Ok(AgentLosses {
            actor: actor_loss.to_scalar()?,
            critic: critic_loss.to_scalar()?,
            entropy: (entropy.mul(&weights)?.sum_all()?.to_scalar::<f32>()? as f64 / weight_sum)
                as f32,
            return_mean: mean(&flat),
            value_mean: mean(&values.concat()),
            return_scale: scale,
            actor_grad_norm: actor_norm,
            critic_grad_norm: critic_norm,
            behaviour_cloning: cloning.map(|(bc, _)| bc.to_scalar()).transpose()?,
        })
    }
}
