//! Run folders and the files in them: atomic writes, the logged-driving data files and their
//! evaluation files, the ego-dynamics run loader ([`load_egodyn_run`]), the trained-agent run
//! loader ([`load_trained_run`]), and a training checkpoint's `state.json` ([`LoopState`]) and
//! safetensors files.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use candle_core::{Device, Tensor};
use dynadreamer_core::agent::Agent;
use dynadreamer_core::egodyn::{EgoDynConfig, EgoDynamics};
use dynadreamer_core::nn::Params;
use dynadreamer_core::replay::Dataset;
use dynadreamer_core::wm::model::WorldModel;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::config::TrainConfig;

/// Writes through a temporary file and a rename, so a killed run leaves no half file.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = path.with_extension("partial");
    std::fs::write(&tmp, bytes).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("renaming to {}", path.display()))?;
    Ok(())
}

/// The evaluation files written next to a training file `FILE`: `FILE.eval` (training-pool
/// vehicles, other seeds) and `FILE.zero-shot` (Fusorosa and Microlino).
pub fn eval_paths(train: &Path) -> (PathBuf, PathBuf) {
    let stem = train.with_extension("");
    (
        stem.with_extension("eval.safetensors"),
        stem.with_extension("zero-shot.safetensors"),
    )
}

/// The episodes of every file in `paths`, in order, without their BEV frames: the module reads
/// none, and files with and without them can then mix.
pub fn load_files(paths: &[PathBuf]) -> Result<Dataset> {
    let mut all: Option<Dataset> = None;
    for path in paths {
        let mut d = load_data(path)?;
        d.frames = Vec::new();
        d.frame_size = 0;
        match &mut all {
            None => all = Some(d),
            Some(all) => all.append(d),
        }
    }
    all.ok_or_else(|| anyhow::anyhow!("no data file given"))
}

pub fn load_data(path: &Path) -> Result<Dataset> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    Dataset::from_safetensors(&bytes).with_context(|| format!("in {}", path.display()))
}

/// What a training run leaves in its folder besides the weights.
#[derive(Clone, Debug, Serialize, serde::Deserialize)]
pub struct RunInfo {
    pub config: EgoDynConfig,
    pub data: String,
    /// Further training files beside `data`.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub more_data: Vec<String>,
    pub seconds: f64,
    pub final_aux: f32,
    pub final_param: f32,
    /// The learnt actuator time constants `tau_*` (s) and the drive and brake gains on a_max
    /// (1 unless learnt), when the model has the lags.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub actuators: Option<std::collections::BTreeMap<String, f32>>,
}

/// Loads a trained module from its run folder.
pub fn load_egodyn_run(dir: &Path) -> Result<(EgoDynamics, RunInfo)> {
    if dir.is_file() {
        bail!(
            "{} is a file: an ego-dynamics run is the folder that `egodyn train --out` wrote \
             (run.json and weights.safetensors), e.g. results/egodyn/scaled-pool/scaled",
            dir.display()
        );
    }
    let info: RunInfo = serde_json::from_str(
        &std::fs::read_to_string(dir.join("run.json"))
            .with_context(|| format!("reading {}/run.json", dir.display()))?,
    )
    .with_context(|| format!("parsing {}/run.json", dir.display()))?;
    let bytes = std::fs::read(dir.join("weights.safetensors"))
        .with_context(|| format!("reading {}/weights.safetensors", dir.display()))?;
    let model = EgoDynamics::from_safetensors(info.config.clone(), &bytes, &Device::Cpu)?;
    Ok((model, info))
}

/// A trained run's modules, from `run/checkpoint`.
pub struct TrainedRun {
    pub config: TrainConfig,
    pub env_steps: usize,
    pub wm: WorldModel,
    pub agent: Agent,
    pub ego: Option<EgoDynamics>,
}

