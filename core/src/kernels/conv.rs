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
//! Method (implicit gemm, no im2col): with q = k/s (the kernel must be a multiple of the
//! stride), the padded image is rearranged space-to-depth into a matrix X with one row per
//! (channel, row phase r, column phase t) and one column per (image, block row i, block column
//! j) on a grid of Hₒ + q − 1 by Wₒ + q − 1 blocks. Tap (a, b) of the kernel then reads X
//! shifted by the constant column offset a·(Wₒ + q − 1) + b, so
//!   Y = Σ_{a,b < q} W_ab · X[:, offset_ab ..]
//! on the same grid, where W_ab (O × C·s²) holds w[o][c][a·s + r][b·s + t]. Grid columns
//! outside the Hₒ × Wₒ outputs are computed and dropped (their gradient is zero). The input
//! gradient is Σ W_abᵀ · dY added at those offsets, the weight gradient dY · X[:, offset_ab..]ᵀ;
//! X is never expanded k² times as im2col would.

use std::sync::Mutex;

use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};

use super::elementwise::{silu_all, silu_grad_all};
use super::gemm::{gemm_into, gemm_threads, View};
use super::{cpu_slice, fail, for_each_chunk, needs_grad, threads, with_data};

/// The large image side of a convolution: N images of C channels, H × W, read by a k × k
/// kernel with stride s and zero padding p into Hₒ × Wₒ outputs.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Plan {
    batch: usize,
    channels: usize,
    height: usize,
    width: usize,
    out_h: usize,
    out_w: usize,
    stride: usize,
    pad: usize,
    /// Kernel taps per dimension after space-to-depth: k / s.
    taps: usize,
    /// Block grid: Hₒ + q − 1 by Wₒ + q − 1.
    grid_h: usize,
    grid_w: usize,
}

impl Plan {
    fn new(
        (batch, channels, height, width): (usize, usize, usize, usize),
        kernel: usize,
        stride: usize,
        pad: usize,
    ) -> Result<Self> {
        if stride == 0 || kernel == 0 || height + 2 * pad < kernel || width + 2 * pad < kernel {
            return fail(format!(
                "conv: kernel {kernel}, stride {stride}, padding {pad} do not fit a {height}×{width} image"
            ));
        }
        if !kernel.is_multiple_of(stride) {
            return fail(format!(
                "conv: kernel {kernel} is not a multiple of stride {stride}"
            ));
        }
        let (out_h, out_w) = (
            (height + 2 * pad - kernel) / stride + 1,
            (width + 2 * pad - kernel) / stride + 1,
        );
        let taps = kernel / stride;
        Ok(Self {
            batch,
            channels,
            height,
            width,
            out_h,
            out_w,
            stride,
            pad,
            taps,
            grid_h: out_h + taps - 1,
            grid_w: out_w + taps - 1,
        })
    }

    /// Rows of X: C·s².
    fn rows(&self) -> usize {
        self.channels * self.stride * self.stride
    }

    /// Grid columns: N·grid_h·grid_w.
    fn columns(&self) -> usize {
        self.batch * self.grid_h * self.grid_w
    }

    /// Row length of X: the grid plus the largest tap offset, so every shifted view fits.
    fn stored_columns(&self) -> usize {
        self.columns() + self.offset(self.taps - 1, self.taps - 1)
    }

    fn offset(&self, a: usize, b: usize) -> usize {
        a * self.grid_w + b
    }

    fn image_len(&self) -> usize {
        self.batch * self.channels * self.height * self.width
    }

    /// Block indices j in [lo, hi) whose pixel j·s + phase − p lies inside [0, len).
    fn valid(&self, blocks: usize, len: usize, phase: usize) -> (usize, usize) {
        let s = self.stride;
        let lo = self.pad.saturating_sub(phase).div_ceil(s);
        let hi = if len + self.pad > phase {
            ((len + self.pad - phase - 1) / s + 1).min(blocks)
        } else {
            0
        };
        (lo.min(hi), hi)
    }

    /// Visits every (row of X, image, block row) line that overlaps the image:
    /// `f(line offset in X's row, image offset of its first pixel, count)`, where grid columns
    /// j_lo.. read pixels with stride s.
    fn for_each_line(&self, row: usize, mut f: impl FnMut(usize, usize, usize)) {
        let s = self.stride;
        let (c, r, t) = (row / (s * s), (row / s) % s, row % s);
        let (i_lo, i_hi) = self.valid(self.grid_h, self.height, r);
        let (j_lo, j_hi) = self.valid(self.grid_w, self.width, t);
        if j_lo >= j_hi {
            return;
        }
        let iw = j_lo * s + t - self.pad;
        let plane = self.height * self.width;
        for n in 0..self.batch {
            for i in i_lo..i_hi {
                let ih = i * s + r - self.pad;
                let line = (n * self.grid_h + i) * self.grid_w + j_lo;
                let pixel = (n * self.channels + c) * plane + ih * self.width + iw;
                f(line, pixel, j_hi - j_lo);
            }
        }
    }

