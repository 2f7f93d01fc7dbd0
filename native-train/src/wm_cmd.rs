//! `dynadreamer bench wm`: the cost of a world-model update and of an imagination batch for a
//! preset, with the achieved GFLOP/s against the machine's matmul peak measured in the same run.

use std::time::Instant;

use anyhow::Result;
use candle_core::{DType, Device, Tensor};
use dynadreamer_core::nn::{Kernels, Params};
use dynadreamer_core::optim::{clip_scale, grad_norm, Adam};
use dynadreamer_core::wm::model::{ContextInput, WarmUp, WmBatch, WmConfig, WorldModel};
use rand::Rng;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::config::preset;
use crate::metrics::{open_loop, split_metrics, WmSplitMetrics, HORIZONS, K_CTX};
use dynadreamer_core::replay::sampler::SequenceSampler;
use dynadreamer_core::wm::model::GRAD_CLIP as WM_GRAD_CLIP;

/// Milliseconds and achieved GFLOP/s of one phase of an update.
#[derive(Clone, Debug, Serialize)]
pub struct Phase {
    pub ms: f64,
    pub gflops_per_sec: f64,
}

/// Where an update's time goes.
#[derive(Clone, Debug, Serialize)]
pub struct Phases {
    pub encoder: Phase,
    pub decoder: Phase,
    pub transformer: Phase,
    pub heads: Phase,
    /// Backprop through everything (2 × forward FLOPs).
    pub backward: Phase,
    /// Gradient clipping and the Adam step (no FLOPs counted).
    pub optimiser: Phase,
}

/// One kernel set's figures.
#[derive(Clone, Debug, Serialize)]
pub struct WmTiming {
    /// `fast` (gemm convs, fused SiLU) or `candle` (candle 0.11's built-in ops).
    pub kernels: String,
    /// One update: loss, backward and Adam step on a (batch, seq_len) batch.
    pub ms_per_update: f64,
    /// One imagination batch: `batch` starts, K_ctx = 8 warm-up frames, horizon 16.
    pub ms_per_imagination: f64,
    /// Analytic forward FLOPs × 3 (forward + backward) per update, over the measured time.
    pub gflops_per_sec: f64,
    pub phases: Phases,
}

#[derive(Clone, Debug, Serialize)]
pub struct WmBench {
    pub preset: String,
    pub variant: String,
    pub params: usize,
    pub batch: usize,
    pub seq_len: usize,
    pub image: usize,
    pub threads: usize,
    pub ms_per_update: f64,
    pub ms_per_imagination: f64,
    pub gflops_per_sec: f64,
    /// Two-core f32 matmul (1024³) measured in the same run.
    pub peak_gflops_per_sec: f64,
    pub updates_timed: usize,
    /// The default (fast) kernels; the top-level figures repeat them.
    pub fast: WmTiming,
    /// candle's built-in kernels on the same model and batch, when asked for (`--baseline`).
    pub baseline: Option<WmTiming>,
    /// baseline.ms_per_update / fast.ms_per_update.
    pub speedup: Option<f64>,
}

/// Analytic forward FLOPs of one update's batch, per phase.
#[derive(Clone, Copy, Debug)]
pub struct PhaseFlops {
    pub encoder: f64,
    pub decoder: f64,
    pub transformer: f64,
    pub heads: f64,
}

impl PhaseFlops {
    pub fn new(c: &WmConfig) -> Self {
        let frames = (c.batch * c.seq_len) as f64;
        let t = &c.tokenizer;
        let mut conv = 0.0;
        let mut size = t.image;
        let mut channels_in = 3;
        for i in 0..t.layers() {
            let out = t.channels << i;
            let out_size = size / 2;
            // An encoder conv and its mirrored transposed conv cost the same.
            conv += 2.0 * 16.0 * (channels_in * out * out_size * out_size) as f64;
            channels_in = out;
            size = out_size;
        }
        let latent = t.latent() as f64;
        let top = (t.channels << (t.layers() - 1)) as f64 * 16.0;
        let d = c.width as f64;
        let stem = (latent + 2.0) * d + d * d;
        let blocks = c.layers as f64 * (4.0 * d * d + 8.0 * d * d); // attention projections, FFN
        let attention = c.layers as f64 * 2.0 * (c.seq_len as f64) * d; // QKᵀ and AV per token
        let heads = d * latent + d * d + d * c.reward_bins as f64 + d * d + d;
        Self {
            encoder: frames * (conv + 2.0 * top * latent),
            decoder: frames * (conv + 2.0 * top * latent),
            transformer: frames * (2.0 * (stem + blocks) + 2.0 * attention),
            heads: frames * 2.0 * heads,
        }
    }

