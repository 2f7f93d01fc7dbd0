//! The linear layer as one gemm op for training: y = x·Wᵀ + b forward and its two backward
//! gemms (the helpers of `kernels::gemm`), a candle `CustomOp3` over (input, weight, bias). In
//! wasm, a forward of up to four rows (the demo's batch-1 networks) takes dot products of
//! contiguous rows instead, about a third faster in imagination than gemm's small-matrix path.

use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};

use super::gemm::{gemm_into, View};
use super::{cpu_slice, fail, needs_grad, threads, with_data};

/// y = x·Wᵀ + b for x (rows, in), W (out, in), b (out) as one op: one gemm forward, two
/// backward, and no transposed-weight node whose gradient candle would accumulate separately.
struct LinearOp;

impl CustomOp3 for LinearOp {
    fn name(&self) -> &'static str {
        "gemm-linear"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        ws: &CpuStorage,
        wl: &Layout,
        bs: &CpuStorage,
        bl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (&[rows, inputs], &[outputs, w_in], &[b_len]) = (xl.dims(), wl.dims(), bl.dims())
        else {
            return fail(format!(
                "linear: input {:?}, weight {:?}, bias {:?} (expected 2, 2 and 1 dimensions)",
                xl.dims(),
                wl.dims(),
                bl.dims()
            ));
        };
        if w_in != inputs || b_len != outputs {
            return fail(format!(
                "linear: input {:?}, weight {:?}, bias {:?} do not match",
                xl.dims(),
                wl.dims(),
                bl.dims()
            ));
        }
        let (x, w, b) = (
            cpu_slice(xs, xl, "input")?,
            cpu_slice(ws, wl, "weight")?,
            cpu_slice(bs, bl, "bias")?,
        );
        let mut y: Vec<f32> = (0..rows).flat_map(|_| b.iter().copied()).collect();
        #[cfg(target_arch = "wasm32")]
        if rows <= FEW_ROWS {
            few_rows(&mut y, x, w, inputs, outputs);
            return Ok((CpuStorage::F32(y), Shape::from((rows, outputs))));
        }
        let wt = View::rows(w, inputs).t();
        gemm_into(
            &mut y,
            outputs,
            true,
            rows,
            outputs,
            inputs,
            View::rows(x, inputs),
            wt,
            threads(),
        )?;
        Ok((CpuStorage::F32(y), Shape::from((rows, outputs))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (rows, inputs) = x.dims2()?;
        let outputs = w.dim(0)?;
        let device = x.device();
        with_data(grad, "gradient", |g| {
            let gv = View::rows(g, outputs);
            let mut db = vec![0f32; outputs];
            for row in g.chunks(outputs) {
                db.iter_mut().zip(row).for_each(|(d, v)| *d += v);
            }
            let mut dw = vec![0f32; outputs * inputs];
            with_data(x, "input", |x| {
                let xv = View::rows(x, inputs);
                gemm_into(
                    &mut dw,
                    inputs,
                    false,
                    outputs,
                    inputs,
                    rows,
                    gv.t(),
                    xv,
                    threads(),
                )
            })?;
            let dx = if needs_grad(x) {
                let mut dx = vec![0f32; rows * inputs];
                with_data(w, "weight", |w| {
                    let wv = View::rows(w, inputs);
                    gemm_into(
                        &mut dx,
                        inputs,
                        false,
                        rows,
                        inputs,
                        outputs,
                        gv,
                        wv,
                        threads(),
                    )
                })?;
                Some(Tensor::from_vec(dx, (rows, inputs), device)?)
            } else {
                None
            };
            Ok((
                dx,
                Some(Tensor::from_vec(dw, (outputs, inputs), device)?),
                Some(Tensor::from_vec(db, outputs, device)?),
            ))
        })
    }
}

/// Rows up to which wasm multiplies by dot products instead of gemm.
#[cfg(target_arch = "wasm32")]
const FEW_ROWS: usize = 4;

/// y (rows, out) += x (rows, in) · Wᵀ for W (out, in): one dot product of two contiguous rows per
/// output (simd128, four accumulators of four lanes).
#[cfg(target_arch = "wasm32")]
fn few_rows(y: &mut [f32], x: &[f32], w: &[f32], inputs: usize, outputs: usize) {
    use core::arch::wasm32::*;
    let whole = inputs - inputs % 16;
    for (xr, yr) in x.chunks(inputs).zip(y.chunks_mut(outputs)) {
        for (wr, out) in w.chunks(inputs).zip(yr.iter_mut()) {
            let (mut a0, mut a1, mut a2, mut a3) = (
                f32x4_splat(0.0),
                f32x4_splat(0.0),
                f32x4_splat(0.0),
                f32x4_splat(0.0),
            );
            let (xp, wp) = (xr.as_ptr(), wr.as_ptr());
            let mut k = 0;
            while k < whole {
                // SAFETY: k + 16 ≤ inputs = xr.len() = wr.len().
                unsafe {
                    let l = |p: *const f32, o: usize| v128_load(p.add(k + o) as *const v128);
                    a0 = f32x4_add(a0, f32x4_mul(l(xp, 0), l(wp, 0)));
                    a1 = f32x4_add(a1, f32x4_mul(l(xp, 4), l(wp, 4)));
                    a2 = f32x4_add(a2, f32x4_mul(l(xp, 8), l(wp, 8)));
                    a3 = f32x4_add(a3, f32x4_mul(l(xp, 12), l(wp, 12)));
                }
                k += 16;
            }
            let a = f32x4_add(f32x4_add(a0, a1), f32x4_add(a2, a3));
            let mut sum = (f32x4_extract_lane::<0>(a) + f32x4_extract_lane::<1>(a))
                + (f32x4_extract_lane::<2>(a) + f32x4_extract_lane::<3>(a));
            for j in whole..inputs {
                sum += xr[j] * wr[j];
            }
            *out += sum;
        }
    }
}

/// x·Wᵀ + b for x (rows, in) through gemm (candle's `x.matmul(&w.t())` plus a broadcast bias).
pub fn linear(x: &Tensor, weight: &Tensor, bias: &Tensor) -> Result<Tensor> {
    x.contiguous()?
        .apply_op3(&weight.contiguous()?, &bias.contiguous()?, LinearOp)
}
