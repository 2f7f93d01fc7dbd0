//! The browser demo's session (DESIGN.md §8), platform-agnostic so that `web` only converts
//! types: a driving episode in which the trained actor drives through the world model (or the
//! expert drives, before weights exist), with each tick's real BEV, the BEV frames the world
//! model imagines `horizon` steps ahead from the current context, θ̂ against θ*, the ego state,
//! the reward terms and the outcome.
//!
//! Weights come as safetensors bytes in the layout `dynadreamer export` writes: `wm`, `actor`
//! (names `actor.…`) and, for variants that read ψ, `egodyn` (with its normalisation); the
//! `ModelCard` (its `config.json`) says how to build them.

use std::collections::HashMap;

use candle_core::{Device, Result, Tensor};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::agent::actor::{clip_action, Actor};
use crate::agent::AgentConfig;
use crate::egodyn::online::OnlineIdentifier;
use crate::egodyn::{EgoDynConfig, EgoDynamics};
use crate::nn::Params;
use crate::sim::env::{
    DrivingEnv, EnvConfig, Info, Observation, ResetOptions, Scenario, VehicleChoice,
};
use crate::sim::expert::Expert;
use crate::sim::task::{EndEvent, RewardTerms};
use crate::wm::model::{ContextInput, WarmUp, WmConfig, WmVariant, WorldModel};

fn fail<T>(message: String) -> Result<T> {
    Err(candle_core::Error::Msg(message))
}

/// What a set of exported weights is (`config.json` of `dynadreamer export`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelCard {
    pub wm: WmConfig,
    pub agent: AgentConfig,
    /// The ego-dynamics config (its window and sizes), for variants that read ψ.
    pub egodyn: Option<EgoDynConfig>,
    /// The scenario the agent was trained on.
    pub scenario: String,
    pub env_steps: usize,
}

impl ModelCard {
    /// The smoke-sized networks (tests, and a page without trained weights).
    pub fn smoke() -> Self {
        Self {
            wm: WmConfig::smoke(),
            agent: AgentConfig::smoke(),
            egodyn: Some(EgoDynConfig::smoke()),
            scenario: "urban".into(),
            env_steps: 0,
        }
    }
}

/// Weight bytes in the layout `dynadreamer export` writes.
pub struct Weights {
    pub wm: Vec<u8>,
    pub actor: Vec<u8>,
    pub egodyn: Option<Vec<u8>>,
}

/// Untrained networks of `card` drawn from `seed`, as export-layout bytes.
pub fn seeded_weights(card: &ModelCard, seed: u64) -> Result<Weights> {
    let device = Device::Cpu;
    let wm = Params::seeded(seed, &device);
    WorldModel::new(&wm, card.wm.clone())?;
    let agent = Params::seeded(seed + 1, &device);
    let inputs = card.wm.tokenizer.latent() + card.wm.width;
    crate::agent::Agent::new(agent.clone(), card.agent.clone(), inputs)?;
    let egodyn = match &card.egodyn {
        Some(config) => {
            // Typical state spreads of the fleet's driving, [vx, vy, ax, ay, ω, ω̇].
            let norm = crate::egodyn::Normaliser::from_fleet([5.0, 0.3, 1.0, 1.5, 0.15, 0.5]);
            Some(EgoDynamics::new(config.clone(), norm, &device)?.to_safetensors()?)
        }
        None => None,
    };
    Ok(Weights {
        wm: wm.to_safetensors(Vec::new())?,
        actor: agent.to_safetensors(Vec::new())?,
        egodyn,
    })
}

/// The networks of a session.
pub struct Models {
    pub card: ModelCard,
    pub wm: WorldModel,
    /// None: the expert drives (and the world model only imagines).
    pub actor: Option<Actor>,
    pub ego: Option<EgoDynamics>,
}

fn load(bytes: &[u8], what: &str) -> Result<HashMap<String, Tensor>> {
    let tensors = candle_core::safetensors::load_buffer(bytes, &Device::Cpu).map_err(|e| {
        candle_core::Error::Msg(format!(
            "{what} weights: truncated or not safetensors ({e})"
        ))
    })?;
    tensors
        .into_iter()
        .map(|(k, t)| Ok((k, t.to_dtype(candle_core::DType::F32)?)))
        .collect()
}

