//! `dynadreamer bench wm`: the cost of a world-model update and of an imagination batch for a
//! preset, with the achieved GFLOP/s against the machine's matmul peak measured in the same run.

use std::time::Instant;

use anyhow::Result;
use candle_core::{DType, Device, Tensor};
use dynadreamer_core::nn::{Kernels, Params};
use dynadreamer_core::optim::{clip_scale, grad_norm, Adam};
use dynadreamer_core::sim::privileged::FEATURES;
use dynadreamer_core::wm::model::{ContextInput, WarmUp, WmBatch, WmConfig, WorldModel};
use rand::Rng;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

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

pub fn preset(name: &str) -> Result<WmConfig> {
    Ok(match name {
        "paper" => WmConfig::paper(),
        "cpu" => WmConfig::cpu(),
        "smoke" => WmConfig::smoke(),
        other => anyhow::bail!("unknown preset `{other}`; choose paper, cpu or smoke"),
    })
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
    let ms_imagine = crate::speed_cmd::median_ms(reps, || {
        wm.imagine(
            WarmUp {
                context: ContextInput::Frames(&frames),
                actions: &actions,
                psi: psi.as_ref(),
            },
            16,
            &mut rng,
            |h, _z| h.narrow(1, 0, 2)?.tanh(),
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
        peak_gflops_per_sec: crate::speed_cmd::matmul_peak(&Device::Cpu)?,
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

/// Global-norm clip of world-model gradients (STORM / DreamerV3 use 1000 on their losses).
pub const WM_GRAD_CLIP: f64 = 1000.0;

/// Logged episodes as world-model training sequences, with ψ from a frozen ego-dynamics module.
///
/// Two kinds of window. Complete windows (`random_starts`, for evaluation) lie inside an
/// episode. Training windows (`training_starts`) make every transition, the last one of an
/// episode included, a target about as often as any other: a window cut off by its episode's
/// end would otherwise be dropped, so that an episode's final transition, the only one whose
/// continuation target is 0, was a target in 2 windows where a middle one is in T, and
/// episodes shorter than T never at all (in the agent's early runs most episodes are 15-40
/// steps and end out of lane, and the continuation head learnt almost nothing).
pub struct SequenceSampler<'a> {
    data: &'a dynadreamer_core::egodyn::data::Dataset,
    starts: Vec<usize>,
    /// Training windows: (cumulative weight, episode index) per episode with a transition.
    training_weights: Vec<(usize, usize)>,
    /// Episodes that end in a terminal state and have a transition.
    terminated: Vec<usize>,
    seq_len: usize,
    egodyn: Option<&'a dynadreamer_core::egodyn::EgoDynamics>,
}

impl<'a> SequenceSampler<'a> {
    pub fn new(
        data: &'a dynadreamer_core::egodyn::data::Dataset,
        config: &WmConfig,
        egodyn: Option<&'a dynadreamer_core::egodyn::EgoDynamics>,
    ) -> Result<Self> {
        let size = config.tokenizer.image;
        if data.frame_size != size {
            anyhow::bail!(
                "the data holds BEV frames of {} px, the preset needs {size}: collect with `egodyn collect --bev {size}`",
                data.frame_size
            );
        }
        let t = config.seq_len;
        let starts: Vec<usize> = data
            .episodes
            .iter()
            .filter(|e| e.len >= t)
            .flat_map(|e| e.start..=e.start + e.len - t)
            .collect();
        let mut training_weights = Vec::new();
        let mut total = 0;
        for (index, e) in data.episodes.iter().enumerate().filter(|(_, e)| e.len >= 2) {
            total += (e.len - 1).max(t);
            training_weights.push((total, index));
        }
        if training_weights.is_empty() {
            anyhow::bail!("no episode has a transition to learn from");
        }
        let terminated = (data.episodes.iter().enumerate())
            .filter(|(_, e)| e.terminated && e.len >= 2)
            .map(|(index, _)| index)
            .collect();
        if let Some(e) = egodyn {
            if e.config.context != config.context {
                anyhow::bail!(
                    "the ego-dynamics module has |ψ| = {}, the world model expects {}",
                    e.config.context,
                    config.context
                );
            }
        }
        Ok(Self {
            data,
            starts,
            training_weights,
            terminated,
            seq_len: t,
            egodyn,
        })
    }

    /// The batch of sequences starting at `starts` (global step indices); a sequence that
    /// runs past its episode's last observation is padded with it and masked from there on.
    pub fn batch(&self, starts: &[usize], config: &WmConfig, device: &Device) -> Result<WmBatch> {
        let (b, t, s) = (starts.len(), config.seq_len, config.tokenizer.image);
        let d = self.data;
        let frame = s * s * 3;
        let mut pixels = Vec::with_capacity(b * t * frame);
        let (mut actions, mut rewards, mut continues) = (Vec::new(), Vec::new(), Vec::new());
        let (mut frame_mask, mut transition_mask) = (Vec::new(), Vec::new());
        for &start in starts {
            let ep = d.episode(start);
            let last = ep.start + ep.len - 1;
            for i in start..start + t {
                let j = i.min(last);
                pixels.extend(
                    d.frames[j * frame..(j + 1) * frame]
                        .iter()
                        .map(|&p| p as f32 / 255.0),
                );
                actions.extend_from_slice(&d.actions[j]);
                rewards.push(if i < last { d.rewards[i] } else { 0.0 });
                continues.push(if ep.terminated && i + 1 == last {
                    0.0f32
                } else {
                    1.0
                });
                frame_mask.push(f32::from(u8::from(i <= last)));
                transition_mask.push(f32::from(u8::from(i < last)));
            }
        }
        // Only a model with a privileged head reads the targets.
        let privileged = if config.privileged_weight > 0.0 && d.has_privileged() {
            let mut rows = Vec::with_capacity(b * t * FEATURES);
            for &start in starts {
                let ep = d.episode(start);
                let last = ep.start + ep.len - 1;
                for i in start..start + t {
                    rows.extend_from_slice(&d.privileged[i.min(last)]);
                }
            }
            Some(Tensor::from_vec(rows, (b, t, FEATURES), device)?)
        } else {
            None
        };
        let images = Tensor::from_vec(pixels, (b, t, s, s, 3), device)?
            .permute((0, 1, 4, 2, 3))?
            .contiguous()?;
        let psi = match self.egodyn {
            Some(e) if dynadreamer_core::agent::pilot::uses_psi(config.variant) => {
                let k = e.config.window;
                let (mut ws, mut wa) = (Vec::new(), Vec::new());
                for &start in starts {
                    let ep = d.episode(start);
                    let last = ep.start + ep.len - 1;
                    for i in start..start + t {
                        d.window_into(i.min(last), k, &mut ws, &mut wa);
                    }
                }
                let states = Tensor::from_vec(ws, (b * t, k, 6), device)?;
                let acts = Tensor::from_vec(wa, (b * t, k, 2), device)?;
                Some(
                    e.encode(&states, &acts)?
                        .psi
                        .detach()
                        .reshape((b, t, config.context))?,
                )
            }
            _ => None,
        };
        Ok(WmBatch {
            images,
            actions: Tensor::from_vec(actions, (b, t, 2), device)?,
            rewards,
            continues: Tensor::from_vec(continues, (b, t), device)?,
            frame_mask: Tensor::from_vec(frame_mask, (b, t), device)?,
            transition_mask: Tensor::from_vec(transition_mask, (b, t), device)?,
            psi,
            privileged,
        })
    }

    /// `count` complete windows, uniformly among those that lie inside an episode.
    pub fn random_starts(&self, count: usize, rng: &mut ChaCha8Rng) -> Result<Vec<usize>> {
        use rand::Rng;
        if self.starts.is_empty() {
            anyhow::bail!("no episode is {} steps long", self.seq_len);
        }
        Ok((0..count)
            .map(|_| self.starts[rng.random_range(0..self.starts.len())])
            .collect())
    }

    /// `count` training windows. An episode of L observations has L − 1 transitions; a
    /// window starts at one of them drawn uniformly, moved back to L − T if the window would
    /// outrun the episode, so a transition near the end is covered T times like one in the
    /// middle (those between L − T and L − 1 up to 2T, the first T fewer, as in every
    /// causal window sampler). An episode shorter than T is one padded window drawn with
    /// weight T, so each of its transitions is covered T times too.
    pub fn training_starts(&self, count: usize, rng: &mut ChaCha8Rng) -> Vec<usize> {
        use rand::Rng;
        let total = self.training_weight();
        (0..count)
            .map(|_| self.training_start(rng.random_range(0..total)))
            .collect()
    }

    /// Up to `count` windows that end at a terminated episode's final transition, the episode
    /// drawn uniformly among the terminated ones (an episode shorter than T is its one padded
    /// window); none while the replay holds no terminated episode, and no random draw then.
    pub fn terminal_starts(&self, count: usize, rng: &mut ChaCha8Rng) -> Vec<usize> {
        use rand::Rng;
        if self.terminated.is_empty() {
            return Vec::new();
        }
        (0..count)
            .map(|_| {
                let e = &self.data.episodes
                    [self.terminated[rng.random_range(0..self.terminated.len())]];
                e.start + e.len.saturating_sub(self.seq_len)
            })
            .collect()
    }

    /// Σ of the episodes' training-window weights.
    fn training_weight(&self) -> usize {
        self.training_weights.last().map_or(0, |w| w.0)
    }

    /// The training window of draw `r` in [0, training_weight).
    fn training_start(&self, r: usize) -> usize {
        let k = self.training_weights.partition_point(|w| w.0 <= r);
        let before = if k == 0 {
            0
        } else {
            self.training_weights[k - 1].0
        };
        let e = &self.data.episodes[self.training_weights[k].1];
        if e.len >= self.seq_len {
            e.start + (r - before).min(e.len - self.seq_len)
        } else {
            e.start
        }
    }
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
    let data = crate::egodyn_cmd::load_data(data_path)?;
    let needs_psi = matches!(variant, WmVariant::Dynadreamer | WmVariant::NoModulation);
    let egodyn = match (needs_psi, egodyn_dir) {
        (true, Some(dir)) => Some(crate::egodyn_cmd::load_run(dir)?.0),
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
    let mut bar =
        crate::egodyn_cmd::Progress::new(&format!("wm train-offline {variant:?}"), updates);
    let save = |path: &std::path::Path| -> Result<()> {
        crate::egodyn_cmd::write_atomic(path, &params.to_safetensors(Vec::new())?)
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

#[derive(Clone, Debug, Serialize)]
pub struct WmEvalReport {
    pub variant: String,
    pub updates: usize,
    pub in_dist: WmSplitMetrics,
    pub zero_shot: WmSplitMetrics,
}

fn psnr(a: &Tensor, b: &Tensor) -> Result<f64> {
    let mse = (a.clamp(0f32, 1f32)? - b)?
        .sqr()?
        .mean_all()?
        .to_scalar::<f32>()? as f64;
    Ok(10.0 * (1.0 / mse.max(1e-10)).log10())
}

const K_CTX: usize = 8;
const HORIZONS: [usize; 4] = [1, 5, 10, 16];
/// Steps of one evaluation sequence: K_ctx real ones, then the longest horizon imagined. A
/// world model trained on shorter sequences cannot be evaluated on it.
pub const EVAL_STEPS: usize = K_CTX + HORIZONS[HORIZONS.len() - 1];

/// Whether a world model was trained on sequences as long as the evaluation's.
pub fn evaluable(config: &WmConfig) -> bool {
    config.seq_len >= EVAL_STEPS
}

pub fn split_metrics(
    wm: &WorldModel,
    data: &dynadreamer_core::egodyn::data::Dataset,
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
fn open_loop(
    wm: &WorldModel,
    data: &dynadreamer_core::egodyn::data::Dataset,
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
        |_h, _z| {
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
    dynadreamer_core::egodyn::data::Dataset,
    dynadreamer_core::egodyn::data::Dataset,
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
        Some(dir) => Some(crate::egodyn_cmd::load_run(std::path::Path::new(dir))?.0),
        None => None,
    };
    let (eval, zero) = crate::egodyn_cmd::eval_paths(std::path::Path::new(&info.data));
    let in_dist = crate::egodyn_cmd::load_data(&eval)?;
    let zero_shot = crate::egodyn_cmd::load_data(&zero)?;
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

#[cfg(test)]
mod tests {
    use super::*;
    use dynadreamer_core::egodyn::data::Dataset;
    use dynadreamer_core::sim::fleet::Theta;
    use dynadreamer_core::sim::task::EndEvent;

    /// Episodes of `lengths` observations (the last one closing each), frames filled with the
    /// step's index so that padding can be told apart, rewards = index.
    fn dataset(size: usize, episodes: &[(usize, EndEvent)]) -> Dataset {
        let mut d = Dataset::with_frames(size);
        let theta = Theta {
            m: 1500.0,
            iz: 2500.0,
            lf: 1.2,
            lr: 1.4,
            cf: 8e4,
            cr: 9e4,
            delta_max: 0.6,
        };
        let mut step = 0u8;
        for &(len, end) in episodes {
            for _ in 0..len - 1 {
                let frame = vec![step; size * size * 3];
                d.record_step([0.0; 6], [0.1, 0.2], f32::from(step), &frame);
                step = step.wrapping_add(1);
            }
            d.end_episode(
                [0.0; 6],
                &vec![step; size * size * 3],
                end,
                &theta,
                "test",
                "urban",
            );
            step = step.wrapping_add(1);
        }
        d
    }

    #[test]
    fn training_windows_cover_every_transition_the_last_one_as_often_as_a_middle_one() {
        let config = WmConfig::smoke();
        let t = config.seq_len;
        let episodes = [
            (5, EndEvent::OutOfLane),
            (30, EndEvent::Collision),
            (12, EndEvent::Timeout),
            (t, EndEvent::OutOfLane),
        ];
        let d = dataset(config.tokenizer.image, &episodes);
        let sampler = SequenceSampler::new(&d, &config, None).unwrap();
        // Every draw once: how often each step is a loss target.
        let mut covered = vec![0usize; d.len()];
        let mut end_targets = 0;
        let mut targets = 0;
        for r in 0..sampler.training_weight() {
            let start = sampler.training_start(r);
            let e = d.episode(start);
            let last = e.start + e.len - 1;
            assert!(
                start >= e.start && start < last,
                "window {start} outside its episode"
            );
            let end = (start + t).min(last);
            for (i, c) in covered.iter_mut().enumerate().take(end).skip(start) {
                *c += 1;
                targets += 1;
                end_targets += usize::from(e.terminated && i + 1 == last);
            }
        }
        for e in &d.episodes {
            let last = e.start + e.len - 1;
            assert_eq!(
                covered[last], 0,
                "an episode's last observation is no transition"
            );
            assert_eq!(covered[last - 1], t, "the final transition of {e:?}");
            if e.len <= t {
                assert!(
                    covered[e.start..last].iter().all(|&c| c == t),
                    "{e:?}: {covered:?}"
                );
            } else {
                assert!(covered[e.start..last]
                    .iter()
                    .all(|&c| (1..=2 * t).contains(&c)));
                if e.len > 2 * t + 1 {
                    assert_eq!(covered[e.start + t], t, "a middle transition");
                }
            }
        }
        // 3 of the 4 episodes end in a terminal state: 3·T of the targets.
        assert_eq!(end_targets, 3 * t);
        assert!(targets > 0);
    }

    #[test]
    fn a_window_that_outruns_its_episode_is_padded_with_the_last_observation_and_masked() {
        let config = WmConfig::smoke();
        let t = config.seq_len;
        let d = dataset(
            config.tokenizer.image,
            &[(5, EndEvent::OutOfLane), (30, EndEvent::Arrival)],
        );
        let sampler = SequenceSampler::new(&d, &config, None).unwrap();
        let batch = sampler
            .batch(&[0, 5 + 30 - t], &config, &Device::Cpu)
            .unwrap();
        let frames = batch.frame_mask.to_vec2::<f32>().unwrap();
        let transitions = batch.transition_mask.to_vec2::<f32>().unwrap();
        let continues = batch.continues.to_vec2::<f32>().unwrap();
        let ones = |n: usize| -> Vec<f32> { (0..t).map(|i| f32::from(u8::from(i < n))).collect() };
        assert_eq!(frames[0], ones(5));
        assert_eq!(transitions[0], ones(4));
        assert_eq!(
            continues[0][3], 0.0,
            "the transition into the out-of-lane state"
        );
        assert_eq!(frames[1], ones(t));
        assert_eq!(transitions[1], ones(t - 1));
        assert_eq!(continues[1][t - 2], 0.0, "arrival ends the episode too");
        assert_eq!(batch.rewards[..5], [0.0, 1.0, 2.0, 3.0, 0.0]);
        assert!(batch.rewards[5..t].iter().all(|&r| r == 0.0));
        // Padding repeats the last observation (step 4): pixel value 4/255.
        let pixel = |b: usize, i: usize| -> f32 {
            batch
                .images
                .get(b)
                .unwrap()
                .get(i)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()[0]
        };
        assert_eq!(pixel(0, 4), 4.0 / 255.0);
        assert_eq!(pixel(0, t - 1), 4.0 / 255.0);
    }

    #[test]
    fn terminal_windows_end_at_a_terminated_episodes_final_transition() {
        let config = WmConfig::smoke();
        let t = config.seq_len;
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let only_timeouts = dataset(config.tokenizer.image, &[(30, EndEvent::Timeout)]);
        let sampler = SequenceSampler::new(&only_timeouts, &config, None).unwrap();
        assert!(sampler.terminal_starts(4, &mut rng).is_empty());
        let episodes = [
            (40, EndEvent::Timeout),
            (5, EndEvent::OutOfLane),
            (50, EndEvent::Timeout),
            (t + 10, EndEvent::Collision),
        ];
        let d = dataset(config.tokenizer.image, &episodes);
        let sampler = SequenceSampler::new(&d, &config, None).unwrap();
        let starts = sampler.terminal_starts(200, &mut rng);
        assert_eq!(starts.len(), 200);
        // The short out-of-lane episode is one padded window; the collision's window ends on it.
        let collision_start = 40 + 5 + 50 + 10;
        assert!(
            starts.iter().all(|&s| s == 40 || s == collision_start),
            "{starts:?}"
        );
        let short = starts.iter().filter(|&&s| s == 40).count();
        assert!(
            (70..=130).contains(&short),
            "uniform over the 2 terminated episodes: {short}"
        );
        let batch = sampler
            .batch(&[40, collision_start], &config, &Device::Cpu)
            .unwrap();
        let continues = batch.continues.to_vec2::<f32>().unwrap();
        assert_eq!(continues[0][3], 0.0);
        assert_eq!(
            continues[1][t - 2],
            0.0,
            "the collision is the window's last transition"
        );
        assert!(continues[1][..t - 2].iter().all(|&c| c == 1.0));
    }
}
