//! A training run's checkpoint folder: the world model, the agent, the optimiser moments, the
//! replay, the identifier trained online and the expert's labels, written atomically next to
//! the previous checkpoint, and read back in full before anything is applied.

use std::collections::HashMap;
use std::path::Path;

use anyhow::{bail, Context, Result};
use candle_core::{Device, Tensor};
use dynadreamer_core::agent::Agent;
use dynadreamer_core::egodyn::train::Trainer;
use dynadreamer_core::nn::Params;
use dynadreamer_core::optim::Adam;
use dynadreamer_core::replay::Dataset;

use crate::run_dir::{read_safetensors, read_state, write_safetensors, LoopState};

/// The checkpoint file of the expert's actions at the demonstration steps.
const DEMONSTRATIONS_FILE: &str = "demonstrations.safetensors";
/// The modules a checkpoint saves.
pub(crate) struct Modules<'a> {
    pub(crate) wm_params: &'a Params,
    pub(crate) wm_opt: &'a Adam,
    pub(crate) agent: &'a Agent,
    pub(crate) ego: Option<&'a Trainer>,
    pub(crate) replay: &'a Dataset,
    /// The expert's action at each labelled step: the replay's first steps.
    pub(crate) demonstration_labels: &'a [[f32; 2]],
}

/// Writes `out/checkpoint` atomically: into `checkpoint.tmp`, then renamed over the old one.
pub(crate) fn save_checkpoint(out: &Path, state: &LoopState, m: Modules<'_>) -> Result<()> {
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
pub(crate) struct Restored {
    pub(crate) state: LoopState,
    pub(crate) wm: HashMap<String, Tensor>,
    pub(crate) agent: HashMap<String, Tensor>,
    pub(crate) optim: HashMap<String, Tensor>,
    pub(crate) replay: Dataset,
    pub(crate) egodyn: Option<Vec<u8>>,
    pub(crate) demonstration_labels: Vec<[f32; 2]>,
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
pub(crate) fn latest_checkpoint(out: &Path) -> Result<Option<Restored>> {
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
