//! `dynadreamer export --run DIR --out DIR`: what the browser demo loads from a trained run —
//! the world model, the actor (the critics are training-only), the ego-dynamics module with its
//! normalisation scales as safetensors (optionally f16 to halve the download, and the world
//! model's largest matrices as per-row 8-bit, `core::quant`), the `core::demo::ModelCard` as
//! `config.json`, the training config and the run's eval.json.

use std::path::Path;

use anyhow::{Context, Result};
use candle_core::{DType, Tensor};
use serde::Serialize;

#[derive(Clone, Debug, Serialize)]
pub struct ExportReport {
    pub files: Vec<(String, u64)>,
    pub dtype: String,
    /// Matrices of at least this many entries were stored as per-row 8-bit.
    pub q8_min_entries: Option<usize>,
    pub env_steps: usize,
}

/// How exported weights are stored.
#[derive(Clone, Copy, Debug)]
pub struct Precision {
    /// f16 instead of f32.
    pub half: bool,
    /// World-model matrices with at least this many entries as per-row 8-bit.
    pub q8_min_entries: Option<usize>,
}

/// Matrices of at least 2^20 entries: at the `cpu` preset the tokenizer's latent → feature
/// map and its mirror.
pub const Q8_MIN_ENTRIES: usize = 1 << 20;

fn rewrite(
    from: &Path,
    to: &Path,
    keep: impl Fn(&str) -> bool,
    dtype: DType,
    q8_min_entries: Option<usize>,
) -> Result<()> {
    let bytes = std::fs::read(from).with_context(|| format!("reading {}", from.display()))?;
    let tensors = candle_core::safetensors::load_buffer(&bytes, &candle_core::Device::Cpu)?;
    let mut kept: Vec<(String, Tensor)> = Vec::new();
    for (name, t) in tensors.into_iter().filter(|(name, _)| keep(name)) {
        let large = q8_min_entries.is_some_and(|n| t.rank() == 2 && t.elem_count() >= n);
        if large {
            let (q, scale) = dynadreamer_core::quant::quantise_rows(&t)?;
            kept.push((format!("{name}{}", dynadreamer_core::quant::Q8_SUFFIX), q));
            kept.push((
                format!("{name}{}", dynadreamer_core::quant::SCALE_SUFFIX),
                scale,
            ));
        } else if t.dtype() == DType::F32 {
            kept.push((name, t.to_dtype(dtype)?));
        } else {
            kept.push((name, t));
        }
    }
    kept.sort_by(|a, b| a.0.cmp(&b.0));
    let views: Vec<(&str, &Tensor)> = kept.iter().map(|(k, t)| (k.as_str(), t)).collect();
    std::fs::write(to, safetensors::serialize(views, None)?)?;
    Ok(())
}

pub fn export(run: &Path, out: &Path, precision: Precision) -> Result<ExportReport> {
    // Loading the run first checks that every file is complete and matches the config.
    let trained = crate::run_dir::load_trained_run(run)?;
    std::fs::create_dir_all(out)?;
    let dtype = if precision.half {
        DType::F16
    } else {
        DType::F32
    };
    let ckpt = run.join("checkpoint");
    rewrite(
        &ckpt.join("wm.safetensors"),
        &out.join("wm.safetensors"),
        |_| true,
        dtype,
        precision.q8_min_entries,
    )?;
    rewrite(
        &ckpt.join("agent.safetensors"),
        &out.join("actor.safetensors"),
        |name| name.starts_with("actor."),
        dtype,
        None,
    )?;
    if trained.ego.is_some() {
        // The normalisation scales stay f32: they are few and set the physics' units.
        rewrite(
            &ckpt.join("egodyn.safetensors"),
            &out.join("egodyn.safetensors"),
            |_| true,
            DType::F32,
            None,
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
        q8_min_entries: precision.q8_min_entries,
        env_steps: trained.env_steps,
    })
}
