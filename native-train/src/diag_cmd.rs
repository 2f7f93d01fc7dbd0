//! `dynadreamer diag`: diagnostics that isolate one part of the agent's pipeline.
//! - `perfect-model`: the actor-critic on rollouts of the simulator itself
//!   (`core::agent::perfect`), so a failure there is the actor-critic's, the reward's or the
//!   action space's, not the world model's;
//! - `noise`: the expert with i.i.d. steering noise, to see how much exploration the road
//!   forgives;
//! - `clone`: the recipe's behaviour cloning on privileged features instead of the world
//!   model's [z, h], so a gap between the two is the representation's.

use std::io::Write;
use std::path::Path;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use dynadreamer_core::agent::perfect::{
    drive_episodes, noisy_expert, DriveOutcomes, PerfectModel, PerfectModelConfig, EVAL_SEED,
};
use dynadreamer_core::agent::AgentConfig;
use dynadreamer_core::sim::env::{DrivingEnv, EnvConfig, ResetOptions, Scenario};
use dynadreamer_core::sim::expert::Expert;
use dynadreamer_core::util::standard_normal;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::config::with_overrides;

/// The perfect-model diagnostic's whole config: its schedule and the actor-critic's settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PerfectRunConfig {
    pub perfect: PerfectModelConfig,
    pub agent: AgentConfig,
}

impl PerfectRunConfig {
    /// Preset `name` of `core/presets.toml`: its `perfect` and `agent` sections.
    pub fn preset(name: &str) -> Result<Self> {
        let table = dynadreamer_core::presets::table(name, None).map_err(anyhow::Error::msg)?;
        let keep = |key: &str| table.get(key).cloned().map(|v| (key.to_string(), v));
        let sections: toml::Table = ["perfect", "agent"].into_iter().filter_map(keep).collect();
        sections
            .try_into()
            .with_context(|| format!("core/presets.toml: preset `{name}` for diag perfect-model"))
    }
}

/// What `diag perfect-model` writes to `result.json`.
#[derive(Clone, Debug, Serialize)]
pub struct PerfectModelResult {
    pub config: PerfectRunConfig,
    /// The expert on the final evaluation's episodes.
    pub expert: DriveOutcomes,
    /// (updates, env steps, greedy outcomes) at each evaluation, the untrained actor first
    /// and the final one (on `final_eval_episodes`) last.
    pub evaluations: Vec<(usize, usize, DriveOutcomes)>,
    pub seconds: f64,
}

/// Trains the actor-critic on the simulator, logging each update to `out/metrics.jsonl`
/// (when `out` is given) and evaluating every `eval_every` updates and at the end.
pub fn perfect_model_cmd(
    preset: &str,
    sets: &[String],
    out: Option<&Path>,
) -> Result<PerfectModelResult> {
    let config: PerfectRunConfig = with_overrides(&PerfectRunConfig::preset(preset)?, sets)?;
    let mut log = match out {
        Some(dir) => {
            std::fs::create_dir_all(dir)?;
            std::fs::write(
                dir.join("config.json"),
                serde_json::to_string_pretty(&config)?,
            )?;
            Some(std::fs::File::create(dir.join("metrics.jsonl"))?)
        }
        None => None,
    };
    let t0 = Instant::now();
    let mut model = PerfectModel::new(config.perfect.clone(), config.agent.clone())?;
    let episodes = config.perfect.eval_episodes;
    let final_episodes = config.perfect.final_eval_episodes;
    let expert = model.evaluate_expert(final_episodes)?;
    let mut evaluations = vec![(0, 0, model.evaluate(episodes)?)];
    let report = |model: &PerfectModel, evaluations: &mut Vec<_>, episodes| -> Result<()> {
        let outcome = model.evaluate(episodes)?;
        eprintln!(
            "perfect model: {} updates, {} env steps, {:.0} s: greedy drove {:.2} of {episodes} (arrival {:.2}, out of lane {:.2}), return {:.1}, length {:.1}",
            model.updates,
            model.env_steps,
            t0.elapsed().as_secs_f64(),
            outcome.drove,
            outcome.arrival,
            outcome.out_of_lane,
            outcome.mean_return,
            outcome.mean_length
        );
        evaluations.push((model.updates, model.env_steps, outcome));
        Ok(())
    };
    while let Some(line) = model.advance()? {
        if let Some(file) = log.as_mut() {
            writeln!(file, "{}", serde_json::to_string(&line)?)?;
        }
        if line
            .updates
            .is_multiple_of(config.perfect.eval_every.max(1))
        {
            report(&model, &mut evaluations, episodes)?;
        }
    }
    report(&model, &mut evaluations, final_episodes)?;
    let result = PerfectModelResult {
        config,
        expert,
        evaluations,
        seconds: t0.elapsed().as_secs_f64(),
    };
    if let Some(dir) = out {
        std::fs::write(
            dir.join("result.json"),
            serde_json::to_string_pretty(&result)?,
        )?;
        std::fs::write(
            dir.join("actor-critic.safetensors"),
            model.agent.params.to_safetensors(Vec::new())?,
        )?;
    }
    Ok(result)
}

