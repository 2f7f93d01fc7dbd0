//! `dynadreamer eval --run DIR`: the paper's protocol (Section VI-B) on a trained run. The agent
//! drives with its mean action, S1 on vehicles of the 17-variant training pool, S2 on the
//! Fusorosa, S3 on the Microlino, every episode randomised; per condition: success, collision,
//! out-of-lane and timeout rates, cumulative reward; heading error, lateral deviation, jerk and
//! speed; the world model's BEV PSNR / MAE and KL(prior ‖ posterior) on the driven episodes;
//! ego-state MAE at H1/H3/H5 and θ̂ relative error, log-MSE and consistency.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{bail, Context, Result};
use candle_core::Device;
use dynadreamer_core::agent::Agent;
use dynadreamer_core::egodyn::data::Dataset;
use dynadreamer_core::egodyn::EgoDynamics;
use dynadreamer_core::metrics;
use dynadreamer_core::nn::Params;
use dynadreamer_core::sim::env::{DrivingEnv, EnvConfig, ResetOptions, Scenario, VehicleChoice};
use dynadreamer_core::sim::task::EndEvent;
use dynadreamer_core::wm::model::WorldModel;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::train_cmd::TrainConfig;
use dynadreamer_core::agent::pilot::{Driver, Pilot};

#[derive(Clone, Debug, Default, Serialize)]
pub struct StateMae {
    pub h1: f64,
    pub h3: f64,
    pub h5: f64,
}

/// One condition's metrics (the fields of the issue's `eval.json`).
#[derive(Clone, Debug, Default, Serialize)]
pub struct ConditionMetrics {
    pub episodes: usize,
    pub success: f64,
    pub collision: f64,
    pub out_of_lane: f64,
    pub timeout: f64,
    pub reward: f64,
    pub heading_error: f64,
    pub lateral_deviation: f64,
    pub jerk: f64,
    pub speed: f64,
    pub psnr: f64,
    pub bev_mae: f64,
    pub kl: f64,
    pub state_mae: StateMae,
    pub param_rel_err: f64,
    pub param_log_mse: f64,
    pub param_consistency: f64,
}

#[derive(Clone, Debug, Serialize)]
pub struct EvalReport {
    pub variant: String,
    pub scenario: String,
    pub env_steps: usize,
    pub seed: u64,
    pub conditions: BTreeMap<String, ConditionMetrics>,
}

/// A trained run's modules, from `run/checkpoint`.
pub struct TrainedRun {
    pub config: TrainConfig,
    pub env_steps: usize,
    pub wm: WorldModel,
    pub agent: Agent,
    pub ego: Option<EgoDynamics>,
}

pub fn load_run(run: &Path) -> Result<TrainedRun> {
    let config = TrainConfig::from_toml(
        &std::fs::read_to_string(run.join("config.toml"))
            .with_context(|| format!("{} is not a run folder", run.display()))?,
    )?;
    let dir = run.join("checkpoint");
    let state = crate::train_cmd::read_state(&dir)
        .with_context(|| format!("{} has no readable checkpoint", run.display()))?;
    let env_steps = state.env_steps;
    let device = Device::Cpu;
    let load = |name: &str| -> Result<Params> {
        Ok(Params::loaded(
            crate::train_cmd::read_safetensors(&dir.join(name))?,
            &device,
        ))
    };
    let wm = WorldModel::new(&load("wm.safetensors")?, config.wm.clone())?;
    let inputs = config.wm.tokenizer.latent() + config.wm.width;
    let agent = Agent::from_loaded(load("agent.safetensors")?, config.agent.clone(), inputs)?;
    let ego = match state.egodyn {
        Some((ego_config, ..)) => {
            let bytes = std::fs::read(dir.join("egodyn.safetensors"))?;
            Some(EgoDynamics::from_safetensors(ego_config, &bytes, &device)?)
        }
        None => None,
    };
    Ok(TrainedRun {
        config,
        env_steps,
        wm,
        agent,
        ego,
    })
}

fn condition_vehicle(name: &str) -> Result<VehicleChoice> {
    Ok(match name {
        "S1" => VehicleChoice::TrainPool,
        "S2" => VehicleChoice::Named("Fusorosa".into()),
        "S3" => VehicleChoice::Named("Microlino".into()),
        other => bail!("unknown condition `{other}`; choose S1, S2 or S3"),
    })
}