    pub fn total(&self) -> f64 {
        self.encoder + self.decoder + self.transformer + self.heads
    }
}

/// Forward FLOPs of one update's batch: convs (encoder, decoder), stem, transformer, heads.
pub fn forward_flops(c: &WmConfig) -> f64 {
    PhaseFlops::new(c).total()
}

/// The optimiser of each kernel set: the fused Adam, or (for the baseline) candle_nn's AdamW
/// with weight decay off and clipping through tensor ops, as before the speed work.
enum BenchOptimiser {
    Fused(Adam),
    Candle(candle_nn::AdamW),
}

impl BenchOptimiser {
    fn new(kernels: Kernels, vars: &[candle_core::Var], lr: f64) -> Result<Self> {
        use candle_nn::Optimizer;
        Ok(match kernels {
            Kernels::Fast => Self::Fused(Adam::new(vars.to_vec(), lr)?),
            Kernels::Candle => Self::Candle(candle_nn::AdamW::new(
                vars.to_vec(),
                candle_nn::ParamsAdamW {
                    lr,
                    weight_decay: 0.0,
                    ..Default::default()
                },
            )?),
        })
    }

    fn clip_and_step(
        &mut self,
        vars: &[candle_core::Var],
        mut grads: candle_core::backprop::GradStore,
    ) -> Result<()> {
        use candle_nn::Optimizer;
        match self {
            Self::Fused(adam) => {
                let norm = grad_norm(vars, &grads)?;
                adam.step_scaled(&grads, clip_scale(norm, WM_GRAD_CLIP))?;
            }
            Self::Candle(adamw) => {
                let mut norm2 = 0.0f64;
                for v in vars {
                    if let Some(g) = grads.get(v.as_tensor()) {
                        norm2 += g.sqr()?.sum_all()?.to_scalar::<f32>()? as f64;
                    }
                }
                let scale = clip_scale(norm2.sqrt(), WM_GRAD_CLIP);
                if scale < 1.0 {
                    for v in vars {
                        if let Some(g) = grads.remove(v.as_tensor()) {
                            grads.insert(v.as_tensor(), g.affine(scale, 0.0)?);
                        }
                    }
                }
                adamw.step(&grads)?;
            }
        }
        Ok(())
    }
}

