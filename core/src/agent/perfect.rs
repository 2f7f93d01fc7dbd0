//! The perfect-model diagnostic: the unchanged actor-critic update of [`Agent::update`]
//! (Eq. `eq:lambda-return`, REINFORCE with the percentile-scaled advantage, the two-hot critic)
//! trained on rollouts of the simulator itself instead of the world model's imagination.
//!
//! Real episodes are driven by the actor's samples; every state they pass through is kept as a
//! [`WorldState`] snapshot. Each update restores `starts` snapshots drawn uniformly from that
//! replay and rolls the simulator `horizon` steps forward with the actor, no rendering: the
//! rewards, terminations and states are exact, so whatever the agent fails to learn here is the
//! fault of the actor-critic, the reward or the action space, not of the world model.
//!
//! The actor and critic read privileged low-dimensional state instead of [z, h]
//! ([`privileged_features`]): lateral deviation, heading error, speed, yaw rate, the route's
//! curvature 10, 20 and 30 m ahead, and the road-wheel angle (the steering lags behind its
//! command, so without it the state would not be Markov).

use std::collections::VecDeque;
use std::sync::Arc;

use candle_core::{Device, Result, Tensor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::actor::clip_action;
use super::{Agent, AgentConfig, AgentLosses, Rollout};
use crate::nn::Params;
use crate::sim::env::{
    DrivingEnv, EnvConfig, EnvError, MapAssets, ResetOptions, Scenario, WorldState,
};
pub use crate::sim::privileged::{privileged_features, route_curvature, CURVATURE_AHEAD, FEATURES};
use crate::sim::task::EndEvent;

/// Seeds of evaluation episodes start here, far from any training episode's.
pub const EVAL_SEED: u64 = 1 << 40;

fn env_err(e: EnvError) -> candle_core::Error {
    candle_core::Error::Msg(format!("perfect model: {e}"))
}

/// The diagnostic's schedule. The actor-critic's own settings are an [`AgentConfig`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PerfectModelConfig {
    pub scenario: Scenario,
    /// Background vehicles (0: the road to itself).
    pub traffic_vehicles: usize,
    pub seed: u64,
    /// Real env steps, summed over the acting environments.
    pub env_steps: usize,
    /// Environments acting in lockstep.
    pub envs: usize,
    /// Real env steps (summed over environments) per actor-critic update.
    pub train_every: usize,
    /// Real env steps before the first update.
    pub warmup_steps: usize,
    /// Rollouts per update, each from a snapshot drawn uniformly from the replay.
    pub starts: usize,
    /// Steps of each rollout.
    pub horizon: usize,
    /// Snapshots kept (oldest dropped first).
    pub replay_capacity: usize,
    /// Greedy evaluation episodes every `eval_every` updates...
    pub eval_episodes: usize,
    pub eval_every: usize,
    /// ...and at the end (the expert drives these too).
    pub final_eval_episodes: usize,
}

impl PerfectModelConfig {
    /// STORM's imagination batch (1024 starts, H = 16) at one update per env step.
    pub fn paper() -> Self {
        crate::presets::builtin("paper", "perfect")
    }

    /// Urban without traffic, 256 starts of H = 16 per update, one update per 4 env steps.
    pub fn cpu() -> Self {
        crate::presets::builtin("cpu", "perfect")
    }

    /// Seconds, for tests.
    pub fn smoke() -> Self {
        crate::presets::builtin("smoke", "perfect")
    }

    fn env_config(&self) -> EnvConfig {
        let mut config = EnvConfig::new(self.scenario);
        config.render = false;
        config.traffic.vehicles = self.traffic_vehicles;
        config
    }
}

/// How a set of episodes ended.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct DriveOutcomes {
    pub episodes: usize,
    pub arrival: f64,
    pub collision: f64,
    pub out_of_lane: f64,
    pub timeout: f64,
    /// Arrival or the step limit: the episodes that drove to the end.
    pub drove: f64,
    pub mean_return: f64,
    pub mean_length: f64,
    /// Mean share of the route completed.
    pub mean_progress: f64,
    /// Share of the out-of-lane ends where the route bends (|κ| > 0.02 /m, radius < 50 m,
    /// within 5 m of the ego).
    pub out_of_lane_in_bends: f64,
}

/// How one episode ended.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EpisodeEnd {
    pub end: EndEvent,
    pub total_return: f64,
    pub length: u32,
    pub progress: f64,
    /// |κ| (1/m) of the route at the ego when it ended.
    pub curvature: f64,
}

