//! `dynadreamer train`: the online loop of Algorithm `alg:dd-combined` (DESIGN.md §7). The
//! agent drives the simulator through the world model (posterior of each real BEV, one token per
//! step into the KV cache, ψ from the online identifier); finished episodes enter the replay;
//! every `train_every` env steps the ego-dynamics module, the world model (Eq. `eq:dd-loss`, ψ
//! through a stop-gradient) and the actor-critic (on imagination from the batch's first K_ctx
//! steps) are updated. The run folder gets `config.toml` (the resolved config) and
//! `metrics.jsonl`.

use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use candle_core::{Device, Tensor, Var};
use dynadreamer_core::agent::pilot::{Driver, Pilot};
use dynadreamer_core::agent::{Agent, Demonstrations, Rollout};
use dynadreamer_core::egodyn::train::Trainer;
use dynadreamer_core::egodyn::EgoDynamics;
use dynadreamer_core::nn::Params;
use dynadreamer_core::optim::{Adam, AdamState};
use dynadreamer_core::replay::{Dataset, Recorded};
use dynadreamer_core::sim::clearance::clearance_feature;
use dynadreamer_core::sim::env::{
    DrivingEnv, EnvConfig, Info, Observation, ResetOptions, Scenario, VehicleChoice,
};
use dynadreamer_core::sim::expert::Expert;
use dynadreamer_core::sim::privileged::privileged_features;
use dynadreamer_core::sim::task::EndEvent;
use dynadreamer_core::util::standard_normal;
use dynadreamer_core::wm::model::{ContextInput, WarmUp, WmBatch, WorldModel};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::checkpoint::{latest_checkpoint, save_checkpoint, Modules, Restored};
use crate::config::TrainConfig;
use crate::demonstrations::demonstration_noise_step;
use crate::latent_cache::{CacheField, LatentCache};
use crate::run_dir::{load_into, LoopState};
use crate::train_updates::{demonstration_rows, wm_metrics, world_model_step, WmStep};

/// Pretraining updates between checkpoints (half an hour of pretraining is not redone).
const PRETRAIN_CHECKPOINT_EVERY: usize = 250;

/// What the loop reports at the end.
#[derive(Clone, Debug, Serialize)]
pub struct TrainSummary {
    pub env_steps: usize,
    pub updates: usize,
    pub episodes: usize,
    pub seconds: f64,
    pub env_steps_per_sec: f64,
    /// Seconds acting in the simulator (world-model inference included), in world-model and
    /// ego-dynamics updates, and in agent updates.
    pub seconds_env: f64,
    pub seconds_wm: f64,
    pub seconds_agent: f64,
    pub mean_return_last_10: f64,
}

/// Runs `config` and writes the run folder `out`; with `resume`, continues from the folder's
/// last checkpoint (a fresh start when there is none).
pub fn train(
    config: &TrainConfig,
    out: &Path,
    resume: bool,
    mut progress: impl FnMut(usize, usize),
) -> Result<TrainSummary> {
    config.check_trainable()?;
    let pretrained = match config.run.pretrained_egodyn.as_str() {
        "" => None,
        dir => Some(crate::run_dir::load_egodyn_run(Path::new(dir))?.0),
    };
    let config = &match &pretrained {
        Some(model) => TrainConfig {
            egodyn: model.config.clone(),
            ..config.clone()
        },
        None => config.clone(),
    };
    std::fs::create_dir_all(out)?;
    std::fs::write(out.join("config.toml"), config.to_toml()?)?;
    let checkpoint = if resume {
        latest_checkpoint(out)?
    } else {
        None
    };
    let mut run = OnlineLoop::new(config, out, pretrained)?;
    let resumed = checkpoint.is_some();
    if let Some(r) = checkpoint {
        run.restore(r)?;
    }
    run.start(resumed)?;
    for step in run.first_step..config.run.env_steps {
        run.step(step)?;
        progress(step + 1, config.run.env_steps);
        run.train_and_checkpoint(step)?;
    }
    Ok(run.summary())
}

