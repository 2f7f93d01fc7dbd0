//! Fused element-wise kernels: SiLU, tanh and σ as one vectorised pass forward and one
//! backward, and one GRU step from its projections, each a candle custom op on f32 CPU tensors.
//! Every SIMD width gives the same bits (plain multiplies and adds, no libm), natively and in
//! wasm.

use candle_core::{Result, Tensor};

use super::{cpu_slice, for_each_chunk, with_data};

/// SiLU x·σ(x) as one fused op: one pass forward and one pass backward, where candle's own
/// `silu` runs nine tensor ops in its backward.
pub fn silu(x: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op1(ActivationOp::Silu)
}

/// e^x in f32 without a libm call or a branch, so that element-wise loops over it vectorise:
/// x = n·ln 2 + r with |r| ≤ ln 2 / 2 (Cody-Waite split of ln 2), e^r from its degree-6 Taylor
/// polynomial (truncation below 1.2e-7 relative), 2^n from the exponent bits. Inputs are
/// clamped to [−87, 88], where 2^n stays a normal number. Plain multiplies and adds only, so
/// every SIMD width (SSE2, AVX2, wasm simd128) gives the same bits.
#[inline(always)]
pub(crate) fn exp_f32(x: f32) -> f32 {
    // Adding and subtracting 1.5·2^23 rounds to the nearest integer.
    const ROUND: f32 = 12_582_912.0;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    let x = x.clamp(-87.0, 88.0);
    let n = (x * core::f32::consts::LOG2_E + ROUND) - ROUND;
    let r = (x - n * LN2_HI) - n * LN2_LO;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0))))));
    // 2^n from the bits of n + 127 + 2^23, an integer whose low mantissa bits are n + 127
    // (no float-to-int cast, which keeps the loop vectorised).
    let biased = (n + (127.0 + 8_388_608.0))
        .to_bits()
        .wrapping_sub(0x4B00_0000);
    p * f32::from_bits(biased << 23)
}

#[inline(always)]
pub(crate) fn silu_value(x: f32) -> f32 {
    x / (1.0 + exp_f32(-x))
}

/// d/dx x·σ(x) = σ(x)·(1 + x·(1 − σ(x))).
#[inline(always)]
pub(crate) fn silu_derivative(x: f32) -> f32 {
    let s = 1.0 / (1.0 + exp_f32(-x));
    s * (1.0 + x * (1.0 - s))
}

/// Runs `body` compiled for AVX2 when the CPU has it (8 lanes instead of SSE2's 4); the
/// results are the same bits either way.
#[inline(always)]
fn widest(body: impl FnOnce()) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        #[target_feature(enable = "avx2")]
        fn avx2(body: impl FnOnce()) {
            body()
        }
        // SAFETY: the CPU supports AVX2, checked above.
        return unsafe { avx2(body) };
    }
    body()
}

/// f(x) element by element, in parallel chunks; `f` is inlined into a loop compiled for the
/// widest SIMD the CPU has.
fn map_all(x: &[f32], f: impl Fn(f32) -> f32 + Copy + Sync) -> Vec<f32> {
    let mut out = vec![0f32; x.len()];
    for_each_chunk(&mut out, CHUNK, |i, chunk| {
        let x = &x[i * CHUNK..][..chunk.len()];
        widest(|| {
            for (y, &x) in chunk.iter_mut().zip(x) {
                *y = f(x);
            }
        })
    });
    out
}

/// f(a, b) element by element, as `map_all`.
fn map2_all(a: &[f32], b: &[f32], f: impl Fn(f32, f32) -> f32 + Copy + Sync) -> Vec<f32> {
    let mut out = vec![0f32; a.len()];
    for_each_chunk(&mut out, CHUNK, |i, chunk| {
        let n = chunk.len();
        let (a, b) = (&a[i * CHUNK..][..n], &b[i * CHUNK..][..n]);
        widest(|| {
            for ((d, &a), &b) in chunk.iter_mut().zip(a).zip(b) {
                *d = f(a, b);
            }
        })
    });
    out
}

/// SiLU(x), element by element.
pub(crate) fn silu_all(x: &[f32]) -> Vec<f32> {
    map_all(x, silu_value)
}