/// One row of `diag noise`: the expert with i.i.d. N(0, σ²) added to its steering command.
#[derive(Clone, Debug, Serialize)]
pub struct NoiseRow {
    pub steer_sigma: f64,
    pub scenario: Scenario,
    pub traffic_vehicles: usize,
    pub outcomes: DriveOutcomes,
}

/// The expert with i.i.d. steering noise of each σ in `sigmas` on `episodes` evaluation
/// episodes of `scenario` (with and without traffic).
pub fn noise_cmd(scenario: Scenario, sigmas: &[f64], episodes: usize) -> Result<Vec<NoiseRow>> {
    if let Some(bad) = sigmas.iter().find(|s| !(s.is_finite() && **s >= 0.0)) {
        bail!("diag noise: --sigma {bad}: expected finite values ≥ 0");
    }
    let mut rows = Vec::new();
    for traffic_vehicles in [0, EnvConfig::new(scenario).traffic.vehicles] {
        for &sigma in sigmas {
            let mut config = EnvConfig::new(scenario);
            config.render = false;
            config.traffic.vehicles = traffic_vehicles;
            let mut env = DrivingEnv::new(config)?;
            let outcomes = drive_episodes(
                &mut env,
                (0..episodes as u64).map(|i| EVAL_SEED + i),
                &ResetOptions::default(),
                noisy_expert(sigma, sigma.to_bits()),
            )?;
            rows.push(NoiseRow {
                steer_sigma: sigma,
                scenario,
                traffic_vehicles,
                outcomes,
            });
        }
    }
    Ok(rows)
}

/// One row of `diag probe`: a ridge probe from one set of inputs to one quantity.
#[derive(Clone, Debug, Serialize)]
pub struct ProbeRow {
    /// `[z, h]` (what the actor reads), `z`, or `privileged head` (the world model's own head
    /// on [z, h], where it has one: no fit, so λ is 0).
    pub inputs: String,
    pub target: String,
    /// RMSE of the probe on the held-out episodes' frames, in the target's unit.
    pub rmse: f64,
    /// RMSE of the training frames' mean on them: the probe explains nothing above this.
    pub mean_rmse: f64,
    /// Ridge penalty per sample, chosen on a validation split of the training episodes.
    pub lambda: f64,
}

#[derive(Clone, Debug, Serialize)]
pub struct ProbeReport {
    pub weights: String,
    pub episodes: usize,
    pub train_frames: usize,
    pub test_frames: usize,
    pub steer_sigma: f64,
    pub rows: Vec<ProbeRow>,
}

/// Names and units of the probe's targets.
pub const PROBE_TARGETS: [&str; 3] = [
    "lateral deviation (m)",
    "heading error (rad)",
    "speed (m/s)",
];

