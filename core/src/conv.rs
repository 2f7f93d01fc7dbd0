//! Gemm-based 2-D convolution and transposed convolution for training (the tokenizer of
//! DESIGN.md §5). candle 0.11 runs the input gradient of `conv2d` and the forward of
//! `conv_transpose2d` through a direct kernel without gemm, which keeps a training step at
//! 12-15% of this machine's peak; here both ops are candle `CustomOp3`s over (input, weight,
//! bias) whose forward and backward are im2col / col2im around one large gemm each.
//!
//! Layouts (all f32, row-major, contiguous):
//! - conv2d: input (N, C, H, W), weight (O, C, k, k), bias (O) → (N, O, Hₒ, Wₒ) with
//!   Hₒ = (H + 2p − k)/s + 1.
//! - conv_transpose2d: input (N, C, h, w), weight (C, O, k, k), bias (O) → (N, O, H, W) with
//!   H = (h − 1)s − 2p + k; it is the adjoint of conv2d in its input.
//!
//! The column matrix of an image has one row per (channel, kernel row, kernel column) and one
//! column per (image, output row, output column), so the whole batch is one gemm and the
//! weight gradient is a single reduction over every output position.

use std::sync::Mutex;

use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Storage, Tensor};

fn fail<T>(message: String) -> Result<T> {
    Err(candle_core::Error::Msg(message))
}

/// The image side of an im2col pair: a batch of `channels`-plane images of `height × width`
/// read by a `kernel × kernel` window with `stride` and zero `pad`, giving `out_h × out_w`
/// positions.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Geometry {
    batch: usize,
    channels: usize,
    height: usize,
    width: usize,
    out_h: usize,
    out_w: usize,
    kernel: usize,
    stride: usize,
    pad: usize,
}

impl Geometry {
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
        Ok(Self {
            batch,
            channels,
            height,
            width,
            out_h: (height + 2 * pad - kernel) / stride + 1,
            out_w: (width + 2 * pad - kernel) / stride + 1,
            kernel,
            stride,
            pad,
        })
    }

    /// Rows of the column matrix: C·k².
    fn rows(&self) -> usize {
        self.channels * self.kernel * self.kernel
    }

    /// Output positions of one image.
    fn positions(&self) -> usize {
        self.out_h * self.out_w
    }

    /// Columns of the column matrix: N·Hₒ·Wₒ.
    fn columns(&self) -> usize {
        self.batch * self.positions()
    }

    fn image_len(&self) -> usize {
        self.batch * self.channels * self.height * self.width
    }

    /// Output indices o in [lo, hi) whose input index o·s + offset − p lies in [0, len).
    fn valid(&self, out_len: usize, len: usize, offset: usize) -> (usize, usize) {
        let s = self.stride;
        let lo = self.pad.saturating_sub(offset).div_ceil(s);
        let hi = if len + self.pad > offset {
            ((len + self.pad - offset - 1) / s + 1).min(out_len)
        } else {
            0
        };
        (lo.min(hi), hi)
    }

    /// Visits every (image, output row) line of column-matrix row `row` that overlaps the
    /// image: `f(n, c, ih, oh, ow_lo, count, iw_lo)` where output columns ow_lo..ow_lo + count
    /// read input columns iw_lo, iw_lo + s, …
    fn for_each_line(
        &self,
        row: usize,
        mut f: impl FnMut(usize, usize, usize, usize, usize, usize, usize),
    ) {
        let k = self.kernel;
        let (c, ki, kj) = (row / (k * k), (row / k) % k, row % k);
        let (oh_lo, oh_hi) = self.valid(self.out_h, self.height, ki);
        let (ow_lo, ow_hi) = self.valid(self.out_w, self.width, kj);
        if ow_lo >= ow_hi {
            return;
        }
        let iw_lo = ow_lo * self.stride + kj - self.pad;
        for n in 0..self.batch {
            for oh in oh_lo..oh_hi {
                let ih = oh * self.stride + ki - self.pad;
                f(n, c, ih, oh, ow_lo, ow_hi - ow_lo, iw_lo);
            }
        }
    }

    /// cols[(c·k + i)·k + j][(n·Hₒ + oh)·Wₒ + ow] = image[n][c][oh·s + i − p][ow·s + j − p],
    /// zero where the window reads padding.
    fn im2col(&self, image: &[f32]) -> Vec<f32> {
        let (s, w, l) = (self.stride, self.width, self.positions());
        let (hw, chw) = (self.height * w, self.channels * self.height * w);
        let mut cols = vec![0f32; self.rows() * self.columns()];
        for_each_chunk(&mut cols, self.columns(), |row, line| {
            self.for_each_line(row, |n, c, ih, oh, ow_lo, count, iw_lo| {
                let src = &image[n * chw + c * hw + ih * w + iw_lo..];
                let dst = &mut line[n * l + oh * self.out_w + ow_lo..][..count];
                gather(s, src, dst);
            });
        });
        cols
    }

    /// The adjoint of `im2col`: image[n][c][ih][iw] = Σ of every column entry that reads it.
    fn col2im(&self, cols: &[f32]) -> Vec<f32> {
        let columns = self.columns();
        let (s, w, l) = (self.stride, self.width, self.positions());
        let hw = self.height * w;
        let mut image = vec![0f32; self.image_len()];
        // Images are independent, so each one is accumulated by one thread.
        let single = Geometry { batch: 1, ..*self };
        for_each_chunk(&mut image, self.channels * hw, |n, plane| {
            for row in 0..self.rows() {
                let line = &cols[row * columns + n * l..][..l];
                single.for_each_line(row, |_, c, ih, oh, ow_lo, count, iw_lo| {
                    let dst = &mut plane[c * hw + ih * w + iw_lo..];
                    let src = &line[oh * self.out_w + ow_lo..][..count];
                    scatter_add(s, dst, src);
                });
            }
        });
        image
    }
}

