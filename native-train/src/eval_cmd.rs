//! `dynadreamer eval --run DIR`: the paper's protocol (Section VI-B) on a trained run. The agent
//! drives with its mean action, S1 on vehicles of the 17-variant training pool, S2 on the
//! Fusorosa, S3 on the Microlino, every episode randomised; per condition: success, collision,
//! out-of-lane and timeout rates, cumulative reward; heading error, lateral deviation, jerk and
//! speed; the world model's BEV PSNR / MAE and KL(prior ‖ posterior) on the driven episodes;
//! ego-state MAE at H1/H3/H5 and θ̂ relative error, log-MSE and consistency.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::Result;
use candle_core::Device;
use dynadreamer_core::agent::pilot::{Driver, Pilot};
use dynadreamer_core::metrics;
use dynadreamer_core::metrics::driving::{Condition, DrivingTally};
use dynadreamer_core::metrics::report::{ConditionMetrics, EpisodeTrace, EvalReport, StateMae};
use dynadreamer_core::replay::{Dataset, Recorded};
use dynadreamer_core::sim::env::{DrivingEnv, EnvConfig, Scenario};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::run_dir::{load_trained_run, TrainedRun};

/// Drives `episodes` episodes of one condition and measures them.
fn evaluate_condition(
    run: &TrainedRun,
    condition: &str,
    episodes: usize,
    seed: u64,
) -> Result<(ConditionMetrics, EpisodeTrace)> {
    let driven = drive_condition(run, condition, episodes, seed)?;
    let mut m = driven.tally.finish();
    let mean_or_unmeasured = |xs: &[f64]| {
        if xs.is_empty() {
            f64::NAN
        } else {
            metrics::mean(xs)
        }
    };
    m.continue_at_end = mean_or_unmeasured(&driven.continue_at_end);
    m.continue_elsewhere = mean_or_unmeasured(&driven.continue_elsewhere);
    m.reward_error = mean_or_unmeasured(&driven.reward_error);
    model_metrics(run, &driven.data, episodes, seed, &mut m)?;
    Ok((m, driven.trace))
}

/// What driving a condition's episodes logs: every step's driving figures and head errors,
/// the episodes themselves, and episode 0's trace.
struct Driven {
    data: Dataset,
    tally: DrivingTally,
    continue_at_end: Vec<f64>,
    continue_elsewhere: Vec<f64>,
    reward_error: Vec<f64>,
    trace: EpisodeTrace,
}

/// Drives the condition's episodes with the mean action.
fn drive_condition(
    run: &TrainedRun,
    condition: &str,
    episodes: usize,
    seed: u64,
) -> Result<Driven> {
    let c = &run.config;
    let scenario = Scenario::parse(&c.run.scenario).map_err(anyhow::Error::msg)?;
    let image = c.wm.tokenizer.image;
    let mut env = DrivingEnv::new(EnvConfig::new(scenario).with_bev_size(image))?;
    let options = Condition::parse(condition)
        .map_err(anyhow::Error::msg)?
        .reset_options();
    let pilot = Pilot {
        wm: &run.wm,
        actor: Some(run.agent.actor()),
        ego: run.ego.as_ref(),
    };
    let mut wm_rng = ChaCha8Rng::seed_from_u64(seed ^ 0xe7a1);
    let mut actor_rng = ChaCha8Rng::seed_from_u64(seed ^ 0xac7);
    let mut d = Driven {
        data: Dataset::with_frames(image),
        tally: DrivingTally::new(episodes),
        continue_at_end: Vec::new(),
        continue_elsewhere: Vec::new(),
        reward_error: Vec::new(),
        trace: EpisodeTrace::default(),
    };
    for episode in 0..episodes {
        let (mut obs, info) = env.reset(seed + episode as u64, &options)?;
        let mut driver = Driver::new(c.wm.width, &Device::Cpu)?;
        let mut state = info.ego.to_array().map(|x| x as f32);
        if episode == 0 {
            d.trace.vehicle = info.vehicle.clone();
            d.trace.theta_true = dynadreamer_core::egodyn::theta_f32(&info.theta);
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
            d.reward_error.push(
                (predicted_reward.flatten_all()?.to_vec1::<f32>()?[0] as f64 - step.reward).abs(),
            );
            let predicted_continue = predicted_continue.flatten_all()?.to_vec1::<f32>()?[0] as f64;
            if step.info.end.is_some_and(|e| e.terminated()) {
                d.continue_at_end.push(predicted_continue);
            } else {
                d.continue_elsewhere.push(predicted_continue);
            }
            if episode == 0 {
                d.trace.theta_hat.extend(driver.theta_hat);
                d.trace.lateral_deviation.push(step.info.lateral_deviation);
                d.trace.heading_error.push(step.info.heading_error);
                d.trace.actions.push(action);
                if let Some(end) = step.info.end {
                    d.trace.end = format!("{end:?}").to_lowercase();
                }
            }
            let end = d.tally.record(&env, &step);
            let from = Recorded {
                state,
                action,
                frame: &obs.bev,
                privileged: None,
                clearance: None,
            };
            state = (d.data).record_transition(from, &step, &info, scenario.name());
            obs = step.obs;
            if let Some(end) = end {
                eprintln!("eval {condition}: episode {}/{episodes} {end}", episode + 1);
                break;
            }
        }
    }
    Ok(d)
}

/// The world model's and the identifier's figures on the driven episodes.
fn model_metrics(
    run: &TrainedRun,
    data: &Dataset,
    episodes: usize,
    seed: u64,
    m: &mut ConditionMetrics,
) -> Result<()> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5e9);
    let long_enough = data
        .episodes
        .iter()
        .any(|e| e.len >= crate::metrics::EVAL_STEPS);
    if long_enough && crate::metrics::evaluable(&run.wm.config) {
        let wm_ego = run.ego.as_ref();
        let split =
            crate::metrics::split_metrics(&run.wm, data, wm_ego, episodes.clamp(1, 32), &mut rng)?;
        m.psnr = split.psnr;
        m.bev_mae = split.mae;
        m.kl = split.kl_prior_posterior;
    }
    if let Some(ego) = &run.ego {
        let id = crate::metrics::id_metrics(ego, data)?;
        m.param_rel_err = id.rel_err;
        m.param_log_mse = id.log_mse;
        m.param_consistency = id.consistency;
        m.param_rel_err_per_param = id.rel_err_per_param;
        m.param_truth = id.truth;
        m.param_predicted = id.predicted;
        let mae = crate::metrics::horizon_mae(
            ego,
            data,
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
    Ok(())
}

/// `eval --run DIR`: every condition of `conditions`, `episodes` each; writes `DIR/eval.json`.
pub fn eval_run(
    run_dir: &Path,
    episodes: usize,
    conditions: &[String],
    seed: u64,
) -> Result<EvalReport> {
    let run = load_trained_run(run_dir)?;
    if !crate::metrics::evaluable(&run.wm.config) {
        eprintln!(
            "warning: this run's world model was trained on {}-step sequences, shorter than the \
             {}-step evaluation sequences: its BEV PSNR, MAE and KL are left unmeasured (NaN)",
            run.wm.config.seq_len,
            crate::metrics::EVAL_STEPS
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
        crate::tables::tables(&[(run_dir.display().to_string(), report.clone())]),
    )?;
    Ok(report)
}
