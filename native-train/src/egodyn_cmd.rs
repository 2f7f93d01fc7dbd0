//! `dynadreamer egodyn collect | train | eval`: logged driving, training of the ego-dynamics
//! module, and the paper's identification and prediction metrics.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Result};
use candle_core::Device;
use dynadreamer_core::egodyn::data::{collect, Exploration};
use dynadreamer_core::egodyn::online::OnlineIdentifier;
use dynadreamer_core::egodyn::train::Trainer;
use dynadreamer_core::egodyn::{EgoDynConfig, EgoDynamics, Normaliser, RolloutContext, Variant};
use dynadreamer_core::replay::{Dataset, Recorded};
use dynadreamer_core::sim::env::VehicleChoice;
use dynadreamer_core::sim::fleet::Theta;
use serde::Serialize;

use crate::metrics::{
    by_vehicle, horizon_mae, id_metrics, identify, summarise, HorizonMae, IdMetrics,
};
use crate::progress::Progress;
use crate::run_dir::{eval_paths, load_data, load_egodyn_run, load_files, write_atomic, RunInfo};

/// What `egodyn collect` reports.
#[derive(Clone, Debug, Serialize)]
pub struct CollectReport {
    pub files: Vec<(String, usize, usize)>,
    pub seconds: f64,
}

/// Seeds of the evaluation files are far from the training seeds.
const EVAL_SEED_OFFSET: u64 = 1_000_000;
const ZERO_SHOT_SEED_OFFSET: u64 = 2_000_000;

/// `egodyn collect`: `episodes` training episodes and a quarter as many of each evaluation set,
/// with the BEV frames at `bev` pixels if given (the world model's offline data); driven by the
/// expert with exploratory noise, or by the trained agent of the run folder `agent`. The
/// training file's vehicles come from `pool` (`train-pool` or `scaled-pool`); the expert's
/// exploration noise is the default × `noise` (0: the expert alone).
pub fn collect_cmd(
    episodes: usize,
    out: &Path,
    seed: u64,
    bev: Option<usize>,
    agent: Option<&Path>,
    pool: &str,
    noise: f64,
) -> Result<CollectReport> {
    let start = Instant::now();
    if agent.is_some() && bev.is_some() {
        bail!("egodyn collect: --bev records the expert's driving; drop it with --agent");
    }
    if !(noise.is_finite() && noise >= 0.0) {
        bail!("egodyn collect: --noise {noise}: expected a finite factor ≥ 0");
    }
    if agent.is_some() && noise != 1.0 {
        bail!("egodyn collect: --noise scales the expert's exploration; the agent samples its own");
    }
    let Some(pool) = VehicleChoice::pool(pool) else {
        bail!("egodyn collect: --pool `{pool}`: expected train-pool or scaled-pool");
    };
    let (eval, zero) = eval_paths(out);
    let eval_episodes = (episodes / 4).max(1);
    // The agent samples its actions for the training file, as it acts in training, and takes
    // the actor's mean for the evaluation files, as `eval` and the demo drive.
    let jobs = [
        (out.to_path_buf(), pool, episodes, seed, true),
        (
            eval,
            VehicleChoice::TrainPool,
            eval_episodes,
            seed + EVAL_SEED_OFFSET,
            false,
        ),
        (
            zero,
            VehicleChoice::ZeroShot,
            eval_episodes,
            seed + ZERO_SHOT_SEED_OFFSET,
            false,
        ),
    ];
    let mut files = Vec::new();
    for (path, vehicle, n, s, explore) in jobs {
        let bar = std::sync::Mutex::new(Progress::new(&format!("collect {}", path.display()), n));
        let finished = std::sync::atomic::AtomicUsize::new(0);
        let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
        let on_episode = |_| {
            let done = finished.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
            if let Ok(mut bar) = bar.lock() {
                bar.tick(done, "");
            }
        };
        let data = match agent {
            None => collect(
                &vehicle,
                n,
                s,
                Exploration::default().scaled(noise),
                bev,
                threads,
                on_episode,
            )?,
            Some(run) => collect_with_agent(run, &vehicle, n, s, explore, threads, on_episode)?,
        };
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir)?;
        }
        write_atomic(&path, &data.to_safetensors()?)?;
        files.push((path.display().to_string(), data.episodes.len(), data.len()));
    }
    Ok(CollectReport {
        files,
        seconds: start.elapsed().as_secs_f64(),
    })
}

