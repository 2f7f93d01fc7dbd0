//! The evaluation metrics that more than one command computes: the ego-dynamics module's
//! identification metrics ([`id_metrics`]) and open-loop prediction MAE ([`horizon_mae`]), and
//! the world model's BEV reconstruction, KL and imagination figures on held-out sequences
//! ([`split_metrics`]).

use anyhow::Result;
use candle_core::{Device, Tensor};
use dynadreamer_core::egodyn::{EgoDynamics, RolloutContext, STATE_DIM, THETA_DIM};
use dynadreamer_core::metrics;
use dynadreamer_core::replay::Dataset;
use dynadreamer_core::sim::fleet::Theta;
use dynadreamer_core::wm::model::{ContextInput, WarmUp, WmBatch, WmConfig, WorldModel};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use dynadreamer_core::replay::sampler::SequenceSampler;

/// Identification metrics of one evaluation set.
#[derive(Clone, Debug, Default, Serialize)]
pub struct IdMetrics {
    pub episodes: usize,
    pub windows: usize,
    /// Mean over episodes of the per-window relative error, per parameter and averaged.
    pub rel_err_mean: f64,
    pub rel_err_per_param: std::collections::BTreeMap<String, f64>,
    /// The same mean relative error for the ODE's identifiable combinations
    /// ([`Theta::COMBINATION_NAMES`]): how well the motion itself is identified, apart from
    /// the common scale of m, Iz, Cf and Cr, which in the ODE's linear regime only the prior
    /// can supply.
    pub rel_err_combinations: std::collections::BTreeMap<String, f64>,
    pub rel_err: f64,
    pub log_mse: f64,
    /// Standard deviation of the per-episode relative error across episodes.
    pub consistency: f64,
    /// Per parameter, [mean, std] over episodes of θ* and of the episode's mean θ̂ (the paper's
    /// Table tab:param_detail).
    pub truth: std::collections::BTreeMap<String, [f64; 2]>,
    pub predicted: std::collections::BTreeMap<String, [f64; 2]>,
}

/// Prediction metrics at horizons 1, 3, 5: normalised MAE (mean over components of
/// |x̂ − x| / s) and per-component MAE in physical units.
#[derive(Clone, Debug, Default, Serialize)]
pub struct HorizonMae {
    pub h1: f64,
    pub h3: f64,
    pub h5: f64,
    pub per_component: std::collections::BTreeMap<String, [f64; 3]>,
    pub origins: usize,
}

const STATE_NAMES: [&str; STATE_DIM] = ["vx", "vy", "ax", "ay", "yaw_rate", "yaw_accel"];
const CHUNK: usize = 512;

/// θ̂ for every step of `data` that has a full window (t ≥ K − 1), by episode.
pub(crate) fn identify(model: &EgoDynamics, data: &Dataset) -> Result<Vec<Vec<[f32; THETA_DIM]>>> {
    let k = model.config.window;
    let mut out = Vec::new();
    for ep in &data.episodes {
        let steps: Vec<usize> = (ep.start + k - 1..ep.start + ep.len).collect();
        let mut thetas = Vec::new();
        for chunk in steps.chunks(CHUNK) {
            let (mut ws, mut wa) = (Vec::new(), Vec::new());
            for &i in chunk {
                data.window_into(i, k, &mut ws, &mut wa);
            }
            let b = chunk.len();
            let states = Tensor::from_vec(ws, (b, k, STATE_DIM), model.device())?;
            let actions = Tensor::from_vec(wa, (b, k, 2), model.device())?;
            let enc = model.encode(&states, &actions)?;
            for row in enc.theta_hat.to_vec2::<f32>()? {
                thetas.push(std::array::from_fn(|j| row[j]));
            }
        }
        out.push(thetas);
    }
    Ok(out)
}

pub fn id_metrics(model: &EgoDynamics, data: &Dataset) -> Result<IdMetrics> {
    Ok(summarise(data, &identify(model, data)?, |_| true))
}

/// The identification metrics of each vehicle of `data` alone, by name, from θ̂ by step.
pub(crate) fn by_vehicle(
    data: &Dataset,
    thetas: &[Vec<[f32; THETA_DIM]>],
) -> std::collections::BTreeMap<String, IdMetrics> {
    let names: std::collections::BTreeSet<&str> =
        data.episodes.iter().map(|e| e.vehicle.as_str()).collect();
    names
        .into_iter()
        .map(|name| {
            let metrics = summarise(data, thetas, |e| e.vehicle == name);
            (name.to_string(), metrics)
        })
        .collect()
}

