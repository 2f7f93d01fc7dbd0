//! `dynadreamer train`: the online loop of Algorithm `alg:dd-combined` (DESIGN.md §7). The
//! agent drives the simulator through the world model (posterior of each real BEV, one token per
//! step into the KV cache, ψ from the online identifier); finished episodes enter the replay;
//! every `train_every` env steps the ego-dynamics module, the world model (Eq. `eq:dd-loss`, ψ
//! through a stop-gradient) and the actor-critic (on imagination from the batch's first K_ctx
//! steps) are updated. The run folder gets `config.toml` (the resolved config) and
//! `metrics.jsonl`.

use crate::demonstrations::demonstration_noise_step;
use std::io::Write;
use std::path::Path;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use candle_core::{Device, Tensor};
use dynadreamer_core::agent::pilot::{Driver, Pilot};
use dynadreamer_core::agent::{Agent, Demonstrations};
use dynadreamer_core::egodyn::train::{Trainer, UpdateLosses};
use dynadreamer_core::egodyn::{EgoDynConfig, EgoDynamics, Normaliser};
use dynadreamer_core::nn::Params;
use dynadreamer_core::optim::{clip_scale, grad_norm, Adam};
use dynadreamer_core::replay::Dataset;
use dynadreamer_core::sim::env::{DrivingEnv, EnvConfig, ResetOptions, Scenario, VehicleChoice};
use dynadreamer_core::sim::expert::Expert;
use dynadreamer_core::sim::privileged::privileged_features;
use dynadreamer_core::util::standard_normal;
use dynadreamer_core::wm::model::{
    previous_hidden, ContextInput, WarmUp, WmBatch, WmLosses, WorldModel,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::config::TrainConfig;
use crate::run_dir::{load_into, read_safetensors, read_state, write_safetensors, LoopState};
use dynadreamer_core::replay::sampler::SequenceSampler;

/// The checkpoint file of the expert's actions at the demonstration steps.
const DEMONSTRATIONS_FILE: &str = "demonstrations.safetensors";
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

/// The modules a checkpoint saves.
struct Modules<'a> {
    wm_params: &'a Params,
    wm_opt: &'a Adam,
    agent: &'a Agent,
    ego: Option<&'a Trainer>,
    replay: &'a Dataset,
    /// The expert's action at each labelled step: the replay's first steps.
    demonstration_labels: &'a [[f32; 2]],
}

/// Writes `out/checkpoint` atomically: into `checkpoint.tmp`, then renamed over the old one.
fn save_checkpoint(out: &Path, state: &LoopState, m: Modules<'_>) -> Result<()> {
    let tmp = out.join("checkpoint.tmp");
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp)?;
    let mut optim = m.wm_opt.state().to_tensors("wm")?;
    let [actor, critic] = m.agent.optimiser_states();
    optim.extend(actor.to_tensors("actor")?);
    optim.extend(critic.to_tensors("critic")?);
    if let Some(trainer) = m.ego {
        optim.extend(trainer.state().0.to_tensors("egodyn")?);
        std::fs::write(
            tmp.join("egodyn.safetensors"),
            trainer.model.to_safetensors()?,
        )?;
    }
    write_safetensors(&tmp.join("optim.safetensors"), optim)?;
    std::fs::write(
        tmp.join("wm.safetensors"),
        m.wm_params.to_safetensors(Vec::new())?,
    )?;
    std::fs::write(
        tmp.join("agent.safetensors"),
        m.agent.params.to_safetensors(Vec::new())?,
    )?;
    std::fs::write(tmp.join("replay.safetensors"), m.replay.to_safetensors()?)?;
    if !m.demonstration_labels.is_empty() {
        let n = m.demonstration_labels.len();
        let labels = Tensor::from_vec(m.demonstration_labels.concat(), (n, 2), &Device::Cpu)?;
        write_safetensors(
            &tmp.join(DEMONSTRATIONS_FILE),
            vec![("labels".into(), labels)],
        )?;
    }
    // The state goes last: a checkpoint without it is incomplete and never used.
    std::fs::write(tmp.join("state.json"), serde_json::to_vec(state)?)?;
    // The previous checkpoint stays as `checkpoint.prev`, the fallback for a damaged newest.
    let dir = out.join("checkpoint");
    let prev = out.join("checkpoint.prev");
    if dir.exists() {
        let _ = std::fs::remove_dir_all(&prev);
        std::fs::rename(&dir, &prev)?;
    }
    std::fs::rename(&tmp, &dir)?;
    Ok(())
}

/// A checkpoint read and parsed in full before anything is applied.
struct Restored {
    state: LoopState,
    wm: std::collections::HashMap<String, Tensor>,
    agent: std::collections::HashMap<String, Tensor>,
    optim: std::collections::HashMap<String, Tensor>,
    replay: Dataset,
    egodyn: Option<Vec<u8>>,
    demonstration_labels: Vec<[f32; 2]>,
}

