//! An integer transposed convolution (k 4, s 2, p 1) for decoding frames at inference, the
//! tokenizer decoder's layers of DESIGN.md §5 without training: weights in 11 bits per output
//! channel, activations in 13 bits per input pixel, products summed exactly in i32.
//!
//! Why: the page decodes 16 imagined frames per tick per model, and in wasm a float gemm issues
//! one `f32x4.mul` and one `f32x4.add` per 4 products. `i32x4.dot_i16x8_s` (x86's `pmaddwd`)
//! issues one instruction per 8, so the same layer takes about half the instructions.
//!
//! Numerics, for input pixel p and tap t = (ky, kx), into output pixel (2·iy + ky − 1,
//! 2·ix + kx − 1):
//! - w_q[ci, co, t] = round(w / s_w[co]), s_w[co] = max |w[·, co, ·]| / 1023;
//! - x_q[p, ci] = round(x / s_x[p]), s_x[p] = max |x[p, ·]| / 4095;
//! - y[o, co] += (Σ_ci x_q[p, ci]·w_q[ci, co, t]) · (s_x[p]·s_w[co]), the four (p, t) of each
//!   output added in a fixed order, then the bias and the activation.
//!
//! |Σ| ≤ 512 · 4095 · 1023 < 2³¹, so no sum wraps for up to 512 input channels. Every platform
//! computes the same integers; the float steps run in the same order everywhere, with no fused
//! multiply-add, so the output has the same bits natively (SSE2 or scalar) and in wasm
//! (simd128).
//!
//! Layouts are channel-last (N, H, W, C), f32.

use candle_core::Result;

use super::super::elementwise::silu_all;
use super::super::fail;
use super::Post;

const WEIGHT_LEVELS: f32 = 1023.0;
const INPUT_LEVELS: f32 = 4095.0;
const MAX_INPUTS: usize = 512;
/// Magnitudes below this are zeros to the quantiser (their reciprocal scales would overflow).
const TINY: f32 = 1e-30;
/// Input pixels per tile: each of the tile's rows is multiplied by the same weight vectors.
const ROWS: usize = 4;

/// One transposed convolution (k 4, s 2, p 1) with integer weights, packed for the tile kernel.
pub struct QuantizedConvTranspose {
    inputs: usize,
    outputs: usize,
    /// Output channels per block: 8 (two vectors of four lanes), or 4 when there are fewer.
    block: usize,
    /// [block b][tap t][input pair j][lane pair]: for lane l of the block, (w_q[2j, co],
    /// w_q[2j + 1, co]) with co = b·block + l, zero past `outputs`.
    packed: Vec<i16>,
    /// s_w per output channel.
    scales: Vec<f32>,
    bias: Vec<f32>,
}

impl QuantizedConvTranspose {
    /// From a (inputs, outputs, 4, 4) weight, row-major, and its (outputs) bias.
    pub fn new(weight: &[f32], bias: &[f32], inputs: usize, outputs: usize) -> Result<Self> {
        if weight.len() != inputs * outputs * 16 || bias.len() != outputs {
            return fail(format!(
                "quantized conv: weight of {} and bias of {} values do not make \
                 ({inputs}, {outputs}, 4, 4) and ({outputs})",
                weight.len(),
                bias.len()
            ));
        }
        if inputs == 0 || !inputs.is_multiple_of(2) || inputs > MAX_INPUTS || outputs == 0 {
            return fail(format!(
                "quantized conv: {inputs} input channels (an even number up to {MAX_INPUTS}) \
                 and {outputs} outputs"
            ));
        }
        if weight.iter().chain(bias).any(|v| !v.is_finite()) {
            return fail("quantized conv: the weight or bias is not finite".into());
        }
        let at = |ci: usize, co: usize, t: usize| weight[(ci * outputs + co) * 16 + t];
        let scales: Vec<f32> = (0..outputs)
            .map(|co| {
                let column: Vec<f32> = (0..inputs * 16).map(|i| at(i / 16, co, i % 16)).collect();
                let max = largest_magnitude(&column);
                if max > TINY {
                    max / WEIGHT_LEVELS
                } else {
                    1.0
                }
            })
            .collect();
        let block = if outputs > 4 { 8 } else { 4 };
        let blocks = outputs.div_ceil(block);
        let pairs = inputs / 2;
        let mut packed = Vec::with_capacity(blocks * 16 * pairs * block * 2);
        for b in 0..blocks {
            for t in 0..16 {
                for j in 0..pairs {
                    for lane in 0..block {
                        let co = b * block + lane;
                        for ci in [2 * j, 2 * j + 1] {
                            packed.push(if co < outputs {
                                round_to_even(at(ci, co, t) / scales[co])
                                    .clamp(-WEIGHT_LEVELS, WEIGHT_LEVELS)
                                    as i16
                            } else {
                                0
                            });
                        }
                    }
                }
            }
        }
        Ok(Self {
            inputs,
            outputs,
            block,
            packed,
            scales,
            bias: bias.to_vec(),
        })
    }