/// Ridge probes from the world model's [z_t, h_{t−1}] (the actor's input) and from z_t alone
/// to lateral deviation, heading error and speed. The expert with i.i.d. steering noise of
/// σ `steer_sigma` drives `episodes` urban episodes (with traffic) through the exported
/// networks of `weights` (posterior of each BEV, one token per step); the last quarter of the
/// episodes is held out, and the penalty is chosen on the last fifth of the rest.
pub fn probe_cmd(weights: &Path, episodes: usize, steer_sigma: f64) -> Result<ProbeReport> {
    use dynadreamer_core::agent::pilot::{Driver, Pilot};
    use dynadreamer_core::metrics::RidgeProbe;
    if episodes < 8 {
        bail!("diag probe: --episodes {episodes}: need at least 8 (a quarter is held out)");
    }
    let models = crate::run_dir::load_export(weights)?;
    let card = &models.card;
    let pilot = Pilot {
        wm: &models.wm,
        actor: None,
        ego: models.ego.as_ref(),
    };
    let config = EnvConfig::new(Scenario::Urban).with_bev_size(card.wm.tokenizer.image);
    let mut env = DrivingEnv::new(config)?;
    let (latent, width) = (card.wm.tokenizer.latent(), card.wm.width);
    // Frames of each episode: [z, h] rows and the targets; the privileged head's reading of
    // the targets, where the world model has one.
    let mut frames: Vec<(Vec<f32>, Vec<f32>)> = Vec::new();
    let mut head_reads: Vec<Vec<f32>> = Vec::new();
    let scales = [
        env.config.max_lateral_deviation as f32,
        1.0,
        env.config.reward.v_des as f32,
    ];
    let mut wm_rng = ChaCha8Rng::seed_from_u64(1);
    let mut rng = ChaCha8Rng::seed_from_u64(steer_sigma.to_bits() ^ 7);
    for e in 0..episodes {
        let (mut obs, mut info) = env.reset(EVAL_SEED + e as u64, &ResetOptions::default())?;
        let mut driver = Driver::new(width, &candle_core::Device::Cpu)?;
        let mut expert = Expert::new();
        let (mut xs, mut ys, mut reads) = (Vec::new(), Vec::new(), Vec::new());
        loop {
            let state = info.ego.to_array().map(|x| x as f32);
            let psi = pilot.identify(&mut driver, state)?;
            let seen = pilot.encode(psi, &obs.bev, &mut wm_rng)?;
            let features = candle_core::Tensor::cat(&[&seen.z, driver.hidden()], 1)?;
            if let Some(read) = models.wm.privileged(&features) {
                let read = read?.flatten_all()?.to_vec1::<f32>()?;
                reads.extend((0..3).map(|k| read[k] * scales[k]));
            }
            xs.extend(features.flatten_all()?.to_vec1::<f32>()?);
            ys.extend([
                info.lateral_deviation as f32,
                info.heading_error as f32,
                info.speed as f32,
            ]);
            let a = expert.act(&mut env);
            let action = [
                a.acc().clamp(-1.0, 1.0),
                (a.steer() + steer_sigma * standard_normal(&mut rng)).clamp(-1.0, 1.0),
            ];
            pilot.advance(&mut driver, seen, action.map(|x| x as f32))?;
            let step = env.step(action)?;
            (obs, info) = (step.obs, step.info);
            if info.end.is_some() {
                break;
            }
        }
        frames.push((xs, ys));
        head_reads.push(reads);
    }
    let test_from = episodes - episodes / 4;
    let val_from = test_from - (test_from / 5).max(1);
    let dim = latent + width;
    let gather = |range: std::ops::Range<usize>, z_only: bool| -> (Vec<f32>, Vec<f32>) {
        let (mut x, mut y) = (Vec::new(), Vec::new());
        for (xs, ys) in &frames[range] {
            for (row, target) in xs.chunks(dim).zip(ys.chunks(3)) {
                x.extend_from_slice(if z_only { &row[..latent] } else { row });
                y.extend_from_slice(target);
            }
        }
        (x, y)
    };
    let mut rows = Vec::new();
    let (mut train_frames, mut test_frames) = (0, 0);
    for (name, z_only) in [("[z, h]", false), ("z", true)] {
        let d = if z_only { latent } else { dim };
        let (fit_x, fit_y) = gather(0..val_from, z_only);
        let (val_x, val_y) = gather(val_from..test_from, z_only);
        let (train_x, train_y) = gather(0..test_from, z_only);
        let (test_x, test_y) = gather(test_from..episodes, z_only);
        (train_frames, test_frames) = (train_y.len() / 3, test_y.len() / 3);
        let fit = |x: &[f32], y: &[f32], lambda| {
            RidgeProbe::fit(x, y, d, 3, lambda).map_err(anyhow::Error::msg)
        };
        let spread = |y: &[f32]| -> Vec<f64> {
            (0..3)
                .map(|k| {
                    let column: Vec<f64> = y.iter().skip(k).step_by(3).map(|v| *v as f64).collect();
                    dynadreamer_core::metrics::mean(&column)
                })
                .collect()
        };
        let train_mean = spread(&train_y);
        let lambdas = [1e-4, 1e-3, 1e-2, 1e-1, 1.0];
        let validation: Vec<Vec<f64>> = lambdas
            .iter()
            .map(|&lambda| Ok(fit(&fit_x, &fit_y, lambda)?.rmse(&val_x, &val_y)))
            .collect::<Result<_>>()?;
        let mut probes: Vec<Option<RidgeProbe>> = vec![None; lambdas.len()];
        for k in 0..3 {
            let best = (0..lambdas.len())
                .min_by(|&a, &b| validation[a][k].total_cmp(&validation[b][k]))
                .expect("several penalties");
            if probes[best].is_none() {
                probes[best] = Some(fit(&train_x, &train_y, lambdas[best])?);
            }
            let probe = probes[best].as_ref().expect("fitted above");
            let n = test_y.len() / 3;
            let mean_rmse = ((0..n)
                .map(|i| (test_y[i * 3 + k] as f64 - train_mean[k]).powi(2))
                .sum::<f64>()
                / n.max(1) as f64)
                .sqrt();
            rows.push(ProbeRow {
                inputs: name.into(),
                target: PROBE_TARGETS[k].into(),
                rmse: probe.rmse(&test_x, &test_y)[k],
                mean_rmse,
                lambda: lambdas[best],
            });
        }
    }
    if head_reads.iter().all(|r| !r.is_empty()) {
        let test = test_from..episodes;
        let head = head_rows(&head_reads[test.clone()], &frames[test], &rows[..3]);
        rows.extend(head);
    }
    Ok(ProbeReport {
        weights: weights.display().to_string(),
        episodes,
        train_frames,
        test_frames,
        steer_sigma,
        rows,
    })
}