fn read_checkpoint(dir: &Path) -> Result<Restored> {
    let state = read_state(dir)?;
    let replay_path = dir.join("replay.safetensors");
    let replay = Dataset::from_safetensors(&std::fs::read(&replay_path)?)
        .with_context(|| format!("{}", replay_path.display()))?;
    let egodyn = match state.egodyn {
        Some(_) => Some(std::fs::read(dir.join("egodyn.safetensors"))?),
        None => None,
    };
    let labels_path = dir.join(DEMONSTRATIONS_FILE);
    let demonstration_labels = if labels_path.exists() {
        let labels = read_safetensors(&labels_path)?;
        let labels = labels
            .get("labels")
            .with_context(|| format!("{} has no `labels`", labels_path.display()))?;
        let rows = labels
            .to_vec2::<f32>()
            .with_context(|| format!("{}: `labels` is not (N, 2)", labels_path.display()))?;
        if rows.len() > replay.len() || rows.iter().any(|r| r.len() != 2) {
            bail!(
                "{}: {} labels of width 2 expected for at most {} replay steps",
                labels_path.display(),
                rows.len(),
                replay.len()
            );
        }
        rows.into_iter().map(|r| [r[0], r[1]]).collect()
    } else {
        Vec::new()
    };
    Ok(Restored {
        demonstration_labels,
        wm: read_safetensors(&dir.join("wm.safetensors"))?,
        agent: read_safetensors(&dir.join("agent.safetensors"))?,
        optim: read_safetensors(&dir.join("optim.safetensors"))?,
        state,
        replay,
        egodyn,
    })
}

/// The newest readable checkpoint of `out`: `checkpoint`, else `checkpoint.prev` (a damaged
/// newest one is reported on stderr and skipped); None when `out` has neither.
fn latest_checkpoint(out: &Path) -> Result<Option<Restored>> {
    let mut failure: Option<anyhow::Error> = None;
    for name in ["checkpoint", "checkpoint.prev"] {
        let dir = out.join(name);
        if !dir.exists() {
            continue;
        }
        match read_checkpoint(&dir) {
            Ok(r) => {
                if let Some(e) = &failure {
                    eprintln!("train: {e:#}; resuming from {} instead", dir.display());
                }
                return Ok(Some(r));
            }
            Err(e) => {
                failure.get_or_insert(e);
            }
        }
    }
    match failure {
        Some(e) => Err(e.context("no readable checkpoint")),
        None => Ok(None),
    }
}

