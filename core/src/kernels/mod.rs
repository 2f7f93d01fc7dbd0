//! The CPU kernels under the layers of [`crate::nn`] and the tokenizer: gemm convolutions
//! ([`conv`]), the linear layer ([`linear`]), both over the gemm helpers of `gemm`, and fused
//! element-wise activations and the GRU cell ([`elementwise`]), each a candle custom op with
//! its own backward. Here are the helpers they share: parallel chunks on rayon's pool natively
//! (one thread in wasm), raw f32 slices of CPU tensors, and whether a tensor needs a gradient.

pub mod conv;
pub mod elementwise;
mod gemm;
pub mod linear;

use candle_core::{CpuStorage, Layout, Result, Storage, Tensor};

fn fail<T>(message: String) -> Result<T> {
    Err(candle_core::Error::Msg(message))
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
        if threads() > 1 && data.len() >= 1 << 15 {
            data.par_chunks_mut(len)
                .enumerate()
                .for_each(|(i, c)| f(i, c));
            return;
        }
    }
    data.chunks_mut(len).enumerate().for_each(|(i, c)| f(i, c));
}

/// [`for_each_chunk`] with a fallible `f`: every chunk runs, and the call returns an error one
/// of them gave.
pub(crate) fn try_for_each_chunk(
    data: &mut [f32],
    len: usize,
    f: impl Fn(usize, &mut [f32]) -> Result<()> + Sync + Send,
) -> Result<()> {
    let result = std::sync::Mutex::new(Ok(()));
    for_each_chunk(data, len, |index, chunk| {
        if let Err(e) = f(index, chunk) {
            *result.lock().unwrap_or_else(|p| p.into_inner()) = Err(e);
        }
    });
    result.into_inner().unwrap_or_else(|p| p.into_inner())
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

/// Whether backprop needs the gradient of this tensor.
pub(crate) fn needs_grad(t: &Tensor) -> bool {
    t.track_op()
}