/// dst[i] = src[i·s] (im2col reads the image with stride s); strides 1 and 2 are constants so
/// the loop vectorises.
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

/// dst[i·s] += src[i] (col2im writes the image with stride s).
fn scatter_add(s: usize, dst: &mut [f32], src: &[f32]) {
    fn by<const S: usize>(dst: &mut [f32], src: &[f32]) {
        for (chunk, v) in dst.chunks_mut(S).zip(src) {
            chunk[0] += v;
        }
    }
    match s {
        1 => by::<1>(dst, src),
        2 => by::<2>(dst, src),
        _ => dst
            .iter_mut()
            .step_by(s)
            .zip(src)
            .for_each(|(d, v)| *d += v),
    }
}

/// Runs `f(index, chunk)` over consecutive `len`-sized chunks, on rayon's pool natively.
pub(crate) fn for_each_chunk(
    data: &mut [f32],
    len: usize,
    f: impl Fn(usize, &mut [f32]) + Sync + Send,
) {
    if len == 0 {
        return;
    }
    #[cfg(not(target_arch = "wasm32"))]
    {
        use rayon::prelude::*;
        if crate::conv::threads() > 1 && data.len() >= 1 << 15 {
            data.par_chunks_mut(len)
                .enumerate()
                .for_each(|(i, c)| f(i, c));
            return;
        }
    }
    data.chunks_mut(len).enumerate().for_each(|(i, c)| f(i, c));
}

pub(crate) fn threads() -> usize {
    #[cfg(not(target_arch = "wasm32"))]
    {
        candle_core::utils::get_num_threads()
    }
    #[cfg(target_arch = "wasm32")]
    {
        1
    }
}

/// A strided view of a matrix for gemm: element (i, j) is at data[i·rs + j·cs].
#[derive(Clone, Copy)]
struct View<'a> {
    data: &'a [f32],
    rs: usize,
    cs: usize,
}

impl<'a> View<'a> {
    fn rows(data: &'a [f32], cols: usize) -> Self {
        Self {
            data,
            rs: cols,
            cs: 1,
        }
    }

    fn t(self) -> Self {
        Self {
            data: self.data,
            rs: self.cs,
            cs: self.rs,
        }
    }

    fn covers(&self, rows: usize, cols: usize) -> bool {
        rows == 0 || cols == 0 || (rows - 1) * self.rs + (cols - 1) * self.cs < self.data.len()
    }
}

/// dst (m × n, row-major) = lhs (m × k) · rhs (k × n).
fn gemm(m: usize, n: usize, k: usize, lhs: View, rhs: View) -> Result<Vec<f32>> {
    if !lhs.covers(m, k) || !rhs.covers(k, n) {
        return fail(format!(
            "conv: gemm operands do not cover {m}×{k} · {k}×{n}"
        ));
    }
    if m == 0 || n == 0 || k == 0 {
        return Ok(vec![0f32; m * n]);
    }
    let mut dst = Vec::<f32>::with_capacity(m * n);
    let threads = threads();
    let parallelism = if threads > 1 {
        gemm::Parallelism::Rayon(threads)
    } else {
        gemm::Parallelism::None
    };
    // SAFETY: `covers` checked that every index gemm reads lies inside lhs and rhs; dst has
    // capacity m × n, and gemm with read_dst = false and k > 0 writes each of its m × n entries
    // (row stride n, column stride 1) without reading them, so the length can then be set.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            false,
            lhs.data.as_ptr(),
            lhs.cs as isize,
            lhs.rs as isize,
            rhs.data.as_ptr(),
            rhs.cs as isize,
            rhs.rs as isize,
            0.0,
            1.0,
            false,
            false,
            false,
            parallelism,
        );
        dst.set_len(m * n);
    }
    Ok(dst)
}