/// [`collect`]'s episodes (seeds `seed`, `seed + 1`, …; even ones urban, odd ones highway)
/// driven by the trained agent of `run` through `Pilot::act`, its actions sampled from the actor
/// if `explore`, else the actor's mean: the ego-dynamics module then also sees the agent's own
/// driving, as the paper's joint training on the replay does. Each episode seeds its own
/// generators, so the data does not depend on the number of threads.
pub fn collect_with_agent(
    run: &Path,
    vehicle: &VehicleChoice,
    episodes: usize,
    seed: u64,
    explore: bool,
    threads: usize,
    on_episode: impl Fn(usize) + Sync,
) -> Result<Dataset> {
    use dynadreamer_core::agent::pilot::{Driver, Pilot};
    use dynadreamer_core::sim::env::{DrivingEnv, EnvConfig, ResetOptions, Scenario};
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    let threads = threads.clamp(1, episodes.max(1));
    let worker = |first: usize| -> Result<Vec<(usize, Dataset)>> {
        let trained = crate::run_dir::load_trained_run(run)?;
        let pilot = Pilot {
            wm: &trained.wm,
            actor: Some(trained.agent.actor()),
            ego: trained.ego.as_ref(),
        };
        let c = &trained.config.wm;
        let mut envs = Vec::new();
        for scenario in [Scenario::Urban, Scenario::Highway] {
            envs.push(DrivingEnv::new(
                EnvConfig::new(scenario).with_bev_size(c.tokenizer.image),
            )?);
        }
        let options = ResetOptions {
            vehicle: vehicle.clone(),
            randomise: true,
        };
        let mut done = Vec::new();
        for episode in (first..episodes).step_by(threads) {
            let env = &mut envs[episode % 2];
            let episode_seed = seed + episode as u64;
            let mut wm_rng = ChaCha8Rng::seed_from_u64(episode_seed ^ 0x5eed_a6e7);
            let mut actor_rng = ChaCha8Rng::seed_from_u64(episode_seed ^ 0xac70_c011);
            let (mut obs, info) = env.reset(episode_seed, &options)?;
            let mut driver = Driver::new(c.width, &Device::Cpu)?;
            let mut state = info.ego.to_array().map(|x| x as f32);
            let mut data = Dataset::with_frames(0);
            loop {
                let action = pilot.act(
                    &mut driver,
                    &obs.bev,
                    state,
                    explore,
                    &mut wm_rng,
                    &mut actor_rng,
                )?;
                let step = env.step([action[0] as f64, action[1] as f64])?;
                let from = Recorded {
                    state,
                    action,
                    frame: &[],
                    privileged: None,
                    clearance: None,
                };
                state = data.record_transition(from, &step, &info, env.config.scenario.name());
                if step.info.end.is_some() {
                    break;
                }
                obs = step.obs;
            }
            on_episode(episode);
            done.push((episode, data));
        }
        Ok(done)
    };
    dynadreamer_core::egodyn::data::in_episode_order(threads, 0, worker)
}

