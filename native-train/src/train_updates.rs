//! The updates of one training step that do not touch the loop's state: a world-model step on
//! a replay batch (Eq. `eq:dd-loss`, with the identifier's own update when it trains online),
//! the behaviour-cloning rows of that batch, and the world-model losses as a metrics line.

use anyhow::Result;
use candle_core::{Device, Tensor};
use dynadreamer_core::egodyn::train::{Trainer, UpdateLosses};
use dynadreamer_core::egodyn::{EgoDynConfig, EgoDynamics, Normaliser};
use dynadreamer_core::optim::{clip_scale, grad_norm, Adam};
use dynadreamer_core::replay::sampler::SequenceSampler;
use dynadreamer_core::replay::Dataset;
use dynadreamer_core::wm::model::{previous_hidden, WmBatch, WmLosses, WorldModel, GRAD_CLIP};
use rand_chacha::ChaCha8Rng;

use crate::config::TrainConfig;

/// The world-model losses of a log line; `privileged` only for a model with that head.
pub(crate) fn wm_metrics(
    l: &WmLosses,
    grad_norm: f64,
    privileged: bool,
) -> Result<serde_json::Value> {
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
pub(crate) struct WmStep {
    /// The replay step each of the batch's sequences starts at.
    pub(crate) starts: Vec<usize>,
    pub(crate) batch: WmBatch,
    pub(crate) losses: WmLosses,
    pub(crate) grad_norm: f64,
    pub(crate) ego: Option<UpdateLosses>,
}

/// Draws a batch and takes one world-model step. The ego-dynamics module is made on first use:
/// the pretrained one, or one trained from scratch on the replay over `planned` updates.
pub(crate) fn world_model_step(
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
    wm_opt.step_scaled(&grads, clip_scale(norm, GRAD_CLIP))?;
    Ok(WmStep {
        starts,
        batch,
        losses,
        grad_norm: norm,
        ego: ego_losses,
    })
}

/// The actor's features (`WorldModel::actor_features` of z_t, h_{t−1} and ψ_t; N, F) and the expert's
/// actions (N, 2) at the batch's demonstration steps (replay steps below `labels.len()`) that
/// have a successor; a sequence's first step counts only where it starts its episode (there
/// h_{−1} = 0 is right). None when the batch holds no such step.
pub(crate) fn demonstration_rows(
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
    let psi = step
        .batch
        .psi
        .as_ref()
        .map(|p| p.to_dtype(f32))
        .transpose()?;
    let features = wm.actor_features(&z, &previous_hidden(&h)?, psi.as_ref())?;
    let features = features.reshape((b * t, features.dim(2)?))?;
    let n = rows.len();
    let index = Tensor::from_vec(rows, n, device)?;
    Ok(Some((
        features.index_select(&index, 0)?,
        Tensor::from_vec(actions, (n, 2), device)?,
    )))
}