/// Runs `config` and writes the run folder `out`; with `resume`, continues from the folder's
/// last checkpoint (a fresh start when there is none).
pub fn train(
    config: &TrainConfig,
    out: &Path,
    resume: bool,
    mut progress: impl FnMut(usize, usize),
) -> Result<TrainSummary> {
    let rc = &config.run;
    let scenario = Scenario::parse(&rc.scenario).map_err(anyhow::Error::msg)?;
    let Some(pool) = VehicleChoice::pool(&rc.vehicles) else {
        bail!(
            "run.vehicles `{}`: expected train-pool or scaled-pool",
            rc.vehicles
        );
    };
    if rc.imagination_context == 0
        || rc.imagination_context + rc.imagination_horizon > config.wm.seq_len
    {
        bail!(
            "run.imagination_context {} + run.imagination_horizon {} must be at least 1 and at \
             most wm.seq_len {}: an imagination may not run past the sequence length the world \
             model is trained on (a run saved with a shorter wm.seq_len resumes with \
             --set wm.seq_len={})",
            rc.imagination_context,
            rc.imagination_horizon,
            config.wm.seq_len,
            rc.imagination_context + rc.imagination_horizon
        );
    }
    let dc = &rc.demonstrations;
    if dc.steps == 0
        && (dc.pretrain_updates > 0 || dc.cloning_weight > 0.0 || dc.cloning_final_weight > 0.0)
    {
        bail!(
            "run.demonstrations: pretrain_updates {} and cloning_weight {} need demonstrations              (run.demonstrations.steps is 0)",
            dc.pretrain_updates,
            dc.cloning_weight
        );
    }
    if dc.relabel && dc.cloning_weight <= 0.0 {
        bail!("run.demonstrations.relabel needs a cloning_weight above 0 to use its labels");
    }
    let finite = |x: f64| x >= 0.0 && x.is_finite();
    if !(finite(dc.noise) && finite(dc.cloning_weight) && finite(dc.cloning_final_weight)) {
        bail!(
            "run.demonstrations: noise {}, cloning_weight {} and cloning_final_weight {} must be \
             finite and ≥ 0",
            dc.noise,
            dc.cloning_weight,
            dc.cloning_final_weight
        );
    }
    let pw = config.wm.privileged_weight;
    if !(pw >= 0.0 && pw.is_finite()) {
        bail!("wm.privileged_weight {pw} must be finite and ≥ 0");
    }
    if rc.imagination_repeats == 0 {
        bail!("run.imagination_repeats must be at least 1");
    }
    if rc.terminal_windows > config.wm.batch {
        bail!(
            "run.terminal_windows {} exceeds the world model's batch of {} windows (wm.batch)",
            rc.terminal_windows,
            config.wm.batch
        );
    }
    let mut pretrained = match rc.pretrained_egodyn.as_str() {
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
    let device = Device::Cpu;
    let image = config.wm.tokenizer.image;
    let mut env = DrivingEnv::new(EnvConfig::new(scenario).with_bev_size(image))?;
    let options = ResetOptions {
        vehicle: pool,
        randomise: true,
    };
    let wm_params = Params::seeded(rc.seed, &device);
    let wm = WorldModel::new(&wm_params, config.wm.clone())?;
    let wm_vars: Vec<_> = wm_params.vars().into_values().collect();
    let mut wm_opt = Adam::new(wm_vars.clone(), config.wm.learning_rate)?;
    let inputs = config.wm.actor_inputs();
    let mut agent = Agent::new(
        Params::seeded(rc.seed ^ 0xa6e7, &device),
        config.agent.clone(),
        inputs,
    )?;
    let mut replay = Dataset::with_frames(image);
    // Not checkpointed: after a resume it refills from the next world-model batches.
    let mut latent_cache = LatentCache::default();
    let mut ego: Option<Trainer> = None;
    let mut rng = ChaCha8Rng::seed_from_u64(rc.seed ^ 0x7a11);
    let mut wm_rng = ChaCha8Rng::seed_from_u64(rc.seed ^ 0x3a7);
    let mut actor_rng = ChaCha8Rng::seed_from_u64(rc.seed ^ 0xac70);
    // Ornstein-Uhlenbeck warm-up actions: correlated over about a second.
    let keep = (-0.1f64 / 1.0).exp();
    let mut noise = [0.0f64; 2];
    let started = Instant::now();
    let mut seconds_before = 0.0;
    let (mut seconds_env, mut seconds_wm, mut seconds_agent) = (0.0, 0.0, 0.0);
    let mut returns: Vec<f64> = Vec::new();
    let mut updates = 0usize;
    let mut episode = 0u64;
    let mut first_step = 0usize;
    let mut pretrain_updates = 0usize;
    let mut demo_labels: Vec<[f32; 2]> = Vec::new();
    let resumed = checkpoint.is_some();
    if let Some(r) = checkpoint {
        let s = r.state;
        load_into(&wm_params, &r.wm)?;
        load_into(&agent.params, &r.agent)?;
        let optim = r.optim;
        use dynadreamer_core::optim::AdamState;
        wm_opt.load_state(AdamState::from_tensors(
            &optim,
            "wm",
            wm_vars.len(),
            s.wm_adam_step,
        )?)?;
        let [a, c] = agent.optimiser_states().map(|st| st.first.len());
        agent.load_optimiser_states([
            AdamState::from_tensors(&optim, "actor", a, s.actor_adam_step)?,
            AdamState::from_tensors(&optim, "critic", c, s.critic_adam_step)?,
        ])?;
        agent.normaliser = s.normaliser.clone();
        agent.updates = s.agent_updates;
        replay = r.replay;
        if config.wm.privileged_weight > 0.0 && !replay.has_privileged() {
            bail!(
                "wm.privileged_weight is {} but the checkpoint's replay in {} holds no privileged \
                 state (it was recorded before the replay logged it): start a new run",
                config.wm.privileged_weight,
                out.display()
            );
        }
        demo_labels = r.demonstration_labels;
        pretrain_updates = s.pretrain_updates;
        if let (Some((ego_config, ego_updates, ego_rng, ego_step)), Some(bytes)) =
            (s.egodyn.clone(), r.egodyn)
        {
            let model = EgoDynamics::from_safetensors(ego_config, &bytes, &device)?;
            let mut trainer = Trainer::new(model, &replay)?;
            let count = trainer.model.vars().len();
            trainer.restore(
                AdamState::from_tensors(&optim, "egodyn", count, ego_step)?,
                ego_rng,
                ego_updates,
            )?;
            ego = Some(trainer);
        }
        (rng, wm_rng, actor_rng, noise) = (s.rng, s.wm_rng, s.actor_rng, s.noise);
        (seconds_before, seconds_env, seconds_wm, seconds_agent) =
            (s.seconds, s.seconds_env, s.seconds_wm, s.seconds_agent);
        (returns, updates, episode, first_step) = (s.returns, s.updates, s.episode, s.env_steps);
        // Metric lines written after this checkpoint by the killed process are dropped.
        let kept: Vec<String> = std::fs::read_to_string(out.join("metrics.jsonl"))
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
        std::fs::write(out.join("metrics.jsonl"), kept.concat())?;
    }
    let mut log = std::fs::OpenOptions::new()
        .create(true)
        .append(resumed)
        .write(true)
        .truncate(!resumed)
        .open(out.join("metrics.jsonl"))?;
    let mut last_checkpoint = first_step;
    // Writes the checkpoint of the loop as it stands after `$env_steps` env steps. An episode
    // in progress is not saved (the replay keeps closed episodes only): the resumed run starts
    // the next episode, the steps spent stay counted.
    macro_rules! checkpoint {
        ($env_steps:expr) => {{
            let closed = replay.episodes.last().map_or(0, |e| e.start + e.len);
            let state = LoopState {
                env_steps: $env_steps,
                updates,
                pretrain_updates,
                episode: episode + u64::from(replay.len() > closed),
                returns: returns.clone(),
                noise,
                rng: rng.clone(),
                wm_rng: wm_rng.clone(),
                actor_rng: actor_rng.clone(),
                seconds: seconds_before + started.elapsed().as_secs_f64(),
                seconds_env,
                seconds_wm,
                seconds_agent,
                wm_adam_step: wm_opt.state().step,
                actor_adam_step: agent.optimiser_states()[0].step,
                critic_adam_step: agent.optimiser_states()[1].step,
                normaliser: agent.normaliser.clone(),
                agent_updates: agent.updates,
                egodyn: ego.as_ref().map(|t| {
                    let (adam, stream) = t.state();
                    (t.model.config.clone(), t.updates, stream.clone(), adam.step)
                }),
            };
            let modules = Modules {
                wm_params: &wm_params,
                wm_opt: &wm_opt,
                agent: &agent,
                ego: ego.as_ref(),
                replay: &replay,
                demonstration_labels: &demo_labels[..demo_labels.len().min(closed)],
            };
            save_checkpoint(out, &state, modules)?;
        }};
    }
    let (mut obs, mut info) = env.reset(rc.seed + episode, &options)?;
    let mut driver = Driver::new(config.wm.width, &device)?;
    let mut episode_return = 0.0f64;
    let mut state = info.ego.to_array().map(|x| x as f32);
    if dc.relabel && demo_labels.len() < replay.len() {
        bail!(
            "run.demonstrations.relabel: the replay holds {} steps, only the first {} with the \
             expert's labels (relabel from the start, or from a checkpoint taken before the \
             agent drove)",
            replay.len(),
            demo_labels.len()
        );
    }
    let mut demo_episode = dc.steps > first_step;
    let mut expert = Expert::new();
    let mut demo_sigma = 0.0;
    if demo_episode {
        noise = [0.0; 2];
        demo_sigma = dc.noise * rng.random::<f64>();
    }
    for step in first_step..rc.env_steps {
        if !demo_episode && pretrain_updates < dc.pretrain_updates {
            // MoDem's pretraining: the world model on the demonstrations alone, the actor
            // cloning the expert on the same batches' features.
            while pretrain_updates < dc.pretrain_updates {
                let t_wm = Instant::now();
                let planned = (rc.env_steps - step) / rc.train_every + 1 + dc.pretrain_updates
                    - pretrain_updates;
                let wm_step = world_model_step(
                    config,
                    &replay,
                    (&mut ego, &mut pretrained, planned),
                    (&wm, &wm_vars, &mut wm_opt),
                    (&mut rng, &mut wm_rng),
                    &device,
                )?;
                let cloning = if dc.cloning_weight > 0.0 {
                    demonstration_rows(&wm, &wm_step, &demo_labels, &replay, &device)?
                } else {
                    None
                };
                let cloning = cloning
                    .map(|(features, actions)| {
                        agent.clone_step(&Demonstrations {
                            features: &features,
                            actions: &actions,
                            weight: dc.cloning_weight,
                        })
                    })
                    .transpose()?;
                seconds_wm += t_wm.elapsed().as_secs_f64();
                pretrain_updates += 1;
                let l = &wm_step.losses;
                if pretrain_updates.is_multiple_of(rc.log_every.max(1)) {
                    writeln!(
                        log,
                        "{}",
                        serde_json::json!({
                            "env_steps": step, "pretrain_updates": pretrain_updates,
                            "wm": wm_metrics(l, wm_step.grad_norm, config.wm.privileged_weight > 0.0)?,
                            "egodyn": wm_step.ego,
                            "behaviour_cloning": cloning,
                        })
                    )?;
                }
                if pretrain_updates.is_multiple_of(PRETRAIN_CHECKPOINT_EVERY)
                    || pretrain_updates == dc.pretrain_updates
                {
                    checkpoint!(step);
                }
            }
        }
        let t_env = Instant::now();
        // Until the first update: demonstrations (the expert plus noise) or random, temporally
        // smooth actions. Then the agent drives through the world model: ψ_t of x_t, z_t of
        // the BEV, a_t from [z_t, h_{t−1}], and the token (z_t, a_t, ψ_t) advances h.
        let action: [f32; 2] = if demo_episode {
            let a = expert.act(&mut env);
            let label = [a.acc() as f32, a.steer() as f32];
            demonstration_noise_step(&mut noise, demo_sigma, &mut rng);
            demo_labels.push(label);
            [
                (a.acc() + noise[0]).clamp(-1.0, 1.0) as f32,
                (a.steer() + noise[1]).clamp(-1.0, 1.0) as f32,
            ]
        } else if updates == 0 && dc.steps == 0 {
            let drive = (1.0 - keep * keep).sqrt();
            noise[0] = keep * noise[0] + drive * 0.6 * standard_normal(&mut rng);
            noise[1] = keep * noise[1] + drive * 0.4 * standard_normal(&mut rng);
            [
                (0.3 + noise[0]).clamp(-1.0, 1.0) as f32,
                noise[1].clamp(-1.0, 1.0) as f32,
            ]
        } else {
            if dc.relabel {
                let a = expert.advise(&mut env);
                demo_labels.push([a.acc() as f32, a.steer() as f32]);
            }
            let model = ego.as_ref().map(|t| &t.model);
            let pilot = Pilot {
                wm: &wm,
                actor: Some(agent.actor()),
                ego: model,
            };
            pilot.act(
                &mut driver,
                &obs.bev,
                state,
                true,
                &mut wm_rng,
                &mut actor_rng,
            )?
        };
        let here = privileged_features(&env).context("the episode has not been reset")?;
        let result = env.step([action[0] as f64, action[1] as f64])?;
        replay.record_step(state, action, result.reward as f32, &obs.bev);
        replay.record_privileged(here);
        episode_return += result.reward;
        driver.previous_action = action;
        obs = result.obs;
        state = result.info.ego.to_array().map(|x| x as f32);
        if let Some(end) = result.info.end {
            replay.end_episode(
                state,
                &obs.bev,
                end,
                &info.theta,
                &info.vehicle,
                scenario.name(),
            );
            replay.record_privileged(
                privileged_features(&env).context("the episode has not been reset")?,
            );
            if demo_episode || dc.relabel {
                // The terminal step's action is padding, never cloned.
                demo_labels.push([0.0; 2]);
            }
            let steps_before = replay.len();
            replay.trim(rc.replay_capacity);
            let dropped = steps_before - replay.len();
            latent_cache.drop_front(dropped);
            demo_labels.drain(..dropped.min(demo_labels.len()));
            writeln!(
                log,
                "{}",
                serde_json::json!({
                    "env_steps": step + 1, "episode_return": episode_return,
                    "episode_length": result.info.step, "end": format!("{end:?}").to_lowercase(),
                    "success": end == dynadreamer_core::sim::task::EndEvent::Arrival,
                    "vehicle": info.vehicle,
                })
            )?;
            returns.push(episode_return);
            episode += 1;
            (obs, info) = env.reset(rc.seed + episode, &options)?;
            state = info.ego.to_array().map(|x| x as f32);
            driver = Driver::new(config.wm.width, &device)?;
            episode_return = 0.0;
            demo_episode = dc.steps > step + 1;
            expert = Expert::new();
            if demo_episode {
                noise = [0.0; 2];
                demo_sigma = dc.noise * rng.random::<f64>();
            }
        }
        seconds_env += t_env.elapsed().as_secs_f64();
        progress(step + 1, rc.env_steps);

        let demonstrations_done = !demo_episode && pretrain_updates >= dc.pretrain_updates;
        let ready = step + 1 >= rc.warmup_steps
            && demonstrations_done
            && replay.episodes.iter().any(|e| e.len >= config.wm.seq_len);
        if ready && (step + 1).is_multiple_of(rc.train_every) {
            let t_wm = Instant::now();
            let planned = (rc.env_steps - step) / rc.train_every + 1;
            let wm_step = world_model_step(
                config,
                &replay,
                (&mut ego, &mut pretrained, planned),
                (&wm, &wm_vars, &mut wm_opt),
                (&mut rng, &mut wm_rng),
                &device,
            )?;
            let WmStep {
                ref starts,
                ref batch,
                losses: ref l,
                grad_norm: wm_norm,
                ego: ego_losses,
            } = wm_step;
            seconds_wm += t_wm.elapsed().as_secs_f64();

            let t_agent = Instant::now();
            // Imagination starts from every K_ctx window of the batch (its posterior samples,
            // so the encoder does not run again) whose last context step has a successor in
            // its episode: up to B·(T − K_ctx + 1) starts, none from a terminal observation or
            // from the padding after one; each start `imagination_repeats` times.
            let k_ctx = rc.imagination_context;
            let t_len = config.wm.seq_len;
            let has_successor = batch.transition_mask.to_vec2::<f32>()?;
            latent_cache.store(starts, &l.latents, batch.psi.as_ref(), &batch.frame_mask)?;
            // The first replay step of each start's context window, the batch's first.
            let mut chosen: Vec<usize> = (0..=t_len - k_ctx)
                .flat_map(|o| (0..starts.len()).map(move |b| (o, b)))
                .filter(|&(o, b)| has_successor[b][o + k_ctx - 1] > 0.5)
                .map(|(o, b)| starts[b] + o)
                .collect();
            if chosen.len() < rc.imagination_starts {
                let pool = latent_cache.windows(&replay, k_ctx, batch.psi.is_some());
                if !pool.is_empty() {
                    use rand::Rng;
                    let extra = rc.imagination_starts - chosen.len();
                    chosen.extend((0..extra).map(|_| pool[rng.random_range(0..pool.len())]));
                }
            }
            let chosen: Vec<usize> = chosen
                .into_iter()
                .flat_map(|start| std::iter::repeat_n(start, rc.imagination_repeats))
                .collect();
            let imagination_starts = chosen.len();
            let imagination_episodes = {
                let mut eps: Vec<usize> = chosen.iter().map(|&i| replay.episode(i).start).collect();
                eps.sort_unstable();
                eps.dedup();
                eps.len()
            };
            let windows = |what: CacheField| latent_cache.gather(&chosen, k_ctx, what, &device);
            let actions_of = || -> Result<Tensor> {
                let flat: Vec<f32> = chosen
                    .iter()
                    .flat_map(|&i| replay.actions[i..i + k_ctx].iter().flatten().copied())
                    .collect();
                Ok(Tensor::from_vec(flat, (chosen.len(), k_ctx, 2), &device)?)
            };
            let rollout = if chosen.is_empty() {
                None
            } else {
                let latents = windows(CacheField::Latent)?;
                let actions = actions_of()?;
                let psi = match batch.psi {
                    Some(_) => Some(windows(CacheField::Psi)?),
                    None => None,
                };
                Some(match (&ego, config.wm.variant.uses_psi()) {
                    (Some(trainer), true) => {
                        let e = &trainer.model;
                        let k = e.config.window;
                        let (mut ws, mut wa) = (Vec::new(), Vec::new());
                        for &first in &chosen {
                            replay.window_into(first + k_ctx - 1, k, &mut ws, &mut wa);
                        }
                        let n = chosen.len();
                        let mut ctx = e.imagination_start(
                            &Tensor::from_vec(ws, (n, k, 6), &device)?,
                            &Tensor::from_vec(wa, (n, k, 2), &device)?,
                        )?;
                        agent.imagine(
                            &wm,
                            WarmUp {
                                context: ContextInput::Latents(&latents),
                                actions: &actions,
                                psi: psi.as_ref(),
                            },
                            rc.imagination_horizon,
                            &mut wm_rng,
                            &mut actor_rng,
                            |_p, a, alive| {
                                ctx = e.imagine_step(&ctx, a, Some(alive))?;
                                Ok(ctx.psi.clone())
                            },
                        )?
                    }
                    _ => agent.imagine(
                        &wm,
                        WarmUp {
                            context: ContextInput::Latents(&latents),
                            actions: &actions,
                            psi: None,
                        },
                        rc.imagination_horizon,
                        &mut wm_rng,
                        &mut actor_rng,
                        |p, _, _| Ok(p.clone()),
                    )?,
                })
            };
            let weight = dc.cloning_weight_at(updates);
            let cloned = if weight > 0.0 {
                demonstration_rows(&wm, &wm_step, &demo_labels, &replay, &device)?
            } else {
                None
            };
            let demos = cloned.as_ref().map(|(features, actions)| Demonstrations {
                features,
                actions,
                weight,
            });
            let agent_losses = rollout
                .map(|r| agent.update_with(&r, demos.as_ref()))
                .transpose()?;
            seconds_agent += t_agent.elapsed().as_secs_f64();
            updates += 1;
            if updates.is_multiple_of(rc.log_every.max(1)) {
                writeln!(
                    log,
                    "{}",
                    serde_json::json!({
                        "env_steps": step + 1, "updates": updates,
                        "wm": wm_metrics(l, wm_norm, config.wm.privileged_weight > 0.0)?,
                        "egodyn": ego_losses,
                        "behaviour_cloning_weight": weight,
                        "agent": agent_losses,
                        "imagination": {"starts": imagination_starts, "episodes": imagination_episodes},
                        "env_steps_per_sec": (step + 1) as f64 / (seconds_before + started.elapsed().as_secs_f64()),
                        "seconds": {"env": seconds_env, "wm": seconds_wm, "agent": seconds_agent},
                    })
                )?;
            }
        }
        if step + 1 >= last_checkpoint + rc.checkpoint_every.max(1) || step + 1 == rc.env_steps {
            checkpoint!(step + 1);
            last_checkpoint = step + 1;
        }
    }
    let seconds = seconds_before + started.elapsed().as_secs_f64();
    let tail = &returns[returns.len().saturating_sub(10)..];
    Ok(TrainSummary {
        env_steps: rc.env_steps,
        updates,
        episodes: returns.len(),
        seconds,
        env_steps_per_sec: rc.env_steps as f64 / seconds,
        seconds_env,
        seconds_wm,
        seconds_agent,
        mean_return_last_10: tail.iter().sum::<f64>() / tail.len().max(1) as f64,
    })
}

/// A world-model update's losses as a metrics line reports them.
/// The world-model losses of a log line; `privileged` only for a model with that head.
fn wm_metrics(l: &WmLosses, grad_norm: f64, privileged: bool) -> Result<serde_json::Value> {
    let scalar = |t: &Tensor| t.to_scalar::<f32>();
    let mut line = serde_json::json!({
        "total": scalar(&l.total)?, "reconstruction": scalar(&l.reconstruction)?,
        "reward": scalar(&l.reward)?, "continuation": scalar(&l.continuation)?,
        "dynamics": scalar(&l.dynamics)?, "representation": scalar(&l.representation)?,
        "kl": scalar(&l.kl)?, "grad_norm": grad_norm,
    });
    if privileged {
        line["privileged"] = scalar(&l.privileged)?.into();
    }
    Ok(line)
}

/// One world-model update (and, for an identifier trained online, one ego-dynamics update).
struct WmStep {
    /// The replay step each of the batch's sequences starts at.
    starts: Vec<usize>,
    batch: WmBatch,
    losses: WmLosses,
    grad_norm: f64,
    ego: Option<UpdateLosses>,
}

/// Draws a batch and takes one world-model step. The ego-dynamics module is made on first use:
/// the pretrained one, or one trained from scratch on the replay over `planned` updates.
fn world_model_step(
    config: &TrainConfig,
    replay: &Dataset,
    (ego, pretrained, planned): (&mut Option<Trainer>, &mut Option<EgoDynamics>, usize),
    (wm, wm_vars, wm_opt): (&WorldModel, &[candle_core::Var], &mut Adam),
    (rng, wm_rng): (&mut ChaCha8Rng, &mut ChaCha8Rng),
    device: &Device,
) -> Result<WmStep> {
    if ego.is_none() && config.wm.variant.uses_psi() {
        let model = match pretrained.take() {
            Some(model) => model,
            None => {
                let norm = Normaliser::from_fleet(replay.state_scale());
                // Trained online, the identifier never finishes, so there is no
                // imagination-encoder phase after it: one encoder reads both, and L_cons, if
                // weighed for that phase, waits with it.
                let phase = config.egodyn.imagination_updates > 0;
                let egodyn_config = EgoDynConfig {
                    updates: planned,
                    seed: config.run.seed,
                    imagination_updates: 0,
                    alpha_consistency: if phase {
                        0.0
                    } else {
                        config.egodyn.alpha_consistency
                    },
                    ..config.egodyn.clone()
                };
                EgoDynamics::new(egodyn_config, norm, device)?
            }
        };
        *ego = Some(Trainer::new(model, replay)?);
    }
    let ego_losses = match ego.as_mut() {
        Some(trainer) if config.run.pretrained_egodyn.is_empty() => Some(trainer.update(replay)?),
        _ => None,
    };
    let model = ego.as_ref().map(|t| &t.model);
    let sampler = SequenceSampler::new(
        replay,
        &config.wm,
        model.filter(|_| config.wm.variant.uses_psi()),
    )?;
    let terminal = sampler.terminal_starts(config.run.terminal_windows, rng);
    let mut starts = sampler.training_starts(config.wm.batch - terminal.len(), rng);
    starts.extend(terminal);
    let batch = sampler.batch(&starts, &config.wm, device)?;
    let losses = wm.losses(&batch, wm_rng)?;
    let grads = losses.total.backward()?;
    let norm = grad_norm(wm_vars, &grads)?;
    wm_opt.step_scaled(
        &grads,
        clip_scale(norm, dynadreamer_core::wm::model::GRAD_CLIP),
    )?;
    Ok(WmStep {
        starts,
        batch,
        losses,
        grad_norm: norm,
        ego: ego_losses,
    })
}

/// The actor's features (`WorldModel::actor_features` of z_t, h_{t−1}; N, F) and the expert's
/// actions (N, 2) at the batch's demonstration steps (replay steps below `labels.len()`) that
/// have a successor; a sequence's first step counts only where it starts its episode (there
/// h_{−1} = 0 is right). None when the batch holds no such step.
fn demonstration_rows(
    wm: &WorldModel,
    step: &WmStep,
    labels: &[[f32; 2]],
    replay: &Dataset,
    device: &Device,
) -> Result<Option<(Tensor, Tensor)>> {
    let f32 = candle_core::DType::F32;
    let z = step.losses.latents.to_dtype(f32)?;
    let h = step.losses.hidden.to_dtype(f32)?;
    let (b, t, _) = z.dims3()?;
    let has_successor = step.batch.transition_mask.to_vec2::<f32>()?;
    let mut rows = Vec::new();
    let mut actions = Vec::new();
    for (row, &first) in step.starts.iter().enumerate() {
        let opens_episode = replay.episode(first).start == first;
        for (i, successor) in has_successor[row].iter().enumerate() {
            let index = first + i;
            if index < labels.len() && *successor > 0.5 && (i > 0 || opens_episode) {
                rows.push((row * t + i) as u32);
                actions.extend_from_slice(&labels[index]);
            }
        }
    }
    if rows.is_empty() {
        return Ok(None);
    }
    let features = wm.actor_features(&z, &previous_hidden(&h)?)?;
    let features = features.reshape((b * t, features.dim(2)?))?;
    let n = rows.len();
    let index = Tensor::from_vec(rows, n, device)?;
    Ok(Some((
        features.index_select(&index, 0)?,
        Tensor::from_vec(actions, (n, 2), device)?,
    )))
}

/// Which per-step quantity [`LatentCache::gather`] stacks.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum CacheField {
    /// The posterior sample z.
    Latent,
    /// ψ as the world model read it.
    Psi,
}