/// (N, C, L) → (C, N·L), and the per-channel sum of the input.
fn channel_major(data: &[f32], n: usize, c: usize, l: usize) -> (Vec<f32>, Vec<f32>) {
    let mut out = vec![0f32; data.len()];
    let mut sums = vec![0f32; c];
    for b in 0..n {
        for ch in 0..c {
            let src = &data[(b * c + ch) * l..][..l];
            out[ch * n * l + b * l..][..l].copy_from_slice(src);
            sums[ch] += src.iter().sum::<f32>();
        }
    }
    (out, sums)
}

/// (C, N·L) → (N, C, L), adding `bias[c]` to every element of channel c.
fn batch_major(data: &[f32], n: usize, c: usize, l: usize, bias: Option<&[f32]>) -> Vec<f32> {
    let mut out = vec![0f32; data.len()];
    for b in 0..n {
        for ch in 0..c {
            let add = bias.map_or(0.0, |bias| bias[ch]);
            let src = &data[ch * n * l + b * l..][..l];
            for (d, s) in out[(b * c + ch) * l..][..l].iter_mut().zip(src) {
                *d = s + add;
            }
        }
    }
    out
}

pub(crate) fn cpu_slice<'a>(
    storage: &'a CpuStorage,
    layout: &Layout,
    what: &str,
) -> Result<&'a [f32]> {
    let CpuStorage::F32(data) = storage else {
        return fail(format!("conv: {what} must be f32"));
    };
    match layout.contiguous_offsets() {
        Some((start, end)) => Ok(&data[start..end]),
        None => fail(format!("conv: {what} must be contiguous")),
    }
}