    /// Space-to-depth: X[(c·s + r)·s + t][(n·grid_h + i)·grid_w + j] =
    /// image[n][c][i·s + r − p][j·s + t − p], zero outside the image, `stored_columns` wide.
    fn space_to_depth(&self, image: &[f32]) -> Vec<f32> {
        let s = self.stride;
        let mut x = vec![0f32; self.rows() * self.stored_columns()];
        for_each_chunk(&mut x, self.stored_columns(), |row, dst| {
            self.for_each_line(row, |line, pixel, count| {
                gather(s, &image[pixel..], &mut dst[line..line + count]);
            });
        });
        x
    }

    /// The adjoint of `space_to_depth`: each image pixel takes its one entry of X; pixels no tap
    /// reads (beyond the last window) get zero.
    fn depth_to_space(&self, x: &[f32]) -> Vec<f32> {
        let s = self.stride;
        let columns = self.stored_columns();
        let plane = self.height * self.width;
        let mut image = vec![0f32; self.image_len()];
        // One (image, channel) plane per chunk; each reads the s² rows of its channel.
        let single = Plan {
            batch: 1,
            channels: 1,
            ..*self
        };
        for_each_chunk(&mut image, plane, |index, dst| {
            let (n, c) = (index / self.channels, index % self.channels);
            for phase in 0..s * s {
                let src = &x[(c * s * s + phase) * columns + n * self.grid_h * self.grid_w..];
                single.for_each_line(phase, |line, pixel, count| {
                    scatter(s, &mut dst[pixel..], &src[line..line + count]);
                });
            }
        });
        image
    }

    /// (N, C', Hₒ, Wₒ) outputs → (C', columns) on the grid, zero off the outputs.
    fn onto_grid(&self, y: &[f32], channels: usize) -> Vec<f32> {
        let (ho, wo, m) = (self.out_h, self.out_w, self.columns());
        let mut grid = vec![0f32; channels * m];
        for_each_chunk(&mut grid, m, |o, dst| {
            for n in 0..self.batch {
                for i in 0..ho {
                    let src = &y[((n * channels + o) * ho + i) * wo..][..wo];
                    dst[(n * self.grid_h + i) * self.grid_w..][..wo].copy_from_slice(src);
                }
            }
        });
        grid
    }

    /// (C', ≥ columns) grid with row stride `stride` → (N, C', Hₒ, Wₒ), plus `bias[c']`.
    fn off_grid(
        &self,
        grid: &[f32],
        stride: usize,
        channels: usize,
        bias: Option<&[f32]>,
    ) -> Vec<f32> {
        let (ho, wo) = (self.out_h, self.out_w);
        let mut y = vec![0f32; self.batch * channels * ho * wo];
        for_each_chunk(&mut y, ho * wo, |index, dst| {
            let (n, o) = (index / channels, index % channels);
            let add = bias.map_or(0.0, |b| b[o]);
            for i in 0..ho {
                let src = &grid[o * stride + (n * self.grid_h + i) * self.grid_w..][..wo];
                for (d, v) in dst[i * wo..][..wo].iter_mut().zip(src) {
                    *d = v + add;
                }
            }
        });
        y
    }

    /// Index in the packed weights of w[o][c][ki][kj], for one (o, c): `k²` entries in w's
    /// order (row-major over ki, kj).
    fn packed_indices(&self, outputs: usize) -> Vec<usize> {
        let (s, q) = (self.stride, self.taps);
        let rows = self.rows();
        let mut indices = Vec::with_capacity(q * q * s * s);
        for ki in 0..s * q {
            for kj in 0..s * q {
                let ((a, r), (b, t)) = ((ki / s, ki % s), (kj / s, kj % s));
                indices.push((a * q + b) * outputs * rows + r * s + t);
            }
        }
        indices
    }

    /// w (O, C, k, k) → q² matrices W_ab (O × C·s²), tap-major:
    /// W_ab[o][(c·s + r)·s + t] = w[o][c][a·s + r][b·s + t].
    fn pack_weight(&self, w: &[f32], outputs: usize) -> Vec<f32> {
        let (rows, s2) = (self.rows(), self.stride * self.stride);
        let indices = self.packed_indices(outputs);
        let kk = indices.len();
        let mut packed = vec![0f32; kk * outputs * rows / s2];
        for (oc, block) in w.chunks_exact(kk).enumerate() {
            let base = (oc / self.channels) * rows + (oc % self.channels) * s2;
            for (&index, &v) in indices.iter().zip(block) {
                packed[base + index] = v;
            }
        }
        packed
    }