    pub fn outputs(&self) -> usize {
        self.outputs
    }

    /// (N, h, w, inputs) → (N, 2h, 2w, outputs), then `post`.
    pub fn forward(&self, x: &[f32], n: usize, h: usize, w: usize, post: Post) -> Result<Vec<f32>> {
        let (cin, cout) = (self.inputs, self.outputs);
        if x.len() != n * h * w * cin {
            return fail(format!(
                "quantized conv: {} input values are not ({n}, {h}, {w}, {cin})",
                x.len()
            ));
        }
        let pixels = n * h * w;
        let (quantized, pixel_scales) = quantize_rows(x, cin, pixels.next_multiple_of(ROWS));
        let (out_h, out_w) = (2 * h as isize, 2 * w as isize);
        // Channels padded to whole blocks, so that every block adds whole vectors.
        let padded = cout.next_multiple_of(self.block);
        let mut y = vec![0f32; n * (4 * h * w) * padded];
        let mut channel_scales = self.scales.clone();
        channel_scales.resize(padded, 0.0);
        let pairs = cin / 2;
        let tap_len = pairs * self.block * 2;
        // Where each tile row's tap lands: the output pixel's offset (channel 0) and the row's
        // scale, None outside the output or past the last pixel. [tile][tap][row].
        let tiles = pixels.div_ceil(ROWS);
        let mut targets = vec![[None; ROWS]; tiles * 16];
        for (p, &scale) in pixel_scales.iter().enumerate() {
            let (frame, iy, ix) = (p / (h * w), p / w % h, p % w);
            let (y0, x0) = (2 * iy as isize - 1, 2 * ix as isize - 1);
            for t in 0..16 {
                let (oy, ox) = (y0 + (t / 4) as isize, x0 + (t % 4) as isize);
                if oy >= 0 && ox >= 0 && oy < out_h && ox < out_w {
                    let pixel = (frame as isize * out_h + oy) * out_w + ox;
                    targets[(p / ROWS) * 16 + t][p % ROWS] = Some((pixel as usize * padded, scale));
                }
            }
        }
        for (b, block_weights) in self.packed.chunks(16 * tap_len).enumerate() {
            let first = b * self.block;
            let scales = &channel_scales[first..first + self.block];
            for (tile, tile_targets) in targets.chunks(16).enumerate() {
                let rows = &quantized[tile * ROWS * pairs..][..ROWS * pairs];
                for (taps, tap_targets) in block_weights.chunks(tap_len).zip(tile_targets) {
                    let block = Block {
                        taps,
                        scales,
                        first,
                    };
                    tile_accumulate(rows, pairs, &block, tap_targets, &mut y);
                }
            }
        }
        if padded != cout {
            let mut compact = Vec::with_capacity(y.len() / padded * cout);
            for pixel in y.chunks(padded) {
                compact.extend_from_slice(&pixel[..cout]);
            }
            y = compact;
        }
        for pixel in y.chunks_mut(cout) {
            for (v, b) in pixel.iter_mut().zip(&self.bias) {
                *v += b;
            }
        }
        Ok(match post {
            Post::Silu => silu_all(&y),
            Post::Linear => y,
        })
    }
}

/// max |v| over `values`, by comparisons (f32::max is a libm call in wasm); NaN is skipped.
fn largest_magnitude(values: &[f32]) -> f32 {
    let mut max = 0f32;
    for v in values {
        let a = v.abs();
        if a > max {
            max = a;
        }
    }
    max
}

/// x rounded to the nearest integer, ties to even, for |x| < 2²²: adding 1.5·2²³ leaves no bits
/// below the units. Plain IEEE additions, so the same everywhere, and no libm call in wasm.
fn round_to_even(x: f32) -> f32 {
    const SHIFT: f32 = 12_582_912.0;
    (x + SHIFT) - SHIFT
}

