//! The browser demo (DESIGN.md §8), platform-agnostic so that `web` only converts types:
//! exported weights ([`ModelCard`], [`Models`]) driving episodes in which the world model
//! imagines ahead of the car and the identifier reads its chassis.
//!
//! - [`session`]: one episode, tick by tick, recordable and replayable;
//! - [`driver`]: who drives (the actor, the expert, or actions the caller gives) and the
//!   keyboard driver's smoothing;
//! - [`imagination`]: each imagined frame scored against what really happened;
//! - [`chassis`]: the chassis editor's knobs on a vehicle spec.
//!
//! Weights come as safetensors bytes in the layout `dynadreamer export` writes: `wm`, `actor`
//! (names `actor.…`) and, for variants that read ψ, `egodyn` (with its normalisation); the
//! `ModelCard` (its `config.json`) says how to build them.

pub mod chassis;
pub mod driver;
pub mod imagination;
pub mod session;

pub use driver::{DriverChoice, HeldKeys, KeyboardDriver};
pub use imagination::ImaginationReadout;
pub use session::{EpisodeStart, Recording, Session};

use std::collections::HashMap;

use candle_core::{Device, Result, Tensor};
use serde::{Deserialize, Serialize};

use crate::agent::actor::Actor;
use crate::agent::AgentConfig;
use crate::egodyn::{EgoDynConfig, EgoDynamics};
use crate::nn::Params;
use crate::sim::task::{EndEvent, RewardTerms};
use crate::wm::model::{WmConfig, WorldModel};
use crate::wm::tokenizer::{QuantizedDecoder, Tokenizer};

pub(crate) fn fail<T>(message: String) -> Result<T> {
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
    /// The tokenizer's decoder in integers, made at the first inline decode (a session whose
    /// frames are decoded in other workers never needs it).
    decoder: std::sync::OnceLock<QuantizedDecoder>,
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
            decoder: std::sync::OnceLock::new(),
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
    /// Earlier ticks' imagination scored against this tick's real BEV (inline decoding only).
    pub imagination: Option<ImaginationReadout>,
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

/// Latents (count, latent) to RGB u8 frames (side × side × 3 each), in one decoder batch.
pub(crate) fn decode_frames(decoder: &QuantizedDecoder, latents: &[f32]) -> Result<Vec<Vec<u8>>> {
    let rgb = decoder.decode(latents)?;
    let side = decoder.side();
    Ok(rgb
        .chunks(side * side * 3)
        .map(|f| {
            f.iter()
                .map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8)
                .collect()
        })
        .collect())
}

impl Models {
    /// The decoder of inline decodes, made at the first.
    pub(crate) fn decoder(&self) -> Result<&QuantizedDecoder> {
        if let Some(d) = self.decoder.get() {
            return Ok(d);
        }
        let d = QuantizedDecoder::new(&self.wm.tokenizer)?;
        Ok(self.decoder.get_or_init(|| d))
    }
}

/// The world model's BEV decoder alone, for decoding a session's imagined latents elsewhere
/// (the page runs it in its own workers).
pub struct FrameDecoder {
    decoder: QuantizedDecoder,
}

impl FrameDecoder {
    /// The tokenizer of exported world-model weights (`wm.safetensors`) built as `card` says.
    pub fn from_bytes(card: &ModelCard, wm: &[u8]) -> Result<Self> {
        let params = Params::loaded(load(wm, "world-model")?, &Device::Cpu);
        let tokenizer = Tokenizer::new(&params.pp("tokenizer"), card.wm.tokenizer.clone())?;
        Ok(Self {
            decoder: QuantizedDecoder::new(&tokenizer)?,
        })
    }

    /// `latents`, count × latent floats (as `Tick::imagined_latents`), to RGB u8 frames.
    pub fn decode(&self, latents: &[f32]) -> Result<Vec<Vec<u8>>> {
        decode_frames(&self.decoder, latents)
    }
}