/// Everything the online loop holds: the modules and their optimisers, the replay, the random
/// streams, the clocks and counters a checkpoint saves, and the episode being driven.
struct OnlineLoop<'c> {
    config: &'c TrainConfig,
    out: PathBuf,
    device: Device,
    scenario: Scenario,
    options: ResetOptions,
    env: DrivingEnv,
    wm_params: Params,
    wm: WorldModel,
    wm_vars: Vec<Var>,
    wm_opt: Adam,
    agent: Agent,
    replay: Dataset,
    /// Not checkpointed: after a resume it refills from the next world-model batches.
    latent_cache: LatentCache,
    ego: Option<Trainer>,
    /// The frozen identifier of `run.pretrained_egodyn`, until the first update takes it.
    pretrained: Option<EgoDynamics>,
    rng: ChaCha8Rng,
    wm_rng: ChaCha8Rng,
    actor_rng: ChaCha8Rng,
    /// The Ornstein-Uhlenbeck state of the warm-up or demonstration noise.
    noise: [f64; 2],
    started: Instant,
    seconds_before: f64,
    seconds_env: f64,
    seconds_wm: f64,
    seconds_agent: f64,
    returns: Vec<f64>,
    updates: usize,
    episode: u64,
    first_step: usize,
    last_checkpoint: usize,
    pretrain_updates: usize,
    /// The expert's action at each labelled step: the replay's first steps.
    demo_labels: Vec<[f32; 2]>,
    log: Option<File>,
    /// The episode in progress.
    obs: Observation,
    info: Option<Info>,
    driver: Driver,
    episode_return: f64,
    state: [f32; 6],
    demo_episode: bool,
    expert: Expert,
    demo_sigma: f64,
}

impl<'c> OnlineLoop<'c> {
    /// A fresh loop: the modules seeded from `run.seed`, an empty replay.
    fn new(config: &'c TrainConfig, out: &Path, pretrained: Option<EgoDynamics>) -> Result<Self> {
        let rc = &config.run;
        let scenario = Scenario::parse(&rc.scenario).map_err(anyhow::Error::msg)?;
        let pool = VehicleChoice::pool(&rc.vehicles).context("run.vehicles")?;
        let device = Device::Cpu;
        let image = config.wm.tokenizer.image;
        let env = DrivingEnv::new(EnvConfig::new(scenario).with_bev_size(image))?;
        let wm_params = Params::seeded(rc.seed, &device);
        let wm = WorldModel::new(&wm_params, config.wm.clone())?;
        let wm_vars: Vec<_> = wm_params.vars().into_values().collect();
        let wm_opt = Adam::new(wm_vars.clone(), config.wm.learning_rate)?;
        let agent = Agent::new(
            Params::seeded(rc.seed ^ 0xa6e7, &device),
            config.agent.clone(),
            config.wm.actor_inputs(),
        )?;
        let driver = Driver::new(config.wm.width, &device)?;
        Ok(Self {
            config,
            out: out.to_path_buf(),
            scenario,
            options: ResetOptions {
                vehicle: pool,
                randomise: true,
            },
            env,
            wm_params,
            wm,
            wm_vars,
            wm_opt,
            agent,
            replay: Dataset::with_frames(image),
            latent_cache: LatentCache::default(),
            ego: None,
            pretrained,
            rng: ChaCha8Rng::seed_from_u64(rc.seed ^ 0x7a11),
            wm_rng: ChaCha8Rng::seed_from_u64(rc.seed ^ 0x3a7),
            actor_rng: ChaCha8Rng::seed_from_u64(rc.seed ^ 0xac70),
            noise: [0.0; 2],
            started: Instant::now(),
            seconds_before: 0.0,
            seconds_env: 0.0,
            seconds_wm: 0.0,
            seconds_agent: 0.0,
            returns: Vec::new(),
            updates: 0,
            episode: 0,
            first_step: 0,
            last_checkpoint: 0,
            pretrain_updates: 0,
            demo_labels: Vec::new(),
            log: None,
            obs: Observation {
                bev: Vec::new(),
                ego: [0.0; 6],
            },
            info: None,
            driver,
            episode_return: 0.0,
            state: [0.0; 6],
            demo_episode: false,
            expert: Expert::new(),
            demo_sigma: 0.0,
            device,
        })
    }