    /// The inverse of `pack_weight`.
    fn unpack_weight(&self, packed: &[f32], outputs: usize) -> Vec<f32> {
        let (rows, s2) = (self.rows(), self.stride * self.stride);
        let indices = self.packed_indices(outputs);
        let kk = indices.len();
        let mut w = vec![0f32; outputs * self.channels * kk];
        for (oc, block) in w.chunks_exact_mut(kk).enumerate() {
            let base = (oc / self.channels) * rows + (oc % self.channels) * s2;
            for (&index, v) in indices.iter().zip(block) {
                *v = packed[base + index];
            }
        }
        w
    }

    /// (tap index a·q + b, column offset) of every kernel tap.
    fn tap_offsets(&self) -> impl Iterator<Item = (usize, usize)> {
        let plan = *self;
        let q = plan.taps;
        (0..q * q).map(move |i| (i, plan.offset(i / q, i % q)))
    }

    /// Y (O × columns) = Σ_ab W_ab · X[:, c + offset_ab] for every grid column c.
    fn forward(&self, packed: &[f32], x: &[f32], outputs: usize) -> Result<Vec<f32>> {
        let (rows, m, stored) = (self.rows(), self.columns(), self.stored_columns());
        let taps: Vec<_> = self
            .tap_offsets()
            .map(|(tap, offset)| (View::rows(&packed[tap * outputs * rows..], rows), offset))
            .collect();
        tap_sum(outputs, m, rows, &taps, x, stored)
    }

    /// dX (C·s² × stored) = Σ_ab W_abᵀ · dY[:, c − offset_ab] (zero before the first column):
    /// the adjoint of `forward` in X, written column by column so tiles never overlap.
    fn input_grad(&self, packed: &[f32], dy: &[f32], outputs: usize) -> Result<Vec<f32>> {
        let (rows, m, stored) = (self.rows(), self.columns(), self.stored_columns());
        let lead = stored - m;
        // dY with `lead` zero columns in front, so column c − offset reads lead + c − offset.
        let mut padded = vec![0f32; outputs * stored];
        for (dst, src) in padded.chunks_mut(stored).zip(dy.chunks(m)) {
            dst[lead..].copy_from_slice(src);
        }
        let taps: Vec<_> = self
            .tap_offsets()
            .map(|(tap, offset)| {
                let w = View::rows(&packed[tap * outputs * rows..], rows).t();
                (w, lead - offset)
            })
            .collect();
        // The last `lead` columns of dX need dY beyond its end: the padded rows cover them
        // because every tap reads at most `stored − (lead − offset)` columns from its start.
        let mut tail = padded;
        tail.extend(std::iter::repeat_n(0.0, lead));
        tap_sum(rows, stored, outputs, &taps, &tail, stored)
    }

    /// dW_ab = dY · X[:, offset_ab ..]ᵀ, packed like `pack_weight`; the taps run in parallel.
    fn weight_grad(&self, dy: &[f32], x: &[f32], outputs: usize) -> Result<Vec<f32>> {
        let (rows, m, stored) = (self.rows(), self.columns(), self.stored_columns());
        let mut dw = vec![0f32; self.taps * self.taps * outputs * rows];
        let offsets: Vec<usize> = self.tap_offsets().map(|(_, offset)| offset).collect();
        let result = Mutex::new(Ok(()));
        for_each_chunk(&mut dw, outputs * rows, |tap, dst| {
            let xt = View {
                data: &x[offsets[tap]..],
                rs: stored,
                cs: 1,
            }
            .t();
            let parallelism = if offsets.len() >= threads() {
                1
            } else {
                threads()
            };
            if let Err(e) = gemm_into(
                dst,
                rows,
                false,
                outputs,
                rows,
                m,
                View::rows(dy, m),
                xt,
                parallelism,
            ) {
                *lock(&result) = Err(e);
            }
        });
        result.into_inner().unwrap_or(Ok(()))?;
        Ok(dw)
    }
}

