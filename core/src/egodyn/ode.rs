//! Slip angles (paper Eq. `eq:slip-angles`) and the single-track bicycle ODE (Eq.
//! `eq:bicycle-ode`), integrated by forward Euler with substeps inside the 0.1 s step (one
//! 0.1 s Euler step is unstable for light, stiff chassis such as the Microlino at low speed):
//!
//! v̇x = (F_xr − F_yf sin δ)/m + vy ω,  v̇y = (F_yf cos δ + F_yr)/m − vx ω,
//! ω̇ = (lf F_yf cos δ − lr F_yr)/Iz,
//!
//! with F_xr = a_acc·m·a_max, δ = a_steer·g(vx)·δmax and g a fixed piecewise-linear steering
//! curve. The step reports x = [vx, vy, ax, ay, ω, ω̇] as the simulator does: velocities at
//! the end, ax = (F_xr − F_yf sin δ)/m and ay = (F_yf cos δ + F_yr)/m (what an IMU reads) and ω̇
//! averaged over the substeps. Slip angles divide by max(vx, 1 m/s), as the simulator's
//! kinematic blend does below walking pace; vx stays ≥ 0 (no reverse).

use candle_core::{Result, Tensor, D};

use super::tire::NeuralTire;

/// Knots (speed m/s, gain) of the fixed steering curve g(vx): the sedan curve of the fleet.
pub const STEER_CURVE: [(f64, f64); 4] = [(0.0, 1.0), (8.0, 0.95), (20.0, 0.75), (35.0, 0.6)];
/// Speed floor (m/s) of the slip-angle denominators.
pub const SLIP_SPEED_FLOOR: f64 = 1.0;
/// Env step (s).
pub const STEP_DT: f64 = crate::sim::chassis::STEP_DT;

/// g(vx) as a sum of clamped ramps (piecewise linear, constant past the last knot).
pub fn steer_gain(vx: &Tensor) -> Result<Tensor> {
    let mut g = vx.zeros_like()?.affine(1.0, STEER_CURVE[0].1)?;
    for pair in STEER_CURVE.windows(2) {
        let ((v0, g0), (v1, g1)) = (pair[0], pair[1]);
        let ramp = vx
            .affine(1.0 / (v1 - v0), -v0 / (v1 - v0))?
            .clamp(0.0, 1.0)?;
        g = (g + ramp.affine(g1 - g0, 0.0)?)?;
    }
    Ok(g)
}

/// The chassis parameters the ODE reads, each (batch, 1).
pub struct OdeParams {
    pub m: Tensor,
    pub iz: Tensor,
    pub lf: Tensor,
    pub lr: Tensor,
    pub cf: Tensor,
    pub cr: Tensor,
    pub delta_max: Tensor,
}

impl OdeParams {
    /// From θ of shape (batch, 7) in the order of `Theta::NAMES`.
    pub fn from_theta(theta: &Tensor) -> Result<Self> {
        let c = |i: usize| theta.narrow(D::Minus1, i, 1);
        Ok(Self {
            m: c(0)?,
            iz: c(1)?,
            lf: c(2)?,
            lr: c(3)?,
            cf: c(4)?,
            cr: c(5)?,
            delta_max: c(6)?,
        })
    }
}

/// One 0.1 s step from states (batch, 6), one Euler substep per entry of `substep_actions`,
/// each (batch, 2): the action a_t itself in every substep (the paper), or what the actuators
/// deliver in each ([`super::actuator`]). Returns (batch, 6).
pub fn bicycle_step(
    state: &Tensor,
    substep_actions: &[Tensor],
    p: &OdeParams,
    tire: &NeuralTire,
    a_max: f64,
) -> Result<Tensor> {
    let (batch, _s) = state.dims2()?;
    let substeps = substep_actions.len();
    if substeps == 0 {
        return Err(candle_core::Error::Msg(
            "ego-dynamics: substeps must be at least 1".into(),
        ));
    }
    let h = STEP_DT / substeps as f64;
    let mut vx = state.narrow(1, 0, 1)?;
    let mut vy = state.narrow(1, 1, 1)?;
    let mut w = state.narrow(1, 4, 1)?;
    let stiffness = Tensor::cat(&[&p.cf, &p.cr], 0)?;
    let (mut ax_sum, mut ay_sum, mut wdot_sum) = (None::<Tensor>, None::<Tensor>, None::<Tensor>);
    for action in substep_actions {
        let acc = action.narrow(1, 0, 1)?;
        let steer = action.narrow(1, 1, 1)?;
        let fxr = acc.mul(&p.m)?.affine(a_max, 0.0)?;
        let delta = steer.mul(&steer_gain(&vx)?)?.mul(&p.delta_max)?;
        let vx_floor = vx.maximum(SLIP_SPEED_FLOOR)?;
        let alpha_f = (&delta - crate::nn::atan(&(&vy + w.mul(&p.lf)?)?.div(&vx_floor)?)?)?;
        let alpha_r = crate::nn::atan(&(&vy - w.mul(&p.lr)?)?.div(&vx_floor)?)?.neg()?;
        let forces = tire.force(
            &Tensor::cat(&[&alpha_f, &alpha_r], 0)?,
            &Tensor::cat(&[&vx, &vx], 0)?,
            &stiffness,
        )?;
        let fyf = forces.narrow(0, 0, batch)?;
        let fyr = forces.narrow(0, batch, batch)?;
        let (sin, cos) = (delta.sin()?, delta.cos()?);
        let fyf_cos = fyf.mul(&cos)?;
        let ax = (&fxr - fyf.mul(&sin)?)?.div(&p.m)?;
        let ay = (&fyf_cos + &fyr)?.div(&p.m)?;
        let wdot = (fyf_cos.mul(&p.lf)? - fyr.mul(&p.lr)?)?.div(&p.iz)?;
        let vx_dot = (&ax + vy.mul(&w)?)?;
        let vy_dot = (&ay - vx.mul(&w)?)?;
        vx = (&vx + vx_dot.affine(h, 0.0)?)?.relu()?;
        vy = (&vy + vy_dot.affine(h, 0.0)?)?;
        w = (&w + wdot.affine(h, 0.0)?)?;
        let add = |sum: Option<Tensor>, x: Tensor| -> Result<Option<Tensor>> {
            Ok(Some(match sum {
                Some(s) => (s + x)?,
                None => x,
            }))
        };
        ax_sum = add(ax_sum, ax)?;
        ay_sum = add(ay_sum, ay)?;
        wdot_sum = add(wdot_sum, wdot)?;
    }
    let mean = |s: Option<Tensor>| -> Result<Tensor> {
        s.ok_or_else(|| candle_core::Error::Msg("no substep".into()))?
            .affine(1.0 / substeps as f64, 0.0)
    };
    Tensor::cat(
        &[vx, vy, mean(ax_sum)?, mean(ay_sum)?, w, mean(wdot_sum)?],
        1,
    )
}
