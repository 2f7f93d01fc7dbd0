//! The ego-dynamics context encoder and parameter head (paper Section III-A, Eq.
//! `eq:phys-feat`, Eq. `eq:vd-context-encoder`):
//! φ_phys = [β, v, κ, F̃x, F̃y, M̃z] per window step, with β = atan(vy/vx), v = ‖(vx, vy)‖,
//! κ = ω / max(v, 1 m/s), F̃x = m̂·ax, F̃y = m̂·ay, M̃z = Îz·ω̇ (each divided by its nominal scale);
//! a GRU over [x/s; φ_phys; a] gives ψ_t = tanh(W h_K); the head gives
//! θ̂ = θ_nom · exp(b ⊙ tanh(MLP(ψ))), so θ̂ stays within θ_nom·e^{±b} for any input.
//!
//! With `iz_from_dynamic_index` (our deviation, DESIGN.md §4) the head's I_z output is the
//! dynamic index k = I_z/(m·lf·lr) instead, within k_nom·e^{±ln 1.5}, and Î_z = k̂·m̂·l̂f·l̂r.
//! The ODE's yaw response fixes l_f·C_f/I_z and l_r·C_r/I_z, and the lateral one C/m, so a free
//! I_z is a second unidentifiable scale beside the common one of (m, I_z, C_f, C_r); tied to
//! m̂ through k, it shares the mass's scale and k itself is identifiable.

use candle_core::{Result, Tensor, D};

use super::{EgoDynConfig, Encoded, Normaliser, ACTION_DIM, STATE_DIM, THETA_DIM};
use crate::nn::{atan, Activation, Gru, Linear, Mlp, Params};

/// Number of physics features.
pub const PHYS_DIM: usize = 6;
/// Feature scales of β (rad), v (m/s) and κ (1/m).
const BETA_SCALE: f64 = 0.1;
const SPEED_SCALE: f64 = 10.0;
const CURVATURE_SCALE: f64 = 0.1;
/// Log bound of the dynamic index k = I_z/(m·lf·lr) around k_nom: passenger cars and trucks
/// lie within about 0.7-1.3.
pub const DYNAMIC_INDEX_BOUND: f32 = 0.405_465_1; // ln 1.5
/// Column of I_z in θ and of m, lf, lr, whose offsets it adds under the dynamic index.
const IZ: usize = 1;
const M_LF_LR: [usize; 3] = [0, 2, 3];

pub struct Encoder {
    gru: Gru,
    to_context: Linear,
    head: Option<Mlp>,
    iz_from_dynamic_index: bool,
}

impl Encoder {
    pub fn new(p: &Params, config: &EgoDynConfig) -> Result<Self> {
        let physics = config.variant.physics();
        let inputs = STATE_DIM + ACTION_DIM + if physics { PHYS_DIM } else { 0 };
        let head = if physics {
            Some(Mlp::new(
                &p.pp("param_head"),
                &[config.context, config.head_hidden, THETA_DIM],
                Activation::Silu,
                false,
            )?)
        } else {
            None
        };
        Ok(Self {
            gru: Gru::new(&p.pp("gru"), inputs, config.gru_hidden)?,
            to_context: Linear::new(
                &p.pp("to_context"),
                config.gru_hidden,
                config.context,
                false,
            )?,
            head,
            iz_from_dynamic_index: config.iz_from_dynamic_index,
        })
    }

    /// The per-output log bounds of the head's tanh: b, with I_z's replaced by the dynamic
    /// index's under `iz_from_dynamic_index`.
    fn output_bounds(&self, norm: &Normaliser) -> [f32; THETA_DIM] {
        let mut bound = norm.theta_bound;
        if self.iz_from_dynamic_index {
            bound[IZ] = DYNAMIC_INDEX_BOUND;
        }
        bound
    }

    /// The largest |ln(θ̂/θ_nom)| the head can give, per parameter.
    pub fn theta_log_bounds(&self, norm: &Normaliser) -> [f32; THETA_DIM] {
        let mut bound = self.output_bounds(norm);
        if self.iz_from_dynamic_index {
            bound[IZ] += M_LF_LR.iter().map(|&k| bound[k]).sum::<f32>();
        }
        bound
    }