/// The privileged head's own error on the held-out episodes: its reading (`reads`, 3 per frame)
/// against the targets of `frames`, beside the mean's error of the `[z, h]` probe's rows
/// (`probe_rows`, one per target: the same held-out frames).
fn head_rows(
    reads: &[Vec<f32>],
    frames: &[(Vec<f32>, Vec<f32>)],
    probe_rows: &[ProbeRow],
) -> Vec<ProbeRow> {
    (0..3)
        .map(|k| {
            let (mut squared, mut n) = (0.0f64, 0usize);
            for (episode_reads, (_, targets)) in reads.iter().zip(frames) {
                for (read, truth) in episode_reads.chunks(3).zip(targets.chunks(3)) {
                    squared += (read[k] as f64 - truth[k] as f64).powi(2);
                    n += 1;
                }
            }
            ProbeRow {
                inputs: "privileged head".into(),
                target: PROBE_TARGETS[k].into(),
                rmse: (squared / n.max(1) as f64).sqrt(),
                mean_rmse: probe_rows[k].mean_rmse,
                lambda: 0.0,
            }
        })
        .collect()
}

/// What `diag clone` reports: an actor behaviour-cloned on privileged features from
/// expert-plus-noise demonstrations (the `cpu` recipe's demonstrations, without a world model),
/// and the expert on the same evaluation episodes.
#[derive(Clone, Debug, Serialize)]
pub struct CloneReport {
    pub demonstration_steps: usize,
    pub demonstration_episodes: usize,
    /// Largest σ of the Ornstein-Uhlenbeck noise; each episode draws its own from [0, this].
    pub noise: f64,
    pub updates: usize,
    pub batch: usize,
    pub traffic_vehicles: usize,
    /// Mean cloning loss −log π(a_expert | s) over the last 100 updates.
    pub final_loss: f32,
    pub cloned: DriveOutcomes,
    pub expert: DriveOutcomes,
    pub seconds: f64,
}