/// The posterior sample z (and ψ) of every replay step as the latest world-model batch that
/// held the step saw it, indexed by replay step: imagination starts beyond the batch's own
/// windows without a second pass through the encoder. A step's entry is as old as the last
/// batch that held it (DreamerV3 keeps replay latents the same way).
#[derive(Default)]
struct LatentCache {
    z: Vec<Option<Box<[f32]>>>,
    psi: Vec<Option<Box<[f32]>>>,
}

impl LatentCache {
    /// Keeps z (and ψ) of each real (unpadded) step of a batch: `latents` (B, T, |z|),
    /// `psi` (B, T, |ψ|), `frame_mask` (B, T), sequence b starting at replay step `starts[b]`.
    fn store(
        &mut self,
        starts: &[usize],
        latents: &Tensor,
        psi: Option<&Tensor>,
        frame_mask: &Tensor,
    ) -> Result<()> {
        let (b, t, _) = latents.dims3()?;
        let z = latents
            .to_dtype(candle_core::DType::F32)?
            .to_vec3::<f32>()?;
        let psi = psi.map(|p| p.to_vec3::<f32>()).transpose()?;
        let mask = frame_mask.to_vec2::<f32>()?;
        for row in 0..b {
            for step in 0..t {
                if mask[row][step] < 0.5 {
                    continue;
                }
                let i = starts[row] + step;
                if self.z.len() <= i {
                    self.z.resize(i + 1, None);
                    self.psi.resize(i + 1, None);
                }
                self.z[i] = Some(z[row][step].clone().into_boxed_slice());
                if let Some(p) = &psi {
                    self.psi[i] = Some(p[row][step].clone().into_boxed_slice());
                }
            }
        }
        Ok(())
    }