    /// Applies a checkpoint read in full by [`latest_checkpoint`], and drops the metric lines
    /// that the killed process wrote after it.
    fn restore(&mut self, r: Restored) -> Result<()> {
        let s = r.state;
        load_into(&self.wm_params, &r.wm)?;
        load_into(&self.agent.params, &r.agent)?;
        let optim = r.optim;
        self.wm_opt.load_state(AdamState::from_tensors(
            &optim,
            "wm",
            self.wm_vars.len(),
            s.wm_adam_step,
        )?)?;
        let [a, c] = self.agent.optimiser_states().map(|st| st.first.len());
        self.agent.load_optimiser_states([
            AdamState::from_tensors(&optim, "actor", a, s.actor_adam_step)?,
            AdamState::from_tensors(&optim, "critic", c, s.critic_adam_step)?,
        ])?;
        self.agent.normaliser = s.normaliser.clone();
        self.agent.updates = s.agent_updates;
        self.replay = r.replay;
        if self.config.wm.privileged_weight > 0.0 && !self.replay.has_privileged() {
            bail!(
                "wm.privileged_weight is {} but the checkpoint's replay in {} holds no privileged \
                 state (it was recorded before the replay logged it): start a new run",
                self.config.wm.privileged_weight,
                self.out.display()
            );
        }
        self.demo_labels = r.demonstration_labels;
        self.pretrain_updates = s.pretrain_updates;
        if let (Some((ego_config, ego_updates, ego_rng, ego_step)), Some(bytes)) =
            (s.egodyn.clone(), r.egodyn)
        {
            let model = EgoDynamics::from_safetensors(ego_config, &bytes, &self.device)?;
            let mut trainer = Trainer::new(model, &self.replay)?;
            let count = trainer.model.vars().len();
            trainer.restore(
                AdamState::from_tensors(&optim, "egodyn", count, ego_step)?,
                ego_rng,
                ego_updates,
            )?;
            self.ego = Some(trainer);
        }
        (self.rng, self.wm_rng, self.actor_rng, self.noise) =
            (s.rng, s.wm_rng, s.actor_rng, s.noise);
        (
            self.seconds_before,
            self.seconds_env,
            self.seconds_wm,
            self.seconds_agent,
        ) = (s.seconds, s.seconds_env, s.seconds_wm, s.seconds_agent);
        (self.returns, self.updates, self.episode, self.first_step) =
            (s.returns, s.updates, s.episode, s.env_steps);
        let (first_step, pretrain_updates) = (self.first_step, self.pretrain_updates);
        let kept: Vec<String> = std::fs::read_to_string(self.out.join("metrics.jsonl"))
            .unwrap_or_default()
            .lines()
            .filter(|l| {
                serde_json::from_str::<serde_json::Value>(l)
                    .ok()
                    .is_some_and(|v| {
                        let steps = v["env_steps"].as_u64().map(|n| n as usize);
                        let pretrain = v["pretrain_updates"].as_u64().unwrap_or(0) as usize;
                        steps.is_some_and(|n| n <= first_step) && pretrain <= pretrain_updates
                    })
            })
            .map(|l| format!("{l}\n"))
            .collect();
        std::fs::write(self.out.join("metrics.jsonl"), kept.concat())?;
        Ok(())
    }

    /// Opens the metrics log (appending after a resume) and resets the first episode.
    fn start(&mut self, resumed: bool) -> Result<()> {
        self.log = Some(
            std::fs::OpenOptions::new()
                .create(true)
                .append(resumed)
                .write(true)
                .truncate(!resumed)
                .open(self.out.join("metrics.jsonl"))?,
        );
        self.last_checkpoint = self.first_step;
        self.reset_episode()?;
        let dc = &self.config.run.demonstrations;
        if dc.relabel && self.demo_labels.len() < self.replay.len() {
            bail!(
                "run.demonstrations.relabel: the replay holds {} steps, only the first {} with the \
                 expert's labels (relabel from the start, or from a checkpoint taken before the \
                 agent drove)",
                self.replay.len(),
                self.demo_labels.len()
            );
        }
        self.start_demonstration(self.first_step);
        Ok(())
    }

    /// Resets the environment for episode `self.episode` and a fresh driver.
    fn reset_episode(&mut self) -> Result<()> {
        let seed = self.config.run.seed + self.episode;
        let (obs, info) = self.env.reset(seed, &self.options)?;
        self.state = info.ego.to_array().map(|x| x as f32);
        self.obs = obs;
        self.info = Some(info);
        self.driver = Driver::new(self.config.wm.width, &self.device)?;
        self.episode_return = 0.0;
        Ok(())
    }

    /// Whether the episode that starts after `steps` env steps is a demonstration, and if so
    /// its noise level (drawn once per episode) and a fresh noise state.
    fn start_demonstration(&mut self, steps: usize) {
        let dc = &self.config.run.demonstrations;
        self.demo_episode = dc.steps > steps;
        self.expert = Expert::new();
        if self.demo_episode {
            self.noise = [0.0; 2];
            self.demo_sigma = dc.noise * self.rng.random::<f64>();
        }
    }