/// Loads a trained run's config and modules from its folder (`config.toml`, `checkpoint`).
pub fn load_trained_run(run: &Path) -> Result<TrainedRun> {
    let config = TrainConfig::from_toml(
        &std::fs::read_to_string(run.join("config.toml"))
            .with_context(|| format!("{} is not a run folder", run.display()))?,
    )?;
    let dir = run.join("checkpoint");
    let state = read_state(&dir)
        .with_context(|| format!("{} has no readable checkpoint", run.display()))?;
    let env_steps = state.env_steps;
    let device = Device::Cpu;
    let load = |name: &str| -> Result<Params> {
        Ok(Params::loaded(read_safetensors(&dir.join(name))?, &device))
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

/// Everything of a run that is not a weight, a moment or the replay: counters, streams, the
/// return normaliser, time spent (`checkpoint/state.json`).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub(crate) struct LoopState {
    pub(crate) env_steps: usize,
    pub(crate) updates: usize,
    /// Pretraining updates done (states written before MoDem's recipe read as 0).
    #[serde(default)]
    pub(crate) pretrain_updates: usize,
    pub(crate) episode: u64,
    pub(crate) returns: Vec<f64>,
    pub(crate) noise: [f64; 2],
    pub(crate) rng: ChaCha8Rng,
    pub(crate) wm_rng: ChaCha8Rng,
    pub(crate) actor_rng: ChaCha8Rng,
    pub(crate) seconds: f64,
    pub(crate) seconds_env: f64,
    pub(crate) seconds_wm: f64,
    pub(crate) seconds_agent: f64,
    pub(crate) wm_adam_step: usize,
    pub(crate) actor_adam_step: usize,
    pub(crate) critic_adam_step: usize,
    pub(crate) normaliser: dynadreamer_core::agent::returns::ReturnNormaliser,
    pub(crate) agent_updates: usize,
    /// The ego-dynamics trainer, once created: its config (with the scales it fixed), update
    /// count, sampler stream and Adam step.
    pub(crate) egodyn: Option<(EgoDynConfig, usize, ChaCha8Rng, usize)>,
}

pub(crate) fn write_safetensors(path: &Path, tensors: Vec<(String, Tensor)>) -> Result<()> {
    let views: Vec<(&str, &Tensor)> = tensors.iter().map(|(k, t)| (k.as_str(), t)).collect();
    std::fs::write(path, safetensors::serialize(views, None)?)?;
    Ok(())
}

pub(crate) fn read_safetensors(path: &Path) -> Result<std::collections::HashMap<String, Tensor>> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    candle_core::safetensors::load_buffer(&bytes, &Device::Cpu)
        .with_context(|| format!("{} is truncated or not safetensors", path.display()))
}

/// Sets every parameter of `params` from `tensors` (same names and shapes).
pub(crate) fn load_into(
    params: &Params,
    tensors: &std::collections::HashMap<String, Tensor>,
) -> Result<()> {
    for (name, var) in params.vars() {
        let t = dynadreamer_core::nn::weight_named(tensors, &name)?;
        if t.dims() != var.dims() {
            bail!(
                "checkpoint: `{name}` has shape {:?}, the model needs {:?}",
                t.dims(),
                var.dims()
            );
        }
        var.set(t)?;
    }
    Ok(())
}

/// A checkpoint's `state.json`.
pub(crate) fn read_state(dir: &Path) -> Result<LoopState> {
    let state_path = dir.join("state.json");
    serde_json::from_slice(&std::fs::read(&state_path)?)
        .with_context(|| format!("{}: truncated or invalid", state_path.display()))
}

/// The networks of an export folder (`dynadreamer export`): config.json, wm, actor and egodyn
/// safetensors (actor and egodyn optional, as in the page).
pub fn load_export(dir: &Path) -> Result<dynadreamer_core::demo::Models> {
    let read = |name: &str| std::fs::read(dir.join(name));
    let config = read("config.json").with_context(|| format!("{}/config.json", dir.display()))?;
    let card: dynadreamer_core::demo::ModelCard = serde_json::from_slice(&config)
        .with_context(|| format!("{}/config.json", dir.display()))?;
    let wm = read("wm.safetensors").with_context(|| format!("{}/wm.safetensors", dir.display()))?;
    let actor = read("actor.safetensors").ok();
    let ego = read("egodyn.safetensors").ok();
    Ok(dynadreamer_core::demo::Models::from_bytes(
        card,
        &wm,
        actor.as_deref(),
        ego.as_deref(),
    )?)
}