fn time_update(config: &WmConfig, kernels: Kernels, updates: usize) -> Result<(WmTiming, usize)> {
    let device = Device::Cpu;
    let params = Params::seeded(0, &device);
    params.set_kernels(kernels);
    let wm = WorldModel::new(&params, config.clone())?;
    let count: usize = params.vars().values().map(|v| v.elem_count()).sum();
    let vars: Vec<_> = params.vars().into_values().collect();
    let mut opt = BenchOptimiser::new(kernels, &vars, config.learning_rate)?;
    let (b, t, s) = (config.batch, config.seq_len, config.tokenizer.image);
    // The same batch for every kernel set: a fixed seed, not candle's unseeded CPU rng.
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let mut uniform = |n: usize, lo: f32, hi: f32| -> Vec<f32> {
        (0..n).map(|_| rng.random_range(lo..hi)).collect()
    };
    let images = Tensor::from_vec(
        uniform(b * t * 3 * s * s, 0.0, 1.0),
        (b, t, 3, s, s),
        &device,
    )?;
    let actions = Tensor::from_vec(uniform(b * t * 2, -1.0, 1.0), (b, t, 2), &device)?;
    let psi = Tensor::from_vec(
        uniform(b * t * config.context, -1.0, 1.0),
        (b, t, config.context),
        &device,
    )?;
    let (frame_mask, transition_mask) = WmBatch::complete_masks(b, t, &device)?;
    let batch = WmBatch {
        images,
        actions,
        rewards: (0..b * t).map(|i| (i % 7) as f32 * 0.1).collect(),
        continues: Tensor::ones((b, t), DType::F32, &device)?,
        frame_mask,
        transition_mask,
        psi: Some(psi),
        privileged: None,
    };
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    // Forward phases, backward, optimiser: seconds summed over the timed updates.
    let mut sums = [0f64; 6];
    for step in 0..=updates {
        let mut last = Instant::now();
        let mut forward = [0f64; 4];
        let l = wm.losses_marked(&batch, &mut rng, |phase| {
            forward[phase as usize] = last.elapsed().as_secs_f64();
            last = Instant::now();
        })?;
        let t0 = Instant::now();
        let grads = l.total.backward()?;
        let backward = t0.elapsed().as_secs_f64();
        let t1 = Instant::now();
        opt.clip_and_step(&vars, grads)?;
        let optimiser = t1.elapsed().as_secs_f64();
        // The first update warms caches and allocator; it is not timed.
        if step > 0 {
            for (sum, v) in sums
                .iter_mut()
                .zip(forward.iter().chain(&[backward, optimiser]))
            {
                *sum += v;
            }
        }
    }
    let per = |secs: f64| secs * 1e3 / updates as f64;
    let flops = PhaseFlops::new(config);
    let phase = |secs: f64, flops: f64| Phase {
        ms: per(secs),
        gflops_per_sec: if flops > 0.0 {
            flops / (secs / updates as f64) / 1e9
        } else {
            0.0
        },
    };
    let ms_update = per(sums.iter().sum());
    let k_ctx = 8.min(t);
    let (frames, actions, psi) = batch.prefix(k_ctx)?;
    let reps = 3;
    let ms_imagine = crate::timing::median_ms(reps, || {
        wm.imagine(
            WarmUp {
                context: ContextInput::Frames(&frames),
                actions: &actions,
                psi: psi.as_ref(),
            },
            16,
            &mut rng,
            |h, _z, _psi| h.narrow(1, 0, 2)?.tanh(),
            |p, _a, _alive| Ok(p.clone()),
        )?;
        Ok(())
    })?;
    let timing = WmTiming {
        kernels: format!("{kernels:?}").to_lowercase(),
        ms_per_update: ms_update,
        ms_per_imagination: ms_imagine,
        gflops_per_sec: 3.0 * flops.total() / (ms_update / 1e3) / 1e9,
        phases: Phases {
            encoder: phase(sums[0], flops.encoder),
            decoder: phase(sums[1], flops.decoder),
            transformer: phase(sums[2], flops.transformer),
            heads: phase(sums[3], flops.heads),
            backward: phase(sums[4], 2.0 * flops.total()),
            optimiser: phase(sums[5], 0.0),
        },
    };
    Ok((timing, count))
}

/// `bench wm`: the fast kernels, and with `baseline` candle's built-in ones on the same model.
pub fn bench_wm(preset_name: &str, updates: usize, baseline: bool) -> Result<WmBench> {
    let config = preset(preset_name)?;
    let updates = updates.max(1);
    let (fast, count) = time_update(&config, Kernels::Fast, updates)?;
    let baseline = if baseline {
        Some(time_update(&config, Kernels::Candle, updates)?.0)
    } else {
        None
    };
    Ok(WmBench {
        preset: preset_name.into(),
        variant: format!("{:?}", config.variant).to_lowercase(),
        params: count,
        batch: config.batch,
        seq_len: config.seq_len,
        image: config.tokenizer.image,
        threads: candle_core::utils::get_num_threads(),
        ms_per_update: fast.ms_per_update,
        ms_per_imagination: fast.ms_per_imagination,
        gflops_per_sec: fast.gflops_per_sec,
        peak_gflops_per_sec: crate::timing::matmul_peak(&Device::Cpu)?,
        updates_timed: updates,
        speedup: baseline
            .as_ref()
            .map(|b| b.ms_per_update / fast.ms_per_update),
        fast,
        baseline,
    })
}

/// What a `wm train-offline` run leaves in `run.json`.
#[derive(Clone, Debug, Serialize, serde::Deserialize)]
pub struct WmRunInfo {
    pub config: WmConfig,
    pub preset: String,
    pub data: String,
    /// The ego-dynamics run that supplied ψ (frozen), if the variant reads ψ.
    pub egodyn: Option<String>,
    pub updates: usize,
    pub seconds: f64,
    pub seed: u64,
}

