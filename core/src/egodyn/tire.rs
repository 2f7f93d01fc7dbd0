//! The neural tire (paper Eq. `eq:neural-tire`): lateral axle force
//! F_y = C·α + Δ_nn(α, vx, C), a linear prior plus a zero-initialised two-hidden-layer tanh MLP.
//!
//! Sign: with the slip angles of Eq. `eq:slip-angles` (α_f = δ − atan((vy + lf ω)/vx)), a left
//! steer (δ > 0) gives α_f > 0, and the force must then push the front axle left (+y). The
//! paper writes the prior as −Cα for the opposite slip-angle convention; here it is +Cα.
//! The correction is scaled by C·0.1 rad, so it is measured in the prior's own units.

use candle_core::{Result, Tensor, D};

use crate::nn::{Activation, Mlp, Params};

/// Slip-angle scale (rad) of the MLP input and of its output force unit C·α.
const SLIP_SCALE: f64 = 0.1;
const SPEED_SCALE: f64 = 10.0;

pub struct NeuralTire {
    correction: Mlp,
    /// Reference stiffness (N/rad) the MLP sees C relative to, as ln(C / C_ref).
    stiffness_ref: f64,
}

impl NeuralTire {
    pub fn new(p: &Params, hidden: usize, stiffness_ref: f64) -> Result<Self> {
        Ok(Self {
            correction: Mlp::new(
                &p.pp("correction"),
                &[3, hidden, hidden, 1],
                Activation::Tanh,
                true,
            )?,
            stiffness_ref,
        })
    }

    /// F_y (N) for slip angles α (rad), speeds vx (m/s) and stiffnesses C (N/rad), each (n, 1).
    pub fn force(&self, alpha: &Tensor, vx: &Tensor, stiffness: &Tensor) -> Result<Tensor> {
        let linear = stiffness.mul(alpha)?;
        let input = Tensor::cat(
            &[
                alpha.affine(1.0 / SLIP_SCALE, 0.0)?,
                vx.affine(1.0 / SPEED_SCALE, 0.0)?,
                stiffness.affine(1.0 / self.stiffness_ref, 0.0)?.log()?,
            ],
            D::Minus1,
        )?;
        let delta = self.correction.forward(&input)?;
        linear + stiffness.mul(&delta)?.affine(SLIP_SCALE, 0.0)?
    }
}
