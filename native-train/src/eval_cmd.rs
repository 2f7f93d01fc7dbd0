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
use serde::{Deserialize, Serialize};

use crate::train_cmd::TrainConfig;
use dynadreamer_core::agent::pilot::{Driver, Pilot};

/// Unmeasurable figures are NaN in memory and null in eval.json (JSON has no NaN).
fn nullable<'de, D: serde::Deserializer<'de>>(d: D) -> std::result::Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

/// A figure an older eval.json does not hold reads as unmeasured.
fn unmeasured() -> f64 {
    f64::NAN
}

#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct StateMae {
    #[serde(deserialize_with = "nullable")]
    pub h1: f64,
    #[serde(deserialize_with = "nullable")]
    pub h3: f64,
    #[serde(deserialize_with = "nullable")]
    pub h5: f64,
}

/// One condition's metrics (the fields of the issue's `eval.json`, then the breakdowns of the
/// paper's Table tab:param_detail and Fig. fig:lowdim_comp).
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct ConditionMetrics {
    pub episodes: usize,
    #[serde(deserialize_with = "nullable")]
    pub success: f64,
    #[serde(deserialize_with = "nullable")]
    pub collision: f64,
    #[serde(deserialize_with = "nullable")]
    pub out_of_lane: f64,
    #[serde(deserialize_with = "nullable")]
    pub timeout: f64,
    #[serde(deserialize_with = "nullable")]
    pub reward: f64,
    #[serde(deserialize_with = "nullable")]
    pub heading_error: f64,
    #[serde(deserialize_with = "nullable")]
    pub lateral_deviation: f64,
    #[serde(deserialize_with = "nullable")]
    pub jerk: f64,
    #[serde(deserialize_with = "nullable")]
    pub speed: f64,
    #[serde(deserialize_with = "nullable")]
    pub psnr: f64,
    #[serde(deserialize_with = "nullable")]
    pub bev_mae: f64,
    #[serde(deserialize_with = "nullable")]
    pub kl: f64,
    /// The world model's continuation head ĉ_t = P(x_{t+1} is not terminal) on the driven
    /// episodes: mean over the transitions into a terminal state (collision, out of lane,
    /// arrival; ideal 0) and over every other transition (ideal 1). Imagined returns see an
    /// episode end only through ĉ.
    #[serde(default = "unmeasured", deserialize_with = "nullable")]
    pub continue_at_end: f64,
    #[serde(default = "unmeasured", deserialize_with = "nullable")]
    pub continue_elsewhere: f64,
    /// Mean |r̂_t − r_t| of the reward head on the driven episodes.
    #[serde(default = "unmeasured", deserialize_with = "nullable")]
    pub reward_error: f64,
    pub state_mae: StateMae,
    #[serde(deserialize_with = "nullable")]
    pub param_rel_err: f64,
    #[serde(deserialize_with = "nullable")]
    pub param_log_mse: f64,
    #[serde(deserialize_with = "nullable")]
    pub param_consistency: f64,
    /// Per parameter: relative error, and [mean, std] over episodes of θ* and of θ̂.
    #[serde(default)]
    pub param_rel_err_per_param: BTreeMap<String, f64>,
    #[serde(default)]
    pub param_truth: BTreeMap<String, [f64; 2]>,
    #[serde(default)]
    pub param_predicted: BTreeMap<String, [f64; 2]>,
    /// Ego-state MAE at H5 per component, in SI units.
    #[serde(default)]
    pub state_mae_h5_per_component: BTreeMap<String, f64>,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct EvalReport {
    pub variant: String,
    pub scenario: String,
    pub env_steps: usize,
    pub seed: u64,
    pub conditions: BTreeMap<String, ConditionMetrics>,
}

/// One evaluation episode step by step (the first episode of each condition), for the report's
/// θ̂ traces and tracking figures (`eval_traces.json`).
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct EpisodeTrace {
    pub vehicle: String,
    pub end: String,
    /// θ̂_t (empty where no ego-dynamics module identifies) and θ*.
    pub theta_hat: Vec<[f32; 7]>,
    pub theta_true: [f32; 7],
    /// Signed lateral deviation (m) and heading error (rad) after each step.
    pub lateral_deviation: Vec<f64>,
    pub heading_error: Vec<f64>,
    /// a_t = [acc, steer].
    pub actions: Vec<[f32; 2]>,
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
    let inputs = config.wm.actor_inputs();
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
) -> Result<(ConditionMetrics, EpisodeTrace)> {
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
        continue_at_end: nan,
        continue_elsewhere: nan,
        reward_error: nan,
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
    let (mut continue_at_end, mut continue_elsewhere, mut reward_error) = (vec![], vec![], vec![]);
    let mut trace = EpisodeTrace::default();
    for episode in 0..episodes {
        let (mut obs, info) = env.reset(seed + episode as u64, &options)?;
        let mut driver = Driver::new(c.wm.width, &Device::Cpu)?;
        let mut state = info.ego.to_array().map(|x| x as f32);
        let mut total = 0.0;
        if episode == 0 {
            trace.vehicle = info.vehicle.clone();
            trace.theta_true = dynadreamer_core::egodyn::theta_f32(&info.theta);
        }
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
            let (predicted_reward, predicted_continue) =
                run.wm.reward_and_continue(driver.hidden())?;
            reward_error.push(
                (predicted_reward.flatten_all()?.to_vec1::<f32>()?[0] as f64 - step.reward).abs(),
            );
            let predicted_continue = predicted_continue.flatten_all()?.to_vec1::<f32>()?[0] as f64;
            if step.info.end.is_some_and(|e| e.terminated()) {
                continue_at_end.push(predicted_continue);
            } else {
                continue_elsewhere.push(predicted_continue);
            }
            if episode == 0 {
                trace.theta_hat.extend(driver.theta_hat);
                trace.lateral_deviation.push(step.info.lateral_deviation);
                trace.heading_error.push(step.info.heading_error);
                trace.actions.push(action);
                if let Some(end) = step.info.end {
                    trace.end = format!("{end:?}").to_lowercase();
                }
            }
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
    let mean_or_unmeasured = |xs: &[f64]| {
        if xs.is_empty() {
            nan
        } else {
            metrics::mean(xs)
        }
    };
    m.continue_at_end = mean_or_unmeasured(&continue_at_end);
    m.continue_elsewhere = mean_or_unmeasured(&continue_elsewhere);
    m.reward_error = mean_or_unmeasured(&reward_error);
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5e9);
    let long_enough = data
        .episodes
        .iter()
        .any(|e| e.len >= crate::wm_cmd::EVAL_STEPS);
    if long_enough && crate::wm_cmd::evaluable(&run.wm.config) {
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
        m.param_rel_err_per_param = id.rel_err_per_param;
        m.param_truth = id.truth;
        m.param_predicted = id.predicted;
        let mae = crate::egodyn_cmd::horizon_mae(
            ego,
            &data,
            dynadreamer_core::egodyn::RolloutContext::Refreshed,
        )?;
        m.state_mae = StateMae {
            h1: mae.h1,
            h3: mae.h3,
            h5: mae.h5,
        };
        m.state_mae_h5_per_component = mae
            .per_component
            .iter()
            .map(|(name, h)| (name.clone(), h[2]))
            .collect();
    }
    Ok((m, trace))
}

/// `eval --run DIR`: every condition of `conditions`, `episodes` each; writes `DIR/eval.json`.
pub fn eval_run(
    run_dir: &Path,
    episodes: usize,
    conditions: &[String],
    seed: u64,
) -> Result<EvalReport> {
    let run = load_run(run_dir)?;
    if !crate::wm_cmd::evaluable(&run.wm.config) {
        eprintln!(
            "warning: this run's world model was trained on {}-step sequences, shorter than the \
             {}-step evaluation sequences: its BEV PSNR, MAE and KL are left unmeasured (NaN)",
            run.wm.config.seq_len,
            crate::wm_cmd::EVAL_STEPS
        );
    }
    let mut report = EvalReport {
        variant: format!("{:?}", run.config.wm.variant).to_lowercase(),
        scenario: run.config.run.scenario.clone(),
        env_steps: run.env_steps,
        seed,
        conditions: BTreeMap::new(),
    };
    let mut traces = BTreeMap::new();
    for condition in conditions {
        let (m, trace) = evaluate_condition(&run, condition, episodes, seed)?;
        report.conditions.insert(condition.clone(), m);
        traces.insert(condition.clone(), trace);
    }
    std::fs::write(
        run_dir.join("eval.json"),
        serde_json::to_string_pretty(&report)?,
    )?;
    std::fs::write(
        run_dir.join("eval_traces.json"),
        serde_json::to_string(&traces)?,
    )?;
    std::fs::write(
        run_dir.join("eval.md"),
        crate::tables_cmd::tables(&[(run_dir.display().to_string(), report.clone())]),
    )?;
    Ok(report)
}