/// Clones the expert onto the actor from the privileged features of `steps` demonstration
/// steps (urban, training pool, `traffic` or none) with `updates` steps of `batch` samples,
/// then drives the cloned actor's mean action on `episodes` evaluation episodes. If this
/// drives and the world model's cloned actor does not, the fault is in [z, h].
pub fn clone_cmd(
    steps: usize,
    noise: f64,
    updates: usize,
    batch: usize,
    episodes: usize,
    traffic: bool,
) -> Result<CloneReport> {
    use candle_core::{Device, Tensor};
    use dynadreamer_core::agent::perfect::{privileged_features, FEATURES};
    use dynadreamer_core::agent::{Agent, Demonstrations};
    use rand::Rng;
    if !(noise.is_finite() && noise >= 0.0) || steps == 0 || batch == 0 {
        bail!("diag clone: --noise {noise} must be finite and ≥ 0, --steps and --batch above 0");
    }
    let t0 = Instant::now();
    let mut config = EnvConfig::new(Scenario::Urban);
    config.render = false;
    if !traffic {
        config.traffic.vehicles = 0;
    }
    let traffic_vehicles = config.traffic.vehicles;
    let mut env = DrivingEnv::new(config)?;
    let options = ResetOptions::default();
    let mut rng = ChaCha8Rng::seed_from_u64(0xc10e);
    let (mut features, mut labels) = (Vec::<[f32; FEATURES]>::new(), Vec::<[f32; 2]>::new());
    let mut demonstration_episodes = 0u64;
    while features.len() < steps {
        env.reset(demonstration_episodes, &options)?;
        demonstration_episodes += 1;
        let sigma = noise * rng.random::<f64>();
        let mut expert = Expert::new();
        let mut drift = [0.0f64; 2];
        loop {
            let state = privileged_features(&env).expect("running after reset");
            let a = expert.act(&mut env);
            crate::demonstrations::demonstration_noise_step(&mut drift, sigma, &mut rng);
            features.push(state);
            labels.push([a.acc() as f32, a.steer() as f32]);
            let step = env.step([
                (a.acc() + drift[0]).clamp(-1.0, 1.0),
                (a.steer() + drift[1]).clamp(-1.0, 1.0),
            ])?;
            if step.info.end.is_some() {
                break;
            }
        }
    }
    let device = Device::Cpu;
    let agent_config = crate::config::TrainConfig::preset("cpu")?.agent;
    let mut agent = Agent::new(
        dynadreamer_core::nn::Params::seeded(0, &device),
        agent_config,
        FEATURES,
    )?;
    let mut recent = std::collections::VecDeque::new();
    for _ in 0..updates {
        let rows: Vec<usize> = (0..batch)
            .map(|_| rng.random_range(0..features.len()))
            .collect();
        let x: Vec<f32> = rows.iter().flat_map(|&i| features[i]).collect();
        let y: Vec<f32> = rows.iter().flat_map(|&i| labels[i]).collect();
        let loss = agent.clone_step(&Demonstrations {
            features: &Tensor::from_vec(x, (batch, FEATURES), &device)?,
            actions: &Tensor::from_vec(y, (batch, 2), &device)?,
            weight: 1.0,
        })?;
        recent.push_back(loss);
        if recent.len() > 100 {
            recent.pop_front();
        }
    }
    let final_loss = recent.iter().sum::<f32>() / recent.len().max(1) as f32;
    let seeds = || (0..episodes as u64).map(|i| EVAL_SEED + i);
    let mut actor_rng = ChaCha8Rng::seed_from_u64(0);
    let cloned = drive_episodes(&mut env, seeds(), &options, |_, f| {
        let s = Tensor::from_slice(f, (1, FEATURES), &device)?;
        let a = agent
            .actor()
            .act(&s, &mut actor_rng, false)?
            .to_vec2::<f32>()?;
        Ok([a[0][0] as f64, a[0][1] as f64])
    })?;
    let expert = drive_episodes(&mut env, seeds(), &options, noisy_expert(0.0, 0))?;
    Ok(CloneReport {
        demonstration_steps: features.len(),
        demonstration_episodes: demonstration_episodes as usize,
        noise,
        updates,
        batch,
        traffic_vehicles,
        final_loss,
        cloned,
        expert,
        seconds: t0.elapsed().as_secs_f64(),
    })
}