/// The identification metrics of the episodes of `data` that `keep` accepts, from their θ̂ by
/// step (`identify`).
pub(crate) fn summarise(
    data: &Dataset,
    thetas: &[Vec<[f32; THETA_DIM]>],
    keep: impl Fn(&dynadreamer_core::replay::EpisodeInfo) -> bool,
) -> IdMetrics {
    let mut per_episode = Vec::new();
    let mut per_param = [0.0f64; THETA_DIM];
    let mut per_combination = [0.0f64; 4];
    let mut log_mse = Vec::new();
    let mut windows = 0;
    let mut counted = 0;
    let mut truths: [Vec<f64>; THETA_DIM] = Default::default();
    let mut predictions: [Vec<f64>; THETA_DIM] = Default::default();
    for (ep, est) in data.episodes.iter().zip(thetas) {
        if est.is_empty() || !keep(ep) {
            continue;
        }
        counted += 1;
        windows += est.len();
        for k in 0..THETA_DIM {
            truths[k].push(ep.theta[k] as f64);
            predictions[k].push(est.iter().map(|t| t[k] as f64).sum::<f64>() / est.len() as f64);
        }
        let mut ep_param = [0.0f64; THETA_DIM];
        let mut ep_log = 0.0;
        for t in est {
            let r = metrics::relative_errors(t, &ep.theta);
            for k in 0..THETA_DIM {
                ep_param[k] += r[k] / est.len() as f64;
            }
            ep_log += metrics::log_mse(t, &ep.theta) / est.len() as f64;
            let r =
                metrics::relative_errors(&Theta::combinations(t), &Theta::combinations(&ep.theta));
            for k in 0..4 {
                per_combination[k] += r[k] / est.len() as f64;
            }
        }
        for k in 0..THETA_DIM {
            per_param[k] += ep_param[k];
        }
        per_episode.push(ep_param.iter().sum::<f64>() / THETA_DIM as f64);
        log_mse.push(ep_log);
    }
    let n = counted.max(1) as f64;
    let rel = metrics::mean(&per_episode);
    IdMetrics {
        episodes: counted,
        windows,
        rel_err_mean: rel,
        rel_err_per_param: Theta::NAMES
            .iter()
            .zip(per_param)
            .map(|(name, v)| (name.to_string(), v / n))
            .collect(),
        rel_err_combinations: Theta::COMBINATION_NAMES
            .iter()
            .zip(per_combination)
            .map(|(name, v)| (name.to_string(), v / n))
            .collect(),
        rel_err: rel,
        log_mse: metrics::mean(&log_mse),
        consistency: metrics::std_dev(&per_episode),
        truth: mean_std_by_name(&truths),
        predicted: mean_std_by_name(&predictions),
    }
}

fn mean_std_by_name(
    values: &[Vec<f64>; THETA_DIM],
) -> std::collections::BTreeMap<String, [f64; 2]> {
    Theta::NAMES
        .iter()
        .zip(values)
        .map(|(name, v)| (name.to_string(), [metrics::mean(v), metrics::std_dev(v)]))
        .collect()
}

/// Normalised and per-component MAE of open-loop rollouts from every origin of `data` with a
/// full window and five valid next states.
pub fn horizon_mae(
    model: &EgoDynamics,
    data: &Dataset,
    context: RolloutContext,
) -> Result<HorizonMae> {
    let k = model.config.window;
    let horizon = 5;
    let scale = model.norm.state_scale;
    // Origins whose next five states are all valid.
    let origins: Vec<usize> = data
        .origins()
        .into_iter()
        .filter(|&i| {
            let ep = data.episode(i);
            i + horizon < ep.start + ep.len && (1..=horizon).all(|h| data.valid[i + h] == 1)
        })
        .collect();
    let mut sums = [[0.0f64; STATE_DIM]; 5];
    for chunk in origins.chunks(CHUNK) {
        let batch = data.batch(chunk, k, horizon, model.device())?;
        let enc = model.encode(&batch.window_states, &batch.window_actions)?;
        let pred = model.rollout_with(&enc, &batch, horizon, context)?;
        let err = (pred - &batch.targets)?.abs()?.to_vec3::<f32>()?;
        for sample in err {
            for (h, row) in sample.iter().enumerate() {
                for c in 0..STATE_DIM {
                    sums[h][c] += row[c] as f64;
                }
            }
        }
    }
    let n = origins.len().max(1) as f64;
    let normed = |h: usize| -> f64 {
        (0..STATE_DIM)
            .map(|c| sums[h][c] / n / scale[c] as f64)
            .sum::<f64>()
            / STATE_DIM as f64
    };
    Ok(HorizonMae {
        h1: normed(0),
        h3: normed(2),
        h5: normed(4),
        per_component: STATE_NAMES
            .iter()
            .enumerate()
            .map(|(c, name)| {
                (
                    name.to_string(),
                    [sums[0][c] / n, sums[2][c] / n, sums[4][c] / n],
                )
            })
            .collect(),
        origins: origins.len(),
    })
}

