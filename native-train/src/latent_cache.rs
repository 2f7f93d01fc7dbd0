//! The posterior samples z (and ψ) of the replay's steps as the world model last saw them, so
//! that imagination can start from any replay window without a second pass through the encoder.

use anyhow::{bail, Result};
use candle_core::{Device, Tensor};
use dynadreamer_core::replay::Dataset;

/// Which per-step quantity [`LatentCache::gather`] stacks.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum CacheField {
    /// The posterior sample z.
    Latent,
    /// ψ as the world model read it.
    Psi,
}

/// The posterior sample z (and ψ) of every replay step as the latest world-model batch that
/// held the step saw it, indexed by replay step: imagination starts beyond the batch's own
/// windows without a second pass through the encoder. A step's entry is as old as the last
/// batch that held it (DreamerV3 keeps replay latents the same way).
#[derive(Default)]
pub(crate) struct LatentCache {
    z: Vec<Option<Box<[f32]>>>,
    psi: Vec<Option<Box<[f32]>>>,
}

impl LatentCache {
    /// Keeps z (and ψ) of each real (unpadded) step of a batch: `latents` (B, T, |z|),
    /// `psi` (B, T, |ψ|), `frame_mask` (B, T), sequence b starting at replay step `starts[b]`.
    pub(crate) fn store(
        &mut self,
        starts: &[usize],
        latents: &Tensor,
        psi: Option<&Tensor>,
        frame_mask: &Tensor,
    ) -> Result<()> {
        let (b, t, _) = latents.dims3()?;
        let z = latents
            .to_dtype(candle_core::DType::F32)?
            .to_vec3::<f32>()?;
        let psi = psi.map(|p| p.to_vec3::<f32>()).transpose()?;
        let mask = frame_mask.to_vec2::<f32>()?;
        for row in 0..b {
            for step in 0..t {
                if mask[row][step] < 0.5 {
                    continue;
                }
                let i = starts[row] + step;
                if self.z.len() <= i {
                    self.z.resize(i + 1, None);
                    self.psi.resize(i + 1, None);
                }
                self.z[i] = Some(z[row][step].clone().into_boxed_slice());
                if let Some(p) = &psi {
                    self.psi[i] = Some(p[row][step].clone().into_boxed_slice());
                }
            }
        }
        Ok(())
    }

    /// The replay dropped its first `steps` steps.
    pub(crate) fn drop_front(&mut self, steps: usize) {
        let steps = steps.min(self.z.len());
        self.z.drain(..steps);
        self.psi.drain(..steps);
    }

    /// First steps of every `k_ctx`-step window inside one closed episode whose steps are all
    /// cached (with ψ when `with_psi`) and whose last step has a successor.
    pub(crate) fn windows(&self, replay: &Dataset, k_ctx: usize, with_psi: bool) -> Vec<usize> {
        let cached = |i: usize| {
            self.z.get(i).is_some_and(Option::is_some)
                && (!with_psi || self.psi.get(i).is_some_and(Option::is_some))
        };
        let mut out = Vec::new();
        for e in &replay.episodes {
            // Windows end at e.start + e.len − 2 at the latest: that step has a successor.
            let mut run = 0;
            for i in e.start..(e.start + e.len).saturating_sub(1) {
                run = if cached(i) { run + 1 } else { 0 };
                if run >= k_ctx {
                    out.push(i + 1 - k_ctx);
                }
            }
        }
        out
    }

    /// (N, k_ctx, ·) of the windows starting at `firsts`; every step must be cached.
    pub(crate) fn gather(
        &self,
        firsts: &[usize],
        k_ctx: usize,
        field: CacheField,
        device: &Device,
    ) -> Result<Tensor> {
        let source = match field {
            CacheField::Latent => &self.z,
            CacheField::Psi => &self.psi,
        };
        let mut flat = Vec::new();
        let mut width = 0;
        for &first in firsts {
            for i in first..first + k_ctx {
                let Some(Some(v)) = source.get(i) else {
                    bail!("latent cache: replay step {i} of an imagination start is not cached");
                };
                width = v.len();
                flat.extend_from_slice(v);
            }
        }
        Ok(Tensor::from_vec(
            flat,
            (firsts.len(), k_ctx, width),
            device,
        )?)
    }
}
