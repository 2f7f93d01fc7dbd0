//! The demo's chassis editor: a few physical knobs applied to a vehicle's spec, validated as
//! natively (`VehicleSpec::validate`), so the page and `dynadreamer chassis --spec` refuse the
//! same values with the same field names.
//!
//! The knobs act on θ* = [m, I_z, l_f, l_r, C_f, C_r, δmax] (Eq. θ of the paper):
//! - `scale`: geometric similarity, `VehicleSpec::scaled` (lengths × s, mass × s²);
//! - `mass` (kg) after scaling: a heavier body on the same tires and engine. I_z follows with
//!   the same radius of gyration; C_f and C_r (N/rad) and the drive power stay, so a heavier
//!   car answers the wheel and the throttle more slowly, which is what the identifier reads
//!   (with the cornering stiffness per newton of load kept instead, C/m would not move, and a
//!   heavier car would drive almost exactly like the light one);
//! - `lf_share` = l_f / L, the CoM's position along the wheelbase. I_z keeps the vehicle's
//!   I_z / (m·l_f·l_r);
//! - `cornering`: a factor on the tires' cornering stiffness per newton of load (hence on C_f
//!   and C_r);
//! - `delta_max` (rad): the largest road-wheel angle.

use serde::{Deserialize, Serialize};

use crate::sim::fleet::{SpecError, VehicleSpec};

/// What an edited spec's name ends with (once, however often it is edited).
pub const EDITED: &str = " (edited)";

/// The editor's values.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ChassisEdit {
    pub scale: f64,
    /// kg, after scaling.
    pub mass: f64,
    /// l_f / (l_f + l_r), in (0, 1).
    pub lf_share: f64,
    /// Factor on the front and rear cornering stiffness.
    pub cornering: f64,
    /// rad.
    pub delta_max: f64,
}

impl ChassisEdit {
    /// The edit that leaves `spec` as it is.
    pub fn of(spec: &VehicleSpec) -> Self {
        Self {
            scale: 1.0,
            mass: spec.mass,
            lf_share: spec.lf / spec.wheelbase,
            cornering: 1.0,
            delta_max: spec.delta_max,
        }
    }

