//! `dynadreamer export --run DIR --out DIR`: what the browser demo loads from a trained run —
//! the world model, the actor (the critics are training-only), the ego-dynamics module with its
//! normalisation scales as safetensors (optionally f16 to halve the download), the
//! `core::demo::ModelCard` as `config.json`, the training config and the run's eval.json.

use std::path::Path;

use anyhow::{Context, Result};
use candle_core::{DType, Tensor};
use serde::Serialize;

#[derive(Clone, Debug, Serialize)]
pub struct ExportReport {
    pub files: Vec<(String, u64)>,
    pub dtype: String,
    pub env_steps: usize,
}

fn rewrite(from: &Path, to: &Path, keep: impl Fn(&str) -> bool, dtype: DType) -> Result<()> {
    let bytes = std::fs::read(from).with_context(|| format!("reading {}", from.display()))?;
    let tensors = candle_core::safetensors::load_buffer(&bytes, &candle_core::Device::Cpu)?;
    let mut kept: Vec<(String, Tensor)> = tensors
        .into_iter()
        .filter(|(name, _)| keep(name))
        .map(|(name, t)| {
            let t = if t.dtype() == DType::F32 {
                t.to_dtype(dtype)?
            } else {
                t
            };
            Ok((name, t))
        })
        .collect::<candle_core::Result<_>>()?;
    kept.sort_by(|a, b| a.0.cmp(&b.0));
    let views: Vec<(&str, &Tensor)> = kept.iter().map(|(k, t)| (k.as_str(), t)).collect();
    std::fs::write(to, safetensors::serialize(views, None)?)?;
    Ok(())
}

pub fn export(run: &Path, out: &Path, half: bool) -> Result<ExportReport> {
    // Loading the run first checks that every file is complete and matches the config.
    let trained = crate::eval_cmd::load_run(run)?;
    std::fs::create_dir_all(out)?;
    let dtype = if half { DType::F16 } else { DType::F32 };
    let ckpt = run.join("checkpoint");
    rewrite(
        &ckpt.join("wm.safetensors"),
        &out.join("wm.safetensors"),
        |_| true,
        dtype,
    )?;
    rewrite(
        &ckpt.join("agent.safetensors"),
        &out.join("actor.safetensors"),
        |name| name.starts_with("actor."),
        dtype,
    )?;
    if trained.ego.is_some() {
        // The normalisation scales stay f32: they are few and set the physics' units.
        rewrite(
            &ckpt.join("egodyn.safetensors"),
            &out.join("egodyn.safetensors"),
            |_| true,
            DType::F32,
        )?;
    }
    let card = dynadreamer_core::demo::ModelCard {
        wm: trained.config.wm.clone(),
        agent: trained.config.agent.clone(),
        egodyn: trained.ego.as_ref().map(|e| e.config.clone()),
        scenario: trained.config.run.scenario.clone(),
        env_steps: trained.env_steps,
    };
    std::fs::write(
        out.join("config.json"),
        serde_json::to_string_pretty(&card)?,
    )?;
    // The whole training config, for the record.
    std::fs::write(out.join("train.toml"), trained.config.to_toml()?)?;
    if run.join("eval.json").exists() {
        std::fs::copy(run.join("eval.json"), out.join("eval.json"))?;
    }
    let mut files = Vec::new();
    for entry in std::fs::read_dir(out)? {
        let entry = entry?;
        files.push((
            entry.file_name().to_string_lossy().into_owned(),
            entry.metadata()?.len(),
        ));
    }
    files.sort();
    Ok(ExportReport {
        files,
        dtype: format!("{dtype:?}").to_lowercase(),
        env_steps: trained.env_steps,
    })
}