impl Models {
    /// Builds the networks of `card` from exported weight bytes; a missing, truncated or
    /// mismatched tensor is an error naming it.
    pub fn from_bytes(
        card: ModelCard,
        wm: &[u8],
        actor: Option<&[u8]>,
        ego: Option<&[u8]>,
    ) -> Result<Self> {
        let device = Device::Cpu;
        let world = WorldModel::new(
            &Params::loaded(load(wm, "world-model")?, &device),
            card.wm.clone(),
        )?;
        let inputs = card.wm.tokenizer.latent() + card.wm.width;
        let a = &card.agent;
        let actor = match actor {
            Some(bytes) => Some(Actor::new(
                &Params::loaded(load(bytes, "actor")?, &device).pp("actor"),
                inputs,
                a.hidden,
                a.layers,
                a.actions,
                (a.min_std, a.max_std),
            )?),
            None => None,
        };
        let needs_psi = card.wm.variant != WmVariant::Storm;
        let ego = match (ego, &card.egodyn, needs_psi) {
            (Some(bytes), Some(config), _) => Some(EgoDynamics::from_safetensors(
                config.clone(),
                bytes,
                &device,
            )?),
            (None, _, true) => {
                return fail(format!(
                    "the {:?} world model reads ψ: ego-dynamics weights are required",
                    card.wm.variant
                ))
            }
            (Some(_), None, _) => {
                return fail("ego-dynamics weights without an `egodyn` config".into())
            }
            _ => None,
        };
        Ok(Self {
            card,
            wm: world,
            actor,
            ego,
        })
    }
}

/// One tick of the demo.
#[derive(Clone, Debug)]
pub struct Tick {
    pub step: u32,
    /// The real BEV, RGB u8, side × side × 3.
    pub bev: Vec<u8>,
    /// The world model's imagined BEV frames for the next `horizon` steps (RGB u8 each).
    pub imagined: Vec<Vec<u8>>,
    pub theta_hat: Option<[f32; 7]>,
    pub theta_true: [f32; 7],
    /// x_t = [vx, vy, ax, ay, ω, ω̇].
    pub ego: [f64; 6],
    pub action: [f32; 2],
    pub reward: f64,
    pub reward_terms: RewardTerms,
    pub end: Option<EndEvent>,
    pub vehicle: String,
}

/// A demo episode.
pub struct Session {
    models: Models,
    env: DrivingEnv,
    obs: Observation,
    info: Info,
    expert: Expert,
    identifier: OnlineIdentifier,
    previous_action: [f32; 2],
    /// (z, a, ψ) tokens of the episode, each (1, 1, ·).
    tokens: Vec<(Tensor, Tensor, Option<Tensor>)>,
    theta_hat: Option<[f32; 7]>,
    rng: ChaCha8Rng,
    pub horizon: usize,
    ended: bool,
}

impl Session {
    /// A session on `scenario` with `vehicle` (a fleet name, `train-pool` or `zero-shot`).
    pub fn new(
        models: Models,
        scenario: &str,
        vehicle: &str,
        seed: u64,
        horizon: usize,
    ) -> Result<Self> {
        let scenario =
            Scenario::parse(scenario).map_err(|e| candle_core::Error::Msg(e.to_string()))?;
        let config = EnvConfig::new(scenario).with_bev_size(models.card.wm.tokenizer.image);
        let mut env =
            DrivingEnv::new(config).map_err(|e| candle_core::Error::Msg(e.to_string()))?;
        let options = ResetOptions {
            vehicle: VehicleChoice::parse(vehicle)
                .map_err(|e| candle_core::Error::Msg(e.to_string()))?,
            randomise: true,
        };
        let (obs, info) = env
            .reset(seed, &options)
            .map_err(|e| candle_core::Error::Msg(e.to_string()))?;
        Ok(Self {
            models,
            env,
            obs,
            info,
            expert: Expert::new(),
            identifier: OnlineIdentifier::new(),
            previous_action: [0.0; 2],
            tokens: Vec::new(),
            theta_hat: None,
            rng: ChaCha8Rng::seed_from_u64(seed ^ 0xd3_40),
            horizon,
            ended: false,
        })
    }

    pub fn models(&self) -> &Models {
        &self.models
    }

    /// The networks back, for the next episode's session.
    pub fn into_models(self) -> Models {
        self.models
    }

