//! Small deterministic helpers: uniform sampling from any `RngCore` (independent of `rand`'s
//! distribution code, so streams stay fixed across versions) and FNV-1a trajectory hashing.

use glam::DVec2;
use rand::RngCore;

/// Unit vector at `angle` (rad) from `libm`: glam's `from_angle` uses the platform's sin/cos,
/// which differ between native and wasm in the last bit.
pub fn unit(angle: f64) -> DVec2 {
    DVec2::new(libm::cos(angle), libm::sin(angle))
}

/// A uniform sample from [lo, hi) built from the top 53 bits of one `u64`.
/// Median milliseconds of `reps` runs of `f` after one warm-up run, timed with the clock
/// `now_ms` (the caller's: std's `Instant` does not exist on wasm32-unknown-unknown).
pub fn median_ms<E>(
    reps: usize,
    now_ms: &dyn Fn() -> f64,
    mut f: impl FnMut() -> Result<(), E>,
) -> Result<f64, E> {
    f()?;
    let mut times = Vec::with_capacity(reps.max(1));
    for _ in 0..reps.max(1) {
        let t0 = now_ms();
        f()?;
        times.push(now_ms() - t0);
    }
    times.sort_by(f64::total_cmp);
    Ok(times[times.len() / 2])
}

/// A standard normal draw: Box–Muller on two uniforms of `rng` (libm, so identical in wasm).
pub fn standard_normal(rng: &mut impl RngCore) -> f64 {
    let u1 = uniform(rng, f64::MIN_POSITIVE, 1.0);
    let u2 = uniform(rng, 0.0, 1.0);
    libm::sqrt(-2.0 * libm::log(u1)) * libm::cos(std::f64::consts::TAU * u2)
}

pub fn uniform(rng: &mut impl RngCore, lo: f64, hi: f64) -> f64 {
    let unit = (rng.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64);
    lo + (hi - lo) * unit
}

/// 64-bit FNV-1a over the exact bit patterns of the values fed to it.
#[derive(Clone, Copy, Debug)]
pub struct TrajectoryHash(u64);

impl Default for TrajectoryHash {
    fn default() -> Self {
        Self(0xcbf2_9ce4_8422_2325)
    }
}

impl TrajectoryHash {
    pub fn new() -> Self {
        Self::default()
    }

    pub fn bytes(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.0 ^= u64::from(b);
            self.0 = self.0.wrapping_mul(0x0000_0100_0000_01b3);
        }
    }

    pub fn f64s(&mut self, values: &[f64]) {
        for v in values {
            self.bytes(&v.to_bits().to_le_bytes());
        }
    }

    pub fn finish(&self) -> u64 {
        self.0
    }

    /// The hash as 16 lower-case hex digits.
    pub fn hex(&self) -> String {
        format!("{:016x}", self.0)
    }
}