    fn log_line(&mut self, line: serde_json::Value) -> Result<()> {
        writeln!(self.log.as_mut().context("the log is not open")?, "{line}")?;
        Ok(())
    }

    /// One env step at loop step `step`, with MoDem's pretraining first once the
    /// demonstrations are in.
    fn step(&mut self, step: usize) -> Result<()> {
        let dc = &self.config.run.demonstrations;
        if !self.demo_episode && self.pretrain_updates < dc.pretrain_updates {
            self.pretrain(step)?;
        }
        let t_env = Instant::now();
        let action = self.choose_action()?;
        let here = privileged_features(&self.env).context("the episode has not been reset")?;
        let clearance = clearance_feature(&self.env);
        let result = self.env.step([action[0] as f64, action[1] as f64])?;
        let from = Recorded {
            state: self.state,
            action,
            frame: &self.obs.bev,
            privileged: Some(here),
            clearance,
        };
        let info = self
            .info
            .as_ref()
            .context("the episode has not been reset")?;
        self.state = (self.replay).record_transition(from, &result, info, self.scenario.name());
        self.episode_return += result.reward;
        self.driver.previous_action = action;
        if let Some(end) = result.info.end {
            self.end_episode(step, end, result.info.step)?;
        } else {
            self.obs = result.obs;
        }
        self.seconds_env += t_env.elapsed().as_secs_f64();
        Ok(())
    }

    /// MoDem's pretraining: the world model on the demonstrations alone, the actor cloning the
    /// expert on the same batches' features, checkpointed every few hundred updates.
    fn pretrain(&mut self, step: usize) -> Result<()> {
        let (rc, dc) = (&self.config.run, &self.config.run.demonstrations);
        while self.pretrain_updates < dc.pretrain_updates {
            let t_wm = Instant::now();
            let planned = (rc.env_steps - step) / rc.train_every + 1 + dc.pretrain_updates
                - self.pretrain_updates;
            let wm_step = self.world_model_step(planned)?;
            let cloning = self
                .cloning_rows(&wm_step, dc.cloning_weight)?
                .map(|(features, actions)| {
                    self.agent.clone_step(&Demonstrations {
                        features: &features,
                        actions: &actions,
                        weight: dc.cloning_weight,
                    })
                })
                .transpose()?;
            self.seconds_wm += t_wm.elapsed().as_secs_f64();
            self.pretrain_updates += 1;
            if self.pretrain_updates.is_multiple_of(rc.log_every.max(1)) {
                let privileged = self.config.wm.privileged_weight > 0.0;
                let line = serde_json::json!({
                    "env_steps": step, "pretrain_updates": self.pretrain_updates,
                    "wm": wm_metrics(&wm_step.losses, wm_step.grad_norm, privileged)?,
                    "egodyn": wm_step.ego,
                    "behaviour_cloning": cloning,
                });
                self.log_line(line)?;
            }
            if self
                .pretrain_updates
                .is_multiple_of(PRETRAIN_CHECKPOINT_EVERY)
                || self.pretrain_updates == dc.pretrain_updates
            {
                self.checkpoint(step)?;
            }
        }
        Ok(())
    }

    fn world_model_step(&mut self, planned: usize) -> Result<WmStep> {
        world_model_step(
            self.config,
            &self.replay,
            (&mut self.ego, &mut self.pretrained, planned),
            (&self.wm, &self.wm_vars, &mut self.wm_opt),
            (&mut self.rng, &mut self.wm_rng),
            &self.device,
        )
    }

    /// The batch's behaviour-cloning rows (features and the expert's actions), none when the
    /// cloning term has no weight.
    fn cloning_rows(&self, wm_step: &WmStep, weight: f64) -> Result<Option<(Tensor, Tensor)>> {
        if weight <= 0.0 {
            return Ok(None);
        }
        demonstration_rows(
            &self.wm,
            wm_step,
            &self.demo_labels,
            &self.replay,
            &self.device,
        )
    }