/// Metrics of one held-out set.
#[derive(Clone, Debug, Default, Serialize)]
pub struct WmSplitMetrics {
    pub sequences: usize,
    /// Mean KL(posterior ‖ prior) per step (what L_dyn penalises) and KL(prior ‖ posterior).
    pub kl: f64,
    pub kl_prior_posterior: f64,
    /// Reconstruction of the posterior sample: PSNR (dB, pixels in [0, 1]) and MAE.
    pub psnr: f64,
    pub mae: f64,
    pub reward_mae: f64,
    /// Open-loop imagination from 8 context frames with the logged actions: PSNR at horizons.
    pub imagination_psnr: std::collections::BTreeMap<String, f64>,
}

fn psnr(a: &Tensor, b: &Tensor) -> Result<f64> {
    let mse = (a.clamp(0f32, 1f32)? - b)?
        .sqr()?
        .mean_all()?
        .to_scalar::<f32>()? as f64;
    Ok(dynadreamer_core::metrics::image::psnr_of_mse(mse))
}

pub(crate) const K_CTX: usize = 8;
pub(crate) const HORIZONS: [usize; 4] = [1, 5, 10, 16];
/// Steps of one evaluation sequence: K_ctx real ones, then the longest horizon imagined. A
/// world model trained on shorter sequences cannot be evaluated on it.
pub const EVAL_STEPS: usize = K_CTX + HORIZONS[HORIZONS.len() - 1];

/// Whether a world model was trained on sequences as long as the evaluation's.
pub fn evaluable(config: &WmConfig) -> bool {
    config.seq_len >= EVAL_STEPS
}