/// Real speeds (m/s) that bound the bins of `diag imagination`.
pub const SPEED_BINS: [f64; 3] = [2.0, 5.0, 8.0];

/// One row of `diag imagination`: the imagined rollouts that started at real speeds in one bin.
#[derive(Clone, Debug, Default, Serialize)]
pub struct ImaginationRow {
    /// "[lo, hi) m/s" or "all".
    pub speed: String,
    pub rollouts: usize,
    /// Share of rollouts whose ν fell to 0 within the horizon: ĉ·rule < ½ at some step.
    pub ended: f64,
    /// Share ended at a step where the lane (or clearance) rule read the state as out.
    pub ended_by_rule: f64,
    /// Share ended at a step where the continuation head alone gave ĉ < ½.
    pub ended_by_head: f64,
    /// Mean step (1-based) at which ended rollouts ended.
    pub ended_at: f64,
    /// Mean Σ_t γ^t ν_t r̂_t over the horizon (γ = 0.99).
    pub imagined_return: f64,
    /// Mean real speed the rollouts started at (m/s).
    pub start_speed: f64,
    /// Mean speed the privileged head reads in the first imagined state (m/s).
    pub first_speed: f64,
    /// ... and in the state the rollout ended in, or s_H after the whole horizon.
    pub last_speed: f64,
    /// Mean speed the privileged head reads in the alive imagined states (m/s).
    pub imagined_speed: f64,
    /// Mean sampled throttle/brake command of the alive imagined steps.
    pub imagined_acc: f64,
}

/// What `diag imagination` reports for one export.
#[derive(Clone, Debug, Serialize)]
pub struct ImaginationReport {
    pub weights: String,
    pub variant: String,
    pub episodes: usize,
    pub every: usize,
    /// Real tokens each imagination starts from.
    pub context: usize,
    pub horizon: usize,
    pub rows: Vec<ImaginationRow>,
}