/// `wm train-offline`: trains a world model on logged episodes; metrics.jsonl, weights and
/// run.json in `out`.
pub fn train_offline(
    data_path: &std::path::Path,
    variant: dynadreamer_core::wm::model::WmVariant,
    preset_name: &str,
    updates: usize,
    egodyn_dir: Option<&std::path::Path>,
    out: &std::path::Path,
    seed: u64,
) -> Result<WmRunInfo> {
    use dynadreamer_core::wm::model::WmVariant;
    use std::io::Write;
    let config = WmConfig {
        variant,
        ..preset(preset_name)?
    };
    let data = crate::run_dir::load_data(data_path)?;
    let needs_psi = matches!(variant, WmVariant::Dynadreamer | WmVariant::NoModulation);
    let egodyn = match (needs_psi, egodyn_dir) {
        (true, Some(dir)) => Some(crate::run_dir::load_egodyn_run(dir)?.0),
        (true, None) => anyhow::bail!(
            "variant {variant:?} reads ψ: give --egodyn DIR (a trained ego-dynamics run)"
        ),
        (false, _) => None,
    };
    let device = Device::Cpu;
    let sampler = SequenceSampler::new(&data, &config, egodyn.as_ref())?;
    let params = Params::seeded(seed, &device);
    let wm = WorldModel::new(&params, config.clone())?;
    let vars: Vec<_> = params.vars().into_values().collect();
    let mut opt = Adam::new(vars.clone(), config.learning_rate)?;
    std::fs::create_dir_all(out)?;
    let mut log = std::fs::File::create(out.join("metrics.jsonl"))?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x3a7);
    let mut bar = crate::progress::Progress::new(&format!("wm train-offline {variant:?}"), updates);
    let save = |path: &std::path::Path| -> Result<()> {
        crate::run_dir::write_atomic(path, &params.to_safetensors(Vec::new())?)
    };
    for u in 0..updates {
        let starts = sampler.training_starts(config.batch, &mut rng);
        let batch = sampler.batch(&starts, &config, &device)?;
        let l = wm.losses(&batch, &mut rng)?;
        let grads = l.total.backward()?;
        let norm = grad_norm(&vars, &grads)?;
        opt.step_scaled(&grads, clip_scale(norm, WM_GRAD_CLIP))?;
        let scalar = |t: &Tensor| t.to_scalar::<f32>();
        let line = serde_json::json!({
            "update": u, "total": scalar(&l.total)?, "reconstruction": scalar(&l.reconstruction)?,
            "reward": scalar(&l.reward)?, "continuation": scalar(&l.continuation)?,
            "dynamics": scalar(&l.dynamics)?, "representation": scalar(&l.representation)?,
            "kl": scalar(&l.kl)?, "grad_norm": norm, "seconds": bar.elapsed(),
        });
        writeln!(log, "{line}")?;
        if (u + 1) % 100 == 0 {
            save(&out.join("weights.safetensors"))?;
        }
        bar.tick(
            u + 1,
            &format!("loss {:.1} kl {:.2}", scalar(&l.total)?, scalar(&l.kl)?),
        );
    }
    save(&out.join("weights.safetensors"))?;
    let info = WmRunInfo {
        config,
        preset: preset_name.into(),
        data: data_path.display().to_string(),
        egodyn: egodyn_dir.map(|d| d.display().to_string()),
        updates,
        seconds: bar.elapsed(),
        seed,
    };
    std::fs::write(out.join("run.json"), serde_json::to_string_pretty(&info)?)?;
    Ok(info)
}

#[derive(Clone, Debug, Serialize)]
pub struct WmEvalReport {
    pub variant: String,
    pub updates: usize,
    pub in_dist: WmSplitMetrics,
    pub zero_shot: WmSplitMetrics,
}

