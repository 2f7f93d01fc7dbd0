//! Gemm-based 2-D convolution and transposed convolution for training (the tokenizer of
//! DESIGN.md §5). candle 0.11 runs the input gradient of `conv2d` and the forward of
//! `conv_transpose2d` through a direct kernel without gemm, which keeps a training step at
//! 12-15% of this machine's peak; here both ops are candle `CustomOp3`s over (input, weight,
//! bias) whose forward and backward are a few large gemms.
//!
//! Layouts (all f32, row-major, contiguous):
//! - conv2d: input (N, C, H, W), weight (O, C, k, k), bias (O) → (N, O, Hₒ, Wₒ) with
//!   Hₒ = (H + 2p − k)/s + 1.
//! - conv_transpose2d: input (N, C, h, w), weight (C, O, k, k), bias (O) → (N, O, H, W) with
//!   H = (h − 1)s − 2p + k; it is the adjoint of conv2d in its input.
//!
//! Method: see [`plan`]; in short, implicit gemm on a space-to-depth grid, no im2col.

mod plan;
pub mod quantized;

use std::sync::Mutex;

use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};

use super::elementwise::{silu_all, silu_grad_all};
use super::{cpu_slice, fail, needs_grad, with_data};
use plan::{lock, Plan};

fn dims4(layout: &Layout, what: &str) -> Result<(usize, usize, usize, usize)> {
    match layout.dims() {
        &[a, b, c, d] => Ok((a, b, c, d)),
        other => fail(format!(
            "conv: {what} has shape {other:?}, expected 4 dimensions"
        )),
    }
}

/// Checks a (out/in, in/out, k, k) weight and an (outputs) bias against the input channels.
fn check_weight(
    w: (usize, usize, usize, usize),
    bias: &[usize],
    inputs: usize,
    transposed: bool,
) -> Result<(usize, usize)> {
    let (w_in, w_out) = if transposed { (w.0, w.1) } else { (w.1, w.0) };
    if w_in != inputs || w.2 != w.3 || bias != [w_out] {
        return fail(format!(
            "conv: weight {w:?} and bias {bias:?} do not match {inputs} input channels"
        ));
    }
    Ok((w_out, w.2))
}

/// Per-channel sums of an (N, C, L) tensor.
fn channel_sums(data: &[f32], channels: usize, plane: usize) -> Vec<f32> {
    let mut sums = vec![0f32; channels];
    for (i, p) in data.chunks(plane).enumerate() {
        sums[i % channels] += p.iter().sum::<f32>();
    }
    sums
}

/// SiLU after the bias, fused into the op: `apply` keeps the pre-activation for `grad`.
#[derive(Default)]
struct FusedSilu {
    enabled: bool,
    pre: Mutex<Option<Vec<f32>>>,
}

impl FusedSilu {
    fn new(enabled: bool) -> Self {
        Self {
            enabled,
            pre: Mutex::default(),
        }
    }

    fn apply(&self, y: &mut Vec<f32>) {
        if self.enabled {
            let out = silu_all(y);
            *lock(&self.pre) = Some(std::mem::replace(y, out));
        }
    }

    /// The gradient before the activation, from the gradient after it.
    fn grad(&self, g: &[f32]) -> Result<Option<Vec<f32>>> {
        if !self.enabled {
            return Ok(None);
        }
        let pre = match lock(&self.pre).take() {
            Some(pre) => pre,
            None => return fail("conv: SiLU pre-activation missing (backward ran twice?)".into()),
        };
        Ok(Some(silu_grad_all(&pre, g)))
    }
}

/// conv2d (`transposed` = false) or conv_transpose2d over (input, weight, bias), then `silu`.
/// The two are adjoint: with the plan of the large image, a conv reads it through
/// space-to-depth and writes the small grid, a transposed conv does the reverse, and each one's
/// backward is the other's forward plus the weight gradient.
struct GemmConv {
    stride: usize,
    pad: usize,
    transposed: bool,
    silu: FusedSilu,
    /// The forward's packed weight, reused by the input gradient.
    packed: Mutex<Option<Vec<f32>>>,
    /// A conv's input in the layout its weight gradient reads (the space-to-depth blocks of
    /// the image), kept by the forward and freed with the graph. A transposed conv's forward
    /// does not need its input's grid, so its backward makes it.
    saved: Mutex<Option<Vec<f32>>>,
}

impl GemmConv {
    /// The plan of the large image, and the output and input channel counts of the weight read
    /// as a conv weight (O, C, k, k): a transposed weight (C_in, C_out, k, k) is one with
    /// O = C_in over C = C_out.
    fn plan(&self, dims: (usize, usize, usize, usize), outputs: usize, k: usize) -> Result<Plan> {
        if !self.transposed {
            return Plan::new(dims, k, self.stride, self.pad);
        }
        let (n, _c, h, w) = dims;
        let side = |len: usize| ((len.max(1) - 1) * self.stride + k).checked_sub(2 * self.pad);
        let (Some(height), Some(width)) = (side(h), side(w)) else {
            return fail(format!(
                "conv_transpose: kernel {k}, stride {}, padding {} do not fit a {h}×{w} input",
                self.stride, self.pad
            ));
        };
        let plan = Plan::new((n, outputs, height, width), k, self.stride, self.pad)?;
        if (plan.out_h, plan.out_w) != (h, w) {
            return fail(format!("conv_transpose: {h}×{w} input is not reachable"));
        }
        Ok(plan)
    }