/// `egodyn train` on the episodes of every file in `data` (at least one; the first one's
/// evaluation files are the run's default in `egodyn eval`).
pub fn train_cmd(
    data: &[PathBuf],
    variant: Variant,
    preset: &str,
    updates: Option<usize>,
    seed: u64,
    sets: &[String],
    out: &Path,
) -> Result<RunInfo> {
    let mut config = EgoDynConfig::preset(preset)
        .map_err(anyhow::Error::msg)?
        .with_variant(variant);
    if let Some(u) = updates {
        config.updates = u;
    }
    config.seed = seed;
    let config = crate::config::with_overrides(&config, sets)?;
    // Measured here: one thread runs an update of this small model in 320 ms, two in 430 ms
    // (the per-op overhead of rayon outweighs the split); a user's own setting wins.
    crate::pin_gemm_threads(1);
    let Some((data_path, more_data)) = data.split_first() else {
        bail!("egodyn train: no --data file");
    };
    let data = load_files(data)?;
    let device = Device::Cpu;
    let norm = Normaliser::from_fleet(data.state_scale());
    // With an imagination encoder, the identifier and the predictor train first without it
    // (L_cons, which only ever trains the reader of imagined windows, waits for it).
    let identifier_config = EgoDynConfig {
        imagination_updates: 0,
        alpha_consistency: if config.imagination_updates > 0 {
            0.0
        } else {
            config.alpha_consistency
        },
        ..config.clone()
    };
    let model = EgoDynamics::new(identifier_config, norm, &device)?;
    let mut trainer = Trainer::new(model, &data)?;
    std::fs::create_dir_all(out)?;
    let mut log = std::fs::File::create(out.join("metrics.jsonl"))?;
    let (mut seconds, aux, param) =
        run_updates(&mut trainer, &data, out, &mut log, variant.name())?;
    if config.imagination_updates > 0 {
        let model = trainer.model.with_imagination_encoder(config.clone())?;
        trainer = Trainer::imagination_only(model, &data)?;
        seconds += run_updates(&mut trainer, &data, out, &mut log, "imagination encoder")?.0;
    }
    let actuators = trainer
        .model
        .predictor
        .actuators
        .as_ref()
        .map(|lags| lags.learnt())
        .transpose()?;
    let info = RunInfo {
        config,
        data: data_path.display().to_string(),
        more_data: more_data.iter().map(|p| p.display().to_string()).collect(),
        seconds,
        final_aux: aux,
        final_param: param,
        actuators,
    };
    std::fs::write(out.join("run.json"), serde_json::to_string_pretty(&info)?)?;
    Ok(info)
}

/// `trainer`'s planned updates with a progress bar, a `log` line (metrics.jsonl) every 10
/// updates and the weights every 500 and at the end, into `out`; returns the seconds taken and
/// L_aux, L_param averaged over the last 20 updates.
fn run_updates(
    trainer: &mut Trainer,
    data: &Dataset,
    out: &Path,
    log: &mut std::fs::File,
    label: &str,
) -> Result<(f64, f32, f32)> {
    let updates = trainer.planned_updates();
    let mut bar = Progress::new(&format!("egodyn train {label}"), updates);
    let (mut aux, mut param) = (f32::NAN, f32::NAN);
    let window = 20;
    let mut recent: Vec<(f32, f32)> = Vec::new();
    for u in trainer.updates..updates {
        let l = trainer.update(data)?;
        if !l.total.is_finite() {
            bail!("egodyn train: the loss became non-finite at update {u}: {l:?}");
        }
        recent.push((l.aux, l.param));
        if recent.len() > window {
            recent.remove(0);
        }
        aux = recent.iter().map(|r| r.0).sum::<f32>() / recent.len() as f32;
        param = recent.iter().map(|r| r.1).sum::<f32>() / recent.len() as f32;
        if u % 10 == 0 || u + 1 == updates {
            let line = serde_json::json!({
                "phase": label, "update": u, "total": l.total, "aux": l.aux, "param": l.param,
                "consistency": l.consistency, "grad_norm": l.grad_norm, "seconds": bar.elapsed(),
            });
            writeln!(log, "{line}")?;
        }
        if (u + 1) % 500 == 0 {
            write_atomic(
                &out.join("weights.safetensors"),
                &trainer.model.to_safetensors()?,
            )?;
        }
        bar.tick(u + 1, &format!("aux {aux:.4} param {param:.4}"));
    }
    write_atomic(
        &out.join("weights.safetensors"),
        &trainer.model.to_safetensors()?,
    )?;
    Ok((bar.elapsed(), aux, param))
}

/// What `egodyn distil --set` may change: nothing the trained networks' shapes or behaviour
/// depend on.
const DISTIL_SETTINGS: [&str; 5] = [
    "imagination_learning_rate",
    "alpha_aux",
    "alpha_consistency",
    "batch",
    "grad_clip",
];

