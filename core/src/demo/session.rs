//! A demo episode (DESIGN.md §8): the trained actor (or the expert, or actions the caller
//! gives) drives through the world model, and each tick reports the real BEV, the frames the
//! world model imagines `horizon` steps ahead, θ̂ against θ*, the ego state, the reward terms,
//! the outcome and how well earlier imagination matched what happened.
//!
//! Every episode is reproducible from its [`EpisodeStart`] and the actions taken: a session
//! keeps both as a [`Recording`], and the world fingerprint (`sim::fingerprint::hash_step` over
//! every step) tells whether a replay drove the very same world.

use candle_core::{Device, Result, Tensor};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::imagination::ImaginationScore;
use super::{decode_frames, fail, DriverChoice, Models, Tick, TickTiming};
use crate::agent::pilot::{Driver, Pilot};
use crate::sim::chassis::Action;
use crate::sim::env::{
    DrivingEnv, EnvConfig, Info, Observation, ResetOptions, Scenario, VehicleChoice,
};
use crate::sim::expert::Expert;
use crate::sim::fingerprint::hash_step;
use crate::sim::fleet::VehicleSpec;
use crate::util::TrajectoryHash;

fn msg(e: impl std::fmt::Display) -> candle_core::Error {
    candle_core::Error::Msg(e.to_string())
}

/// What, with the actions, fixes an episode.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EpisodeStart {
    /// `urban` or `highway`.
    pub scenario: String,
    /// A fleet name, `train-pool`, `scaled-pool` or `zero-shot`, randomised as in the paper's
    /// evaluation; only a label when `spec` is given.
    pub vehicle: String,
    /// A custom ground-truth chassis (the editor's), driven as it is, without randomisation.
    #[serde(default)]
    pub spec: Option<VehicleSpec>,
    pub seed: u64,
    /// Imagined frames per tick.
    pub horizon: usize,
}

impl EpisodeStart {
    pub fn new(scenario: &str, vehicle: &str, seed: u64, horizon: usize) -> Self {
        Self {
            scenario: scenario.into(),
            vehicle: vehicle.into(),
            spec: None,
            seed,
            horizon,
        }
    }
}

/// An episode as it was driven: replaying `actions` from `start` with the `given` driver
/// drives the same world, step for step, and ends on the same `fingerprint`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Recording {
    pub start: EpisodeStart,
    /// a_t = [a_acc, a_steer] of every step so far.
    pub actions: Vec<[f32; 2]>,
    /// The world fingerprint after the last of them.
    pub fingerprint: String,
}

