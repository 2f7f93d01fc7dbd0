//! First-order actuator lags in front of the bicycle ODE (a deviation from Eq. `eq:bicycle-ode`,
//! on in the `cpu` preset; README, Design). The paper's ODE applies a_t instantly
//! (F_xr = a_acc·m·a_max, δ = a_steer·g(vx)·δmax), while a vehicle's steering, drivetrain and
//! brakes respond with lags (the simulator's are 0.05-0.2 s, and its steering is also rate
//! limited). Each actuator u here obeys u̇ = (c − u)/τ with its command c and one learnt time
//! constant τ shared by the fleet:
//!
//! - drive: c = max(a_acc, 0); brake: c = max(−a_acc, 0); steering: c = a_steer;
//! - the state at the start of step t follows in closed form from the H executed actions
//!   a_{t−H} … a_{t−1} (the residual's action history), starting at rest on a_{t−H}'s command:
//!   u_t = ρ^{H−1} c_{t−H} + Σ_{j=1}^{H−1} (1 − ρ) ρ^{H−1−j} c_{t−H+j}, ρ = exp(−Δt/τ);
//! - within step t it moves toward c_t: after the k-th of n substeps
//!   u = c_t + (u_t − c_t)·exp(−k·Δt/(n·τ)).
//!
//! With `actuator_gains` the drive and the brake also get a learnt gain each, zero-initialised
//! in log space: F_xr = m·a_max·(e^{g_d}·u_drive − e^{g_b}·u_brake). The paper's single
//! a_max = 3 m/s² serves both, while the simulator's brakes decelerate at 6-8.5 m/s².
//!
//! The ODE then reads the effective action [u_drive − u_brake, u_steer] in each substep. No
//! actuator state is carried: it is a function of the action history, which is exact in an
//! open-loop rollout.

use candle_core::{Result, Tensor, D};

use super::ode::STEP_DT;
use crate::nn::{Init, Params};

/// Initial time constant (s) of every actuator: the middle of the simulator fleet's range.
pub const INITIAL_TAU: f64 = 0.1;
/// Drive, brake, steering: the order of `log_tau`.
pub const ACTUATORS: [&str; 3] = ["drive", "brake", "steer"];

pub struct ActuatorLags {
    /// ln τ (s), one per actuator in the order of [`ACTUATORS`], shape (1, 3).
    log_tau: Tensor,
    /// ln of the drive and brake gains relative to a_max, shape (1, 2), when they are learnt.
    log_gain: Option<Tensor>,
}

impl ActuatorLags {
    pub fn new(p: &Params, gains: bool) -> Result<Self> {
        let init = vec![INITIAL_TAU.ln() as f32; ACTUATORS.len()];
        Ok(Self {
            log_tau: p.get(&[1, ACTUATORS.len()], "log_tau", Init::Values(init))?,
            log_gain: gains
                .then(|| p.get(&[1, 2], "log_gain", Init::Zeros))
                .transpose()?,
        })
    }

    /// What was learnt, by name: `tau_drive`, `tau_brake`, `tau_steer` (s) and `gain_drive`,
    /// `gain_brake` (relative to a_max; 1 without `actuator_gains`).
    pub fn learnt(&self) -> Result<std::collections::BTreeMap<String, f32>> {
        let mut learnt: std::collections::BTreeMap<String, f32> = ACTUATORS
            .iter()
            .map(|name| format!("tau_{name}"))
            .zip(self.time_constants()?)
            .collect();
        let [drive, brake] = self.gains()?;
        learnt.insert("gain_drive".into(), drive);
        learnt.insert("gain_brake".into(), brake);
        Ok(learnt)
    }

    /// The drive and brake gains relative to a_max (1 without `actuator_gains`).
    pub fn gains(&self) -> Result<[f32; 2]> {
        Ok(match &self.log_gain {
            Some(g) => {
                let g = g.exp()?.flatten_all()?.to_vec1::<f32>()?;
                [g[0], g[1]]
            }
            None => [1.0, 1.0],
        })
    }

    /// The time constants τ (s) in the order of [`ACTUATORS`].
    pub fn time_constants(&self) -> Result<Vec<f32>> {
        self.log_tau.exp()?.flatten_all()?.to_vec1::<f32>()
    }

    /// The commands (batch, ..., 3) [drive, brake, steer] of actions (batch, ..., 2).
    fn commands(actions: &Tensor) -> Result<Tensor> {
        let acc = actions.narrow(D::Minus1, 0, 1)?;
        let steer = actions.narrow(D::Minus1, 1, 1)?;
        Tensor::cat(&[acc.relu()?, acc.neg()?.relu()?, steer], D::Minus1)
    }

    /// The effective actions [e^{g_d}·u_drive − e^{g_b}·u_brake, u_steer] (gains 1 without
    /// `actuator_gains`), one (batch, 2) per substep of step t, for the command a_t (batch, 2)
    /// after the executed actions `recent` (batch, H, 2), H ≥ 1.
    pub fn substep_actions(
        &self,
        recent: &Tensor,
        action: &Tensor,
        substeps: usize,
    ) -> Result<Vec<Tensor>> {
        let (_batch, history, _a) = recent.dims3()?;
        let device = recent.device();
        // 1/τ, (1, 3).
        let rate = self.log_tau.neg()?.exp()?;
        // Weights over the history, oldest first: ρ^{H−1−j}(1 − ρ), the oldest ρ^{H−1}.
        let ages: Vec<f32> = (0..history).rev().map(|j| j as f32).collect();
        let ages = Tensor::from_vec(ages, (history, 1), device)?;
        let decay = ages.broadcast_mul(&rate)?.affine(-STEP_DT, 0.0)?.exp()?; // ρ^{age}, (H, 3)
        let rho = rate.affine(-STEP_DT, 0.0)?.exp()?; // (1, 3)
        let mut oldest = vec![0f32; history];
        oldest[0] = 1.0;
        let oldest = Tensor::from_vec(oldest, (history, 1), device)?;
        let weights = (decay.broadcast_mul(&rho.affine(-1.0, 1.0)?)?
            + decay.broadcast_mul(&oldest.broadcast_mul(&rho)?)?)?;
        let start = Self::commands(recent)?
            .broadcast_mul(&weights.unsqueeze(0)?)?
            .sum(1)?; // (batch, 3)
        let command = Self::commands(action)?;
        let gain = self.log_gain.as_ref().map(|g| g.exp()).transpose()?;
        let gap = (start - &command)?;
        (1..=substeps)
            .map(|k| {
                let left = rate
                    .affine(-STEP_DT * k as f64 / substeps as f64, 0.0)?
                    .exp()?;
                let u = (&command + gap.broadcast_mul(&left)?)?;
                let longitudinal = u.narrow(1, 0, 2)?;
                let longitudinal = match &gain {
                    Some(g) => longitudinal.broadcast_mul(g)?,
                    None => longitudinal,
                };
                let acc = (longitudinal.narrow(1, 0, 1)? - longitudinal.narrow(1, 1, 1)?)?;
                Tensor::cat(&[acc, u.narrow(1, 2, 1)?], 1)
            })
            .collect()
    }
}