/// g · SiLU'(x), element by element.
pub(crate) fn silu_grad_all(x: &[f32], g: &[f32]) -> Vec<f32> {
    map2_all(x, g, |x, g| g * silu_derivative(x))
}

/// Elements per parallel chunk of an element-wise op.
const CHUNK: usize = 1 << 14;

/// tanh(x) in f32, vectorisable: the odd Taylor series to x⁹ below |x| = 1/4 (truncation
/// below 1e-8 relative), 1 − 2/(1 + e^{2|x|}) above, where the cancellation costs at most a
/// factor of 3 on f32 rounding; the sign restored.
#[inline(always)]
fn tanh_value(x: f32) -> f32 {
    let a = x.abs();
    let a2 = a * a;
    let series = a
        * (1.0
            + a2 * (-1.0 / 3.0 + a2 * (2.0 / 15.0 + a2 * (-17.0 / 315.0 + a2 * (62.0 / 2835.0)))));
    let far = 1.0 - 2.0 / (1.0 + exp_f32(2.0 * a));
    let t = if a < 0.25 { series } else { far };
    t.copysign(x)
}

#[inline(always)]
fn sigmoid_value(x: f32) -> f32 {
    1.0 / (1.0 + exp_f32(-x))
}

/// An element-wise activation as one op: one vectorised pass forward, one backward (candle's
/// `silu` runs nine tensor ops in its backward, its `tanh` calls libm per element, and a sigmoid
/// composed from it adds two more passes each way).
#[derive(Clone, Copy)]
enum ActivationOp {
    Silu,
    Tanh,
    Sigmoid,
}

impl candle_core::CustomOp1 for ActivationOp {
    fn name(&self) -> &'static str {
        match self {
            Self::Silu => "fused-silu",
            Self::Tanh => "fused-tanh",
            Self::Sigmoid => "fused-sigmoid",
        }
    }

    fn cpu_fwd(
        &self,
        storage: &candle_core::CpuStorage,
        layout: &candle_core::Layout,
    ) -> Result<(candle_core::CpuStorage, candle_core::Shape)> {
        let x = cpu_slice(storage, layout, self.name())?;
        let y = match self {
            Self::Silu => silu_all(x),
            Self::Tanh => map_all(x, tanh_value),
            Self::Sigmoid => map_all(x, sigmoid_value),
        };
        Ok((candle_core::CpuStorage::F32(y), layout.shape().clone()))
    }

    /// dy/dx from the input for SiLU, from the output y for tanh (1 − y²) and σ (y(1 − y)).
    fn bwd(&self, arg: &Tensor, res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let from = if matches!(self, Self::Silu) { arg } else { res };
        let dx = with_data(from, self.name(), |v| {
            with_data(grad, self.name(), |g| {
                Ok(match self {
                    Self::Silu => silu_grad_all(v, g),
                    Self::Tanh => map2_all(v, g, |y, g| g * (1.0 - y * y)),
                    Self::Sigmoid => map2_all(v, g, |y, g| g * y * (1.0 - y)),
                })
            })
        })?;
        Ok(Some(Tensor::from_vec(dx, arg.shape(), arg.device())?))
    }
}

/// tanh(x) as one fused op (f32, CPU).
pub fn tanh(x: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op1(ActivationOp::Tanh)
}

/// σ(x) = 1 / (1 + e^−x) as one fused op (f32, CPU).
pub fn sigmoid(x: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op1(ActivationOp::Sigmoid)
}

/// One GRU step from its projections, as one op: with xi = W x + b and hh = U h + b_h, each
/// (batch, 3·hidden) in gate order r, z, n,
///   r = σ(xi_r + hh_r), z = σ(xi_z + hh_z), n = tanh(xi_n + r ⊙ hh_n), h' = (1 − z) ⊙ n + z ⊙ h.
/// The composition takes ten element-wise tensor ops forward and more backward, per step.
pub fn gru_cell(xi: &Tensor, hh: &Tensor, h: &Tensor) -> Result<Tensor> {
    xi.contiguous()?
        .apply_op3(&hh.contiguous()?, &h.contiguous()?, GruCell)
}

struct GruCell;