/// A demo episode.
pub struct Session {
    models: Models,
    start: EpisodeStart,
    env: DrivingEnv,
    obs: Observation,
    info: Info,
    expert: Expert,
    driver: Driver,
    rng: ChaCha8Rng,
    pub horizon: usize,
    /// Decode the imagined latents inside `tick` (else `Tick::imagined_latents` carries them to
    /// a `FrameDecoder`, e.g. in other web workers, so decoding runs beside the next tick).
    /// Only inline decoding scores imagination (`Tick::imagination`).
    pub decode_inline: bool,
    ended: bool,
    /// Who chooses a_t: the actor, the privileged expert or the caller (the world model and
    /// the identifier still run on every step; imagination then holds the last action).
    driver_choice: DriverChoice,
    actions: Vec<[f32; 2]>,
    world_hash: TrajectoryHash,
    score: ImaginationScore,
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
        Self::start(models, EpisodeStart::new(scenario, vehicle, seed, horizon))
    }

    /// A session from `start`; a bad scenario, vehicle name or custom spec is an error that
    /// names it.
    pub fn start(models: Models, start: EpisodeStart) -> Result<Self> {
        let scenario = Scenario::parse(&start.scenario).map_err(msg)?;
        let config = EnvConfig::new(scenario).with_bev_size(models.card.wm.tokenizer.image);
        let mut env = DrivingEnv::new(config).map_err(msg)?;
        let options = match &start.spec {
            Some(spec) => {
                spec.validate().map_err(msg)?;
                ResetOptions {
                    vehicle: VehicleChoice::Custom(Box::new(spec.clone())),
                    randomise: false,
                }
            }
            None => ResetOptions {
                vehicle: VehicleChoice::parse(&start.vehicle).map_err(msg)?,
                randomise: true,
            },
        };
        let (obs, info) = env.reset(start.seed, &options).map_err(msg)?;
        let driver = Driver::new(models.card.wm.width, &Device::Cpu)?;
        let has_actor = models.actor.is_some();
        Ok(Self {
            models,
            env,
            obs,
            info,
            expert: Expert::new(),
            driver,
            rng: ChaCha8Rng::seed_from_u64(start.seed ^ 0xd3_40),
            horizon: start.horizon,
            decode_inline: true,
            ended: false,
            driver_choice: DriverChoice::default_for(has_actor),
            actions: Vec::new(),
            world_hash: TrajectoryHash::new(),
            score: ImaginationScore::new(start.horizon),
            clock: None,
            start,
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

    /// The world fingerprint of the steps so far (16 hex digits).
    pub fn fingerprint(&self) -> String {
        self.world_hash.hex()
    }

    /// The episode so far, for replaying it.
    pub fn recording(&self) -> Recording {
        Recording {
            start: self.start.clone(),
            actions: self.actions.clone(),
            fingerprint: self.fingerprint(),
        }
    }

    /// One tick with the actor or the expert at the wheel ([`Session::tick_with`] without an
    /// action).
    pub fn tick(&mut self) -> Result<Tick> {
        self.tick_with(None)
    }

    /// Advances one step as training-time acting does (`agent::pilot`): identify, encode, act,
    /// feed the token; then imagine `horizon` frames ahead of it and step the car. `given` is
    /// a_t when the `given` driver drives (and must then be there); a non-finite or
    /// out-of-range action is refused before anything moves.
    pub fn tick_with(&mut self, given: Option<[f32; 2]>) -> Result<Tick> {
        if self.ended {
            return fail("the episode has ended: start a new one".into());
        }
        match (self.driver_choice, given) {
            (DriverChoice::Given, None) => {
                return fail("driver `given`: each tick needs its action".into())
            }
            (DriverChoice::Given, Some(a)) => {
                Action::new(f64::from(a[0]), f64::from(a[1])).map_err(msg)?;
            }
            (other, Some(_)) => {
                return fail(format!(
                    "an action was given, but the {} drives (choose the `given` driver)",
                    other.name()
                ))
            }
            _ => {}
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
        // When the expert or the caller drives, the pilot still feeds the world model and
        // imagines, holding the last action (the actor's choices would not be what happens
        // next). (`set_driver` refuses the agent without actor weights.)
        let actor_drives = self.driver_choice == DriverChoice::Agent;
        let pilot = Pilot {
            wm: &m.wm,
            actor: if !actor_drives {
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
        let action = match (self.driver_choice, given) {
            (DriverChoice::Given, Some(a)) => a,
            (DriverChoice::Expert, _) => {
                let a = self.expert.act(&mut self.env);
                [a.acc() as f32, a.steer() as f32]
            }
            _ => pilot.choose(&self.driver, &seen, false, &mut self.rng)?,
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
                (decode_frames(m.decoder()?, &floats)?, Vec::new())
            } else {
                (Vec::new(), floats)
            }
        };
        let imagination = if self.decode_inline && self.horizon > 0 {
            Some(
                self.score
                    .tick(&self.obs.bev, imagined.clone())
                    .map_err(msg)?,
            )
        } else {
            None
        };
        lap(&mut timing.decode);
        let bev = std::mem::take(&mut self.obs.bev);
        let step = self
            .env
            .step([action[0] as f64, action[1] as f64])
            .map_err(msg)?;
        lap(&mut timing.env);
        hash_step(&mut self.world_hash, &step);
        self.actions.push(action);
        self.obs = step.obs;
        let tick = Tick {
            step: step.info.step,
            bev,
            imagined,
            imagined_latents,
            imagination,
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