/// out (m × n) with out[:, c] = Σ_taps lhs_tap (m × k) · rhs[:, c + start_tap], rhs rows
/// `rhs_rs` apart. Columns are cut into tiles small enough that a tile of `out` stays in cache
/// across the taps; tiles run in parallel, each gemm on one thread.
fn tap_sum(
    m: usize,
    n: usize,
    k: usize,
    taps: &[(View, usize)],
    rhs: &[f32],
    rhs_rs: usize,
) -> Result<Vec<f32>> {
    let mut out = vec![0f32; m * n];
    if m == 0 || n == 0 {
        return Ok(out);
    }
    // Tiles small enough for cache, in an even number of equal widths so that two workers
    // share them evenly (a 400-column product cut 256 + 144 kept one core idle a third of the
    // time). The cut depends on the shapes only, never on the thread count, so one and two
    // threads (and wasm) sum every column in the same order.
    let cache_tile = (1usize << 16).div_ceil(m).next_multiple_of(16).max(64);
    let even = n.div_ceil(cache_tile).next_multiple_of(2);
    let tile = n.div_ceil(even).next_multiple_of(16).max(64).min(n);
    let tiles = n.div_ceil(tile);
    let dst = SharedOut(out.as_mut_ptr());
    let result = Mutex::new(Ok(()));
    let work = |index: usize| {
        let (c0, width) = (index * tile, tile.min(n - index * tile));
        for (tap, &(lhs, start)) in taps.iter().enumerate() {
            let rhs = View {
                data: &rhs[(start + c0).min(rhs.len())..],
                rs: rhs_rs,
                cs: 1,
            };
            // SAFETY: tile `index` writes only columns c0..c0 + width of every row of `out`
            // (m × n, row stride n), which no other tile touches, and `out` outlives the loop.
            let r = unsafe {
                gemm_threads(dst.at(c0), n, m * n - c0, tap > 0, m, width, k, lhs, rhs, 1)
            };
            if let Err(e) = r {
                *lock(&result) = Err(e);
                return;
            }
        }
    };
    #[cfg(not(target_arch = "wasm32"))]
    if threads() > 1 && tiles > 1 {
        use rayon::prelude::*;
        (0..tiles).into_par_iter().for_each(work);
    } else {
        (0..tiles).for_each(work);
    }
    #[cfg(target_arch = "wasm32")]
    (0..tiles).for_each(work);
    result.into_inner().unwrap_or(Ok(()))?;
    Ok(out)
}

/// A pointer into an output buffer that tiles write disjoint columns of.
#[derive(Clone, Copy)]
struct SharedOut(*mut f32);

// SAFETY: only used by `tap_sum`, whose tiles write disjoint element sets.
unsafe impl Send for SharedOut {}
unsafe impl Sync for SharedOut {}

impl SharedOut {
    fn at(self, offset: usize) -> *mut f32 {
        self.0.wrapping_add(offset)
    }
}

/// dst[i] = src[i·s]; strides 1 and 2 are constants so the loop vectorises.
fn gather(s: usize, src: &[f32], dst: &mut [f32]) {
    fn by<const S: usize>(src: &[f32], dst: &mut [f32]) {
        for (d, chunk) in dst.iter_mut().zip(src.chunks(S)) {
            *d = chunk[0];
        }
    }
    match s {
        1 => by::<1>(src, dst),
        2 => by::<2>(src, dst),
        _ => dst
            .iter_mut()
            .zip(src.iter().step_by(s))
            .for_each(|(d, v)| *d = *v),
    }
}

/// dst[i·s] = src[i].
fn scatter(s: usize, dst: &mut [f32], src: &[f32]) {
    fn by<const S: usize>(dst: &mut [f32], src: &[f32]) {
        for (chunk, v) in dst.chunks_mut(S).zip(src) {
            chunk[0] = *v;
        }
    }
    match s {
        1 => by::<1>(dst, src),
        2 => by::<2>(dst, src),
        _ => dst
            .iter_mut()
            .step_by(s)
            .zip(src)
            .for_each(|(d, v)| *d = *v),
    }
}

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

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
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
    /// The forward's input in the layout the weight gradient reads (the space-to-depth blocks
    /// of a conv's image, the grid of a transposed conv's input); freed with the graph.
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
        let input = self.saved_input(&plan, x, small);
        let packed = plan.pack_weight(w, small);
        let (mut y, shape) = if self.transposed {
            let mut y = plan.depth_to_space(&plan.input_grad(&packed, &input, small)?);
            let plane = plan.height * plan.width;
            for (i, p) in y.chunks_mut(plane).enumerate() {
                let add = b[i % outputs];
                p.iter_mut().for_each(|v| *v += add);
            }
            (y, (plan.batch, outputs, plan.height, plan.width))
        } else {
            let grid = plan.forward(&packed, &input, outputs)?;
            let y = plan.off_grid(&grid, plan.columns(), outputs, Some(b));
            (y, (plan.batch, outputs, plan.out_h, plan.out_w))
        };
        *lock(&self.saved) = Some(input);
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
