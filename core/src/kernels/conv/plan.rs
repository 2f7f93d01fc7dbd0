//! The layouts and gemm formulations under the convolutions of [`super`] (the tokenizer of
//! DESIGN.md §5).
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

use candle_core::Result;

use super::super::gemm::{gemm_into, gemm_threads, View};
use super::super::{fail, for_each_chunk, threads, try_for_each_chunk};

/// The large image side of a convolution: N images of C channels, H × W, read by a k × k
/// kernel with stride s and zero padding p into Hₒ × Wₒ outputs.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(super) struct Plan {
    pub(super) batch: usize,
    pub(super) channels: usize,
    pub(super) height: usize,
    pub(super) width: usize,
    pub(super) out_h: usize,
    pub(super) out_w: usize,
    pub(super) stride: usize,
    pub(super) pad: usize,
    /// Kernel taps per dimension after space-to-depth: k / s.
    pub(super) taps: usize,
    /// Block grid: Hₒ + q − 1 by Wₒ + q − 1.
    pub(super) grid_h: usize,
    pub(super) grid_w: usize,
}

impl Plan {
    pub(super) fn new(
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
    pub(super) fn columns(&self) -> usize {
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
    pub(super) fn space_to_depth(&self, image: &[f32]) -> Vec<f32> {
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
    pub(super) fn depth_to_space(&self, x: &[f32]) -> Vec<f32> {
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
    pub(super) fn onto_grid(&self, y: &[f32], channels: usize) -> Vec<f32> {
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
    pub(super) fn off_grid(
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
    pub(super) fn pack_weight(&self, w: &[f32], outputs: usize) -> Vec<f32> {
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
    pub(super) fn unpack_weight(&self, packed: &[f32], outputs: usize) -> Vec<f32> {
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
    pub(super) fn forward(&self, packed: &[f32], x: &[f32], outputs: usize) -> Result<Vec<f32>> {
        let (rows, m, stored) = (self.rows(), self.columns(), self.stored_columns());
        let taps: Vec<_> = self
            .tap_offsets()
            .map(|(tap, offset)| (View::rows(&packed[tap * outputs * rows..], rows), offset))
            .collect();
        tap_sum(outputs, m, rows, &taps, x, stored)
    }

    /// dX (C·s² × stored) = Σ_ab W_abᵀ · dY[:, c − offset_ab] (zero before the first column):
    /// the adjoint of `forward` in X, written column by column so tiles never overlap.
    pub(super) fn input_grad(
        &self,
        packed: &[f32],
        dy: &[f32],
        outputs: usize,
    ) -> Result<Vec<f32>> {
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

    /// The transposed conv's forward without the grid: `depth_to_space(input_grad(packed,
    /// onto_grid(y)))` plus the bias, with the same sums in the same order, so the same bits.
    ///
    /// `input_grad` multiplies over every block of the (Hₒ + q − 1)(Wₒ + q − 1) grid, but only
    /// Hₒ·Wₒ of its columns are non-zero in dY: at 4 × 4 that is 25 columns for 16, and over
    /// the decoder about 30 % more products than needed. Here each tap's product
    /// Z_ab = W_abᵀ · Y runs on the Hₒ·Wₒ input columns only, and block (i + a, j + b) adds
    /// Z_ab's column (i, j), the taps in `input_grad`'s order (a tap that reads padding there
    /// adds an exact zero, so leaving it out changes no bit). The images go in one chunk per
    /// thread, so in wasm one gemm per tap spans the whole batch (fewer, larger products were
    /// faster there than cache-sized ones); how the batch is cut changes no bit.
    pub(super) fn transposed_forward(
        &self,
        packed: &[f32],
        y: &[f32],
        inputs: usize,
        bias: &[f32],
    ) -> Result<Vec<f32>> {
        let images = self.batch.div_ceil(threads()).max(1);
        self.transposed_forward_by(packed, y, inputs, bias, images)
    }

    /// `transposed_forward` with `images` images per chunk.
    fn transposed_forward_by(
        &self,
        packed: &[f32],
        y: &[f32],
        inputs: usize,
        bias: &[f32],
        images: usize,
    ) -> Result<Vec<f32>> {
        let plane = self.height * self.width;
        let mut image = vec![0f32; self.image_len()];
        try_for_each_chunk(&mut image, images * self.channels * plane, |index, dst| {
            let count = dst.len() / (self.channels * plane);
            self.transposed_chunk(packed, y, inputs, bias, index * images, count, dst)
        })?;
        Ok(image)
    }

    /// `transposed_forward` for images first..first + count into `dst`, their output planes.
    #[allow(clippy::too_many_arguments)]
    fn transposed_chunk(
        &self,
        packed: &[f32],
        y: &[f32],
        inputs: usize,
        bias: &[f32],
        first: usize,
        count: usize,
        dst: &mut [f32],
    ) -> Result<()> {
        let (s, q, p) = (self.stride, self.taps, self.pad);
        let (ho, wo) = (self.out_h, self.out_w);
        let (rows, cells) = (self.rows(), ho * wo);
        let cols = count * cells;
        // Y as (inputs × count·Hₒ·Wₒ): image-major columns, one row per input channel.
        let mut compact = vec![0f32; inputs * cols];
        for (c, row) in compact.chunks_mut(cols).enumerate() {
            for (n, cell) in row.chunks_mut(cells).enumerate() {
                cell.copy_from_slice(&y[((first + n) * inputs + c) * cells..][..cells]);
            }
        }
        let mut z = vec![0f32; q * q * rows * cols];
        for (tap, out) in z.chunks_mut(rows * cols).enumerate() {
            let w = View::rows(&packed[tap * inputs * rows..], rows).t();
            gemm_into(
                out,
                cols,
                false,
                rows,
                cols,
                inputs,
                w,
                View::rows(&compact, cols),
                1,
            )?;
        }
        let (height, width) = (self.height, self.width);
        let mut line = vec![0f32; self.grid_w];
        for (index, out) in dst.chunks_mut(height * width).enumerate() {
            let (n, c) = (index / self.channels, index % self.channels);
            // A pixel that no block reaches keeps the bias alone, as in `depth_to_space`.
            out.fill(bias[c]);
            for (r, t) in (0..s).flat_map(|r| (0..s).map(move |t| (r, t))) {
                let row = (c * s + r) * s + t;
                // Block (i, j) at phase (r, t) is pixel (i·s + r − p, j·s + t − p); the blocks
                // whose pixel is inside.
                let (i_lo, i_hi) = self.valid(self.grid_h, height, r);
                let (j_lo, j_hi) = self.valid(self.grid_w, width, t);
                for i in i_lo..i_hi {
                    line.fill(0.0);
                    for tap in 0..q * q {
                        let (a, b) = (tap / q, tap % q);
                        if i < a || i - a >= ho {
                            continue;
                        }
                        let src = &z[(tap * rows + row) * cols + n * cells + (i - a) * wo..][..wo];
                        for (d, v) in line[b..b + wo].iter_mut().zip(src) {
                            *d += v;
                        }
                    }
                    let py = i * s + r - p;
                    let start = py * width + j_lo * s + t - p;
                    let pixels = out[start..].iter_mut().step_by(s);
                    for (o, v) in pixels.zip(&line[j_lo..j_hi]) {
                        *o = v + bias[c];
                    }
                }
            }
        }
        Ok(())
    }

    /// dW_ab = dY · X[:, offset_ab ..]ᵀ, packed like `pack_weight`; the taps run in parallel.
    pub(super) fn weight_grad(&self, dy: &[f32], x: &[f32], outputs: usize) -> Result<Vec<f32>> {
        let (rows, m, stored) = (self.rows(), self.columns(), self.stored_columns());
        let mut dw = vec![0f32; self.taps * self.taps * outputs * rows];
        let offsets: Vec<usize> = self.tap_offsets().map(|(_, offset)| offset).collect();
        try_for_each_chunk(&mut dw, outputs * rows, |tap, dst| {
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
            gemm_into(
                dst,
                rows,
                false,
                outputs,
                rows,
                m,
                View::rows(dy, m),
                xt,
                parallelism,
            )
        })?;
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

/// The guarded value, also after a panic elsewhere (the data is plain numbers).
pub(super) fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn numbers(len: usize, seed: u64) -> Vec<f32> {
        let mut state = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (0..len)
            .map(|_| {
                state = state
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                ((state >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
            })
            .collect()
    }

    /// The transposed forward without the grid gives the grid formulation's bits, on the
    /// decoder's shapes (4 → 8 → … at stride 2) and on odd sizes, strides and paddings.
    #[test]
    fn transposed_forward_equals_the_grid_formulation_bit_for_bit() {
        // (batch, inputs, outputs, input side, kernel, stride, padding)
        let cases = [
            (16, 64, 32, 4, 4, 2, 1),
            (16, 32, 16, 8, 4, 2, 1),
            (5, 16, 3, 32, 4, 2, 1),
            (2, 7, 5, 5, 4, 2, 0),
            (3, 4, 6, 6, 3, 1, 1),
            (1, 3, 2, 4, 6, 3, 2),
        ];
        for (index, &(n, inputs, outputs, side, k, s, p)) in cases.iter().enumerate() {
            let large = (side - 1) * s + k - 2 * p;
            let plan = Plan::new((n, outputs, large, large), k, s, p).unwrap();
            assert_eq!((plan.out_h, plan.out_w), (side, side));
            let seed = index as u64;
            let y = numbers(n * inputs * side * side, seed);
            let w = numbers(inputs * outputs * k * k, seed + 100);
            let bias = numbers(outputs, seed + 200);
            let packed = plan.pack_weight(&w, inputs);
            let grid = plan.onto_grid(&y, inputs);
            let mut expected =
                plan.depth_to_space(&plan.input_grad(&packed, &grid, inputs).unwrap());
            for (i, plane) in expected.chunks_mut(large * large).enumerate() {
                plane.iter_mut().for_each(|v| *v += bias[i % outputs]);
            }
            // One image per chunk, two, and the whole batch in one.
            for images in [1, 2, n] {
                let got = plan
                    .transposed_forward_by(&packed, &y, inputs, &bias, images)
                    .unwrap();
                assert_eq!(got.len(), expected.len());
                for (i, (g, e)) in got.iter().zip(&expected).enumerate() {
                    assert_eq!(
                        g.to_bits(),
                        e.to_bits(),
                        "case {index}, {images} images a chunk, element {i}: {g} against {e}"
                    );
                }
            }
        }
    }
}
