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

use crate::agent::actor::Actor;
use crate::agent::pilot::{Driver, Pilot};
use crate::agent::AgentConfig;
use crate::egodyn::{EgoDynConfig, EgoDynamics};
use crate::nn::Params;
use crate::sim::env::{
    DrivingEnv, EnvConfig, Info, Observation, ResetOptions, Scenario, VehicleChoice,
};
use crate::sim::expert::Expert;
use crate::sim::task::{EndEvent, RewardTerms};
use crate::wm::model::{WmConfig, WorldModel};
use crate::wm::tokenizer::Tokenizer;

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
    let inputs = card.wm.actor_inputs();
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
    /// The tokenizer's first decoder layer transposed, made at the first inline decode (a
    /// session whose frames are decoded in other workers never needs it).
    decoder_columns: std::sync::OnceLock<Vec<f32>>,
}

fn load(bytes: &[u8], what: &str) -> Result<HashMap<String, Tensor>> {
    let tensors = candle_core::safetensors::load_buffer(bytes, &Device::Cpu).map_err(|e| {
        candle_core::Error::Msg(format!(
            "{what} weights: truncated or not safetensors ({e})"
        ))
    })?;
    crate::quant::dequantise_all(tensors)
        .map_err(|e| candle_core::Error::Msg(format!("{what} weights: {e}")))?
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
        let inputs = card.wm.actor_inputs();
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
        let needs_psi = card.wm.variant.uses_psi();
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
            decoder_columns: std::sync::OnceLock::new(),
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
    /// The world model's imagined BEV frames for the next `horizon` steps (RGB u8 each); empty
    /// when the session leaves decoding to a `FrameDecoder` elsewhere.
    pub imagined: Vec<Vec<u8>>,
    /// The imagined latents, `horizon` × latent, when decoding is left to the caller.
    pub imagined_latents: Vec<f32>,
    pub theta_hat: Option<[f32; 7]>,
    pub theta_true: [f32; 7],
    /// x_{t+1} = [vx, vy, ax, ay, ω, ω̇] after this tick's step.
    pub ego: [f64; 6],
    /// The ego-dynamics predictor's x̂_{t+1} from (ψ_t, x_t, a_t; θ̂_t), beside `ego`.
    pub ego_predicted: Option<[f32; 6]>,
    pub action: [f32; 2],
    pub reward: f64,
    pub reward_terms: RewardTerms,
    pub end: Option<EndEvent>,
    pub vehicle: String,
    /// Where the tick's time went (zeros without a clock, see `Session::set_clock`).
    pub timing: TickTiming,
}

/// Milliseconds of one tick by phase.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct TickTiming {
    /// The ego-dynamics encoder's step (ψ_t, θ̂_t).
    pub identify: f64,
    /// The posterior sample z_t of the real BEV.
    pub encode: f64,
    /// h_{t−1} over the recent context and the actor's action.
    pub act: f64,
    /// The prior rollout `horizon` steps ahead (transformer, prior, actor).
    pub imagine: f64,
    /// Decoding the imagined latents to BEV frames.
    pub decode: f64,
    /// The simulator step and its BEV rendering.
    pub env: f64,
}

impl TickTiming {
    fn phases_mut(&mut self) -> [&mut f64; 6] {
        [
            &mut self.identify,
            &mut self.encode,
            &mut self.act,
            &mut self.imagine,
            &mut self.decode,
            &mut self.env,
        ]
    }

    pub fn total(&self) -> f64 {
        let mut copy = *self;
        copy.phases_mut().iter().map(|p| **p).sum()
    }

    /// Adds `other`'s phases to these.
    pub fn accumulate(&mut self, mut other: TickTiming) {
        for (a, b) in self.phases_mut().into_iter().zip(other.phases_mut()) {
            *a += *b;
        }
    }

    /// Every phase times `k` (a sum into a mean).
    pub fn scaled(mut self, k: f64) -> Self {
        for p in self.phases_mut() {
            *p *= k;
        }
        self
    }
}

/// Who drives a demo episode.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DriverChoice {
    /// The trained actor, from the world model's state (what the paper evaluates).
    Agent,
    /// The privileged expert of `sim::expert` (route, traffic and its own limits).
    Expert,
}

impl DriverChoice {
    pub fn parse(name: &str) -> Result<Self> {
        match name {
            "agent" => Ok(Self::Agent),
            "expert" => Ok(Self::Expert),
            other => fail(format!("driver `{other}` (choose agent or expert)")),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::Agent => "agent",
            Self::Expert => "expert",
        }
    }