/// `egodyn distil`: the trained module of `weights` with an imagination encoder that starts as a
/// copy of its identifier and trains alone ([`Trainer::imagination_only`]) for `updates`
/// updates, under its config and then `sets` (`--set`, e.g. imagination_learning_rate=1e-3),
/// on the episodes of `data` (default: the files the module trained on); the identifier and the
/// predictor are left as they are. A `--set` that changes the networks' shapes is refused.
pub fn distil_cmd(
    weights: &Path,
    data: &[PathBuf],
    updates: usize,
    sets: &[String],
    out: &Path,
) -> Result<RunInfo> {
    crate::pin_gemm_threads(1);
    let (model, trained) = load_egodyn_run(weights)?;
    let files: Vec<PathBuf> = if data.is_empty() {
        std::iter::once(&trained.data)
            .chain(&trained.more_data)
            .map(PathBuf::from)
            .collect()
    } else {
        data.to_vec()
    };
    for set in sets {
        let key = set.split('=').next().unwrap_or_default().trim();
        if !DISTIL_SETTINGS.contains(&key) {
            bail!(
                "egodyn distil: `--set {set}`: only the training settings {DISTIL_SETTINGS:?} \
                 may change (the identifier and the predictor are trained)"
            );
        }
    }
    let mut config = model.config.clone();
    config.imagination_updates = updates;
    let config = crate::config::with_overrides(&config, sets)?;
    if config.k_pred < 2 {
        bail!(
            "egodyn distil: with k_pred {} the rollout reaches no imagined window, so there is \
             nothing for an imagination encoder to learn",
            config.k_pred
        );
    }
    let all = load_files(&files)?;
    let model = model.with_imagination_encoder(config.clone())?;
    std::fs::create_dir_all(out)?;
    let mut log = std::fs::File::create(out.join("metrics.jsonl"))?;
    let mut trainer = Trainer::imagination_only(model, &all)?;
    let (seconds, _, _) = run_updates(&mut trainer, &all, out, &mut log, "imagination encoder")?;
    // `final_aux` and `final_param` stay the identifier's, as `egodyn train` records them.
    let info = RunInfo {
        config,
        data: files[0].display().to_string(),
        more_data: files[1..].iter().map(|p| p.display().to_string()).collect(),
        seconds,
        final_aux: trained.final_aux,
        final_param: trained.final_param,
        actuators: trained.actuators,
    };
    std::fs::write(out.join("run.json"), serde_json::to_string_pretty(&info)?)?;
    Ok(info)
}

#[derive(Clone, Debug, Serialize)]
pub struct EvalReport {
    pub variant: String,
    /// Where θ̂ comes from: the parameter head, or θ_nom for `no-ode` (which has none; its
    /// identification figures are then the nominal guess, a baseline).
    pub theta_source: String,
    pub in_dist: IdMetrics,
    pub zero_shot: IdMetrics,
    /// The zero-shot figures of each vehicle alone (Fusorosa, Microlino).
    pub zero_shot_by_vehicle: std::collections::BTreeMap<String, IdMetrics>,
    /// Rollouts with ψ and θ̂ refreshed every step (the paper's protocol).
    pub mae: std::collections::BTreeMap<String, HorizonMae>,
    /// The same rollouts with ψ and θ̂ held at the origin's (L_aux's rollout).
    pub mae_fixed_context: std::collections::BTreeMap<String, HorizonMae>,
}

