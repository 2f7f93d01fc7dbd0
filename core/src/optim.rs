//! The optimiser of every module (paper Section VI-A: Adam, global-norm gradient clipping):
//! Adam (β₁ 0.9, β₂ 0.999, ε 1e-8, no weight decay, bias-corrected moments) fused into one
//! in-place pass per parameter, and the global L2 norm of the gradients from slices.
//!
//! candle_nn's AdamW runs about ten tensor ops with an allocation each per parameter and step
//! (230 ms for the 12 M parameters of the `cpu` world model on this machine); this pass reads
//! the gradient and writes θ, m and v once. The moments are plain vectors so that checkpoints
//! save and restore them exactly.

use std::cell::RefCell;

use candle_core::backprop::GradStore;
use candle_core::{CpuStorage, InplaceOp2, Layout, Result, Tensor, Var};
use serde::{Deserialize, Serialize};

use crate::kernels::{cpu_slice, with_data};

const BETA1: f64 = 0.9;
const BETA2: f64 = 0.999;
const EPS: f64 = 1e-8;

/// Adam's state: step count and first and second moments per parameter (in `vars` order).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct AdamState {
    pub step: usize,
    pub first: Vec<Vec<f32>>,
    pub second: Vec<Vec<f32>>,
}

impl AdamState {
    /// The moments as named tensors `{prefix}.first.{i}` / `{prefix}.second.{i}` (checkpoints);
    /// the step count goes with the caller's metadata.
    pub fn to_tensors(&self, prefix: &str) -> Result<Vec<(String, Tensor)>> {
        let mut out = Vec::new();
        for (kind, moments) in [("first", &self.first), ("second", &self.second)] {
            for (i, m) in moments.iter().enumerate() {
                let t = Tensor::from_slice(m, m.len(), &candle_core::Device::Cpu)?;
                out.push((format!("{prefix}.{kind}.{i}"), t));
            }
        }
        Ok(out)
    }

    /// The inverse of `to_tensors` for `count` parameters; a missing tensor is an error naming it.
    pub fn from_tensors(
        tensors: &std::collections::HashMap<String, Tensor>,
        prefix: &str,
        count: usize,
        step: usize,
    ) -> Result<Self> {
        let read = |kind: &str| -> Result<Vec<Vec<f32>>> {
            (0..count)
                .map(|i| {
                    crate::nn::weight_named(tensors, &format!("{prefix}.{kind}.{i}"))?.to_vec1()
                })
                .collect()
        };
        Ok(Self {
            step,
            first: read("first")?,
            second: read("second")?,
        })
    }
}

pub struct Adam {
    vars: Vec<Var>,
    state: AdamState,
    learning_rate: f64,
}

impl Adam {
    pub fn new(vars: impl IntoIterator<Item = Var>, learning_rate: f64) -> Result<Self> {
        let vars: Vec<Var> = vars.into_iter().collect();
        for v in &vars {
            if v.dtype() != candle_core::DType::F32 || !v.device().is_cpu() {
                return Err(candle_core::Error::Msg(
                    "adam: parameters must be f32 on the CPU".into(),
                ));
            }
        }
        let zeros = || vars.iter().map(|v| vec![0f32; v.elem_count()]).collect();
        Ok(Self {
            state: AdamState {
                step: 0,
                first: zeros(),
                second: zeros(),
            },
            vars,
            learning_rate,
        })
    }

    pub fn learning_rate(&self) -> f64 {
        self.learning_rate
    }

    pub fn set_learning_rate(&mut self, learning_rate: f64) {
        self.learning_rate = learning_rate;
    }

    pub fn state(&self) -> &AdamState {
        &self.state
    }

    /// Restores moments saved by `state()` for the same parameters in the same order.
    pub fn load_state(&mut self, state: AdamState) -> Result<()> {
        let fits = |m: &[Vec<f32>]| {
            m.len() == self.vars.len()
                && m.iter()
                    .zip(&self.vars)
                    .all(|(m, v)| m.len() == v.elem_count())
        };
        if !fits(&state.first) || !fits(&state.second) {
            return Err(candle_core::Error::Msg(
                "adam: saved moments do not match the parameters".into(),
            ));
        }
        self.state = state;
        Ok(())
    }

    pub fn backward_step(&mut self, loss: &Tensor) -> Result<()> {
        let grads = loss.backward()?;
        self.step(&grads)
    }

    /// One Adam step on the parameters that have a gradient in `grads`.
    pub fn step(&mut self, grads: &GradStore) -> Result<()> {
        self.step_scaled(grads, 1.0)
    }

