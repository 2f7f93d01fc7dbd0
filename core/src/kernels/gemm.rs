//! The gemm calls under the convolutions of [`super::conv`] and the linear layer of
//! [`super::linear`]: a strided matrix view and `gemm::gemm` into a checked destination, on
//! rayon's pool or one thread.

use candle_core::Result;

use super::fail;

/// A strided view of a matrix for gemm: element (i, j) is at data[i·rs + j·cs].
#[derive(Clone, Copy)]
pub(super) struct View<'a> {
    pub(super) data: &'a [f32],
    pub(super) rs: usize,
    pub(super) cs: usize,
}

impl<'a> View<'a> {
    pub(super) fn rows(data: &'a [f32], cols: usize) -> Self {
        Self {
            data,
            rs: cols,
            cs: 1,
        }
    }

    pub(super) fn t(self) -> Self {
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

/// dst (m × n, row stride `dst_rs`) = lhs (m × k) · rhs (k × n), or += when `accumulate`, on
/// `threads` threads.
#[allow(clippy::too_many_arguments)]
pub(super) fn gemm_into(
    dst: &mut [f32],
    dst_rs: usize,
    accumulate: bool,
    m: usize,
    n: usize,
    k: usize,
    lhs: View,
    rhs: View,
    threads: usize,
) -> Result<()> {
    // SAFETY: dst is an exclusive slice of dst.len() elements.
    unsafe {
        gemm_threads(
            dst.as_mut_ptr(),
            dst_rs,
            dst.len(),
            accumulate,
            m,
            n,
            k,
            lhs,
            rhs,
            threads,
        )
    }
}

/// `gemm_into` through a raw destination of `dst_len` elements.
///
/// # Safety
/// `dst` must be valid for writes of `dst_len` elements that nothing else reads or writes
/// during the call.
#[allow(clippy::too_many_arguments)]
pub(super) unsafe fn gemm_threads(
    dst: *mut f32,
    dst_rs: usize,
    dst_len: usize,
    accumulate: bool,
    m: usize,
    n: usize,
    k: usize,
    lhs: View,
    rhs: View,
    threads: usize,
) -> Result<()> {
    let dst_covers = m == 0 || n == 0 || (m - 1) * dst_rs + n <= dst_len;
    if !lhs.covers(m, k) || !rhs.covers(k, n) || !dst_covers || n > dst_rs {
        return fail(format!(
            "conv: gemm operands do not cover {m}×{k} · {k}×{n}"
        ));
    }
    if m == 0 || n == 0 || k == 0 {
        return Ok(());
    }
    let parallelism = if threads > 1 {
        gemm::Parallelism::Rayon(threads)
    } else {
        gemm::Parallelism::None
    };
    // SAFETY: the checks above keep every index gemm reads inside lhs and rhs and every index
    // it writes, (m − 1)·dst_rs + n − 1 at most, inside the caller's dst_len elements.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst,
            1,
            dst_rs as isize,
            accumulate,
            lhs.data.as_ptr(),
            lhs.cs as isize,
            lhs.rs as isize,
            rhs.data.as_ptr(),
            rhs.cs as isize,
            rhs.rs as isize,
            if accumulate { 1.0 } else { 0.0 },
            1.0,
            false,
            false,
            false,
            parallelism,
        );
    }
    Ok(())
}