/// `egodyn eval`: the metrics on the run's evaluation files (or `data`'s).
pub fn eval_cmd(weights: &Path, data: Option<&Path>) -> Result<EvalReport> {
    let (model, info) = load_egodyn_run(weights)?;
    let train = data.map_or_else(|| PathBuf::from(&info.data), Path::to_path_buf);
    let (eval_path, zero_path) = eval_paths(&train);
    let in_dist = load_data(&eval_path)?;
    let zero = load_data(&zero_path)?;
    let mae_with = |context| -> Result<std::collections::BTreeMap<String, HorizonMae>> {
        Ok([
            (
                "in_dist".to_string(),
                horizon_mae(&model, &in_dist, context)?,
            ),
            (
                "zero_shot".to_string(),
                horizon_mae(&model, &zero, context)?,
            ),
        ]
        .into())
    };
    let mae = mae_with(RolloutContext::Refreshed)?;
    let mae_fixed_context = mae_with(RolloutContext::Fixed)?;
    let zero_thetas = identify(&model, &zero)?;
    Ok(EvalReport {
        variant: model.config.variant.name().into(),
        theta_source: if model.config.variant.physics() {
            "parameter head".into()
        } else {
            "nominal (no parameter head)".into()
        },
        in_dist: id_metrics(&model, &in_dist)?,
        zero_shot: summarise(&zero, &zero_thetas, |_| true),
        zero_shot_by_vehicle: by_vehicle(&zero, &zero_thetas),
        mae,
        mae_fixed_context,
    })
}

/// `egodyn eval --trace FILE`: θ̂ over the first zero-shot episode of `vehicle`, step by step
/// through the online identifier, as CSV (step, time, θ̂…, θ*…).
pub fn trace_csv(weights: &Path, data: Option<&Path>, vehicle: &str) -> Result<String> {
    let (model, info) = load_egodyn_run(weights)?;
    let train = data.map_or_else(|| PathBuf::from(&info.data), Path::to_path_buf);
    let (_, zero_path) = eval_paths(&train);
    let zero = load_data(&zero_path)?;
    let Some(ep) = zero
        .episodes
        .iter()
        .find(|e| e.vehicle.eq_ignore_ascii_case(vehicle))
    else {
        bail!("no episode of `{vehicle}` in {}", zero_path.display());
    };
    let mut csv = String::from("step,time_s");
    for prefix in ["hat", "true"] {
        for name in Theta::NAMES {
            csv.push_str(&format!(",{name}_{prefix}"));
        }
    }
    csv.push('\n');
    let mut online = OnlineIdentifier::new();
    for t in 0..ep.len {
        let i = ep.start + t;
        let previous = if t == 0 {
            [0.0; 2]
        } else {
            zero.actions[i - 1]
        };
        let id = online.push(&model, zero.states[i], previous)?;
        csv.push_str(&format!("{t},{:.1}", t as f64 * 0.1));
        for v in id.theta_hat.iter().chain(&ep.theta) {
            csv.push_str(&format!(",{v}"));
        }
        csv.push('\n');
    }
    Ok(csv)
}

/// A readable table of an [`EvalReport`].
pub fn format_eval(r: &EvalReport) -> String {
    let mut s = format!(
        "ego-dynamics eval, variant {} (θ̂ from the {})\n",
        r.variant, r.theta_source
    );
    let sets = [
        ("in-dist".to_string(), &r.in_dist),
        ("zero-shot".into(), &r.zero_shot),
    ];
    let vehicles = r
        .zero_shot_by_vehicle
        .iter()
        .map(|(v, m)| (format!("zero-shot, {v} alone"), m));
    for (name, m) in sets.into_iter().chain(vehicles) {
        s.push_str(&format!(
            "{name}: {} episodes, rel err {:.3}, log-MSE {:.3}, consistency {:.3}\n ",
            m.episodes, m.rel_err, m.log_mse, m.consistency
        ));
        for (p, v) in &m.rel_err_per_param {
            s.push_str(&format!(" {p} {v:.3}"));
        }
        s.push_str("\n  identifiable combinations:");
        for (p, v) in &m.rel_err_combinations {
            s.push_str(&format!(" {p} {v:.3}"));
        }
        s.push('\n');
    }
    let runs = [("refreshed ψ", &r.mae), ("fixed ψ", &r.mae_fixed_context)];
    for (name, m) in runs
        .iter()
        .flat_map(|(c, m)| m.iter().map(move |(n, v)| (format!("{n}, {c}"), v)))
    {
        s.push_str(&format!(
            "MAE {name} (normalised): H1 {:.4} H3 {:.4} H5 {:.4} (H5/H1 {:.2}) over {} origins\n",
            m.h1,
            m.h3,
            m.h5,
            m.h5 / m.h1.max(1e-12),
            m.origins
        ));
    }
    s
}