impl DriveOutcomes {
    /// Rates and means over episodes.
    pub fn from_episodes(episodes: &[EpisodeEnd]) -> Self {
        let n = episodes.len().max(1) as f64;
        let rate = |e: EndEvent| episodes.iter().filter(|x| x.end == e).count() as f64 / n;
        let (arrival, timeout) = (rate(EndEvent::Arrival), rate(EndEvent::Timeout));
        let out: Vec<&EpisodeEnd> = episodes
            .iter()
            .filter(|x| x.end == EndEvent::OutOfLane)
            .collect();
        Self {
            mean_progress: episodes.iter().map(|x| x.progress).sum::<f64>() / n,
            out_of_lane_in_bends: out.iter().filter(|x| x.curvature > 0.02).count() as f64
                / out.len().max(1) as f64,
            episodes: episodes.len(),
            arrival,
            collision: rate(EndEvent::Collision),
            out_of_lane: rate(EndEvent::OutOfLane),
            timeout,
            drove: arrival + timeout,
            mean_return: episodes.iter().map(|x| x.total_return).sum::<f64>() / n,
            mean_length: episodes.iter().map(|x| x.length as f64).sum::<f64>() / n,
        }
    }
}

/// Drives `seeds` episodes of `env` to their end with `policy(env, features)` → [acc, steer]
/// (clamped to [−1, 1]).
pub fn drive_episodes(
    env: &mut DrivingEnv,
    seeds: impl IntoIterator<Item = u64>,
    options: &ResetOptions,
    mut policy: impl FnMut(&mut DrivingEnv, &[f32; FEATURES]) -> Result<[f64; 2]>,
) -> Result<DriveOutcomes> {
    let mut episodes = Vec::new();
    for seed in seeds {
        env.reset(seed, options).map_err(env_err)?;
        let mut total = 0.0;
        loop {
            let features = privileged_features(env).expect("running after reset");
            let [acc, steer] = policy(env, &features)?;
            let step = env
                .step([acc.clamp(-1.0, 1.0), steer.clamp(-1.0, 1.0)])
                .map_err(env_err)?;
            total += step.reward;
            if let Some(end) = step.info.end {
                let world = env.world().expect("running");
                let index = world.route_state.index;
                let curvature = [0.0, 2.5, 5.0]
                    .map(|d| route_curvature(world, index, d).abs())
                    .into_iter()
                    .fold(0.0, f64::max);
                episodes.push(EpisodeEnd {
                    end,
                    total_return: total,
                    length: step.info.step,
                    progress: step.info.progress,
                    curvature,
                });
                break;
            }
        }
    }
    Ok(DriveOutcomes::from_episodes(&episodes))
}

/// One acting environment and its running episode.
struct Actor {
    env: DrivingEnv,
    features: [f32; FEATURES],
    episode_return: f64,
}

/// What the loop reports every update.
#[derive(Clone, Debug, Serialize)]
pub struct PerfectModelLog {
    pub env_steps: usize,
    pub updates: usize,
    pub episodes: usize,
    /// Return and length of the last 20 finished training episodes.
    pub recent_return: f64,
    pub recent_length: f64,
    pub imagined_reward: f32,
    pub imagined_termination: f32,
    pub losses: AgentLosses,
}

/// The actor-critic learning on the simulator.
pub struct PerfectModel {
    pub config: PerfectModelConfig,
    pub agent: Agent,
    env_config: EnvConfig,
    assets: Arc<MapAssets>,
    actors: Vec<Actor>,
    dreams: Vec<DrivingEnv>,
    replay: VecDeque<WorldState>,
    rng: ChaCha8Rng,
    actor_rng: ChaCha8Rng,
    pub env_steps: usize,
    pub updates: usize,
    pub episodes: usize,
    recent: VecDeque<(f64, u32)>,
    /// Updates due but not yet made (a lockstep of several environments can cross more
    /// than one `train_every` boundary).
    pending: usize,
}