/// The gates of one element: (r, z, n).
#[inline(always)]
fn gru_gates(xi: [f32; 3], hh: [f32; 3]) -> (f32, f32, f32) {
    let r = sigmoid_value(xi[0] + hh[0]);
    let z = sigmoid_value(xi[1] + hh[1]);
    let n = tanh_value(xi[2] + r * hh[2]);
    (r, z, n)
}

impl candle_core::CustomOp3 for GruCell {
    fn name(&self) -> &'static str {
        "fused-gru-cell"
    }

    fn cpu_fwd(
        &self,
        xs: &candle_core::CpuStorage,
        xl: &candle_core::Layout,
        hhs: &candle_core::CpuStorage,
        hhl: &candle_core::Layout,
        hs: &candle_core::CpuStorage,
        hl: &candle_core::Layout,
    ) -> Result<(candle_core::CpuStorage, candle_core::Shape)> {
        let (xi, hh, h) = (
            cpu_slice(xs, xl, "gru input projection")?,
            cpu_slice(hhs, hhl, "gru hidden projection")?,
            cpu_slice(hs, hl, "gru state")?,
        );
        let (batch, hidden) = hl.shape().dims2()?;
        if xl.dims() != [batch, 3 * hidden] || hhl.dims() != [batch, 3 * hidden] {
            return Err(candle_core::Error::Msg(format!(
                "gru cell: projections {:?} and {:?} do not match a ({batch}, {hidden}) state",
                xl.dims(),
                hhl.dims()
            )));
        }
        let mut out = vec![0f32; batch * hidden];
        for (b, row) in out.chunks_mut(hidden).enumerate() {
            let (x, u, h) = (
                &xi[3 * hidden * b..],
                &hh[3 * hidden * b..],
                &h[hidden * b..],
            );
            for (j, o) in row.iter_mut().enumerate() {
                let at = |v: &[f32]| [v[j], v[hidden + j], v[2 * hidden + j]];
                let (_, z, n) = gru_gates(at(x), at(u));
                *o = (1.0 - z) * n + z * h[j];
            }
        }
        Ok((candle_core::CpuStorage::F32(out), hl.shape().clone()))
    }

    fn bwd(
        &self,
        xi: &Tensor,
        hh: &Tensor,
        h: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (batch, hidden) = h.dims2()?;
        let (xi_v, hh_v, h_v, g_v) = (
            xi.flatten_all()?.to_vec1::<f32>()?,
            hh.flatten_all()?.to_vec1::<f32>()?,
            h.flatten_all()?.to_vec1::<f32>()?,
            grad.contiguous()?.flatten_all()?.to_vec1::<f32>()?,
        );
        let mut d_xi = vec![0f32; batch * 3 * hidden];
        let mut d_hh = vec![0f32; batch * 3 * hidden];
        let mut d_h = vec![0f32; batch * hidden];
        for b in 0..batch {
            let (x, u) = (&xi_v[3 * hidden * b..], &hh_v[3 * hidden * b..]);
            let (dx, du) = (
                &mut d_xi[3 * hidden * b..][..3 * hidden],
                &mut d_hh[3 * hidden * b..][..3 * hidden],
            );
            for j in 0..hidden {
                let at = |v: &[f32]| [v[j], v[hidden + j], v[2 * hidden + j]];
                let (r, z, n) = gru_gates(at(x), at(u));
                let g = g_v[hidden * b + j];
                let state = h_v[hidden * b + j];
                // Through n (tanh), z and r (sigmoids); hh_n meets r in a product.
                let da = g * (1.0 - z) * (1.0 - n * n);
                let dz = g * (state - n) * z * (1.0 - z);
                let dr = da * u[2 * hidden + j] * r * (1.0 - r);
                dx[j] = dr;
                du[j] = dr;
                dx[hidden + j] = dz;
                du[hidden + j] = dz;
                dx[2 * hidden + j] = da;
                du[2 * hidden + j] = da * r;
                d_h[hidden * b + j] = g * z;
            }
        }
        let device = h.device();
        Ok((
            Some(Tensor::from_vec(d_xi, (batch, 3 * hidden), device)?),
            Some(Tensor::from_vec(d_hh, (batch, 3 * hidden), device)?),
            Some(Tensor::from_vec(d_h, (batch, hidden), device)?),
        ))
    }
}