/// Drives `episodes` episodes of one condition and measures them.
fn evaluate_condition(
    run: &TrainedRun,
    condition: &str,
    episodes: usize,
    seed: u64,
) -> Result<ConditionMetrics> {
    let c = &run.config;
    let scenario = Scenario::parse(&c.run.scenario).map_err(anyhow::Error::msg)?;
    let image = c.wm.tokenizer.image;
    let mut env = DrivingEnv::new(EnvConfig::new(scenario).with_bev_size(image))?;
    let options = ResetOptions {
        vehicle: condition_vehicle(condition)?,
        randomise: true,
    };
    let pilot = Pilot {
        wm: &run.wm,
        actor: Some(run.agent.actor()),
        ego: run.ego.as_ref(),
    };
    let mut wm_rng = ChaCha8Rng::seed_from_u64(seed ^ 0xe7a1);
    let mut actor_rng = ChaCha8Rng::seed_from_u64(seed ^ 0xac7);
    let mut data = Dataset::with_frames(image);
    // Figures a condition cannot measure (no episode long enough for the world-model
    // sequences, no ego-dynamics module for `storm`) stay NaN: null in eval.json.
    let nan = f64::NAN;
    let mut m = ConditionMetrics {
        episodes,
        psnr: nan,
        bev_mae: nan,
        kl: nan,
        state_mae: StateMae {
            h1: nan,
            h3: nan,
            h5: nan,
        },
        param_rel_err: nan,
        param_log_mse: nan,
        param_consistency: nan,
        ..Default::default()
    };
    let (mut heading, mut lateral, mut jerk, mut speed) = (vec![], vec![], vec![], vec![]);
    for episode in 0..episodes {
        let (mut obs, info) = env.reset(seed + episode as u64, &options)?;
        let mut driver = Driver::new(c.wm.width, &Device::Cpu)?;
        let mut state = info.ego.to_array().map(|x| x as f32);
        let mut total = 0.0;
        loop {
            let action = pilot.act(
                &mut driver,
                &obs.bev,
                state,
                false,
                &mut wm_rng,
                &mut actor_rng,
            )?;
            let step = env.step([action[0] as f64, action[1] as f64])?;
            data.record_step(state, action, step.reward as f32, &obs.bev);
            total += step.reward;
            heading.push(step.info.heading_error.abs());
            lateral.push(step.info.lateral_deviation.abs());
            jerk.push(step.info.jerk);
            speed.push(step.info.speed);
            obs = step.obs;
            state = step.info.ego.to_array().map(|x| x as f32);
            if let Some(end) = step.info.end {
                data.end_episode(
                    state,
                    &obs.bev,
                    end,
                    &info.theta,
                    &info.vehicle,
                    scenario.name(),
                );
                let share = 1.0 / episodes as f64;
                match end {
                    EndEvent::Arrival => m.success += share,
                    EndEvent::Collision => m.collision += share,
                    EndEvent::OutOfLane => m.out_of_lane += share,
                    EndEvent::Timeout => m.timeout += share,
                }
                m.reward += total * share;
                eprintln!(
                    "eval {condition}: episode {}/{episodes} {} ({:.1} reward)",
                    episode + 1,
                    format!("{end:?}").to_lowercase(),
                    total
                );
                break;
            }
        }
    }
    m.heading_error = metrics::mean(&heading);
    m.lateral_deviation = metrics::mean(&lateral);
    m.jerk = metrics::mean(&jerk);
    m.speed = metrics::mean(&speed);
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5e9);
    let long_enough = data.episodes.iter().any(|e| e.len >= 24);
    if long_enough {
        let wm_ego = run.ego.as_ref();
        let split =
            crate::wm_cmd::split_metrics(&run.wm, &data, wm_ego, episodes.clamp(1, 32), &mut rng)?;
        m.psnr = split.psnr;
        m.bev_mae = split.mae;
        m.kl = split.kl_prior_posterior;
    }
    if let Some(ego) = &run.ego {
        let id = crate::egodyn_cmd::id_metrics(ego, &data)?;
        m.param_rel_err = id.rel_err;
        m.param_log_mse = id.log_mse;
        m.param_consistency = id.consistency;
        let mae = crate::egodyn_cmd::horizon_mae(ego, &data)?;
        m.state_mae = StateMae {
            h1: mae.h1,
            h3: mae.h3,
            h5: mae.h5,
        };
    }
    Ok(m)
}

/// `eval --run DIR`: every condition of `conditions`, `episodes` each; writes `DIR/eval.json`.
pub fn eval_run(
    run_dir: &Path,
    episodes: usize,
    conditions: &[String],
    seed: u64,
) -> Result<EvalReport> {
    let run = load_run(run_dir)?;
    let mut report = EvalReport {
        variant: format!("{:?}", run.config.wm.variant).to_lowercase(),
        scenario: run.config.run.scenario.clone(),
        env_steps: run.env_steps,
        seed,
        conditions: BTreeMap::new(),
    };
    for condition in conditions {
        let m = evaluate_condition(&run, condition, episodes, seed)?;
        report.conditions.insert(condition.clone(), m);
    }
    std::fs::write(
        run_dir.join("eval.json"),
        serde_json::to_string_pretty(&report)?,
    )?;
    Ok(report)
}