    /// One Adam step with every gradient multiplied by `scale` (gradient clipping).
    pub fn step_scaled(&mut self, grads: &GradStore, scale: f64) -> Result<()> {
        self.state.step += 1;
        let t = self.state.step as i32;
        let update = AdamUpdate {
            scale: scale as f32,
            lr: self.learning_rate as f32,
            m_hat: (1.0 / (1.0 - BETA1.powi(t))) as f32,
            v_hat: (1.0 / (1.0 - BETA2.powi(t))) as f32,
            moments: RefCell::new(None),
        };
        for (i, var) in self.vars.iter().enumerate() {
            let Some(grad) = grads.get(var.as_tensor()) else {
                continue;
            };
            let grad = grad.contiguous()?;
            let (m, v) = (&mut self.state.first[i], &mut self.state.second[i]);
            *update.moments.borrow_mut() = Some((std::mem::take(m), std::mem::take(v)));
            let result = var.as_tensor().inplace_op2(&grad, &update);
            let (m_new, v_new) = update.moments.borrow_mut().take().unwrap_or_default();
            (*m, *v) = (m_new, v_new);
            result?;
        }
        Ok(())
    }
}

/// θ ← θ − lr · m̂ / (√v̂ + ε) with m ← β₁m + (1 − β₁)g, v ← β₂v + (1 − β₂)g², g = scale · ∇.
struct AdamUpdate {
    scale: f32,
    lr: f32,
    m_hat: f32,
    v_hat: f32,
    moments: RefCell<Option<(Vec<f32>, Vec<f32>)>>,
}

impl InplaceOp2 for AdamUpdate {
    fn name(&self) -> &'static str {
        "fused-adam"
    }

    fn cpu_fwd(
        &self,
        dst: &mut CpuStorage,
        dst_l: &Layout,
        grad: &CpuStorage,
        grad_l: &Layout,
    ) -> Result<()> {
        let grad = cpu_slice(grad, grad_l, "adam gradient")?;
        let (CpuStorage::F32(theta), Some((start, end))) = (dst, dst_l.contiguous_offsets()) else {
            return Err(candle_core::Error::Msg(
                "adam: parameter must be a contiguous f32 tensor".into(),
            ));
        };
        let theta = &mut theta[start..end];
        let mut moments = self.moments.borrow_mut();
        let Some((m, v)) = moments.as_mut() else {
            return Err(candle_core::Error::Msg("adam: moments missing".into()));
        };
        if theta.len() != grad.len() || m.len() != grad.len() || v.len() != grad.len() {
            return Err(candle_core::Error::Msg(format!(
                "adam: parameter of {} values, gradient of {}",
                theta.len(),
                grad.len()
            )));
        }
        let (b1, b2, eps) = (BETA1 as f32, BETA2 as f32, EPS as f32);
        let (scale, lr, m_hat, v_hat) = (self.scale, self.lr, self.m_hat, self.v_hat);
        let step = move |theta: &mut [f32], m: &mut [f32], v: &mut [f32], g: &[f32]| {
            for (((p, m), v), g) in theta.iter_mut().zip(m).zip(v).zip(g) {
                let g = g * scale;
                *m = *m * b1 + g * (1.0 - b1);
                *v = *v * b2 + g * g * (1.0 - b2);
                *p -= lr * (*m * m_hat) / ((*v * v_hat).sqrt() + eps);
            }
        };
        #[cfg(not(target_arch = "wasm32"))]
        if theta.len() > 1 << 16 && crate::kernels::threads() > 1 {
            use rayon::prelude::*;
            const CHUNK: usize = 1 << 16;
            theta
                .par_chunks_mut(CHUNK)
                .zip(m.par_chunks_mut(CHUNK))
                .zip(v.par_chunks_mut(CHUNK))
                .zip(grad.par_chunks(CHUNK))
                .for_each(|(((p, m), v), g)| step(p, m, v, g));
            return Ok(());
        }
        step(theta, m, v, grad);
        Ok(())
    }
}

/// The global L2 norm of the gradients of `vars`.
pub fn grad_norm(vars: &[Var], grads: &GradStore) -> Result<f64> {
    let mut norm2 = 0.0f64;
    for v in vars {
        if let Some(g) = grads.get(v.as_tensor()) {
            norm2 += with_data(g, "gradient", |g| {
                Ok(g.iter().map(|&x| (x as f64) * (x as f64)).sum::<f64>())
            })?;
        }
    }
    Ok(norm2.sqrt())
}

/// The factor that brings a gradient of global norm `norm` down to at most `max_norm`.
pub fn clip_scale(norm: f64, max_norm: f64) -> f64 {
    if norm > max_norm {
        max_norm / norm
    } else {
        1.0
    }
}