pub fn split_metrics(
    wm: &WorldModel,
    data: &dynadreamer_core::replay::Dataset,
    egodyn: Option<&dynadreamer_core::egodyn::EgoDynamics>,
    sequences: usize,
    rng: &mut ChaCha8Rng,
) -> Result<WmSplitMetrics> {
    use dynadreamer_core::wm::dist::{categorical_kl, straight_through_sample, unimix_probs};
    let device = Device::Cpu;
    let horizon = EVAL_STEPS - K_CTX;
    if !evaluable(&wm.config) {
        anyhow::bail!(
            "the evaluation runs {K_CTX} context steps and {horizon} imagined ones, past the \
             {} steps this world model was trained on (wm.seq_len); train with seq_len ≥ \
             {EVAL_STEPS}",
            wm.config.seq_len,
        );
    }
    let config = WmConfig {
        seq_len: K_CTX + horizon,
        batch: 1,
        ..wm.config.clone()
    };
    let sampler = SequenceSampler::new(data, &config, egodyn)?;
    let tk = &config.tokenizer;
    let mut m = WmSplitMetrics {
        sequences,
        ..Default::default()
    };
    let mut imagined = vec![0.0f64; HORIZONS.len()];
    for _ in 0..sequences {
        let starts = sampler.random_starts(1, rng)?;
        let batch = sampler.batch(&starts, &config, &device)?;
        let t = config.seq_len;
        let frames = batch.images.reshape((t, 3, tk.image, tk.image))?;
        // Teacher-forced: posterior, reconstruction, prior of the next step, reward.
        let posterior = unimix_probs(&wm.tokenizer.encode(&frames)?, config.unimix)?;
        let z = straight_through_sample(&posterior, rng)?.reshape((1, t, tk.latent()))?;
        let decoded = wm.tokenizer.decode(&z.reshape((t, tk.latent()))?)?;
        m.psnr += psnr(&decoded, &frames)? / sequences as f64;
        m.mae += (decoded.clamp(0f32, 1f32)? - &frames)?
            .abs()?
            .mean_all()?
            .to_scalar::<f32>()? as f64
            / sequences as f64;
        let tokens = wm.embed(&z, &batch.actions, batch.psi.as_ref())?;
        let h = wm.sequence(&tokens, batch.psi.as_ref(), &mut Default::default())?;
        let prior = wm.prior(&h.narrow(1, 0, t - 1)?)?.squeeze(0)?;
        let post_next = posterior.narrow(0, 1, t - 1)?;
        m.kl += categorical_kl(&post_next, &prior)?
            .mean_all()?
            .to_scalar::<f32>()? as f64
            / sequences as f64;
        m.kl_prior_posterior += categorical_kl(&prior, &post_next)?
            .mean_all()?
            .to_scalar::<f32>()? as f64
            / sequences as f64;
        // Over the steps with a successor (not a window's final observation of its episode).
        let (reward, _) = wm.reward_and_continue(&h)?;
        let reward = reward.flatten_all()?.to_vec1::<f32>()?;
        let has_successor = batch.transition_mask.flatten_all()?.to_vec1::<f32>()?;
        let (error, count) = reward
            .iter()
            .zip(&batch.rewards)
            .zip(&has_successor)
            .filter(|(_, &valid)| valid > 0.5)
            .fold((0.0f64, 0usize), |(e, n), ((p, r), _)| {
                (e + (p - r).abs() as f64, n + 1)
            });
        m.reward_mae += error / count.max(1) as f64 / sequences as f64;
        let out = open_loop(wm, data, egodyn, &batch, starts[0], horizon, rng)?;
        for (j, &hz) in HORIZONS.iter().enumerate() {
            let z = &out.latents[hz - 1];
            let frame = wm.tokenizer.decode(z)?;
            let truth = frames.narrow(0, K_CTX + hz - 1, 1)?;
            imagined[j] += psnr(&frame, &truth)? / sequences as f64;
        }
    }
    m.imagination_psnr = HORIZONS
        .iter()
        .zip(imagined)
        .map(|(h, v)| (format!("h{h}"), v))
        .collect();
    Ok(m)
}

/// Open-loop imagination of one sequence: K_CTX real frames, then the prior under the logged
/// actions, with ψ following Eq. online-ctx from the last context window (the ego-dynamics
/// module rolls the imagined ego state forward under the same actions).
pub(crate) fn open_loop(
    wm: &WorldModel,
    data: &dynadreamer_core::replay::Dataset,
    egodyn: Option<&dynadreamer_core::egodyn::EgoDynamics>,
    batch: &WmBatch,
    start: usize,
    horizon: usize,
    rng: &mut ChaCha8Rng,
) -> Result<dynadreamer_core::wm::model::Imagined> {
    let device = Device::Cpu;
    let t = batch.actions.dim(1)?;
    let (ctx_frames, ctx_actions, ctx_psi) = batch.prefix(K_CTX)?;
    let logged = batch.actions.clone();
    let mut ego_ctx = match (egodyn, batch.psi.is_some()) {
        (Some(e), true) => {
            let k = e.config.window;
            let (mut ws, mut wa) = (Vec::new(), Vec::new());
            data.window_into(start + K_CTX - 1, k, &mut ws, &mut wa);
            Some(e.imagination_start(
                &Tensor::from_vec(ws, (1, k, 6), &device)?,
                &Tensor::from_vec(wa, (1, k, 2), &device)?,
            )?)
        }
        _ => None,
    };
    let mut step = 0usize;
    Ok(wm.imagine(
        WarmUp {
            context: ContextInput::Frames(&ctx_frames),
            actions: &ctx_actions,
            psi: ctx_psi.as_ref(),
        },
        horizon,
        rng,
        |_h, _z, _psi| {
            let a = logged.narrow(1, (K_CTX + step).min(t - 1), 1)?.squeeze(1)?;
            step += 1;
            Ok(a)
        },
        |p, a, alive| match (&mut ego_ctx, egodyn) {
            (Some(ctx), Some(e)) => {
                *ctx = e.imagine_step(ctx, a, Some(alive))?;
                Ok(ctx.psi.clone())
            }
            _ => Ok(p.clone()),
        },
    )?)
}