    /// Until the first update: demonstrations (the expert plus noise) or random, temporally
    /// smooth actions. Then the agent drives through the world model: ψ_t of x_t, z_t of the
    /// BEV, a_t from [z_t, h_{t−1}], and the token (z_t, a_t, ψ_t) advances h.
    fn choose_action(&mut self) -> Result<[f32; 2]> {
        let dc = &self.config.run.demonstrations;
        if self.demo_episode {
            let a = self.expert.act(&mut self.env);
            let label = [a.acc() as f32, a.steer() as f32];
            demonstration_noise_step(&mut self.noise, self.demo_sigma, &mut self.rng);
            self.demo_labels.push(label);
            return Ok([
                (a.acc() + self.noise[0]).clamp(-1.0, 1.0) as f32,
                (a.steer() + self.noise[1]).clamp(-1.0, 1.0) as f32,
            ]);
        }
        if self.updates == 0 && dc.steps == 0 {
            // Ornstein-Uhlenbeck warm-up actions: correlated over about a second.
            let keep = (-0.1f64 / 1.0).exp();
            let drive = (1.0 - keep * keep).sqrt();
            let noise = &mut self.noise;
            noise[0] = keep * noise[0] + drive * 0.6 * standard_normal(&mut self.rng);
            noise[1] = keep * noise[1] + drive * 0.4 * standard_normal(&mut self.rng);
            return Ok([
                (0.3 + noise[0]).clamp(-1.0, 1.0) as f32,
                noise[1].clamp(-1.0, 1.0) as f32,
            ]);
        }
        if dc.relabel {
            let a = self.expert.advise(&mut self.env);
            self.demo_labels.push([a.acc() as f32, a.steer() as f32]);
        }
        let pilot = Pilot {
            wm: &self.wm,
            actor: Some(self.agent.actor()),
            ego: self.ego.as_ref().map(|t| &t.model),
        };
        Ok(pilot.act(
            &mut self.driver,
            &self.obs.bev,
            self.state,
            true,
            &mut self.wm_rng,
            &mut self.actor_rng,
        )?)
    }

    /// After the episode that ended at loop step `step` after `length` env steps (the replay
    /// closed it): the replay gets the last state's privileged row and trims to capacity, the
    /// log its line, and the next episode starts.
    fn end_episode(&mut self, step: usize, end: EndEvent, length: u32) -> Result<()> {
        let rc = &self.config.run;
        let info = self.info.take().context("the episode has not been reset")?;
        self.replay.record_privileged(
            privileged_features(&self.env).context("the episode has not been reset")?,
        );
        if let Some(clearance) = clearance_feature(&self.env) {
            self.replay.record_clearance(clearance);
        }
        if self.demo_episode || rc.demonstrations.relabel {
            // The terminal step's action is padding, never cloned.
            self.demo_labels.push([0.0; 2]);
        }
        let steps_before = self.replay.len();
        self.replay.trim(rc.replay_capacity);
        let dropped = steps_before - self.replay.len();
        self.latent_cache.drop_front(dropped);
        self.demo_labels
            .drain(..dropped.min(self.demo_labels.len()));
        let line = serde_json::json!({
            "env_steps": step + 1, "episode_return": self.episode_return,
            "episode_length": length, "end": format!("{end:?}").to_lowercase(),
            "success": end == EndEvent::Arrival,
            "vehicle": info.vehicle,
        });
        self.log_line(line)?;
        self.returns.push(self.episode_return);
        self.episode += 1;
        self.reset_episode()?;
        self.start_demonstration(step + 1);
        Ok(())
    }

    /// After loop step `step`: one update every `train_every` steps once the replay is ready,
    /// and a checkpoint every `checkpoint_every` steps and at the end.
    fn train_and_checkpoint(&mut self, step: usize) -> Result<()> {
        let rc = &self.config.run;
        let demonstrations_done =
            !self.demo_episode && self.pretrain_updates >= rc.demonstrations.pretrain_updates;
        let ready = step + 1 >= rc.warmup_steps
            && demonstrations_done
            && (self.replay.episodes.iter()).any(|e| e.len >= self.config.wm.seq_len);
        if ready && (step + 1).is_multiple_of(rc.train_every) {
            self.update(step)?;
        }
        if step + 1 >= self.last_checkpoint + rc.checkpoint_every.max(1) || step + 1 == rc.env_steps
        {
            self.checkpoint(step + 1)?;
            self.last_checkpoint = step + 1;
        }
        Ok(())
    }