/// A strip of one zero-shot sequence, one column per step: the true frames; the model's frames
/// (reconstructions of the K_CTX context frames framed green, then imagined frames framed red);
/// and |difference| ×4. RGB u8 (width, height, pixels).
pub fn imagination_strip(weights: &std::path::Path, seed: u64) -> Result<(usize, usize, Vec<u8>)> {
    use dynadreamer_core::wm::dist::{straight_through_sample, unimix_probs};
    let (wm, egodyn, _in_dist, zero_shot) = load_offline(weights)?;
    let horizon = *HORIZONS.last().unwrap_or(&16);
    let config = WmConfig {
        seq_len: K_CTX + horizon,
        batch: 1,
        ..wm.config.clone()
    };
    let sampler = SequenceSampler::new(&zero_shot, &config, egodyn.as_ref())?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let starts = sampler.random_starts(1, &mut rng)?;
    let batch = sampler.batch(&starts, &config, &Device::Cpu)?;
    let (t, s) = (config.seq_len, config.tokenizer.image);
    let truth = batch.images.reshape((t, 3, s, s))?;
    let ctx = truth.narrow(0, 0, K_CTX)?;
    let posterior = unimix_probs(&wm.tokenizer.encode(&ctx)?, config.unimix)?;
    let z = straight_through_sample(&posterior, &mut rng)?
        .reshape((K_CTX, config.tokenizer.latent()))?;
    let recon = wm.tokenizer.decode(&z)?;
    let out = open_loop(
        &wm,
        &zero_shot,
        egodyn.as_ref(),
        &batch,
        starts[0],
        horizon,
        &mut rng,
    )?;
    let imagined = wm.tokenizer.decode(&Tensor::cat(&out.latents, 0)?)?;
    let model = Tensor::cat(&[recon, imagined], 0)?.clamp(0f32, 1f32)?;
    let error = ((&model - &truth)?.abs()? * 4.0)?.clamp(0f32, 1f32)?;
    let (border, tile) = (2, s + 4);
    let (width, height) = (t * tile, 3 * tile);
    let mut rgb = vec![255u8; width * height * 3];
    for (row, images) in [&truth, &model, &error].iter().enumerate() {
        let px = images
            .permute((0, 2, 3, 1))?
            .flatten_all()?
            .to_vec1::<f32>()?;
        for col in 0..t {
            let frame = match (row, col < K_CTX) {
                (1, true) => [40u8, 170, 60],
                (1, false) => [200, 40, 40],
                _ => [255, 255, 255],
            };
            let (x0, y0) = (col * tile, row * tile);
            for y in 0..tile {
                for x in 0..tile {
                    let inner =
                        (border..border + s).contains(&x) && (border..border + s).contains(&y);
                    let at = ((y0 + y) * width + x0 + x) * 3;
                    if inner {
                        let src = ((col * s + (y - border)) * s + (x - border)) * 3;
                        for c in 0..3 {
                            rgb[at + c] = (px[src + c] * 255.0).round() as u8;
                        }
                    } else if (1..tile - 1).contains(&x) && (1..tile - 1).contains(&y) {
                        rgb[at..at + 3].copy_from_slice(&frame);
                    }
                }
            }
        }
    }
    Ok((width, height, rgb))
}

type OfflineModels = (
    WorldModel,
    Option<dynadreamer_core::egodyn::EgoDynamics>,
    dynadreamer_core::replay::Dataset,
    dynadreamer_core::replay::Dataset,
);

/// An offline run's world model, its ego-dynamics module and its two held-out files.
fn load_offline(weights: &std::path::Path) -> Result<OfflineModels> {
    let info: WmRunInfo =
        serde_json::from_str(&std::fs::read_to_string(weights.join("run.json"))?)?;
    let bytes = std::fs::read(weights.join("weights.safetensors"))?;
    let device = Device::Cpu;
    let tensors = candle_core::safetensors::load_buffer(&bytes, &device)?;
    let wm = WorldModel::new(&Params::loaded(tensors, &device), info.config.clone())?;
    let egodyn = match &info.egodyn {
        Some(dir) => Some(crate::run_dir::load_egodyn_run(std::path::Path::new(dir))?.0),
        None => None,
    };
    let (eval, zero) = crate::run_dir::eval_paths(std::path::Path::new(&info.data));
    let in_dist = crate::run_dir::load_data(&eval)?;
    let zero_shot = crate::run_dir::load_data(&zero)?;
    Ok((wm, egodyn, in_dist, zero_shot))
}

/// `wm eval-offline`: the metrics on the held-out training-pool and zero-shot files.
pub fn eval_offline(weights: &std::path::Path, sequences: usize) -> Result<WmEvalReport> {
    let info: WmRunInfo =
        serde_json::from_str(&std::fs::read_to_string(weights.join("run.json"))?)?;
    let (wm, egodyn, in_dist, zero_shot) = load_offline(weights)?;
    let mut rng = ChaCha8Rng::seed_from_u64(12345);
    Ok(WmEvalReport {
        variant: format!("{:?}", info.config.variant).to_lowercase(),
        updates: info.updates,
        in_dist: split_metrics(&wm, &in_dist, egodyn.as_ref(), sequences, &mut rng)?,
        zero_shot: split_metrics(&wm, &zero_shot, egodyn.as_ref(), sequences, &mut rng)?,
    })
}