    /// The input in the layout its weight gradient reads.
    fn saved_input(&self, plan: &Plan, x: &[f32], small: usize) -> Vec<f32> {
        if self.transposed {
            plan.onto_grid(x, small)
        } else {
            plan.space_to_depth(x)
        }
    }
}

impl CustomOp3 for GemmConv {
    fn name(&self) -> &'static str {
        if self.transposed {
            "gemm-conv-transpose2d"
        } else {
            "gemm-conv2d"
        }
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
        let dims = dims4(xl, "input")?;
        let (outputs, k) = check_weight(dims4(wl, "weight")?, bl.dims(), dims.1, self.transposed)?;
        let plan = self.plan(dims, outputs, k)?;
        let (x, w, b) = (
            cpu_slice(xs, xl, "input")?,
            cpu_slice(ws, wl, "weight")?,
            cpu_slice(bs, bl, "bias")?,
        );
        // Channels of the small side: a conv's outputs, a transposed conv's inputs.
        let small = if self.transposed { dims.1 } else { outputs };
        let packed = plan.pack_weight(w, small);
        // A transposed conv reads its input as it is; the grid its weight gradient reads is
        // made in the backward, when there is one.
        let (mut y, shape) = if self.transposed {
            let y = plan.transposed_forward(&packed, x, small, b)?;
            (y, (plan.batch, outputs, plan.height, plan.width))
        } else {
            let input = plan.space_to_depth(x);
            let grid = plan.forward(&packed, &input, outputs)?;
            *lock(&self.saved) = Some(input);
            let y = plan.off_grid(&grid, plan.columns(), outputs, Some(b));
            (y, (plan.batch, outputs, plan.out_h, plan.out_w))
        };
        *lock(&self.packed) = Some(packed);
        self.silu.apply(&mut y);
        Ok((CpuStorage::F32(y), Shape::from(shape)))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let dims = x.dims4()?;
        let (w0, w1, k, _) = w.dims4()?;
        let (outputs, small) = if self.transposed { (w1, w0) } else { (w0, w0) };
        let plan = self.plan(dims, outputs, k)?;
        let device = x.device();
        // The output gradient in the layout the weight gradient reads, and the bias gradient.
        let (dy, db) = with_data(grad, "gradient", |g| {
            let pre = self.silu.grad(g)?;
            let g = pre.as_deref().unwrap_or(g);
            let plane = g.len() / (plan.batch * outputs);
            let dy = if self.transposed {
                plan.space_to_depth(g)
            } else {
                plan.onto_grid(g, outputs)
            };
            Ok((dy, channel_sums(g, outputs, plane)))
        })?;
        let input = match lock(&self.saved).take() {
            Some(input) => input,
            None => with_data(x, "input", |x| Ok(self.saved_input(&plan, x, small)))?,
        };
        let (grid, blocks) = if self.transposed {
            (&input, &dy)
        } else {
            (&dy, &input)
        };
        let dw = plan.unpack_weight(&plan.weight_grad(grid, blocks, small)?, small);
        drop(input);
        let dx = if needs_grad(x) {
            let packed = match lock(&self.packed).take() {
                Some(packed) => packed,
                None => with_data(w, "weight", |w| Ok(plan.pack_weight(w, small)))?,
            };
            let dx = if self.transposed {
                let dx_grid = plan.forward(&packed, &dy, small)?;
                plan.off_grid(&dx_grid, plan.columns(), small, None)
            } else {
                plan.depth_to_space(&plan.input_grad(&packed, &dy, small)?)
            };
            Some(Tensor::from_vec(dx, dims, device)?)
        } else {
            None
        };
        Ok((
            dx,
            Some(Tensor::from_vec(dw, w.shape(), device)?),
            Some(Tensor::from_vec(db, outputs, device)?),
        ))
    }
}

/// What follows the bias inside a fused conv op.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Post {
    Linear,
    Silu,
}

fn apply(x: &Tensor, weight: &Tensor, bias: &Tensor, op: GemmConv) -> Result<Tensor> {
    x.contiguous()?
        .apply_op3(&weight.contiguous()?, &bias.contiguous()?, op)
}

fn op(stride: usize, pad: usize, transposed: bool, post: Post) -> GemmConv {
    GemmConv {
        stride,
        pad,
        transposed,
        silu: FusedSilu::new(post == Post::Silu),
        packed: Mutex::default(),
        saved: Mutex::default(),
    }
}

/// conv2d(x, weight) + bias through gemm (same numbers as candle's `conv2d` with dilation 1
/// and one group, followed by a per-channel bias). The kernel must be a multiple of the stride.
pub fn conv2d(
    x: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    stride: usize,
    pad: usize,
) -> Result<Tensor> {
    conv2d_post(x, weight, bias, stride, pad, Post::Linear)
}

/// `conv2d` followed by `post` in the same op (one graph node instead of two).
pub fn conv2d_post(
    x: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    stride: usize,
    pad: usize,
    post: Post,
) -> Result<Tensor> {
    apply(x, weight, bias, op(stride, pad, false, post))
}

/// conv_transpose2d(x, weight) + bias through gemm (candle's `conv_transpose2d` with output
/// padding 0 and dilation 1, followed by a per-channel bias).
pub fn conv_transpose2d(
    x: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    stride: usize,
    pad: usize,
) -> Result<Tensor> {
    conv_transpose2d_post(x, weight, bias, stride, pad, Post::Linear)
}

/// `conv_transpose2d` followed by `post` in the same op.
pub fn conv_transpose2d_post(
    x: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    stride: usize,
    pad: usize,
    post: Post,
) -> Result<Tensor> {
    apply(x, weight, bias, op(stride, pad, true, post))
}