/// Calls `f` with the f32 data of a contiguous CPU tensor.
pub(crate) fn with_data<T>(
    t: &Tensor,
    what: &str,
    f: impl FnOnce(&[f32]) -> Result<T>,
) -> Result<T> {
    let t = t.contiguous()?;
    let (storage, layout) = t.storage_and_layout();
    match &*storage {
        Storage::Cpu(cpu) => f(cpu_slice(cpu, layout, what)?),
        _ => fail(format!("conv: {what} must be on the CPU")),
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

/// Whether backprop needs the gradient of this tensor.
fn needs_grad(t: &Tensor) -> bool {
    t.track_op()
}

struct Conv2d {
    stride: usize,
    pad: usize,
    /// The forward's column matrix, kept for the weight gradient (freed with the graph).
    cols: Mutex<Option<Vec<f32>>>,
}

impl CustomOp3 for Conv2d {
    fn name(&self) -> &'static str {
        "gemm-conv2d"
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
        let (outputs, k) = check_weight(dims4(wl, "weight")?, bl.dims(), dims.1, false)?;
        let g = Geometry::new(dims, k, self.stride, self.pad)?;
        let (x, w, b) = (
            cpu_slice(xs, xl, "input")?,
            cpu_slice(ws, wl, "weight")?,
            cpu_slice(bs, bl, "bias")?,
        );
        let cols = g.im2col(x);
        let y = gemm(
            outputs,
            g.columns(),
            g.rows(),
            View::rows(w, g.rows()),
            View::rows(&cols, g.columns()),
        )?;
        *lock(&self.cols) = Some(cols);
        let y = batch_major(&y, g.batch, outputs, g.positions(), Some(b));
        Ok((
            CpuStorage::F32(y),
            Shape::from((g.batch, outputs, g.out_h, g.out_w)),
        ))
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
        let (outputs, _, k, _) = w.dims4()?;
        let g = Geometry::new(dims, k, self.stride, self.pad)?;
        let device = x.device();
        let (dy, db) = with_data(grad, "gradient", |d| {
            Ok(channel_major(d, g.batch, outputs, g.positions()))
        })?;
        let cols = match lock(&self.cols).take() {
            Some(cols) => cols,
            None => with_data(x, "input", |x| Ok(g.im2col(x)))?,
        };
        let dw = gemm(
            outputs,
            g.rows(),
            g.columns(),
            View::rows(&dy, g.columns()),
            View::rows(&cols, g.columns()).t(),
        )?;
        drop(cols);
        let dx = if needs_grad(x) {
            let dcols = with_data(w, "weight", |w| {
                gemm(
                    g.rows(),
                    g.columns(),
                    outputs,
                    View::rows(w, g.rows()).t(),
                    View::rows(&dy, g.columns()),
                )
            })?;
            Some(Tensor::from_vec(g.col2im(&dcols), dims, device)?)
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

struct ConvTranspose2d {
    stride: usize,
    pad: usize,
    /// The forward's channel-major input, kept for the weight gradient.
    input: Mutex<Option<Vec<f32>>>,
}

impl ConvTranspose2d {
    /// The geometry of the (large) output image for an input of `dims` and `outputs` channels.
    fn geometry(
        &self,
        dims: (usize, usize, usize, usize),
        outputs: usize,
        k: usize,
    ) -> Result<Geometry> {
        let (n, _c, h, w) = dims;
        let side = |len: usize| ((len.max(1) - 1) * self.stride + k).checked_sub(2 * self.pad);
        let (Some(height), Some(width)) = (side(h), side(w)) else {
            return fail(format!(
                "conv_transpose: kernel {k}, stride {}, padding {} do not fit a {h}×{w} input",
                self.stride, self.pad
            ));
        };
        let g = Geometry::new((n, outputs, height, width), k, self.stride, self.pad)?;
        if (g.out_h, g.out_w) != (h, w) {
            return fail(format!("conv_transpose: {h}×{w} input is not reachable"));
        }
        Ok(g)
    }
}

impl CustomOp3 for ConvTranspose2d {
    fn name(&self) -> &'static str {
        "gemm-conv-transpose2d"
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
        let (outputs, k) = check_weight(dims4(wl, "weight")?, bl.dims(), dims.1, true)?;
        let g = self.geometry(dims, outputs, k)?;
        let (x, w, b) = (
            cpu_slice(xs, xl, "input")?,
            cpu_slice(ws, wl, "weight")?,
            cpu_slice(bs, bl, "bias")?,
        );
        let inputs = dims.1;
        let (x2, _) = channel_major(x, g.batch, inputs, g.positions());
        let cols = gemm(
            g.rows(),
            g.columns(),
            inputs,
            View::rows(w, g.rows()).t(),
            View::rows(&x2, g.columns()),
        )?;
        *lock(&self.input) = Some(x2);
        let mut y = g.col2im(&cols);
        let plane = g.height * g.width;
        for (i, chunk) in y.chunks_mut(plane).enumerate() {
            let add = b[i % outputs];
            chunk.iter_mut().for_each(|v| *v += add);
        }
        Ok((
            CpuStorage::F32(y),
            Shape::from((g.batch, outputs, g.height, g.width)),
        ))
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
        let (inputs, outputs, k, _) = w.dims4()?;
        let g = self.geometry(dims, outputs, k)?;
        let device = x.device();
        let (dcols, db) = with_data(grad, "gradient", |d| {
            let mut db = vec![0f32; outputs];
            for (i, plane) in d.chunks(g.height * g.width).enumerate() {
                db[i % outputs] += plane.iter().sum::<f32>();
            }
            Ok((g.im2col(d), db))
        })?;
        let x2 = match lock(&self.input).take() {
            Some(x2) => x2,
            None => with_data(x, "input", |x| {
                Ok(channel_major(x, g.batch, inputs, g.positions()).0)
            })?,
        };
        let dw = gemm(
            inputs,
            g.rows(),
            g.columns(),
            View::rows(&x2, g.columns()),
            View::rows(&dcols, g.columns()).t(),
        )?;
        let dx = if needs_grad(x) {
            let dx2 = with_data(w, "weight", |w| {
                gemm(
                    inputs,
                    g.columns(),
                    g.rows(),
                    View::rows(w, g.rows()),
                    View::rows(&dcols, g.columns()),
                )
            })?;
            let dx = batch_major(&dx2, g.batch, inputs, g.positions(), None);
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

/// conv2d(x, weight) + bias through im2col and gemm (same numbers as candle's `conv2d` with
/// dilation 1 and one group, followed by a per-channel bias).
pub fn conv2d(
    x: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    stride: usize,
    pad: usize,
) -> Result<Tensor> {
    x.contiguous()?.apply_op3(
        &weight.contiguous()?,
        &bias.contiguous()?,
        Conv2d {
            stride,
            pad,
            cols: Mutex::default(),
        },
    )
}

/// conv_transpose2d(x, weight) + bias through gemm and col2im (candle's `conv_transpose2d`
/// with output padding 0 and dilation 1, followed by a per-channel bias).
pub fn conv_transpose2d(
    x: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    stride: usize,
    pad: usize,
) -> Result<Tensor> {
    x.contiguous()?.apply_op3(
        &weight.contiguous()?,
        &bias.contiguous()?,
        ConvTranspose2d {
            stride,
            pad,
            input: Mutex::default(),
        },
    )
}