    /// Whether weights with (or without) an actor can drive this way.
    pub fn check(self, has_actor: bool) -> Result<()> {
        if self == Self::Agent && !has_actor {
            return fail(
                "driver `agent`: these weights have no actor; only the expert can drive".into(),
            );
        }
        Ok(())
    }

    /// The agent when there are actor weights, else the expert.
    pub fn default_for(has_actor: bool) -> Self {
        if has_actor {
            Self::Agent
        } else {
            Self::Expert
        }
    }
}

/// A demo episode.
pub struct Session {
    models: Models,
    env: DrivingEnv,
    obs: Observation,
    info: Info,
    expert: Expert,
    driver: Driver,
    rng: ChaCha8Rng,
    pub horizon: usize,
    /// Decode the imagined latents inside `tick` (else `Tick::imagined_latents` carries them to
    /// a `FrameDecoder`, e.g. in other web workers, so decoding runs beside the next tick).
    pub decode_inline: bool,
    ended: bool,
    /// Who chooses a_t: the actor, or the privileged expert (the world model and the identifier
    /// still run on every step, and imagination then holds the expert's last action).
    driver_choice: DriverChoice,
    /// Milliseconds since some origin; core has no clock of its own (wasm has none).
    clock: Option<Box<dyn Fn() -> f64>>,
}

impl Session {
    /// A session on `scenario` with `vehicle` (a fleet name, `train-pool`, `scaled-pool` or
    /// `zero-shot`).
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
        let driver = Driver::new(models.card.wm.width, &Device::Cpu)?;
        let has_actor = models.actor.is_some();
        Ok(Self {
            models,
            env,
            obs,
            info,
            expert: Expert::new(),
            driver,
            rng: ChaCha8Rng::seed_from_u64(seed ^ 0xd3_40),
            horizon,
            decode_inline: true,
            ended: false,
            driver_choice: DriverChoice::default_for(has_actor),
            clock: None,
        })
    }

    /// Who drives from the next tick on; the agent needs actor weights.
    pub fn set_driver(&mut self, choice: DriverChoice) -> Result<()> {
        choice.check(self.models.actor.is_some())?;
        self.driver_choice = choice;
        Ok(())
    }

    pub fn driver(&self) -> DriverChoice {
        self.driver_choice
    }

    /// Times each tick's phases with `clock` (milliseconds).
    pub fn set_clock(&mut self, clock: impl Fn() -> f64 + 'static) {
        self.clock = Some(Box::new(clock));
    }

    pub fn models(&self) -> &Models {
        &self.models
    }

    /// The networks back, for the next episode's session.
    pub fn into_models(self) -> Models {
        self.models
    }

    /// Advances one step as training-time acting does (`agent::pilot`): identify, encode, act,
    /// feed the token; then imagine `horizon` frames ahead of it and step the car.
    pub fn tick(&mut self) -> Result<Tick> {
        if self.ended {
            return fail("the episode has ended: start a new one".into());
        }
        let mut timing = TickTiming::default();
        let now = || self.clock.as_ref().map_or(0.0, |c| c());
        let mut mark = now();
        let mut lap = |phase: &mut f64| {
            let t = now();
            *phase = t - mark;
            mark = t;
        };
        let m = &self.models;
        // When the expert drives, the pilot still feeds the world model and imagines, holding
        // the expert's action (the actor's choices would not be what happens next).
        // (`set_driver` refuses the agent without actor weights.)
        let expert_drives = self.driver_choice == DriverChoice::Expert;
        let pilot = Pilot {
            wm: &m.wm,
            actor: if expert_drives {
                None
            } else {
                m.actor.as_ref()
            },
            ego: m.ego.as_ref(),
        };
        let state = self.info.ego.to_array().map(|x| x as f32);
        let psi = pilot.identify(&mut self.driver, state)?;
        lap(&mut timing.identify);
        let seen = pilot.encode(psi, &self.obs.bev, &mut self.rng)?;
        lap(&mut timing.encode);
        let action = if expert_drives {
            let a = self.expert.act(&mut self.env);
            [a.acc() as f32, a.steer() as f32]
        } else {
            pilot.choose(&self.driver, &seen, false, &mut self.rng)?
        };
        let ego_predicted = match (&m.ego, &seen.psi, self.driver.theta_hat) {
            (Some(ego), Some(psi), Some(theta)) => {
                let device = Device::Cpu;
                let window = self
                    .driver
                    .identifier()
                    .window_actions(&device)?
                    .ok_or_else(|| {
                        candle_core::Error::Msg("demo: the identifier has no window yet".into())
                    })?;
                let next = ego.predict(
                    &psi.squeeze(1)?,
                    &Tensor::from_slice(&state, (1, 6), &device)?,
                    &Tensor::from_slice(&action, (1, 2), &device)?,
                    &ego.recent_actions(&window)?,
                    &Tensor::from_slice(&theta, (1, 7), &device)?,
                )?;
                let v = next.flatten_all()?.to_vec1::<f32>()?;
                Some([v[0], v[1], v[2], v[3], v[4], v[5]])
            }
            _ => None,
        };
        pilot.advance(&mut self.driver, seen, action)?;
        lap(&mut timing.act);
        let latents = match self.horizon {
            0 => Vec::new(),
            h => pilot
                .imagine(&self.driver, h, &mut self.rng)?
                .map_or_else(Vec::new, |out| out.latents),
        };
        lap(&mut timing.imagine);
        let (imagined, imagined_latents) = if latents.is_empty() {
            (Vec::new(), Vec::new())
        } else {
            let floats = Tensor::cat(&latents, 0)?.flatten_all()?.to_vec1::<f32>()?;
            if self.decode_inline {
                let columns = match m.decoder_columns.get() {
                    Some(c) => c,
                    None => {
                        let c = m.wm.tokenizer.from_latent_columns()?;
                        m.decoder_columns.get_or_init(|| c)
                    }
                };
                (
                    decode_frames(&m.wm.tokenizer, &floats, columns)?,
                    Vec::new(),
                )
            } else {
                (Vec::new(), floats)
            }
        };
        lap(&mut timing.decode);
        let bev = std::mem::take(&mut self.obs.bev);
        let step = self
            .env
            .step([action[0] as f64, action[1] as f64])
            .map_err(|e| candle_core::Error::Msg(e.to_string()))?;
        lap(&mut timing.env);
        self.obs = step.obs;
        let tick = Tick {
            step: step.info.step,
            bev,
            imagined,
            imagined_latents,
            theta_hat: self.driver.theta_hat,
            theta_true: crate::egodyn::theta_f32(&self.info.theta),
            ego: step.info.ego.to_array(),
            ego_predicted,
            action,
            reward: step.reward,
            reward_terms: step.info.reward_terms,
            end: step.info.end,
            vehicle: self.info.vehicle.clone(),
            timing,
        };
        self.ended = step.info.end.is_some();
        self.info = step.info;
        Ok(tick)
    }
}

