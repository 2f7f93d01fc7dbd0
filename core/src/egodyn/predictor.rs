//! The dynamics predictor (paper Eq. `eq:dynpred`):
//! x̂_{t+1} = ODE(x_t³, a_t; θ̂_t) + s ⊙ η(ψ_t, x_t/s, a_t), the Euler-discretised bicycle step
//! plus a zero-initialised residual MLP in normalised state space (s = the state scales), so
//! training starts from the pure physics prediction. The `no-ode` variant keeps only the
//! residual around the current state: x̂_{t+1} = x_t + s ⊙ η(ψ_t, x_t/s, a_t).

use candle_core::{Result, Tensor, D};

use super::actuator::ActuatorLags;
use super::ode::{bicycle_step, OdeParams};
use super::tire::NeuralTire;
use super::{EgoDynConfig, Normaliser, RecentActions, ACTION_DIM, STATE_DIM};

/// The velocity components (vx, vy, ω) of x.
const VELOCITIES: [usize; 3] = [0, 1, 4];
use crate::nn::{Activation, Mlp, Params};

pub struct Predictor {
    pub tire: Option<NeuralTire>,
    /// The actuator lags in front of the ODE, when `actuator_lags` is on.
    pub actuators: Option<ActuatorLags>,
    residual: Mlp,
}

impl Predictor {
    pub fn new(p: &Params, config: &EgoDynConfig, norm: &Normaliser) -> Result<Self> {
        let tire = if config.variant.physics() {
            let stiffness_ref = ((norm.theta_nom[4] as f64) * (norm.theta_nom[5] as f64)).sqrt();
            Some(NeuralTire::new(
                &p.pp("tire"),
                config.tire_hidden,
                stiffness_ref,
            )?)
        } else {
            None
        };
        let actuators = if config.variant.physics() && config.actuator_lags {
            Some(ActuatorLags::new(
                &p.pp("actuators"),
                config.actuator_gains,
            )?)
        } else {
            None
        };
        let state_inputs = if config.residual_velocities_only {
            VELOCITIES.len()
        } else {
            STATE_DIM
        };
        let residual = Mlp::new(
            &p.pp("residual"),
            &[
                config.context
                    + state_inputs
                    + ACTION_DIM * (1 + config.action_history)
                    + usize::from(config.residual_reads_context_age),
                config.head_hidden,
                config.head_hidden,
                STATE_DIM,
            ],
            Activation::Silu,
            true,
        )?;
        Ok(Self {
            tire,
            actuators,
            residual,
        })
    }

    /// The physics part alone: the ODE step with θ (batch, 7) under a_t applied instantly, or
    /// x_t for `no-ode`.
    pub fn physics(
        &self,
        state: &Tensor,
        action: &Tensor,
        theta: &Tensor,
        config: &EgoDynConfig,
    ) -> Result<Tensor> {
        self.physics_after(state, action, None, theta, config)
    }

    /// The physics part after the executed actions `recent` (batch, H, 2): through the actuator
    /// lags when the model has them (and `recent` is given), else a_t applied instantly.
    pub fn physics_after(
        &self,
        state: &Tensor,
        action: &Tensor,
        recent: Option<&Tensor>,
        theta: &Tensor,
        config: &EgoDynConfig,
    ) -> Result<Tensor> {
        let Some(tire) = &self.tire else {
            return Ok(state.clone());
        };
        let substep_actions = match (&self.actuators, recent) {
            (Some(lags), Some(recent)) => lags.substep_actions(recent, action, config.substeps)?,
            _ => vec![action.clone(); config.substeps],
        };
        bicycle_step(
            state,
            &substep_actions,
            &OdeParams::from_theta(theta)?,
            tire,
            config.a_max,
        )
    }

    /// x̂_{t+1} for ψ (batch, |ψ|), x_t (batch, 6), a_t (batch, 2), the recent actions
    /// (batch, H, 2) and θ̂ (batch, 7).
    #[allow(clippy::too_many_arguments)]
    pub fn forward(
        &self,
        psi: &Tensor,
        state: &Tensor,
        action: &Tensor,
        recent: &RecentActions,
        theta: &Tensor,
        norm: &Normaliser,
        config: &EgoDynConfig,
    ) -> Result<Tensor> {
        let (batch, _s) = state.dims2()?;
        let scale = norm.state_scale_tensor(state.device())?;
        let base = self.physics_after(state, action, recent.actions.as_ref(), theta, config)?;
        let normed = state.broadcast_div(&scale)?;
        let normed = if config.residual_velocities_only {
            let columns: Vec<Tensor> = VELOCITIES
                .iter()
                .map(|&c| normed.narrow(1, c, 1))
                .collect::<Result<_>>()?;
            Tensor::cat(&columns, 1)?
        } else {
            normed
        };
        let mut inputs = vec![psi.clone(), normed, action.clone()];
        if let Some(actions) = &recent.actions {
            inputs.push(actions.reshape((batch, ()))?);
        }
        if config.residual_reads_context_age {
            // In units of K_pred, so that the training rollout's ages span [0, 1).
            let age = recent.context_age as f64 / config.k_pred.max(1) as f64;
            inputs.push(Tensor::full(age as f32, (batch, 1), state.device())?);
        }
        let input = Tensor::cat(&inputs, D::Minus1)?;
        base + self.residual.forward(&input)?.broadcast_mul(&scale)?
    }
}