    /// One world-model update, then one actor-critic update on imagination from the batch's
    /// windows (topped up from the latent cache), with the decaying cloning term.
    fn update(&mut self, step: usize) -> Result<()> {
        let rc = &self.config.run;
        let t_wm = Instant::now();
        let planned = (rc.env_steps - step) / rc.train_every + 1;
        let wm_step = self.world_model_step(planned)?;
        self.seconds_wm += t_wm.elapsed().as_secs_f64();

        let t_agent = Instant::now();
        let chosen = self.imagination_starts(&wm_step)?;
        let imagination_episodes = {
            let mut eps: Vec<usize> = (chosen.iter())
                .map(|&i| self.replay.episode(i).start)
                .collect();
            eps.sort_unstable();
            eps.dedup();
            eps.len()
        };
        let rollout = self.imagine(&chosen, &wm_step.batch)?;
        let weight = rc.demonstrations.cloning_weight_at(self.updates);
        let cloned = self.cloning_rows(&wm_step, weight)?;
        let demos = cloned.as_ref().map(|(features, actions)| Demonstrations {
            features,
            actions,
            weight,
        });
        let agent_losses = rollout
            .map(|r| self.agent.update_with(&r, demos.as_ref()))
            .transpose()?;
        self.seconds_agent += t_agent.elapsed().as_secs_f64();
        self.updates += 1;
        if self.updates.is_multiple_of(rc.log_every.max(1)) {
            let privileged = self.config.wm.privileged_weight > 0.0;
            let elapsed = self.seconds_before + self.started.elapsed().as_secs_f64();
            let line = serde_json::json!({
                "env_steps": step + 1, "updates": self.updates,
                "wm": wm_metrics(&wm_step.losses, wm_step.grad_norm, privileged)?,
                "egodyn": wm_step.ego,
                "behaviour_cloning_weight": weight,
                "agent": agent_losses,
                "imagination": {"starts": chosen.len(), "episodes": imagination_episodes},
                "env_steps_per_sec": (step + 1) as f64 / elapsed,
                "seconds": {"env": self.seconds_env, "wm": self.seconds_wm, "agent": self.seconds_agent},
            });
            self.log_line(line)?;
        }
        Ok(())
    }

    /// The first replay step of each imagination start's context window. Imagination starts
    /// from every K_ctx window of the batch (its posterior samples, so the encoder does not run
    /// again) whose last context step has a successor in its episode: up to B·(T − K_ctx + 1)
    /// starts, none from a terminal observation or from the padding after one; topped up to
    /// `run.imagination_starts` from the latent cache; each start `imagination_repeats` times.
    fn imagination_starts(&mut self, wm_step: &WmStep) -> Result<Vec<usize>> {
        let rc = &self.config.run;
        let (starts, batch) = (&wm_step.starts, &wm_step.batch);
        let k_ctx = rc.imagination_context;
        let t_len = self.config.wm.seq_len;
        let has_successor = batch.transition_mask.to_vec2::<f32>()?;
        self.latent_cache.store(
            starts,
            &wm_step.losses.latents,
            batch.psi.as_ref(),
            &batch.frame_mask,
        )?;
        let mut chosen: Vec<usize> = (0..=t_len - k_ctx)
            .flat_map(|o| (0..starts.len()).map(move |b| (o, b)))
            .filter(|&(o, b)| has_successor[b][o + k_ctx - 1] > 0.5)
            .map(|(o, b)| starts[b] + o)
            .collect();
        if chosen.len() < rc.imagination_starts {
            let pool = (self.latent_cache).windows(&self.replay, k_ctx, batch.psi.is_some());
            if !pool.is_empty() {
                let extra = rc.imagination_starts - chosen.len();
                chosen.extend((0..extra).map(|_| pool[self.rng.random_range(0..pool.len())]));
            }
        }
        Ok(chosen
            .into_iter()
            .flat_map(|start| std::iter::repeat_n(start, rc.imagination_repeats))
            .collect())
    }