/// Adds one imagined rollout to its bin's sums: rollouts, ended, by rule, by head, Σ ended-at,
/// Σ return, Σ read speed, Σ acc, steps, Σ start speed, Σ first and Σ last read speed.
fn record_rollout(
    wm: &dynadreamer_core::wm::model::WorldModel,
    out: &dynadreamer_core::wm::model::Imagined,
    horizon: usize,
    v_des: f64,
    start_speed: f64,
    s: &mut [f64; 12],
) -> Result<()> {
    use candle_core::{Tensor, D};
    let scalar = |t: &Tensor| -> Result<f64> { Ok(t.flatten_all()?.to_vec1::<f32>()?[0] as f64) };
    s[0] += 1.0;
    s[9] += start_speed;
    let mut discount = 1.0;
    for t in 0..horizon {
        // The state step t leads into, which its continuation and the rules read.
        let (z, h) = match (out.latents.get(t + 1), out.hidden.get(t + 1)) {
            (Some(z), Some(h)) => (z, h),
            _ => (&out.final_latent, &out.final_hidden),
        };
        let (_, head) = wm.reward_and_continue(h)?;
        let rule = match wm.imagined_rules(z, h) {
            Some(keep) => scalar(&keep?)?,
            None => 1.0,
        };
        let read_speed = |z: &Tensor, h: &Tensor| -> Result<f64> {
            Ok(match wm.privileged(&Tensor::cat(&[z, h], D::Minus1)?) {
                Some(read) => read?.flatten_all()?.to_vec1::<f32>()?[2] as f64 * v_des,
                None => f64::NAN,
            })
        };
        let speed = read_speed(&out.latents[t], &out.hidden[t])?;
        // As `rollout` does: ν falls unless ĉ·rule ≥ ½ (a NaN ends it too).
        let continued = scalar(&out.continues[t])?;
        let ended = continued.is_nan() || continued < 0.5;
        s[5] += discount * scalar(&out.rewards[t])?;
        s[6] += speed;
        if t == 0 {
            s[10] += speed;
        }
        if ended || t + 1 == horizon {
            // The state the rollout ended in, or s_H.
            s[11] += read_speed(z, h)?;
        }
        s[7] += scalar(&out.actions[t])?;
        s[8] += 1.0;
        discount *= 0.99;
        if ended {
            s[1] += 1.0;
            s[2] += (rule == 0.0) as u8 as f64;
            s[3] += (scalar(&head)? < 0.5) as u8 as f64;
            s[4] += (t + 1) as f64;
            break;
        }
    }
    Ok(())
}

