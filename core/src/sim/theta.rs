//! The chassis parameter vector θ = [m, Iz, lf, lr, Cf, Cr, δmax] that the ego-dynamics module
//! identifies (paper Section IV, Eq. `eq:bicycle-ode`): its order, units, and the combinations
//! that the single-track ODE's linear regime pins down.

use serde::{Deserialize, Serialize};

/// Number of chassis parameters θ = [m, Iz, lf, lr, Cf, Cr, δmax].
pub const THETA_DIM: usize = 7;

/// Ground-truth chassis parameter vector θ* = [m, Iz, lf, lr, Cf, Cr, δmax] (SI units, rad).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Theta {
    pub m: f64,
    pub iz: f64,
    pub lf: f64,
    pub lr: f64,
    pub cf: f64,
    pub cr: f64,
    pub delta_max: f64,
}

impl Theta {
    pub const NAMES: [&'static str; THETA_DIM] = ["m", "iz", "lf", "lr", "cf", "cr", "delta_max"];

    pub fn to_array(&self) -> [f64; THETA_DIM] {
        [
            self.m,
            self.iz,
            self.lf,
            self.lr,
            self.cf,
            self.cr,
            self.delta_max,
        ]
    }

    /// The combinations the single-track ODE's linear regime reads (Eq. `eq:bicycle-ode`):
    /// v̇y ∝ (Cf·αf + Cr·αr)/m and ω̇ ∝ (lf·Cf·αf − lr·Cr·αr)/Iz. Scaling m, Iz, Cf and Cr
    /// together leaves all four unchanged, so with linear tires the motion pins these, not the
    /// four parameters one by one (the paper's "dynamically equivalent combinations").
    pub const COMBINATION_NAMES: [&'static str; 4] = ["cf/m", "cr/m", "lf*cf/iz", "lr*cr/iz"];

    /// [`Self::COMBINATION_NAMES`] of a parameter array in the order of [`Self::NAMES`].
    pub fn combinations<T: Into<f64> + Copy>(a: &[T; 7]) -> [f64; 4] {
        let [m, iz, lf, lr, cf, cr, _] = a.map(Into::into);
        [cf / m, cr / m, lf * cf / iz, lr * cr / iz]
    }

    pub fn from_array(a: [f64; THETA_DIM]) -> Self {
        Self {
            m: a[0],
            iz: a[1],
            lf: a[2],
            lr: a[3],
            cf: a[4],
            cr: a[5],
            delta_max: a[6],
        }
    }
}

/// θ as f32, in the order of [`Theta::NAMES`] (how the replay and the identifier keep it).
pub fn theta_f32(theta: &Theta) -> [f32; THETA_DIM] {
    theta.to_array().map(|x| x as f32)
}