    /// Imagination from the windows starting at `chosen`, with ψ stepped by the identifier's
    /// imagination-time update for the variants that read it; None without a start.
    fn imagine(&mut self, chosen: &[usize], batch: &WmBatch) -> Result<Option<Rollout>> {
        if chosen.is_empty() {
            return Ok(None);
        }
        let rc = &self.config.run;
        let k_ctx = rc.imagination_context;
        let device = &self.device;
        let cache = &self.latent_cache;
        let windows = |what: CacheField| cache.gather(chosen, k_ctx, what, device);
        let latents = windows(CacheField::Latent)?;
        let flat: Vec<f32> = (chosen.iter())
            .flat_map(|&i| self.replay.actions[i..i + k_ctx].iter().flatten().copied())
            .collect();
        let actions = Tensor::from_vec(flat, (chosen.len(), k_ctx, 2), device)?;
        let psi = match batch.psi {
            Some(_) => Some(windows(CacheField::Psi)?),
            None => None,
        };
        let trainer = self
            .ego
            .as_ref()
            .filter(|_| self.config.wm.variant.uses_psi());
        let Some(trainer) = trainer else {
            let warm_up = WarmUp {
                context: ContextInput::Latents(&latents),
                actions: &actions,
                psi: None,
            };
            return Ok(Some(self.agent.imagine(
                &self.wm,
                warm_up,
                rc.imagination_horizon,
                &mut self.wm_rng,
                &mut self.actor_rng,
                |p, _, _| Ok(p.clone()),
            )?));
        };
        let e = &trainer.model;
        let k = e.config.window;
        let (mut ws, mut wa) = (Vec::new(), Vec::new());
        for &first in chosen {
            (self.replay).window_into(first + k_ctx - 1, k, &mut ws, &mut wa);
        }
        let n = chosen.len();
        let mut ctx = e.imagination_start(
            &Tensor::from_vec(ws, (n, k, 6), device)?,
            &Tensor::from_vec(wa, (n, k, 2), device)?,
        )?;
        let warm_up = WarmUp {
            context: ContextInput::Latents(&latents),
            actions: &actions,
            psi: psi.as_ref(),
        };
        Ok(Some(self.agent.imagine(
            &self.wm,
            warm_up,
            rc.imagination_horizon,
            &mut self.wm_rng,
            &mut self.actor_rng,
            |_p, a, alive| {
                ctx = e.imagine_step(&ctx, a, Some(alive))?;
                Ok(ctx.psi.clone())
            },
        )?))
    }

    /// Writes the checkpoint of the loop as it stands after `env_steps` env steps. An episode
    /// in progress is not saved (the replay keeps closed episodes only): the resumed run starts
    /// the next episode, the steps spent stay counted.
    fn checkpoint(&self, env_steps: usize) -> Result<()> {
        let closed = self.replay.episodes.last().map_or(0, |e| e.start + e.len);
        let [actor, critic] = self.agent.optimiser_states();
        let state = LoopState {
            env_steps,
            updates: self.updates,
            pretrain_updates: self.pretrain_updates,
            episode: self.episode + u64::from(self.replay.len() > closed),
            returns: self.returns.clone(),
            noise: self.noise,
            rng: self.rng.clone(),
            wm_rng: self.wm_rng.clone(),
            actor_rng: self.actor_rng.clone(),
            seconds: self.seconds_before + self.started.elapsed().as_secs_f64(),
            seconds_env: self.seconds_env,
            seconds_wm: self.seconds_wm,
            seconds_agent: self.seconds_agent,
            wm_adam_step: self.wm_opt.state().step,
            actor_adam_step: actor.step,
            critic_adam_step: critic.step,
            normaliser: self.agent.normaliser.clone(),
            agent_updates: self.agent.updates,
            egodyn: self.ego.as_ref().map(|t| {
                let (adam, stream) = t.state();
                (t.model.config.clone(), t.updates, stream.clone(), adam.step)
            }),
        };
        let labels = &self.demo_labels[..self.demo_labels.len().min(closed)];
        let modules = Modules {
            wm_params: &self.wm_params,
            wm_opt: &self.wm_opt,
            agent: &self.agent,
            ego: self.ego.as_ref(),
            replay: &self.replay,
            demonstration_labels: labels,
        };
        save_checkpoint(&self.out, &state, modules)
    }

    fn summary(&self) -> TrainSummary {
        let env_steps = self.config.run.env_steps;
        let seconds = self.seconds_before + self.started.elapsed().as_secs_f64();
        let tail = &self.returns[self.returns.len().saturating_sub(10)..];
        TrainSummary {
            env_steps,
            updates: self.updates,
            episodes: self.returns.len(),
            seconds,
            env_steps_per_sec: env_steps as f64 / seconds,
            seconds_env: self.seconds_env,
            seconds_wm: self.seconds_wm,
            seconds_agent: self.seconds_agent,
            mean_return_last_10: tail.iter().sum::<f64>() / tail.len().max(1) as f64,
        }
    }
}