/// Latents (count, latent) to RGB u8 frames (side × side × 3 each), in one decoder batch.
fn decode_frames(tokenizer: &Tokenizer, latents: &[f32], columns: &[f32]) -> Result<Vec<Vec<u8>>> {
    let frames = tokenizer.decode_sampled(latents, columns)?;
    let side = tokenizer.config.image;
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

/// The world model's BEV decoder alone, for decoding a session's imagined latents elsewhere
/// (the page runs it in its own workers).
pub struct FrameDecoder {
    tokenizer: Tokenizer,
    columns: Vec<f32>,
}

impl FrameDecoder {
    /// The tokenizer of exported world-model weights (`wm.safetensors`) built as `card` says.
    pub fn from_bytes(card: &ModelCard, wm: &[u8]) -> Result<Self> {
        let params = Params::loaded(load(wm, "world-model")?, &Device::Cpu);
        let tokenizer = Tokenizer::new(&params.pp("tokenizer"), card.wm.tokenizer.clone())?;
        Ok(Self {
            columns: tokenizer.from_latent_columns()?,
            tokenizer,
        })
    }

    /// `latents`, count × latent floats (as `Tick::imagined_latents`), to RGB u8 frames.
    pub fn decode(&self, latents: &[f32]) -> Result<Vec<Vec<u8>>> {
        let width = self.tokenizer.config.latent();
        if latents.is_empty() || !latents.len().is_multiple_of(width) {
            return fail(format!(
                "decoder: {} floats are not a whole number of latents of {width}",
                latents.len()
            ));
        }
        decode_frames(&self.tokenizer, latents, &self.columns)
    }
}