impl PerfectModel {
    pub fn new(config: PerfectModelConfig, agent_config: AgentConfig) -> Result<Self> {
        if config.envs == 0 || config.starts == 0 || config.horizon == 0 || config.train_every == 0
        {
            return Err(candle_core::Error::Msg(
                "perfect model: envs, starts, horizon and train_every must be at least 1".into(),
            ));
        }
        let device = Device::Cpu;
        let agent = Agent::new(Params::seeded(config.seed, &device), agent_config, FEATURES)?;
        let env_config = config.env_config();
        let assets = MapAssets::for_scenario(config.scenario);
        let mut model = Self {
            agent,
            env_config: env_config.clone(),
            assets: Arc::clone(&assets),
            actors: Vec::new(),
            dreams: Vec::new(),
            replay: VecDeque::new(),
            rng: ChaCha8Rng::seed_from_u64(config.seed ^ 0x5eed_0001),
            actor_rng: ChaCha8Rng::seed_from_u64(config.seed ^ 0x5eed_0002),
            env_steps: 0,
            updates: 0,
            episodes: 0,
            recent: VecDeque::new(),
            pending: 0,
            config,
        };
        // Imagination never truncates: a rollout from step 495 runs its whole horizon.
        let dream_config = EnvConfig {
            max_steps: u32::MAX,
            ..env_config.clone()
        };
        for _ in 0..model.config.starts {
            model.dreams.push(
                DrivingEnv::with_assets(dream_config.clone(), Arc::clone(&assets))
                    .map_err(env_err)?,
            );
        }
        for _ in 0..model.config.envs {
            let mut env = DrivingEnv::with_assets(env_config.clone(), Arc::clone(&assets))
                .map_err(env_err)?;
            env.reset(model.next_seed(), &ResetOptions::default())
                .map_err(env_err)?;
            let features = privileged_features(&env).expect("running after reset");
            model.actors.push(Actor {
                env,
                features,
                episode_return: 0.0,
            });
        }
        Ok(model)
    }

    /// The snapshots rollouts start from, oldest first.
    pub fn replay(&self) -> &VecDeque<WorldState> {
        &self.replay
    }

    /// The environment settings of the acting and evaluation episodes.
    pub fn env_config(&self) -> &EnvConfig {
        &self.env_config
    }

    fn next_seed(&mut self) -> u64 {
        let seed = self.config.seed.wrapping_mul(1_000_003) + self.episodes as u64;
        self.episodes += 1;
        seed
    }

    fn features_tensor(rows: &[[f32; FEATURES]]) -> Result<Tensor> {
        Tensor::from_vec(rows.concat(), (rows.len(), FEATURES), &Device::Cpu)
    }

    /// One lockstep of every acting environment with the actor's samples; finished episodes
    /// restart on the next seed.
    fn act(&mut self) -> Result<()> {
        let rows: Vec<[f32; FEATURES]> = self.actors.iter().map(|a| a.features).collect();
        let actions = self
            .agent
            .actor()
            .act(&Self::features_tensor(&rows)?, &mut self.actor_rng, true)?
            .to_vec2::<f32>()?;
        for (i, action) in actions.iter().enumerate() {
            let snapshot = self.actors[i].env.snapshot().expect("running");
            self.replay.push_back(snapshot);
            let step = self.actors[i]
                .env
                .step([action[0] as f64, action[1] as f64])
                .map_err(env_err)?;
            self.actors[i].episode_return += step.reward;
            if step.info.end.is_some() {
                self.recent
                    .push_back((self.actors[i].episode_return, step.info.step));
                if self.recent.len() > 20 {
                    self.recent.pop_front();
                }
                let seed = self.next_seed();
                let a = &mut self.actors[i];
                a.env
                    .reset(seed, &ResetOptions::default())
                    .map_err(env_err)?;
                a.episode_return = 0.0;
            }
            self.actors[i].features = privileged_features(&self.actors[i].env).expect("running");
        }
        while self.replay.len() > self.config.replay_capacity {
            self.replay.pop_front();
        }
        self.env_steps += self.actors.len();
        Ok(())
    }

    /// `horizon` steps of the simulator with the actor from each of `starts`: exact rewards,
    /// continuation 0 on the transition into a terminal state, and after it the terminal
    /// state's features with zero reward and weight.
    pub fn imagine(&mut self, starts: &[WorldState]) -> Result<Rollout> {
        let (b, horizon) = (starts.len(), self.config.horizon);
        while self.dreams.len() < b {
            let config = self.dreams[0].config.clone();
            self.dreams
                .push(DrivingEnv::with_assets(config, Arc::clone(&self.assets)).map_err(env_err)?);
        }
        let mut rows = Vec::with_capacity(b);
        for (env, start) in self.dreams.iter_mut().zip(starts) {
            env.restore(start.clone());
            rows.push(privileged_features(env).expect("restored"));
        }
        let mut alive = vec![1f32; b];
        let mut rollout = Rollout {
            features: Vec::with_capacity(horizon + 1),
            samples: Vec::with_capacity(horizon),
            rewards: Vec::with_capacity(horizon),
            continues: Vec::with_capacity(horizon),
            alive: Vec::with_capacity(horizon),
        };
        for _ in 0..horizon {
            let features = Self::features_tensor(&rows)?;
            let sample = self
                .agent
                .actor()
                .dist(&features)?
                .sample(&mut self.actor_rng)?;
            let actions = clip_action(&sample)?.to_vec2::<f32>()?;
            let (mut rewards, mut continues) = (vec![0f32; b], vec![0f32; b]);
            rollout
                .alive
                .push(Tensor::from_vec(alive.clone(), b, &Device::Cpu)?);
            for i in 0..b {
                if alive[i] == 0.0 {
                    continue;
                }
                let env = &mut self.dreams[i];
                let step = env
                    .step([actions[i][0] as f64, actions[i][1] as f64])
                    .map_err(env_err)?;
                rewards[i] = step.reward as f32;
                continues[i] = if step.terminated { 0.0 } else { 1.0 };
                alive[i] = continues[i];
                rows[i] = privileged_features(env).expect("stepped");
            }
            rollout.features.push(features);
            rollout.samples.push(sample);
            rollout
                .rewards
                .push(Tensor::from_vec(rewards, b, &Device::Cpu)?);
            rollout
                .continues
                .push(Tensor::from_vec(continues, b, &Device::Cpu)?);
        }
        rollout.features.push(Self::features_tensor(&rows)?);
        Ok(rollout)
    }