    /// Eq. `eq:phys-feat` for windows (batch, K, 6) with per-sample θ (batch, 7).
    pub fn phys_features(states: &Tensor, theta: &Tensor, norm: &Normaliser) -> Result<Tensor> {
        let (_batch, _k, _s) = states.dims3()?;
        let col = |i: usize| states.narrow(D::Minus1, i, 1);
        let (vx, vy, ax, ay, w, wdot) = (col(0)?, col(1)?, col(2)?, col(3)?, col(4)?, col(5)?);
        let speed = (vx.sqr()? + vy.sqr()?)?.sqrt()?;
        let beta = atan(&vy.div(&vx.maximum(1.0)?)?)?;
        let kappa = w.div(&speed.maximum(1.0)?)?;
        let rel = |k: usize| -> Result<Tensor> {
            theta
                .narrow(1, k, 1)?
                .affine(1.0 / norm.theta_nom[k] as f64, 0.0)?
                .unsqueeze(1)
        };
        let s = &norm.state_scale;
        let fx = ax.broadcast_mul(&rel(0)?)?.affine(1.0 / s[2] as f64, 0.0)?;
        let fy = ay.broadcast_mul(&rel(0)?)?.affine(1.0 / s[3] as f64, 0.0)?;
        let mz = wdot
            .broadcast_mul(&rel(1)?)?
            .affine(1.0 / s[5] as f64, 0.0)?;
        Tensor::cat(
            &[
                beta.affine(1.0 / BETA_SCALE, 0.0)?,
                speed.affine(1.0 / SPEED_SCALE, 0.0)?,
                kappa.affine(1.0 / CURVATURE_SCALE, 0.0)?,
                fx,
                fy,
                mz,
            ],
            D::Minus1,
        )
    }

    /// ψ from the GRU over [x/s; φ; a] (φ omitted for the `no-ode` variant).
    pub fn context(
        &self,
        states: &Tensor,
        actions: &Tensor,
        phys: Option<&Tensor>,
        norm: &Normaliser,
    ) -> Result<Tensor> {
        let scale = norm.state_scale_tensor(states.device())?.unsqueeze(0)?;
        let normed = states.broadcast_div(&scale)?;
        let input = match phys {
            Some(phi) => Tensor::cat(&[&normed, phi, actions], D::Minus1)?,
            None => Tensor::cat(&[&normed, actions], D::Minus1)?,
        };
        let h = self.gru.last_state(&input)?;
        crate::nn::tanh(&self.to_context.forward(&h)?)
    }

    /// One encoding stage: φ from `theta`, then ψ and θ̂.
    pub fn encode(
        &self,
        states: &Tensor,
        actions: &Tensor,
        theta: &Tensor,
        norm: &Normaliser,
    ) -> Result<Encoded> {
        let phi = Self::phys_features(states, theta, norm)?;
        let psi = self.context(states, actions, Some(&phi), norm)?;
        let theta_hat = self.parameters(&psi, norm)?;
        Ok(Encoded { psi, theta_hat })
    }

    /// The tanh-bounded log-space head: θ̂ = θ_nom · exp(b ⊙ tanh(MLP(ψ))), with I_z's log
    /// offset the sum of k's, m's, lf's and lr's under `iz_from_dynamic_index`.
    pub fn parameters(&self, psi: &Tensor, norm: &Normaliser) -> Result<Tensor> {
        let Some(head) = &self.head else {
            let batch = psi.dim(0)?;
            return norm.theta_nom_tensor(psi.device())?.repeat((batch, 1));
        };
        let device = psi.device();
        let bound = Tensor::from_slice(&self.output_bounds(norm), (1, THETA_DIM), device)?;
        let mut log_offset = crate::nn::tanh(&head.forward(psi)?)?.broadcast_mul(&bound)?;
        if self.iz_from_dynamic_index {
            // Column IZ of the mixing matrix gathers k, m, lf and lr; the rest is the identity.
            let mut mix = [0f32; THETA_DIM * THETA_DIM];
            for k in 0..THETA_DIM {
                mix[k * THETA_DIM + k] = 1.0;
            }
            for k in M_LF_LR {
                mix[k * THETA_DIM + IZ] = 1.0;
            }
            log_offset =
                log_offset.matmul(&Tensor::from_slice(&mix, (THETA_DIM, THETA_DIM), device)?)?;
        }
        log_offset
            .exp()?
            .broadcast_mul(&norm.theta_nom_tensor(psi.device())?)
    }
}
