//! The ego-dynamics losses (paper Eq. `eq:aux-loss`, Eq. `eq:param-loss`):
//! L_aux = 1/K_pred Σ_k b_{t+k} ‖(x̂_{t+k} − x_{t+k}) / s‖₁, an open-loop rollout from the true
//! x_t with ψ_t and θ̂_t fixed (the paper; or, as an option, refreshed every step as in
//! imagination) and the predicted state detached between steps, masked after a collision;
//! L_param = ‖ln θ̂_t − ln θ*‖²₂ (= ‖ln(θ̂/θ_nom) − ln(θ*/θ_nom)‖²). Both are means over the
//! batch. The `no-ode` variant has no L_param.

use candle_core::{Result, Tensor, D};

use super::{slide_window, EgoDynamics, Encoded, RolloutContext};

/// A training batch of rollout origins, all f32.
pub struct Batch {
    /// Windows W_t: (batch, K, 6) states and (batch, K, 2) actions.
    pub window_states: Tensor,
    pub window_actions: Tensor,
    /// x_t (batch, 6).
    pub origin: Tensor,
    /// a_t … a_{t+K_pred−1} (batch, K_pred, 2).
    pub actions: Tensor,
    /// x_{t+1} … x_{t+K_pred} (batch, K_pred, 6).
    pub targets: Tensor,
    /// b_{t+k} (batch, K_pred): 0 past the episode end and at or after a collision.
    pub mask: Tensor,
    /// θ* (batch, 7).
    pub theta: Tensor,
}

/// Named losses (scalars).
pub struct Losses {
    pub total: Tensor,
    pub aux: Tensor,
    pub param: Tensor,
}

impl EgoDynamics {
    /// The rollout of L_aux: open-loop predictions x̂_{t+1..t+H} (batch, H, 6) from the
    /// origins of `batch`, each step fed the previous prediction detached from the graph and the
    /// executed actions, with ψ and θ̂ as `config.aux_rollout_context` says.
    pub fn rollout(&self, encoded: &Encoded, batch: &Batch, horizon: usize) -> Result<Tensor> {
        self.rollout_with(encoded, batch, horizon, self.config.aux_rollout_context)
    }

    /// [`EgoDynamics::rollout`] with ψ and θ̂ either held at the origin's or re-encoded every
    /// step from the window slid over the (detached) predictions and the executed actions, as
    /// imagination does (Eq. `eq:online-ctx`; both give the same first step). The re-encoded ψ
    /// and θ̂ stay in the graph, so L_aux also trains the encoder on imagined windows.
    pub fn rollout_with(
        &self,
        encoded: &Encoded,
        batch: &Batch,
        horizon: usize,
        context: RolloutContext,
    ) -> Result<Tensor> {
        let mut state = batch.origin.clone();
        let (mut psi, mut theta_hat) = (encoded.psi.clone(), encoded.theta_hat.clone());
        let (mut states, mut actions) = (batch.window_states.clone(), batch.window_actions.clone());
        let mut recent = self.recent_actions(&actions)?;
        let mut out = Vec::with_capacity(horizon);
        for step in 0..horizon {
            let action = batch.actions.narrow(1, step, 1)?.squeeze(1)?;
            let next = self.predict(&psi, &state, &action, &recent, &theta_hat)?;
            state = next.detach();
            out.push(next);
            if step + 1 == horizon {
                break;
            }
            match context {
                RolloutContext::Fixed => recent = recent.after(&action)?,
                RolloutContext::Refreshed => {
                    states = slide_window(&states, &state)?;
                    actions = slide_window(&actions, &action)?;
                    let encoded = self.encode_with(&states, &actions, &theta_hat)?;
                    (psi, theta_hat) = (encoded.psi, encoded.theta_hat);
                    recent = self.recent_actions(&actions)?;
                }
            }
        }
        Tensor::stack(&out, 1)
    }

    /// Algorithm `alg:vd-encdec`: encode, roll out K_pred steps, and the two losses.
    pub fn losses(&self, batch: &Batch) -> Result<(Losses, Encoded)> {
        let encoded = self.encode(&batch.window_states, &batch.window_actions)?;
        let k_pred = batch.targets.dim(1)?;
        let predictions = self.rollout(&encoded, batch, k_pred)?;
        let scale = self.norm.state_scale_tensor(self.device())?.unsqueeze(0)?;
        let error = (predictions - &batch.targets)?
            .broadcast_div(&scale)?
            .abs()?
            .sum(D::Minus1)?;
        let aux = (error * &batch.mask)?.mean_all()?;
        let param = if self.config.variant.physics() {
            (encoded.theta_hat.log()? - batch.theta.log()?)?
                .sqr()?
                .sum(D::Minus1)?
                .mean_all()?
        } else {
            Tensor::zeros((), candle_core::DType::F32, self.device())?
        };
        let total = (aux.affine(self.config.alpha_aux, 0.0)?
            + param.affine(self.config.alpha_param, 0.0)?)?;
        Ok((Losses { total, aux, param }, encoded))
    }
}
