//! `dynadreamer bench conv`: the tokenizer's conv encoder and mirrored transposed-conv decoder
//! as training steps (forward, loss, backward; no optimiser), with candle 0.11's built-in
//! kernels and the gemm kernels of `core::conv` side by side in one run, against the machine's
//! matmul peak measured in the same run.

use std::time::Instant;

use anyhow::Result;
use candle_core::{DType, Device, Tensor};
use dynadreamer_core::conv;
use dynadreamer_core::nn::{silu_with, Init, Kernels, Params};
use serde::Serialize;

/// The same stack as the tokenizer: kernel 4, stride 2, padding 1, SiLU between layers.
struct Stack {
    weights: Vec<(Tensor, Tensor)>,
    transposed: bool,
}

impl Stack {
    fn new(p: &Params, widths: &[usize], transposed: bool) -> Result<Self> {
        let mut weights = Vec::new();
        for (i, pair) in widths.windows(2).enumerate() {
            let (from, to) = (pair[0], pair[1]);
            let shape = if transposed {
                [from, to, 4, 4]
            } else {
                [to, from, 4, 4]
            };
            let p = p.pp(&format!("{i}"));
            weights.push((
                p.get(&shape, "weight", Init::FanIn(from * 16))?,
                p.get(&[to], "bias", Init::FanIn(from * 16))?,
            ));
        }
        Ok(Self {
            weights,
            transposed,
        })
    }

    fn forward(&self, x: &Tensor, backend: Kernels) -> Result<Tensor> {
        let mut x = x.clone();
        for (i, (w, b)) in self.weights.iter().enumerate() {
            x = match (backend, self.transposed) {
                (Kernels::Fast, false) => conv::conv2d(&x, w, b, 2, 1)?,
                (Kernels::Fast, true) => conv::conv_transpose2d(&x, w, b, 2, 1)?,
                (Kernels::Candle, false) => x.conv2d(w, 1, 2, 1, 1)?,
                (Kernels::Candle, true) => x.conv_transpose2d(w, 1, 0, 2, 1)?,
            };
            if backend == Kernels::Candle {
                x = x.broadcast_add(&b.reshape((1, b.dim(0)?, 1, 1))?)?;
            }
            if i + 1 < self.weights.len() {
                x = silu_with(&x, backend)?;
            }
        }
        Ok(x)
    }

    /// Forward FLOPs: 2 · k² · C_in · C_out per output pixel of a conv, per input pixel of a
    /// transposed conv.
    fn forward_flops(&self, batch: usize, image: usize) -> f64 {
        let mut flops = 0.0;
        let mut small = image / 2;
        let order: Vec<_> = if self.transposed {
            self.weights.iter().rev().collect()
        } else {
            self.weights.iter().collect()
        };
        for (w, _) in order {
            let d = w.dims();
            flops += 2.0 * 16.0 * (d[0] * d[1] * small * small * batch) as f64;
            small /= 2;
        }
        flops
    }
}

#[derive(Clone, Debug, Serialize)]
pub struct StepTiming {
    pub ms: f64,
    /// 3 × forward FLOPs (forward, input gradient, weight gradient) over the time.
    pub gflops_per_sec: f64,
}

#[derive(Clone, Debug, Serialize)]
pub struct ConvBench {
    pub batch: usize,
    pub image: usize,
    pub channels: Vec<usize>,
    pub threads: usize,
    pub candle_encoder: StepTiming,
    pub candle_decoder: StepTiming,
    pub candle_both: StepTiming,
    pub gemm_encoder: StepTiming,
    pub gemm_decoder: StepTiming,
    pub gemm_both: StepTiming,
    /// gemm over candle on the encoder + decoder step.
    pub speedup: f64,
    pub peak_gflops_per_sec: f64,
}

/// A 1024³ f32 matmul through candle, the machine's practical peak.
pub fn matmul_peak(device: &Device) -> Result<f64> {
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

/// Median milliseconds of `reps` runs of `f` after one warm-up run.
pub fn median_ms(reps: usize, mut f: impl FnMut() -> Result<()>) -> Result<f64> {
    f()?;
    let mut times = Vec::with_capacity(reps);
    for _ in 0..reps.max(1) {
        let t0 = Instant::now();
        f()?;
        times.push(t0.elapsed().as_secs_f64() * 1e3);
    }
    times.sort_by(f64::total_cmp);
    Ok(times[times.len() / 2])
}

pub fn bench_conv(batch: usize, reps: usize) -> Result<ConvBench> {
    let device = Device::Cpu;
    let image = 64;
    let channels = vec![32, 64, 128, 256];
    let params = Params::seeded(0, &device);
    let mut enc_widths = vec![3];
    enc_widths.extend(&channels);
    let encoder = Stack::new(&params.pp("encoder"), &enc_widths, false)?;
    let dec_widths: Vec<usize> = enc_widths.iter().rev().copied().collect();
    let decoder = Stack::new(&params.pp("decoder"), &dec_widths, true)?;
    let images = Tensor::rand(0f32, 1.0, (batch, 3, image, image), &device)?;
    let top = Tensor::rand(-1f32, 1.0, (batch, 256, 4, 4), &device)?;
    let enc_flops = 3.0 * encoder.forward_flops(batch, image);
    let dec_flops = 3.0 * decoder.forward_flops(batch, image);

    let encoder_step = |backend| {
        median_ms(reps, || {
            let y = encoder.forward(&images, backend)?;
            y.sqr()?.mean_all()?.backward()?;
            Ok(())
        })
    };
    let decoder_step = |backend| {
        median_ms(reps, || {
            let y = decoder.forward(&top, backend)?;
            (y - &images)?.sqr()?.mean_all()?.backward()?;
            Ok(())
        })
    };
    let both_step = |backend| {
        median_ms(reps, || {
            let z = silu_with(&encoder.forward(&images, backend)?, backend)?;
            let y = decoder.forward(&z, backend)?;
            (y - &images)?.sqr()?.mean_all()?.backward()?;
            Ok(())
        })
    };
    let timing = |ms: f64, flops: f64| StepTiming {
        ms,
        gflops_per_sec: flops / (ms / 1e3) / 1e9,
    };
    let run = |backend| -> Result<[StepTiming; 3]> {
        Ok([
            timing(encoder_step(backend)?, enc_flops),
            timing(decoder_step(backend)?, dec_flops),
            timing(both_step(backend)?, enc_flops + dec_flops),
        ])
    };
    let [candle_encoder, candle_decoder, candle_both] = run(Kernels::Candle)?;
    let [gemm_encoder, gemm_decoder, gemm_both] = run(Kernels::Fast)?;
    Ok(ConvBench {
        batch,
        image,
        channels,
        threads: candle_core::utils::get_num_threads(),
        speedup: candle_both.ms / gemm_both.ms,
        candle_encoder,
        candle_decoder,
        candle_both,
        gemm_encoder,
        gemm_decoder,
        gemm_both,
        peak_gflops_per_sec: matmul_peak(&device)?,
    })
}