    /// Advances one step: identify, encode, act, imagine `horizon` frames ahead, step the car.
    pub fn tick(&mut self) -> Result<Tick> {
        if self.ended {
            return fail("the episode has ended: start a new one".into());
        }
        let m = &self.models;
        let c = &m.wm.config;
        let device = Device::Cpu;
        let state = self.info.ego.to_array().map(|x| x as f32);
        let psi = match &m.ego {
            Some(ego) => {
                let id = self.identifier.push(ego, state, self.previous_action)?;
                self.theta_hat = Some(id.theta_hat);
                Some(Tensor::from_vec(id.psi, (1, 1, c.context), &device)?)
            }
            None => None,
        };
        let z =
            m.wm.posterior_sample(&self.obs.bev, &mut self.rng)?
                .unsqueeze(1)?;
        let action = match &m.actor {
            Some(actor) => {
                // h_{t−1}: the context of previous tokens (zeros at the episode's start).
                let hidden = match self.context(self.tokens.len())? {
                    Some((zs, acts, psis)) => {
                        let tokens = m.wm.embed(&zs, &acts, psis.as_ref())?;
                        let h =
                            m.wm.sequence(&tokens, psis.as_ref(), &mut Default::default())?;
                        h.narrow(1, h.dim(1)? - 1, 1)?.squeeze(1)?
                    }
                    None => Tensor::zeros((1, c.width), candle_core::DType::F32, &device)?,
                };
                let features = Tensor::cat(&[&z.squeeze(1)?, &hidden], 1)?;
                let a = clip_action(&actor.dist(&features)?.mean)?.to_vec2::<f32>()?;
                [a[0][0], a[0][1]]
            }
            None => {
                let a = self.expert.act(&mut self.env);
                [a.acc() as f32, a.steer() as f32]
            }
        };
        let a_t = Tensor::from_slice(&action, (1, 1, 2), &device)?;
        self.tokens.push((z, a_t, psi));
        let imagined = self.imagine()?;
        let bev = std::mem::take(&mut self.obs.bev);
        let step = self
            .env
            .step([action[0] as f64, action[1] as f64])
            .map_err(|e| candle_core::Error::Msg(e.to_string()))?;
        self.previous_action = action;
        self.obs = step.obs;
        let theta = &self.info.theta;
        let tick = Tick {
            step: step.info.step,
            bev,
            imagined,
            theta_hat: self.theta_hat,
            theta_true: crate::egodyn::theta_f32(theta),
            ego: step.info.ego.to_array(),
            action,
            reward: step.reward,
            reward_terms: step.info.reward_terms,
            end: step.info.end,
            vehicle: self.info.vehicle.clone(),
        };
        self.ended = step.info.end.is_some();
        self.info = step.info;
        Ok(tick)
    }

    /// The last `K_ctx` (at most) tokens before index `upto`, stacked along time.
    fn context(&self, upto: usize) -> Result<Option<(Tensor, Tensor, Option<Tensor>)>> {
        let k = 8.min(self.models.wm.config.seq_len);
        if upto == 0 {
            return Ok(None);
        }
        let recent = &self.tokens[upto.saturating_sub(k)..upto];
        let zs: Vec<Tensor> = recent.iter().map(|t| t.0.clone()).collect();
        let acts: Vec<Tensor> = recent.iter().map(|t| t.1.clone()).collect();
        let psis: Option<Vec<Tensor>> = recent.iter().map(|t| t.2.clone()).collect();
        Ok(Some((
            Tensor::cat(&zs, 1)?,
            Tensor::cat(&acts, 1)?,
            psis.map(|p| Tensor::cat(&p, 1)).transpose()?,
        )))
    }

    /// `horizon` frames from the prior, starting from the episode's recent tokens, ψ held at its
    /// current value and the actor (or the last action) choosing the imagined actions.
    fn imagine(&mut self) -> Result<Vec<Vec<u8>>> {
        if self.horizon == 0 {
            return Ok(Vec::new());
        }
        let Some((zs, acts, psis)) = self.context(self.tokens.len())? else {
            return Ok(Vec::new());
        };
        let m = &self.models;
        let last = self.previous_action;
        let out = m.wm.imagine(
            WarmUp {
                context: ContextInput::Latents(&zs),
                actions: &acts,
                psi: psis.as_ref(),
            },
            self.horizon,
            &mut self.rng,
            |h, z| match &m.actor {
                Some(actor) => clip_action(&actor.dist(&Tensor::cat(&[z, h], 1)?)?.mean),
                None => Tensor::from_slice(&last, (1, 2), h.device()),
            },
            |p, _a, _alive| Ok(p.clone()),
        )?;
        let frames = m.wm.tokenizer.decode(&Tensor::cat(&out.latents, 0)?)?;
        let side = m.wm.config.tokenizer.image;
        let rgb = frames
            .clamp(0f32, 1f32)?
            .permute((0, 2, 3, 1))?
            .flatten_all()?
            .to_vec1::<f32>()?;
        Ok(rgb
            .chunks(side * side * 3)
            .map(|f| f.iter().map(|v| (v * 255.0).round() as u8).collect())
            .collect())
    }
}
