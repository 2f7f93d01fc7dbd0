//! `dynadreamer bench conv`: the tokenizer's conv encoder and mirrored transposed-conv decoder
//! as training steps (forward, loss, backward; no optimiser), with candle 0.11's built-in
//! kernels and the gemm kernels of `core::kernels::conv` side by side in one run, against the machine's
//! matmul peak measured in the same run.

use crate::timing::{matmul_peak, median_ms};

use anyhow::Result;
use candle_core::{Device, Tensor};
use dynadreamer_core::kernels::conv::Post;
use dynadreamer_core::nn::{Kernels, Params};
use dynadreamer_core::wm::tokenizer::ConvLayer;
use serde::Serialize;

/// The tokenizer's layers as a stack: SiLU after every layer but the last.
struct Stack(Vec<ConvLayer>);

impl Stack {
    fn new(p: &Params, widths: &[usize], transposed: bool) -> Result<Self> {
        let layers = widths
            .windows(2)
            .enumerate()
            .map(|(i, pair)| ConvLayer::new(&p.pp(&format!("{i}")), (pair[0], pair[1]), transposed))
            .collect::<candle_core::Result<_>>()?;
        Ok(Self(layers))
    }

    fn forward(&self, x: &Tensor, last: Post) -> Result<Tensor> {
        let mut x = x.clone();
        for (i, layer) in self.0.iter().enumerate() {
            let post = if i + 1 < self.0.len() {
                Post::Silu
            } else {
                last
            };
            x = layer.forward(&x, post)?;
        }
        Ok(x)
    }

    fn forward_flops(&self, batch: usize, image: usize, transposed: bool) -> f64 {
        let sides: Vec<usize> = (0..self.0.len()).map(|i| image >> i).collect();
        let sides: Vec<usize> = if transposed {
            sides.iter().rev().map(|s| s / 2).collect()
        } else {
            sides
        };
        self.0
            .iter()
            .zip(sides)
            .map(|(layer, side)| layer.forward_flops(batch, side))
            .sum()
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

pub fn bench_conv(batch: usize, reps: usize) -> Result<ConvBench> {
    let device = Device::Cpu;
    let image = 64;
    let channels = vec![32, 64, 128, 256];
    let mut enc_widths = vec![3];
    enc_widths.extend(&channels);
    let dec_widths: Vec<usize> = enc_widths.iter().rev().copied().collect();
    let images = Tensor::rand(0f32, 1.0, (batch, 3, image, image), &device)?;
    let top = Tensor::rand(-1f32, 1.0, (batch, 256, 4, 4), &device)?;
    let timing = |ms: f64, flops: f64| StepTiming {
        ms,
        gflops_per_sec: flops / (ms / 1e3) / 1e9,
    };
    let run = |kernels: Kernels| -> Result<[StepTiming; 3]> {
        // The same seed gives both kernel sets the same weights.
        let params = Params::seeded(0, &device);
        params.set_kernels(kernels);
        let encoder = Stack::new(&params.pp("encoder"), &enc_widths, false)?;
        let decoder = Stack::new(&params.pp("decoder"), &dec_widths, true)?;
        let enc_flops = 3.0 * encoder.forward_flops(batch, image, false);
        let dec_flops = 3.0 * decoder.forward_flops(batch, image, true);
        let encoder_ms = median_ms(reps, || {
            let y = encoder.forward(&images, Post::Linear)?;
            y.sqr()?.mean_all()?.backward()?;
            Ok(())
        })?;
        let decoder_ms = median_ms(reps, || {
            let y = decoder.forward(&top, Post::Linear)?;
            (y - &images)?.sqr()?.mean_all()?.backward()?;
            Ok(())
        })?;
        let both_ms = median_ms(reps, || {
            let z = encoder.forward(&images, Post::Silu)?;
            let y = decoder.forward(&z, Post::Linear)?;
            (y - &images)?.sqr()?.mean_all()?.backward()?;
            Ok(())
        })?;
        Ok([
            timing(encoder_ms, enc_flops),
            timing(decoder_ms, dec_flops),
            timing(both_ms, enc_flops + dec_flops),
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
