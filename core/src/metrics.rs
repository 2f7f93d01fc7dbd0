//! Evaluation metrics of the paper's protocol (Section VI-B), as pure functions.
//!
//! Chassis parameter estimation: relative error mean (1/7 Σ_k |θ̂_k − θ*_k| / |θ*_k|),
//! log-space MSE (1/7 Σ_k (ln θ̂_k − ln θ*_k)²) and consistency (the standard deviation of the
//! per-episode relative error across episodes).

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
