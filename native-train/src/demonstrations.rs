//! The noise of the expert's demonstrations (`run.demonstrations`, `diag clone`).

use dynadreamer_core::util::standard_normal;
use rand_chacha::ChaCha8Rng;

/// Correlation time (s) of the demonstrations' noise, as `egodyn collect` uses.
pub const DEMONSTRATION_NOISE_TIME: f64 = 0.25;

/// One 0.1 s step of the demonstrations' Ornstein-Uhlenbeck noise on [throttle, steering]
/// (stationary σ `sigma`, correlation time [`DEMONSTRATION_NOISE_TIME`]); `diag clone` draws
/// its demonstrations with the same noise.
pub fn demonstration_noise_step(drift: &mut [f64; 2], sigma: f64, rng: &mut ChaCha8Rng) {
    let keep = (-dynadreamer_core::sim::chassis::STEP_DT / DEMONSTRATION_NOISE_TIME).exp();
    let drive = (1.0 - keep * keep).sqrt();
    for d in drift {
        *d = keep * *d + drive * sigma * standard_normal(rng);
    }
}