    /// The replay dropped its first `steps` steps.
    fn drop_front(&mut self, steps: usize) {
        let steps = steps.min(self.z.len());
        self.z.drain(..steps);
        self.psi.drain(..steps);
    }

    /// First steps of every `k_ctx`-step window inside one closed episode whose steps are all
    /// cached (with ψ when `with_psi`) and whose last step has a successor.
    fn windows(&self, replay: &Dataset, k_ctx: usize, with_psi: bool) -> Vec<usize> {
        let cached = |i: usize| {
            self.z.get(i).is_some_and(Option::is_some)
                && (!with_psi || self.psi.get(i).is_some_and(Option::is_some))
        };
        let mut out = Vec::new();
        for e in &replay.episodes {
            // Windows end at e.start + e.len − 2 at the latest: that step has a successor.
            let mut run = 0;
            for i in e.start..(e.start + e.len).saturating_sub(1) {
                run = if cached(i) { run + 1 } else { 0 };
                if run >= k_ctx {
                    out.push(i + 1 - k_ctx);
                }
            }
        }
        out
    }

    /// (N, k_ctx, ·) of the windows starting at `firsts`; every step must be cached.
    fn gather(
        &self,
        firsts: &[usize],
        k_ctx: usize,
        field: CacheField,
        device: &Device,
    ) -> Result<Tensor> {
        let source = match field {
            CacheField::Latent => &self.z,
            CacheField::Psi => &self.psi,
        };
        let mut flat = Vec::new();
        let mut width = 0;
        for &first in firsts {
            for i in first..first + k_ctx {
                let Some(Some(v)) = source.get(i) else {
                    bail!("latent cache: replay step {i} of an imagination start is not cached");
                };
                width = v.len();
                flat.extend_from_slice(v);
            }
        }
        Ok(Tensor::from_vec(
            flat,
            (firsts.len(), k_ctx, width),
            device,
        )?)
    }
}