    /// `base` with these values, validated; an out-of-range value is an error naming its field.
    pub fn apply(&self, base: &VehicleSpec) -> Result<VehicleSpec, SpecError> {
        let bad = |field: &'static str, problem: String| SpecError::Invalid {
            vehicle: base.name.clone(),
            field,
            problem,
        };
        let in_range = |field: &'static str, value: f64, lo: f64, hi: f64| {
            if value.is_finite() && value > lo && value < hi {
                Ok(())
            } else {
                Err(bad(field, format!("must lie in ({lo}, {hi}), got {value}")))
            }
        };
        // Beyond these a car is no longer a car the identifier's priors cover.
        in_range("scale", self.scale, 0.25, 4.0)?;
        in_range("lf_share", self.lf_share, 0.05, 0.95)?;
        in_range("cornering", self.cornering, 0.05, 20.0)?;
        in_range("mass", self.mass, 0.0, f64::INFINITY)?;
        let mut spec = if self.scale == 1.0 {
            base.clone()
        } else {
            base.scaled(self.scale)
        };
        spec.name = if base.name.ends_with(EDITED) {
            base.name.clone()
        } else {
            format!("{}{EDITED}", base.name)
        };
        let gyration = spec.iz / (spec.mass * spec.lf * spec.lr);
        // The tires' stiffness is per newton of load: the same tires under more load.
        let same_tires = spec.mass / self.mass;
        spec.k_front *= same_tires;
        spec.k_rear *= same_tires;
        spec.mass = self.mass;
        spec.lf = self.lf_share * spec.wheelbase;
        spec.lr = spec.wheelbase - spec.lf;
        spec.iz = gyration * spec.mass * spec.lf * spec.lr;
        spec.k_front *= self.cornering;
        spec.k_rear *= self.cornering;
        spec.delta_max = self.delta_max;
        spec.validate()?;
        Ok(spec)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::fleet::{self, VehicleInstance};
    use crate::sim::theta::Theta;

    fn theta(spec: &VehicleSpec) -> Theta {
        VehicleInstance::nominal(spec).theta()
    }

    #[test]
    fn the_identity_edit_keeps_theta_and_each_knob_moves_its_parameters() {
        let base = fleet::vehicle("Microlino").unwrap();
        let same = ChassisEdit::of(&base).apply(&base).unwrap();
        let (t0, t1) = (theta(&base), theta(&same));
        for (a, b) in t0.to_array().iter().zip(t1.to_array()) {
            assert!((a - b).abs() <= 1e-9 * a.abs(), "{a} {b}");
        }
        let heavier = ChassisEdit {
            mass: 1.5 * base.mass,
            ..ChassisEdit::of(&base)
        }
        .apply(&base)
        .map(|s| theta(&s))
        .unwrap();
        assert!((heavier.m / t0.m - 1.5).abs() < 1e-9);
        assert!(
            (heavier.iz / t0.iz - 1.5).abs() < 1e-9,
            "same radius of gyration"
        );
        // The same tires: C_f (and C_r) stay, so C/m falls with the mass.
        assert!(
            (heavier.cf / t0.cf - 1.0).abs() < 1e-9,
            "{} {}",
            heavier.cf,
            t0.cf
        );
        assert_eq!(heavier.lf, t0.lf);
        let grippier = ChassisEdit {
            cornering: 2.0,
            ..ChassisEdit::of(&base)
        }
        .apply(&base)
        .map(|s| theta(&s))
        .unwrap();
        assert!((grippier.cr / t0.cr - 2.0).abs() < 1e-6);
        let rearward = ChassisEdit {
            lf_share: 0.6,
            ..ChassisEdit::of(&base)
        }
        .apply(&base)
        .unwrap();
        assert!((rearward.lf / rearward.wheelbase - 0.6).abs() < 1e-12);
        assert!((rearward.lf + rearward.lr - base.wheelbase).abs() < 1e-12);
        let bigger = ChassisEdit {
            scale: 2.0,
            mass: 4.0 * base.mass,
            ..ChassisEdit::of(&base)
        }
        .apply(&base)
        .unwrap();
        assert!((bigger.wheelbase / base.wheelbase - 2.0).abs() < 1e-12);
        assert_eq!(bigger.name, "Microlino (edited)");
        let again = ChassisEdit::of(&bigger).apply(&bigger).unwrap();
        assert_eq!(again.name, "Microlino (edited)", "edited once, named once");
    }

    #[test]
    fn bad_values_name_their_field() {
        let base = fleet::vehicle("Fusorosa").unwrap();
        let edit = ChassisEdit::of(&base);
        let cases = [
            (
                ChassisEdit {
                    mass: -5.0,
                    ..edit.clone()
                },
                "`mass`",
            ),
            (
                ChassisEdit {
                    mass: f64::NAN,
                    ..edit.clone()
                },
                "`mass`",
            ),
            (
                ChassisEdit {
                    scale: 0.0,
                    ..edit.clone()
                },
                "`scale`",
            ),
            (
                ChassisEdit {
                    lf_share: 1.2,
                    ..edit.clone()
                },
                "`lf_share`",
            ),
            (
                ChassisEdit {
                    cornering: f64::INFINITY,
                    ..edit.clone()
                },
                "`cornering`",
            ),
            (
                ChassisEdit {
                    delta_max: 0.0,
                    ..edit.clone()
                },
                "`delta_max`",
            ),
        ];
        for (bad, field) in cases {
            let err = bad.apply(&base).unwrap_err().to_string();
            assert!(err.contains(field), "{field}: {err}");
        }
    }
}