/// The training's imagination, measured on the states the agent drives into: the exported
/// agent drives `episodes` S1 episodes (urban, training pool, randomised, seeds from `seed`) with
/// its mean action; every `every` steps, from the episode's last `context` real tokens (warmed
/// up in one pass), the world model imagines `horizon` steps with actions sampled from the actor,
/// as training imagines from `run.imagination_context` replayed tokens (ψ held). Each
/// rollout is classified by what ended it: the imagined lane rule (`wm.imagined_lane_limit`)
/// or the continuation head, and binned by the real speed it started from.
pub fn imagination_cmd(
    weights: &Path,
    episodes: usize,
    every: usize,
    context: usize,
    horizon: usize,
    seed: u64,
) -> Result<ImaginationReport> {
    use candle_core::Device;
    use dynadreamer_core::agent::actor::clip_action;
    use dynadreamer_core::agent::pilot::{Driver, Pilot};
    use dynadreamer_core::metrics::driving::Condition;
    use dynadreamer_core::wm::model::Outcomes;
    if every == 0 || horizon == 0 || context == 0 {
        bail!("diag imagination: --every, --context and --horizon must be at least 1");
    }
    let models = crate::run_dir::load_export(weights)?;
    let card = &models.card;
    if context + horizon > card.wm.seq_len {
        bail!(
            "diag imagination: --context {context} + --horizon {horizon} is past the {} tokens \
             the world model was trained on",
            card.wm.seq_len
        );
    }
    let Some(actor) = models.actor.as_ref() else {
        bail!("diag imagination: {} has no actor", weights.display());
    };
    let wm = &models.wm;
    let pilot = Pilot {
        wm,
        actor: Some(actor),
        ego: models.ego.as_ref(),
    };
    let config = EnvConfig::new(Scenario::Urban).with_bev_size(card.wm.tokenizer.image);
    let mut env = DrivingEnv::new(config)?;
    let options = Condition::parse("S1")
        .map_err(anyhow::Error::msg)?
        .reset_options();
    let v_des = env.config.reward.v_des;
    let (mut wm_rng, mut actor_rng) = (
        ChaCha8Rng::seed_from_u64(seed ^ 0xe7a1),
        ChaCha8Rng::seed_from_u64(seed ^ 0xac7),
    );
    let mut imagine_rng = ChaCha8Rng::seed_from_u64(seed ^ 0x1a6);
    let mut sample_rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5a);
    let bins = SPEED_BINS.len() + 1;
    // Per bin: rollouts, ended, by rule, by head, Σ ended-at, Σ return, Σ speed, Σ acc, alive
    // steps, Σ start speed, Σ first speed, Σ last speed.
    let mut sums = vec![[0f64; 12]; bins];
    for episode in 0..episodes {
        let (mut obs, mut info) = env.reset(seed + episode as u64, &options)?;
        let mut driver = Driver::new(card.wm.width, &Device::Cpu)?;
        for step in 0.. {
            let state = info.ego.to_array().map(|x| x as f32);
            let action = pilot.act(
                &mut driver,
                &obs.bev,
                state,
                false,
                &mut wm_rng,
                &mut actor_rng,
            )?;
            if step % every == 0 {
                if let Some(start) =
                    driver.rollout_start_from_last(wm, context, &mut imagine_rng)?
                {
                    let bin = SPEED_BINS.iter().filter(|&&b| info.speed >= b).count();
                    let out = wm.rollout(
                        start,
                        horizon,
                        Outcomes::Predict,
                        &mut imagine_rng,
                        |h, z, psi| {
                            let features = wm.actor_features(z, h, psi)?;
                            clip_action(&actor.dist(&features)?.sample(&mut sample_rng)?)
                        },
                        |p, _a, _alive| Ok(p.clone()),
                    )?;
                    record_rollout(wm, &out, horizon, v_des, info.speed, &mut sums[bin])?;
                }
            }
            let next = env.step([action[0] as f64, action[1] as f64])?;
            (obs, info) = (next.obs, next.info);
            if info.end.is_some() {
                break;
            }
        }
        eprintln!("diag imagination: episode {}/{episodes}", episode + 1);
    }
    let row = |label: String, s: &[f64; 12]| {
        let share = |x: f64| if s[0] > 0.0 { x / s[0] } else { f64::NAN };
        let per_step = |x: f64| if s[8] > 0.0 { x / s[8] } else { f64::NAN };
        ImaginationRow {
            speed: label,
            rollouts: s[0] as usize,
            ended: share(s[1]),
            ended_by_rule: share(s[2]),
            ended_by_head: share(s[3]),
            ended_at: if s[1] > 0.0 { s[4] / s[1] } else { f64::NAN },
            imagined_return: share(s[5]),
            start_speed: share(s[9]),
            first_speed: share(s[10]),
            last_speed: share(s[11]),
            imagined_speed: per_step(s[6]),
            imagined_acc: per_step(s[7]),
        }
    };
    let mut rows: Vec<ImaginationRow> = (0..bins)
        .map(|b| {
            let lo = if b == 0 { 0.0 } else { SPEED_BINS[b - 1] };
            let label = match SPEED_BINS.get(b) {
                Some(hi) => format!("[{lo}, {hi}) m/s"),
                None => format!("≥ {lo} m/s"),
            };
            row(label, &sums[b])
        })
        .collect();
    let mut total = [0f64; 12];
    for s in &sums {
        for (t, v) in total.iter_mut().zip(s) {
            *t += v;
        }
    }
    rows.push(row("all".into(), &total));
    Ok(ImaginationReport {
        weights: weights.display().to_string(),
        variant: format!("{:?}", card.wm.variant).to_lowercase(),
        episodes,
        every,
        context,
        horizon,
        rows,
    })
}