/// Each row of `x` (rows × width) in 13 bits with its own scale, as i32 words of two i16
/// (channels 2j, 2j + 1), padded with zero rows to `padded_rows`.
fn quantize_rows(x: &[f32], width: usize, padded_rows: usize) -> (Vec<i32>, Vec<f32>) {
    let pairs = width / 2;
    let mut words = vec![0i32; padded_rows * pairs];
    let mut scales = Vec::with_capacity(x.len() / width);
    for (row, out) in x.chunks(width).zip(words.chunks_mut(pairs)) {
        let max = largest_magnitude(row);
        // A row below 1e-30 (or one with an infinity) is read as zeros: its inverse scale would
        // overflow, and the bound on the sums needs |q| ≤ 4095.
        let usable = max.is_finite() && max > TINY;
        let scale = if usable { max / INPUT_LEVELS } else { 1.0 };
        let inverse = if usable { 1.0 / scale } else { 0.0 };
        for (word, pair) in out.iter_mut().zip(row.chunks(2)) {
            let q = |v: f32| {
                (round_to_even(v * inverse).clamp(-INPUT_LEVELS, INPUT_LEVELS) as i16) as u16 as u32
            };
            *word = (q(pair[0]) | (q(pair[1]) << 16)) as i32;
        }
        scales.push(scale);
    }
    (words, scales)
}

/// One tap's weights for a block of output channels.
struct Block<'a> {
    /// [input pair j][lane pair], as [`QuantizedConvTranspose::packed`] holds them.
    taps: &'a [i16],
    /// s_w of the block's channels, zero for padding; its length is the block's, 4 or 8.
    scales: &'a [f32],
    /// The block's first output channel.
    first: usize,
}

/// For each tile row r with a target (o, s_x): y[o + first + l] += (Σ_j dot(rows[r][j],
/// taps[j][l])) · (s_x · scales[l]) for the block's lanes l.
fn tile_accumulate(
    rows: &[i32],
    pairs: usize,
    block: &Block,
    targets: &[Option<(usize, f32)>; ROWS],
    y: &mut [f32],
) {
    let lanes = block.scales.len();
    assert!(rows.len() >= ROWS * pairs && block.taps.len() >= pairs * lanes * 2);
    assert!(lanes == 4 || lanes == 8);
    assert!(targets
        .iter()
        .flatten()
        .all(|&(o, _)| o + block.first + lanes <= y.len()));
    #[cfg(target_arch = "wasm32")]
    match lanes {
        8 => simd::tile::<2>(rows, pairs, block, targets, y),
        _ => simd::tile::<1>(rows, pairs, block, targets, y),
    }
    #[cfg(target_arch = "x86_64")]
    match lanes {
        8 => sse2::tile::<2>(rows, pairs, block, targets, y),
        _ => sse2::tile::<1>(rows, pairs, block, targets, y),
    }
    #[cfg(not(any(target_arch = "wasm32", target_arch = "x86_64")))]
    scalar_tile(rows, pairs, block, targets, y)
}

/// The reference every SIMD form equals, bit for bit: the same integers, then the same float
/// product and sum per lane.
#[cfg_attr(any(target_arch = "wasm32", target_arch = "x86_64"), allow(dead_code))]
fn scalar_tile(
    rows: &[i32],
    pairs: usize,
    block: &Block,
    targets: &[Option<(usize, f32)>; ROWS],
    y: &mut [f32],
) {
    let lanes = block.scales.len();
    for (r, target) in targets.iter().enumerate() {
        let Some((o, row_scale)) = *target else {
            continue;
        };
        for (lane, &channel_scale) in block.scales.iter().enumerate() {
            let mut s = 0i32;
            for j in 0..pairs {
                let word = rows[r * pairs + j];
                let (x0, x1) = (word as i16 as i32, (word >> 16) as i16 as i32);
                let w = &block.taps[(j * lanes + lane) * 2..];
                s += x0 * w[0] as i32 + x1 * w[1] as i32;
            }
            y[o + block.first + lane] += s as f32 * (row_scale * channel_scale);
        }
    }
}

#[cfg(target_arch = "wasm32")]
mod simd {
    use super::{Block, ROWS};
    use core::arch::wasm32::*;

