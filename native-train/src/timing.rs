//! Timing helpers shared by the benchmarks.

use std::time::Instant;

use anyhow::Result;
use candle_core::{DType, Device, Tensor};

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
pub fn median_ms(reps: usize, f: impl FnMut() -> Result<()>) -> Result<f64> {
    let start = Instant::now();
    dynadreamer_core::util::median_ms(reps, &|| start.elapsed().as_secs_f64() * 1e3, f)
}