    /// Acts until an update is due (one per `train_every` env steps once the warm-up is over),
    /// then updates once on fresh rollouts; None once the
    /// env-step budget is spent.
    pub fn advance(&mut self) -> Result<Option<PerfectModelLog>> {
        let c = self.config.clone();
        while self.pending == 0 {
            if self.env_steps >= c.env_steps {
                return Ok(None);
            }
            let before = self.env_steps;
            self.act()?;
            if self.env_steps >= c.warmup_steps {
                self.pending += self.env_steps / c.train_every - before / c.train_every;
            }
        }
        self.pending -= 1;
        let starts: Vec<WorldState> = (0..c.starts)
            .map(|_| self.replay[self.rng.random_range(0..self.replay.len())].clone())
            .collect();
        let rollout = self.imagine(&starts)?;
        let losses = self.agent.update(&rollout)?;
        self.updates += 1;
        let mean_of = |v: &[Tensor]| -> Result<f32> {
            let total: f32 = v
                .iter()
                .map(|t| t.sum_all()?.to_scalar::<f32>())
                .sum::<Result<f32>>()?;
            Ok(total / (v.len() * c.starts).max(1) as f32)
        };
        let n = self.recent.len().max(1) as f64;
        Ok(Some(PerfectModelLog {
            env_steps: self.env_steps,
            updates: self.updates,
            episodes: self.episodes - self.actors.len(),
            recent_return: self.recent.iter().map(|r| r.0).sum::<f64>() / n,
            recent_length: self.recent.iter().map(|r| r.1 as f64).sum::<f64>() / n,
            imagined_reward: mean_of(&rollout.rewards)?,
            imagined_termination: 1.0 - mean_of(&rollout.continues)?,
            losses,
        }))
    }

    /// The actor's mean action on `episodes` evaluation episodes (seeds from [`EVAL_SEED`]).
    pub fn evaluate(&self, episodes: usize) -> Result<DriveOutcomes> {
        let mut env = DrivingEnv::with_assets(self.env_config.clone(), Arc::clone(&self.assets))
            .map_err(env_err)?;
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        drive_episodes(
            &mut env,
            (0..episodes as u64).map(|i| EVAL_SEED + i),
            &ResetOptions::default(),
            |_, features| {
                let a = self.agent.actor().act(
                    &Self::features_tensor(std::slice::from_ref(features))?,
                    &mut rng,
                    false,
                )?;
                let a = a.to_vec2::<f32>()?;
                Ok([a[0][0] as f64, a[0][1] as f64])
            },
        )
    }

    /// The privileged expert on the same evaluation episodes: what a driver can reach here.
    pub fn evaluate_expert(&self, episodes: usize) -> Result<DriveOutcomes> {
        let mut env = DrivingEnv::with_assets(self.env_config.clone(), Arc::clone(&self.assets))
            .map_err(env_err)?;
        drive_episodes(
            &mut env,
            (0..episodes as u64).map(|i| EVAL_SEED + i),
            &ResetOptions::default(),
            noisy_expert(0.0, 0),
        )
    }
}

/// A [`drive_episodes`] policy: the expert (a fresh one each episode) with i.i.d. N(0, σ²)
/// added to its steering command, drawn from a stream seeded by `seed`.
pub fn noisy_expert(
    steer_sigma: f64,
    seed: u64,
) -> impl FnMut(&mut DrivingEnv, &[f32; FEATURES]) -> Result<[f64; 2]> {
    let mut expert = crate::sim::expert::Expert::new();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    move |env, _| {
        if env.world().is_some_and(|w| w.step == 0) {
            expert = crate::sim::expert::Expert::new();
        }
        let a = expert.act(env);
        let noise = if steer_sigma > 0.0 {
            steer_sigma * crate::util::standard_normal(&mut rng)
        } else {
            0.0
        };
        Ok([a.acc(), a.steer() + noise])
    }
}
