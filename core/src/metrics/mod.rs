//! Evaluation metrics of the paper's protocol (Section VI-B), as pure functions.
//!
//! Chassis parameter estimation: relative error mean (1/7 Σ_k |θ̂_k − θ*_k| / |θ*_k|),
//! log-space MSE (1/7 Σ_k (ln θ̂_k − ln θ*_k)²) and consistency (the standard deviation of the
//! per-episode relative error across episodes).
//!
//! - [`driving`]: the protocol's conditions (S1/S2/S3) and the driving figures of a condition's
//!   episodes, shared by every driver (the Rust agents, the expert, Python baselines).
//! - [`report`]: the shape of `eval.json` and `eval_traces.json`.
//! - [`image`]: PSNR of BEV frames (the world model's reconstruction and imagination).

pub mod driving;
pub mod image;
pub mod report;

/// Per-parameter relative errors |θ̂ − θ*| / |θ*| (the difference taken in the inputs' type).
pub fn relative_errors<T, const N: usize>(estimate: &[T; N], truth: &[T; N]) -> [f64; N]
where
    T: Copy + std::ops::Sub<Output = T> + Into<f64>,
{
    std::array::from_fn(|k| (estimate[k] - truth[k]).into().abs() / truth[k].into().abs())
}

/// Mean relative error over the parameters.
pub fn relative_error<const N: usize>(estimate: &[f32; N], truth: &[f32; N]) -> f64 {
    relative_errors(estimate, truth).iter().sum::<f64>() / N as f64
}

/// Mean squared log error over the parameters.
pub fn log_mse<const N: usize>(estimate: &[f32; N], truth: &[f32; N]) -> f64 {
    (0..N)
        .map(|k| ((estimate[k] as f64).ln() - (truth[k] as f64).ln()).powi(2))
        .sum::<f64>()
        / N as f64
}

/// Mean of a slice (0 for an empty one).
pub fn mean(xs: &[f64]) -> f64 {
    if xs.is_empty() {
        0.0
    } else {
        xs.iter().sum::<f64>() / xs.len() as f64
    }
}

/// Population standard deviation (0 for fewer than two values).
pub fn std_dev(xs: &[f64]) -> f64 {
    if xs.len() < 2 {
        return 0.0;
    }
    let m = mean(xs);
    (xs.iter().map(|x| (x - m).powi(2)).sum::<f64>() / xs.len() as f64).sqrt()
}

/// A linear ridge probe: standardised inputs, centred targets, weights solving
/// (XᵀX + λ·N·I)·w = Xᵀy by Cholesky. `x` is row-major N × D, `y` is N × K.
#[derive(Clone, Debug, PartialEq)]
pub struct RidgeProbe {
    pub mean: Vec<f64>,
    pub scale: Vec<f64>,
    pub target_mean: Vec<f64>,
    /// D × K, row-major.
    pub weights: Vec<f64>,
    pub inputs: usize,
    pub targets: usize,
}

impl RidgeProbe {
    /// Fits the probe; `lambda` is per sample (the penalty grows with N). Errors on empty or
    /// ragged data.
    pub fn fit(
        x: &[f32],
        y: &[f32],
        inputs: usize,
        targets: usize,
        lambda: f64,
    ) -> Result<Self, String> {
        let n = x.len() / inputs.max(1);
        if n == 0
            || x.len() != n * inputs
            || y.len() != n * targets
            || lambda.is_nan()
            || lambda <= 0.0
        {
            return Err(format!(
                "ridge probe: {} inputs and {} targets do not make rows of {inputs} and {targets} (or λ = {lambda} ≤ 0)",
                x.len(),
                y.len()
            ));
        }
        let column = |j: usize| (0..n).map(move |i| x[i * inputs + j] as f64);
        let mean: Vec<f64> = (0..inputs)
            .map(|j| column(j).sum::<f64>() / n as f64)
            .collect();
        let scale: Vec<f64> = (0..inputs)
            .map(|j| {
                let var = column(j).map(|v| (v - mean[j]).powi(2)).sum::<f64>() / n as f64;
                if var > 1e-12 {
                    var.sqrt()
                } else {
                    1.0
                }
            })
            .collect();
        let target_mean: Vec<f64> = (0..targets)
            .map(|k| (0..n).map(|i| y[i * targets + k] as f64).sum::<f64>() / n as f64)
            .collect();
        let mut gram = vec![0.0; inputs * inputs];
        let mut rhs = vec![0.0; inputs * targets];
        let mut row = vec![0.0; inputs];
        for i in 0..n {
            for j in 0..inputs {
                row[j] = (x[i * inputs + j] as f64 - mean[j]) / scale[j];
            }
            for a in 0..inputs {
                let ra = row[a];
                if ra == 0.0 {
                    continue;
                }
                for b in a..inputs {
                    gram[a * inputs + b] += ra * row[b];
                }
                for k in 0..targets {
                    rhs[a * targets + k] += ra * (y[i * targets + k] as f64 - target_mean[k]);
                }
            }
        }
        for a in 0..inputs {
            gram[a * inputs + a] += lambda * n as f64;
            for b in 0..a {
                gram[a * inputs + b] = gram[b * inputs + a];
            }
        }
        // Cholesky: gram = L·Lᵀ, L stored in the lower triangle.
        for j in 0..inputs {
            let mut d = gram[j * inputs + j];
            for k in 0..j {
                d -= gram[j * inputs + k].powi(2);
            }
            let d = d.sqrt();
            gram[j * inputs + j] = d;
            for i in j + 1..inputs {
                let mut s = gram[i * inputs + j];
                for k in 0..j {
                    s -= gram[i * inputs + k] * gram[j * inputs + k];
                }
                gram[i * inputs + j] = s / d;
            }
        }
        let mut weights = rhs;
        for k in 0..targets {
            for i in 0..inputs {
                let mut s = weights[i * targets + k];
                for j in 0..i {
                    s -= gram[i * inputs + j] * weights[j * targets + k];
                }
                weights[i * targets + k] = s / gram[i * inputs + i];
            }
            for i in (0..inputs).rev() {
                let mut s = weights[i * targets + k];
                for j in i + 1..inputs {
                    s -= gram[j * inputs + i] * weights[j * targets + k];
                }
                weights[i * targets + k] = s / gram[i * inputs + i];
            }
        }
        Ok(Self {
            mean,
            scale,
            target_mean,
            weights,
            inputs,
            targets,
        })
    }

    /// The probe's prediction for one input row.
    pub fn predict(&self, row: &[f32]) -> Vec<f64> {
        (0..self.targets)
            .map(|k| {
                self.target_mean[k]
                    + (0..self.inputs)
                        .map(|j| {
                            (row[j] as f64 - self.mean[j]) / self.scale[j]
                                * self.weights[j * self.targets + k]
                        })
                        .sum::<f64>()
            })
            .collect()
    }

    /// Root-mean-square error per target on rows `x` with targets `y`.
    pub fn rmse(&self, x: &[f32], y: &[f32]) -> Vec<f64> {
        let n = x.len() / self.inputs.max(1);
        let mut sq = vec![0.0; self.targets];
        for i in 0..n {
            let p = self.predict(&x[i * self.inputs..(i + 1) * self.inputs]);
            for k in 0..self.targets {
                sq[k] += (p[k] - y[i * self.targets + k] as f64).powi(2);
            }
        }
        sq.iter().map(|s| (s / n.max(1) as f64).sqrt()).collect()
    }
}