    /// [`super::scalar_tile`] with `V` vectors of four output channels; the caller checked
    /// every length.
    pub(super) fn tile<const V: usize>(
        rows: &[i32],
        pairs: usize,
        block: &Block,
        targets: &[Option<(usize, f32)>; ROWS],
        y: &mut [f32],
    ) {
        let (taps, scales) = (block.taps, block.scales);
        let mut acc = [[i32x4_splat(0); V]; ROWS];
        // SAFETY: `tile_accumulate` checked the lengths: row r's word j is rows[r·pairs + j],
        // pair j's vector v is taps[(j·V + v)·8..][..8], and every target o has o + 4V ≤ y.len().
        unsafe {
            let (w, x) = (taps.as_ptr(), rows.as_ptr());
            for j in 0..pairs {
                let wv: [v128; V] =
                    std::array::from_fn(|v| v128_load(w.add((j * V + v) * 8) as *const v128));
                for (r, a) in acc.iter_mut().enumerate() {
                    let xr = v128_load32_splat(x.add(r * pairs + j) as *const u32);
                    for v in 0..V {
                        a[v] = i32x4_add(a[v], i32x4_dot_i16x8(wv[v], xr));
                    }
                }
            }
            let channel: [v128; V] =
                std::array::from_fn(|v| v128_load(scales.as_ptr().add(4 * v) as *const v128));
            for (a, target) in acc.iter().zip(targets) {
                let Some((o, row_scale)) = *target else {
                    continue;
                };
                let row = f32x4_splat(row_scale);
                for v in 0..V {
                    let out = y.as_mut_ptr().add(o + block.first + 4 * v) as *mut v128;
                    let product = f32x4_mul(f32x4_convert_i32x4(a[v]), f32x4_mul(row, channel[v]));
                    v128_store(out, f32x4_add(v128_load(out), product));
                }
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod sse2 {
    use super::{Block, ROWS};
    use core::arch::x86_64::*;

    /// [`super::scalar_tile`] with `V` vectors of four output channels; the caller checked
    /// every length.
    pub(super) fn tile<const V: usize>(
        rows: &[i32],
        pairs: usize,
        block: &Block,
        targets: &[Option<(usize, f32)>; ROWS],
        y: &mut [f32],
    ) {
        let (taps, scales) = (block.taps, block.scales);
        // SAFETY: SSE2 is part of x86_64; `tile_accumulate` checked the lengths as for the wasm
        // form.
        unsafe {
            let mut acc = [[_mm_setzero_si128(); V]; ROWS];
            let w = taps.as_ptr();
            for j in 0..pairs {
                let wv: [__m128i; V] = std::array::from_fn(|v| {
                    _mm_loadu_si128(w.add((j * V + v) * 8) as *const __m128i)
                });
                for (r, a) in acc.iter_mut().enumerate() {
                    let xr = _mm_set1_epi32(*rows.get_unchecked(r * pairs + j));
                    for v in 0..V {
                        a[v] = _mm_add_epi32(a[v], _mm_madd_epi16(wv[v], xr));
                    }
                }
            }
            let channel: [__m128; V] =
                std::array::from_fn(|v| _mm_loadu_ps(scales.as_ptr().add(4 * v)));
            for (a, target) in acc.iter().zip(targets) {
                let Some((o, row_scale)) = *target else {
                    continue;
                };
                let row = _mm_set1_ps(row_scale);
                for v in 0..V {
                    let out = y.as_mut_ptr().add(o + block.first + 4 * v);
                    let product = _mm_mul_ps(_mm_cvtepi32_ps(a[v]), _mm_mul_ps(row, channel[v]));
                    _mm_storeu_ps(out, _mm_add_ps(_mm_loadu_ps(out), product));
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn values(n: usize, seed: u32) -> Vec<f32> {
        let mut s = seed.wrapping_mul(2654435761).wrapping_add(1);
        (0..n)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 17;
                s ^= s << 5;
                (s as f32 / u32::MAX as f32) * 2.0 - 1.0
            })
            .collect()
    }

    /// The float transposed conv, directly from its definition, channel-last.
    fn reference(
        x: &[f32],
        weight: &[f32],
        bias: &[f32],
        (n, h, w, cin, cout): (usize, usize, usize, usize, usize),
    ) -> Vec<f32> {
        let (oh, ow) = (2 * h, 2 * w);
        let mut y = vec![0f32; n * oh * ow * cout];
        for f in 0..n {
            for iy in 0..h {
                for ix in 0..w {
                    for t in 0..16 {
                        let (oy, ox) = (2 * iy + t / 4, 2 * ix + t % 4);
                        if oy == 0 || ox == 0 || oy > oh || ox > ow {
                            continue;
                        }
                        for co in 0..cout {
                            let mut s = 0f32;
                            for ci in 0..cin {
                                s += x[((f * h + iy) * w + ix) * cin + ci]
                                    * weight[(ci * cout + co) * 16 + t];
                            }
                            y[((f * oh + oy - 1) * ow + ox - 1) * cout + co] += s;
                        }
                    }
                }
            }
        }
        for p in y.chunks_mut(cout) {
            for (v, b) in p.iter_mut().zip(bias) {
                *v += b;
            }
        }
        y
    }

    #[test]
    fn quantized_transposed_conv_is_within_a_thousandth_of_the_float_one() {
        // The decoder's channel counts at small sides, an odd pixel count, and 3 outputs.
        for &(n, h, w, cin, cout) in &[
            (2, 4, 4, 32, 16),
            (1, 3, 5, 16, 3),
            (3, 2, 2, 64, 8),
            (1, 1, 3, 2, 5),
        ] {
            let x = values(n * h * w * cin, 1);
            let weight: Vec<f32> = values(cin * cout * 16, 2).iter().map(|v| v * 0.2).collect();
            let bias = values(cout, 3);
            let conv = QuantizedConvTranspose::new(&weight, &bias, cin, cout).unwrap();
            let got = conv.forward(&x, n, h, w, Post::Linear).unwrap();
            let want = reference(&x, &weight, &bias, (n, h, w, cin, cout));
            let scale = want.iter().fold(0f32, |m, v| m.max(v.abs()));
            let worst = got
                .iter()
                .zip(&want)
                .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
            assert!(
                worst <= 1e-3 * scale,
                "{:?}: worst error {worst} against a largest output of {scale}",
                (n, h, w, cin, cout)
            );
        }
    }

    #[test]
    fn simd_tiles_equal_the_scalar_reference_bit_for_bit() {
        for &(pairs, block) in &[(1, 4), (16, 8), (128, 8), (7, 4)] {
            let rows: Vec<i32> = values(ROWS * pairs, 4)
                .iter()
                .zip(values(ROWS * pairs, 5))
                .map(|(a, b)| {
                    let q = |v: f32| ((v * 4095.0) as i16) as u16 as u32;
                    (q(*a) | (q(b) << 16)) as i32
                })
                .collect();
            let taps: Vec<i16> = values(pairs * block * 2, 6)
                .iter()
                .map(|v| (v * 1023.0) as i16)
                .collect();
            let scales: Vec<f32> = values(block, 7).iter().map(|v| v.abs() * 1e-3).collect();
            let targets = [
                Some((0, 0.7)),
                None,
                Some((2 * block, 1.3e-4)),
                Some((block, 3.0)),
            ];
            let start = values(3 * block + 1, 8);
            let (mut simd, mut scalar) = (start.clone(), start);
            let block = Block {
                taps: &taps,
                scales: &scales,
                first: 1,
            };
            tile_accumulate(&rows, pairs, &block, &targets, &mut simd);
            scalar_tile(&rows, pairs, &block, &targets, &mut scalar);
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(
                bits(&simd),
                bits(&scalar),
                "{pairs} pairs, {} lanes",
                scales.len()
            );
        }
    }

    #[test]
    fn bad_shapes_and_values_are_refused_with_what_is_wrong() {
        let e = |r: Result<QuantizedConvTranspose>| r.err().unwrap().to_string();
        assert!(e(QuantizedConvTranspose::new(&[0.0; 10], &[0.0], 3, 1)).contains("(3, 1, 4, 4)"));
        assert!(e(QuantizedConvTranspose::new(&[0.0; 48], &[0.0], 3, 1)).contains("even"));
        let mut w = vec![0.5; 32];
        w[7] = f32::NAN;
        assert!(e(QuantizedConvTranspose::new(&w, &[0.0], 2, 1)).contains("not finite"));
        let conv = QuantizedConvTranspose::new(&[0.5; 32], &[0.0], 2, 1).unwrap();
        let err = conv.forward(&[0.0; 5], 1, 2, 2, Post::Linear).unwrap_err();
        assert!(err.to_string().contains("(1, 2, 2, 2)"), "{err}");
    }
}
