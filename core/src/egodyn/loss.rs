//! The ego-dynamics losses (paper Eq. `eq:aux-loss`, Eq. `eq:param-loss`):
//! L_aux = 1/K_pred Σ_k b_{t+k} ‖(x̂_{t+k} − x_{t+k}) / s‖₁, an open-loop rollout from the true
//! x_t with ψ_t and θ̂_t fixed (the paper; or, as an option, refreshed every step as in
//! imagination) and the predicted state detached between steps, masked after a collision;
//! L_param = ‖ln θ̂_t − ln θ*‖²₂ (= ‖ln(θ̂/θ_nom) − ln(θ*/θ_nom)‖²). Both are means over the
//! batch. The `no-ode` variant has no L_param.
//!
//! Our addition (DESIGN.md §4), off in the `paper` preset: L_cons, which asks the encoder to read
//! a window whose last j states are the rollout's predictions as it reads the real window at
//! t + j, so that refreshing ψ and θ̂ in imagination (Eq. `eq:online-ctx`) tracks what the
//! identifier would give on the real motion instead of re-identifying the model's own output:
//! L_cons = mean over rows of b_{t+j} (‖ψ(Ŵ_{t+j}) − sg ψ(W_{t+j})‖² / |ψ| +
//! ‖ln θ̂(Ŵ_{t+j}) − sg ln θ̂(W_{t+j})‖² / 7), j = 1 … J cycling over the batch's rows, with
//! Ŵ encoded as imagination does (one stage from θ̂_t, by the imagination encoder where the
//! config has one) and W as the identifier does (two stages).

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
    /// L_cons (zero when α_cons = 0, and then not computed).
    pub consistency: Tensor,
}

/// The most imagined steps J in L_cons's windows: the H5 rollout refreshes ψ four times.
pub const CONSISTENCY_STEPS: usize = 4;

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
                    let encoded = self.reencode(&states, &actions, &theta_hat)?;
                    (psi, theta_hat) = (encoded.psi, encoded.theta_hat);
                    recent = self.recent_actions(&actions)?;
                }
            }
        }
        Tensor::stack(&out, 1)
    }

    /// Algorithm `alg:vd-encdec`: encode, roll out K_pred steps, and the two losses.
    pub fn losses(&self, batch: &Batch) -> Result<(Losses, Encoded)> {
        self.losses_with(batch, self.config.aux_rollout_context)
    }

    /// [`EgoDynamics::losses`] with L_aux's rollout context given.
    pub fn losses_with(&self, batch: &Batch, context: RolloutContext) -> Result<(Losses, Encoded)> {
        let encoded = self.encode(&batch.window_states, &batch.window_actions)?;
        let k_pred = batch.targets.dim(1)?;
        let predictions = self.rollout_with(&encoded, batch, k_pred, context)?;
        let scale = self.norm.state_scale_tensor(self.device())?.unsqueeze(0)?;
        let error = (&predictions - &batch.targets)?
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
        let consistency = if self.config.alpha_consistency > 0.0 {
            self.consistency(batch, &predictions, &encoded.theta_hat)?
        } else {
            Tensor::zeros((), candle_core::DType::F32, self.device())?
        };
        let total = (aux.affine(self.config.alpha_aux, 0.0)?
            + param.affine(self.config.alpha_param, 0.0)?
            + consistency.affine(self.config.alpha_consistency, 0.0)?)?;
        Ok((
            Losses {
                total,
                aux,
                param,
                consistency,
            },
            encoded,
        ))
    }

    /// L_cons for the rollout `predictions` (batch, K_pred, 6) from `batch` with θ̂_t (batch, 7):
    /// the rows are split into J equal groups, group j pairing Ŵ_{t+j} (the window slid over the
    /// first j predictions) with W_{t+j} (slid over the first j targets); both take the executed
    /// actions. Zero when the rollout or the window is too short for one imagined step.
    pub fn consistency(
        &self,
        batch: &Batch,
        predictions: &Tensor,
        theta_hat: &Tensor,
    ) -> Result<Tensor> {
        let (rows, k, _s) = batch.window_states.dims3()?;
        let (_rows, k_pred, _s) = predictions.dims3()?;
        let steps = CONSISTENCY_STEPS
            .min(k_pred.saturating_sub(1))
            .min(k.saturating_sub(1));
        let group = rows / steps.max(1);
        if steps == 0 || group == 0 {
            return Tensor::zeros((), candle_core::DType::F32, self.device());
        }
        let slide = |window: &Tensor, new: &Tensor, r0: usize, j: usize| -> Result<Tensor> {
            Tensor::cat(
                &[
                    window.narrow(0, r0, group)?.narrow(1, j, k - j)?,
                    new.narrow(0, r0, group)?.narrow(1, 0, j)?,
                ],
                1,
            )
        };
        let (predictions, theta_hat) = (predictions.detach(), theta_hat.detach());
        let (mut imagined, mut real, mut actions, mut theta, mut mask) =
            (vec![], vec![], vec![], vec![], vec![]);
        for j in 1..=steps {
            let r0 = (j - 1) * group;
            imagined.push(slide(&batch.window_states, &predictions, r0, j)?);
            real.push(slide(&batch.window_states, &batch.targets, r0, j)?);
            actions.push(slide(&batch.window_actions, &batch.actions, r0, j)?);
            theta.push(theta_hat.narrow(0, r0, group)?);
            mask.push(batch.mask.narrow(0, r0, group)?.narrow(1, j - 1, 1)?);
        }
        let actions = Tensor::cat(&actions, 0)?;
        let read = self.reencode(
            &Tensor::cat(&imagined, 0)?,
            &actions,
            &Tensor::cat(&theta, 0)?,
        )?;
        let truth = self.encode(&Tensor::cat(&real, 0)?, &actions)?;
        let mean_sq = |a: &Tensor, b: &Tensor| -> Result<Tensor> {
            (a - b.detach())?.sqr()?.mean_keepdim(D::Minus1)
        };
        let per_row = (mean_sq(&read.psi, &truth.psi)?
            + mean_sq(&read.theta_hat.log()?, &truth.theta_hat.log()?)?)?;
        let mask = Tensor::cat(&mask, 0)?;
        (per_row * &mask)?.mean_all()
    }
}
