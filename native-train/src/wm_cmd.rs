//! `dynadreamer bench wm`: the cost of a world-model update and of an imagination batch for a
//! preset, with the achieved GFLOP/s against the machine's matmul peak measured in the same run.

use std::time::Instant;

use anyhow::Result;
use candle_core::{DType, Device, Tensor};
use candle_nn::Optimizer;
use dynadreamer_core::nn::Params;
use dynadreamer_core::wm::model::{WarmUp, WmBatch, WmConfig, WorldModel};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

#[derive(Clone, Debug, Serialize)]
pub struct WmBench {
    pub preset: String,
    pub variant: String,
    pub params: usize,
    pub batch: usize,
    pub seq_len: usize,
    pub image: usize,
    /// One update: loss, backward and Adam step on a (batch, seq_len) batch.
    pub ms_per_update: f64,
    /// One imagination batch: `batch` starts, K_ctx = 8 warm-up frames, horizon 16.
    pub ms_per_imagination: f64,
    /// Analytic forward FLOPs × 3 (forward + backward) per update, over the measured time.
    pub gflops_per_sec: f64,
    /// Two-core f32 matmul (1024³) measured in the same run.
    pub peak_gflops_per_sec: f64,
    pub updates_timed: usize,
}

pub fn preset(name: &str) -> Result<WmConfig> {
    Ok(match name {
        "paper" => WmConfig::paper(),
        "cpu" => WmConfig::cpu(),
        "smoke" => WmConfig::smoke(),
        other => anyhow::bail!("unknown preset `{other}`; choose paper, cpu or smoke"),
    })
}

/// Forward FLOPs of one update's batch: convs (encoder, decoder), stem, transformer, heads.
pub fn forward_flops(c: &WmConfig) -> f64 {
    let frames = (c.batch * c.seq_len) as f64;
    let t = &c.tokenizer;
    let mut conv = 0.0;
    let mut size = t.image;
    let mut channels_in = 3;
    for i in 0..t.layers() {
        let out = t.channels << i;
        let out_size = size / 2;
        // Encoder conv and its mirrored transposed conv cost the same.
        conv += 2.0 * 2.0 * 16.0 * (channels_in * out * out_size * out_size) as f64;
        channels_in = out;
        size = out_size;
    }
    let latent = t.latent() as f64;
    let top = (t.channels << (t.layers() - 1)) as f64 * 16.0;
    let d = c.width as f64;
    let linear_per_token = 2.0
        * (top * latent * 2.0 // to_logits, from_latent
        + (latent + 2.0) * d + d * d // stem
        + c.layers as f64 * (4.0 * d * d + 8.0 * d * d) // attention projections, FFN
        + d * latent + d * d + d * c.reward_bins as f64 + d * d + d); // heads
    let attention = c.layers as f64 * 4.0 * (c.seq_len as f64) * d; // per token: QKᵀ and AV
    frames * (conv + linear_per_token + attention)
}

fn matmul_peak(device: &Device) -> Result<f64> {
    let n = 1024;
    let a = Tensor::ones((n, n), DType::F32, device)?;
    let b = Tensor::ones((n, n), DType::F32, device)?;
    let _ = a.matmul(&b)?;
    let reps = 8;
    let t0 = Instant::now();
    for _ in 0..reps {
        let _ = a.matmul(&b)?;
    }
    Ok(2.0 * (n as f64).powi(3) * reps as f64 / t0.elapsed().as_secs_f64() / 1e9)
}

pub fn bench_wm(preset_name: &str, updates: usize) -> Result<WmBench> {
    let config = preset(preset_name)?;
    let device = Device::Cpu;
    let params = Params::seeded(0, &device);
    let wm = WorldModel::new(&params, config.clone())?;
    let count: usize = params.vars().values().map(|v| v.elem_count()).sum();
    let mut opt = dynadreamer_core::nn::adam(params.vars().into_values(), config.learning_rate)?;
    let (b, t, s) = (config.batch, config.seq_len, config.tokenizer.image);
    let images = Tensor::rand(0f32, 1.0, (b, t, 3, s, s), &device)?;
    let batch = WmBatch {
        images,
        actions: Tensor::rand(-1f32, 1.0, (b, t, 2), &device)?,
        rewards: (0..b * t).map(|i| (i % 7) as f32 * 0.1).collect(),
        continues: Tensor::ones((b, t), DType::F32, &device)?,
        psi: Some(Tensor::rand(-1f32, 1.0, (b, t, config.context), &device)?),
    };
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    // One warm-up update, then the timed ones.
    let l = wm.losses(&batch, &mut rng)?;
    opt.backward_step(&l.total)?;
    let t0 = Instant::now();
    for _ in 0..updates {
        let l = wm.losses(&batch, &mut rng)?;
        opt.backward_step(&l.total)?;
    }
    let ms_update = t0.elapsed().as_secs_f64() * 1e3 / updates as f64;
    let k_ctx = 8.min(t);
    let frames = batch.images.narrow(1, 0, k_ctx)?;
    let actions = batch.actions.narrow(1, 0, k_ctx)?;
    let psi = batch
        .psi
        .as_ref()
        .map(|p| p.narrow(1, 0, k_ctx))
        .transpose()?;
    let t1 = Instant::now();
    let reps = 3;
    for _ in 0..reps {
        wm.imagine(
            WarmUp {
                frames: &frames,
                actions: &actions,
                psi: psi.as_ref(),
            },
            16,
            &mut rng,
            |h, _z| h.narrow(1, 0, 2)?.tanh(),
            |p, _a, _alive| Ok(p.clone()),
        )?;
    }
    let ms_imagine = t1.elapsed().as_secs_f64() * 1e3 / reps as f64;
    let flops = 3.0 * forward_flops(&config);
    Ok(WmBench {
        preset: preset_name.into(),
        variant: format!("{:?}", config.variant).to_lowercase(),
        params: count,
        batch: b,
        seq_len: t,
        image: s,
        ms_per_update: ms_update,
        ms_per_imagination: ms_imagine,
        gflops_per_sec: flops / (ms_update / 1e3) / 1e9,
        peak_gflops_per_sec: matmul_peak(&device)?,
        updates_timed: updates,
    })
}
