//! The vehicle fleet (paper Section VI-A, Table `tab:vehicle_chassis_categories`; DESIGN.md §3
//! "Fleet"): 17 training variants in four categories plus the two zero-shot vehicles, the
//! nine-factor per-instance randomisation, and the ground-truth parameter vector
//! θ* = [m, Iz, lf, lr, Cf, Cr, δmax] of each instance.
//!
//! Conventions (SI units throughout): lengths in m, masses in kg, forces in N, angles in rad
//! (the fleet table below is written in degrees and converted), speeds in m/s.
//! Base values: Iz = m·lf·lr, axle cornering stiffness C = k·Fz_axle (static axle load) with the
//! per-category k of DESIGN.md. A randomised instance recomputes θ* from its own mass, CoM and
//! stiffness factors, with the tire's load sensitivity applied to the new axle loads, so θ* is
//! exactly the small-slip stiffness the ground-truth model of `chassis.rs` exhibits.

use rand::RngCore;
use serde::{Deserialize, Serialize};

pub use super::theta::{theta_f32, Theta, THETA_DIM};
use crate::util::uniform;

/// Gravitational acceleration (m/s²).
pub const GRAVITY: f64 = 9.81;
/// Share of the nominal load by which cornering stiffness per newton falls off per unit of
/// relative load increase (C_α ∝ Fz·(1 − ε_C·(Fz/Fz0 − 1))): real tires saturate with load.
pub const STIFFNESS_LOAD_SENSITIVITY: f64 = 0.25;
/// The same for the friction coefficient (μ ∝ 1 − ε_μ·(Fz/Fz0 − 1)).
pub const FRICTION_LOAD_SENSITIVITY: f64 = 0.10;

/// Vehicle category of the paper's fleet table.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Category {
    Sedan,
    Suv,
    Van,
    Truck,
    Bus,
    Micro,
}

/// Whether a vehicle belongs to the training pool or is held out for zero-shot evaluation.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Split {
    Train,
    ZeroShot,
}

/// Magic-Formula lateral tire shape. The stiffness factor B is not free: it is derived so that
/// the small-slip slope equals the cornering stiffness (B = C_α / (C·D), D = μ·Fz).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TireShape {
    /// Shape factor C (dimensionless, 1 < C < 2).
    pub c: f64,
    /// Curvature factor E (dimensionless, E < 1).
    pub e: f64,
    /// Peak friction coefficient μ at nominal load.
    pub mu: f64,
    /// Lateral relaxation length σ (m): slip angle builds up over this distance travelled.
    pub relaxation_length: f64,
    /// Longitudinal slip stiffness per newton of load (N per unit slip per N, typically 12-20).
    pub long_stiffness: f64,
}

/// One knot of the speed-dependent steering curve: at `speed` (m/s) the commanded road-wheel
/// angle is `gain`·a_steer·δmax. Linear between knots, constant beyond the last one.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SteerKnot {
    pub speed: f64,
    pub gain: f64,
}

/// Base specification of one vehicle: everything the ground-truth chassis needs.
/// Loaded from the built-in fleet or from a TOML file (`VehicleSpec::from_toml`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VehicleSpec {
    pub name: String,
    pub category: Category,
    pub split: Split,
    /// Body length and width (m), for collision boxes and the BEV.
    pub length: f64,
    pub width: f64,
    /// Wheelbase L = lf + lr (m).
    pub wheelbase: f64,
    /// Distances from the CoM to the front and rear axles (m).
    pub lf: f64,
    pub lr: f64,
    /// Curb mass (kg).
    pub mass: f64,
    /// Yaw inertia (kg·m²). The built-in fleet uses m·lf·lr.
    pub iz: f64,
    /// CoM height above ground (m): drives longitudinal and lateral load transfer.
    pub cg_height: f64,
    /// Front and rear track widths (m).
    pub track_front: f64,
    pub track_rear: f64,
    /// Cornering stiffness per newton of static axle load, front and rear (1/rad).
    pub k_front: f64,
    pub k_rear: f64,
    pub tire: TireShape,
    /// Maximum road-wheel angle (rad).
    pub delta_max: f64,
    /// Road-wheel angle rate limit of the steering actuator (rad/s).
    pub steer_rate: f64,
    /// Steering actuator first-order lag (s).
    pub steer_lag: f64,
    /// Speed-dependent steering gain curve (knots sorted by speed, first at 0 m/s).
    pub steer_curve: Vec<SteerKnot>,
    /// Maximum drive acceleration at low speed (m/s²) and maximum drive power (W).
    pub drive_accel: f64,
    pub drive_power: f64,
    /// Share of drive force on the front axle (0 = rear-wheel drive, 1 = front-wheel drive).
    pub drive_front_share: f64,
    /// Maximum braking deceleration the brakes can apply (m/s²), friction permitting.
    pub brake_accel: f64,
    /// Brake actuation lag (s).
    pub brake_lag: f64,
    /// Drivetrain lag (s) from throttle command to delivered drive force.
    pub drivetrain_lag: f64,
    /// Aerodynamic drag coefficient and frontal area (m²).
    pub drag_coefficient: f64,
    pub frontal_area: f64,
    /// Rolling-resistance coefficient (dimensionless).
    pub rolling_resistance: f64,
}

/// The nine per-instance randomisation factors of the paper (Section VI-A).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Randomisation {
    /// Multiplicative factors, each drawn from U[0.7, 1.5].
    pub mass: f64,
    pub drag: f64,
    pub friction: f64,
    /// Drivetrain damping: scales the drivetrain lag.
    pub damping: f64,
    pub steer_max: f64,
    pub lat_stiffness: f64,
    pub long_stiffness: f64,
    /// CoM offset along the body x axis (m, positive forward), from U[-0.15, 0.15].
    pub com_dx: f64,
    /// CoM height offset (m), from U[-0.05, 0.05].
    pub com_dz: f64,
}

impl Randomisation {
    pub const FACTOR_RANGE: (f64, f64) = (0.7, 1.5);
    pub const COM_DX_RANGE: (f64, f64) = (-0.15, 0.15);
    pub const COM_DZ_RANGE: (f64, f64) = (-0.05, 0.05);

    /// No randomisation: the base vehicle.
    pub const NONE: Self = Self {
        mass: 1.0,
        drag: 1.0,
        friction: 1.0,
        damping: 1.0,
        steer_max: 1.0,
        lat_stiffness: 1.0,
        long_stiffness: 1.0,
        com_dx: 0.0,
        com_dz: 0.0,
    };

    /// Draws the nine factors from `rng` in a fixed order (reproducible per seed).
    pub fn sample(rng: &mut impl RngCore) -> Self {
        let (lo, hi) = Self::FACTOR_RANGE;
        let mut factor = || uniform(rng, lo, hi);
        let mass = factor();
        let drag = factor();
        let friction = factor();
        let damping = factor();
        let steer_max = factor();
        let lat_stiffness = factor();
        let long_stiffness = factor();
        let com_dx = uniform(rng, Self::COM_DX_RANGE.0, Self::COM_DX_RANGE.1);
        let com_dz = uniform(rng, Self::COM_DZ_RANGE.0, Self::COM_DZ_RANGE.1);
        Self {
            mass,
            drag,
            friction,
            damping,
            steer_max,
            lat_stiffness,
            long_stiffness,
            com_dx,
            com_dz,
        }
    }
}

/// One concrete vehicle: a base spec with a randomisation applied. The chassis simulates this.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct VehicleInstance {
    pub base: VehicleSpec,
    pub randomisation: Randomisation,
    /// Effective values after randomisation (SI units).
    pub mass: f64,
    pub iz: f64,
    pub lf: f64,
    pub lr: f64,
    pub cg_height: f64,
    pub mu: f64,
    /// Cornering stiffness per newton of nominal wheel load, front and rear (1/rad).
    pub k_front: f64,
    pub k_rear: f64,
    /// Longitudinal slip stiffness per newton of load.
    pub long_stiffness: f64,
    pub relaxation_length: f64,
    pub delta_max: f64,
    pub drivetrain_lag: f64,
    pub drag_area: f64,
    /// Nominal (base-vehicle) static load of one front and one rear wheel (N): the reference
    /// of the tires' load sensitivity, so that load sensitivity acts on randomised mass too.
    pub nominal_wheel_load_front: f64,
    pub nominal_wheel_load_rear: f64,
}

/// Load-sensitivity multiplier for a wheel loaded with `fz` against its nominal `fz0`.
pub fn load_sensitivity(fz: f64, fz0: f64, epsilon: f64) -> f64 {
    (1.0 - epsilon * (fz / fz0 - 1.0)).clamp(0.4, 1.3)
}

impl VehicleInstance {
    /// Applies `r` to `base`. Iz keeps the base model Iz = m·k² with k² = lf·lr of the new
    /// CoM position, scaled by the base spec's own Iz/(m·lf·lr) for custom specs.
    pub fn new(base: &VehicleSpec, r: Randomisation) -> Self {
        let mass = base.mass * r.mass;
        let lf = base.lf - r.com_dx;
        let lr = base.lr + r.com_dx;
        let gyration_ratio = base.iz / (base.mass * base.lf * base.lr);
        let iz = gyration_ratio * mass * lf * lr;
        let nominal_front = base.mass * GRAVITY * base.lr / base.wheelbase / 2.0;
        let nominal_rear = base.mass * GRAVITY * base.lf / base.wheelbase / 2.0;
        Self {
            base: base.clone(),
            randomisation: r,
            mass,
            iz,
            lf,
            lr,
            cg_height: base.cg_height + r.com_dz,
            mu: base.tire.mu * r.friction,
            k_front: base.k_front * r.lat_stiffness,
            k_rear: base.k_rear * r.lat_stiffness,
            long_stiffness: base.tire.long_stiffness * r.long_stiffness,
            // Relaxation length is stiffness over carcass stiffness: it grows with the former.
            relaxation_length: base.tire.relaxation_length * r.lat_stiffness,
            delta_max: base.delta_max * r.steer_max,
            drivetrain_lag: base.drivetrain_lag * r.damping,
            drag_area: base.drag_coefficient * r.drag * base.frontal_area,
            nominal_wheel_load_front: nominal_front,
            nominal_wheel_load_rear: nominal_rear,
        }
    }

    /// The base vehicle without randomisation.
    pub fn nominal(base: &VehicleSpec) -> Self {
        Self::new(base, Randomisation::NONE)
    }

    /// A randomised instance drawn from `rng`.
    pub fn randomised(base: &VehicleSpec, rng: &mut impl RngCore) -> Self {
        Self::new(base, Randomisation::sample(rng))
    }

    pub fn wheelbase(&self) -> f64 {
        self.lf + self.lr
    }

    /// Static load on one front and one rear wheel (N).
    pub fn static_wheel_loads(&self) -> (f64, f64) {
        let w = self.mass * GRAVITY / self.wheelbase();
        (w * self.lr / 2.0, w * self.lf / 2.0)
    }

    /// Small-slip cornering stiffness of one wheel at load `fz` (N/rad).
    pub fn wheel_cornering_stiffness(&self, front: bool, fz: f64) -> f64 {
        let (k, fz0) = if front {
            (self.k_front, self.nominal_wheel_load_front)
        } else {
            (self.k_rear, self.nominal_wheel_load_rear)
        };
        k * fz * load_sensitivity(fz, fz0, STIFFNESS_LOAD_SENSITIVITY)
    }

    /// Peak friction force of one wheel at load `fz` (N): D = μ(Fz)·Fz.
    pub fn wheel_peak_force(&self, front: bool, fz: f64) -> f64 {
        let fz0 = if front {
            self.nominal_wheel_load_front
        } else {
            self.nominal_wheel_load_rear
        };
        self.mu * fz * load_sensitivity(fz, fz0, FRICTION_LOAD_SENSITIVITY)
    }

    /// Ground truth θ* of this instance: axle stiffnesses at static load.
    pub fn theta(&self) -> Theta {
        let (fzf, fzr) = self.static_wheel_loads();
        Theta {
            m: self.mass,
            iz: self.iz,
            lf: self.lf,
            lr: self.lr,
            cf: 2.0 * self.wheel_cornering_stiffness(true, fzf),
            cr: 2.0 * self.wheel_cornering_stiffness(false, fzr),
            delta_max: self.delta_max,
        }
    }

    /// Understeer gradient of the linear single-track model with this θ*:
    /// K = m/L·(lr/Cf − lf/Cr) in rad per (m/s²).
    pub fn linear_understeer_gradient(&self) -> f64 {
        let t = self.theta();
        t.m / (t.lf + t.lr) * (t.lr / t.cf - t.lf / t.cr)
    }

    /// Steering curve gain at speed `v` (m/s).
    pub fn steer_gain(&self, v: f64) -> f64 {
        steer_curve_gain(&self.base.steer_curve, v)
    }
}

/// Piecewise-linear interpolation of the steering curve, constant outside its knots.
pub fn steer_curve_gain(curve: &[SteerKnot], v: f64) -> f64 {
    let Some(first) = curve.first() else {
        return 1.0;
    };
    if v <= first.speed {
        return first.gain;
    }
    for pair in curve.windows(2) {
        let (a, b) = (pair[0], pair[1]);
        if v <= b.speed {
            let t = (v - a.speed) / (b.speed - a.speed);
            return a.gain + t * (b.gain - a.gain);
        }
    }
    curve[curve.len() - 1].gain
}

/// Error in a vehicle specification; names the offending field.
#[derive(Debug, Clone, thiserror::Error, PartialEq)]
pub enum SpecError {
    #[error("vehicle spec: {0}")]
    Parse(String),
    #[error("vehicle spec `{vehicle}`: field `{field}` {problem}")]
    Invalid {
        vehicle: String,
        field: &'static str,
        problem: String,
    },
    #[error("unknown vehicle `{0}`; known vehicles: {1}")]
    UnknownVehicle(String, String),
}

impl VehicleSpec {
    /// Parses and validates a TOML spec. Unknown keys are rejected by name.
    pub fn from_toml(text: &str) -> Result<Self, SpecError> {
        let spec: Self =
            toml::from_str(text).map_err(|e| SpecError::Parse(format!("invalid TOML: {e}")))?;
        spec.validate()?;
        Ok(spec)
    }

    /// The keys `dynadreamer fleet --json` adds to each spec: read-outs that follow from it.
    pub const DERIVED_KEYS: [&'static str; 2] = ["theta", "understeer_deg_per_g"];

    /// Parses and validates a JSON spec: one object, as `dynadreamer fleet --json` prints each
    /// vehicle (its derived read-outs, [`VehicleSpec::DERIVED_KEYS`], are dropped). Unknown
    /// keys are rejected by name.
    pub fn from_json(text: &str) -> Result<Self, SpecError> {
        let parse = |e: serde_json::Error| SpecError::Parse(format!("invalid JSON: {e}"));
        let mut value: serde_json::Value = serde_json::from_str(text).map_err(parse)?;
        if let Some(entry) = value.as_object_mut() {
            for key in Self::DERIVED_KEYS {
                entry.remove(key);
            }
        }
        let spec: Self = serde_json::from_value(value).map_err(parse)?;
        spec.validate()?;
        Ok(spec)
    }

    /// A spec file's text: JSON when it starts with `{`, TOML otherwise.
    pub fn from_text(text: &str) -> Result<Self, SpecError> {
        if text.trim_start().starts_with('{') {
            Self::from_json(text)
        } else {
            Self::from_toml(text)
        }
    }

    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("a vehicle spec always serialises")
    }

    /// The same vehicle built `scale` times as large (a synthetic fleet member): every length
    /// (body, wheelbase, lf, lr, CoM height, tracks, tire relaxation length) × s, the mass and
    /// the frontal area × s², so that mass per footprint, I_z/(m·lf·lr), the cornering stiffness
    /// per newton of load (hence C/m), power per kilogram, accelerations, steering and δmax stay
    /// the vehicle's own. The name records the scale (`TT*0.62`).
    pub fn scaled(&self, scale: f64) -> Self {
        let area = scale * scale;
        let mut tire = self.tire;
        tire.relaxation_length *= scale;
        Self {
            name: format!("{}*{scale:.2}", self.name),
            length: self.length * scale,
            width: self.width * scale,
            wheelbase: self.wheelbase * scale,
            lf: self.lf * scale,
            lr: self.lr * scale,
            mass: self.mass * area,
            iz: self.iz * area * area,
            cg_height: self.cg_height * scale,
            track_front: self.track_front * scale,
            track_rear: self.track_rear * scale,
            tire,
            drive_power: self.drive_power * area,
            frontal_area: self.frontal_area * area,
            ..self.clone()
        }
    }

    /// Checks every physical constraint the chassis relies on.
    pub fn validate(&self) -> Result<(), SpecError> {
        let bad = |field: &'static str, problem: String| SpecError::Invalid {
            vehicle: self.name.clone(),
            field,
            problem,
        };
        let positive: [(&'static str, f64); 22] = [
            ("length", self.length),
            ("width", self.width),
            ("wheelbase", self.wheelbase),
            ("lf", self.lf),
            ("lr", self.lr),
            ("mass", self.mass),
            ("iz", self.iz),
            ("cg_height", self.cg_height),
            ("track_front", self.track_front),
            ("track_rear", self.track_rear),
            ("k_front", self.k_front),
            ("k_rear", self.k_rear),
            ("tire.mu", self.tire.mu),
            ("tire.relaxation_length", self.tire.relaxation_length),
            ("tire.long_stiffness", self.tire.long_stiffness),
            ("delta_max", self.delta_max),
            ("steer_rate", self.steer_rate),
            ("drive_accel", self.drive_accel),
            ("drive_power", self.drive_power),
            ("brake_accel", self.brake_accel),
            ("frontal_area", self.frontal_area),
            ("drag_coefficient", self.drag_coefficient),
        ];
        for (field, value) in positive {
            if !(value.is_finite() && value > 0.0) {
                return Err(bad(
                    field,
                    format!("must be a positive finite number, got {value}"),
                ));
            }
        }
        let non_negative: [(&'static str, f64); 4] = [
            ("steer_lag", self.steer_lag),
            ("brake_lag", self.brake_lag),
            ("drivetrain_lag", self.drivetrain_lag),
            ("rolling_resistance", self.rolling_resistance),
        ];
        for (field, value) in non_negative {
            if !(value.is_finite() && value >= 0.0) {
                return Err(bad(
                    field,
                    format!("must be a non-negative finite number, got {value}"),
                ));
            }
        }
        if (self.lf + self.lr - self.wheelbase).abs() > 1e-3 {
            return Err(bad(
                "lf",
                format!(
                    "lf + lr = {:.4} m must equal the wheelbase {:.4} m",
                    self.lf + self.lr,
                    self.wheelbase
                ),
            ));
        }
        if !(self.tire.c > 1.0 && self.tire.c < 2.0) {
            return Err(bad(
                "tire.c",
                format!("must lie in (1, 2), got {}", self.tire.c),
            ));
        }
        if !(self.tire.e.is_finite() && self.tire.e < 1.0) {
            return Err(bad(
                "tire.e",
                format!("must be finite and below 1, got {}", self.tire.e),
            ));
        }
        if self.delta_max >= 1.2 {
            return Err(bad(
                "delta_max",
                format!("{} rad is beyond any road wheel's lock", self.delta_max),
            ));
        }
        if !(0.0..=1.0).contains(&self.drive_front_share) {
            return Err(bad(
                "drive_front_share",
                format!("must lie in [0, 1], got {}", self.drive_front_share),
            ));
        }
        if self.steer_curve.is_empty() {
            return Err(bad("steer_curve", "needs at least one knot".into()));
        }
        if self.steer_curve[0].speed != 0.0 {
            return Err(bad(
                "steer_curve",
                "the first knot must be at speed 0".into(),
            ));
        }
        for pair in self.steer_curve.windows(2) {
            if pair[1].speed <= pair[0].speed || pair[1].speed.is_nan() {
                return Err(bad(
                    "steer_curve",
                    "knot speeds must increase strictly".into(),
                ));
            }
        }
        if self
            .steer_curve
            .iter()
            .any(|k| !(k.gain > 0.0 && k.gain <= 1.0))
        {
            return Err(bad("steer_curve", "every gain must lie in (0, 1]".into()));
        }
        // Static stability factor t/(2h) below 0.5: such a vehicle rolls over at 0.5 g.
        if self.cg_height >= self.track_front.min(self.track_rear) {
            return Err(bad(
                "cg_height",
                "must be below the narrower track width".into(),
            ));
        }
        Ok(())
    }
}

/// Row of the built-in fleet table (DESIGN.md §3): the columns the table fixes plus our
/// estimates of geometry, tires and powertrain.
struct Row {
    name: &'static str,
    category: Category,
    split: Split,
    wheelbase: f64,
    mass: f64,
    lf: f64,
    delta_max_deg: f64,
    length: f64,
    width: f64,
    cg_height: f64,
    track: (f64, f64),
    drive_accel: f64,
    drive_power_kw: f64,
    drive_front_share: f64,
    drag_area: (f64, f64),
}

/// Per-category defaults: stiffness per load (front, rear), tire shape, actuators, curve.
struct CategoryDefaults {
    k: (f64, f64),
    tire: TireShape,
    steer_rate: f64,
    steer_lag: f64,
    brake_accel: f64,
    brake_lag: f64,
    drivetrain_lag: f64,
    rolling_resistance: f64,
    curve: [(f64, f64); 4],
}

fn category_defaults(c: Category, name: &str) -> CategoryDefaults {
    let tire = |c, e, mu, relaxation_length, long_stiffness| TireShape {
        c,
        e,
        mu,
        relaxation_length,
        long_stiffness,
    };
    // The Cybertruck's tires and stiffness ratio are SUV-like (DESIGN.md §3).
    let class = if name == "Cybertruck" {
        Category::Suv
    } else {
        c
    };
    let mut d = match class {
        Category::Sedan => CategoryDefaults {
            k: (12.0, 17.0),
            tire: tire(1.35, -0.3, 1.0, 0.45, 18.0),
            steer_rate: 0.9,
            steer_lag: 0.05,
            brake_accel: 8.5,
            brake_lag: 0.05,
            drivetrain_lag: 0.15,
            rolling_resistance: 0.012,
            curve: [(0.0, 1.0), (8.0, 0.95), (20.0, 0.75), (35.0, 0.6)],
        },
        Category::Suv => CategoryDefaults {
            k: (10.0, 14.0),
            tire: tire(1.3, -0.5, 0.95, 0.55, 16.0),
            steer_rate: 0.8,
            steer_lag: 0.06,
            brake_accel: 8.0,
            brake_lag: 0.06,
            drivetrain_lag: 0.18,
            rolling_resistance: 0.013,
            curve: [(0.0, 1.0), (7.0, 0.95), (18.0, 0.72), (33.0, 0.58)],
        },
        Category::Van | Category::Micro => CategoryDefaults {
            k: (8.5, 11.5),
            tire: tire(1.3, -0.6, 0.9, 0.6, 14.0),
            steer_rate: 0.7,
            steer_lag: 0.07,
            brake_accel: 7.5,
            brake_lag: 0.07,
            drivetrain_lag: 0.2,
            rolling_resistance: 0.013,
            curve: [(0.0, 1.0), (6.0, 0.92), (16.0, 0.7), (30.0, 0.55)],
        },
        Category::Truck | Category::Bus => CategoryDefaults {
            k: (6.5, 9.5),
            tire: tire(1.25, -0.8, 0.8, 0.9, 12.0),
            steer_rate: 0.5,
            steer_lag: 0.1,
            brake_accel: 6.5,
            brake_lag: 0.1,
            drivetrain_lag: 0.3,
            rolling_resistance: 0.008,
            curve: [(0.0, 1.0), (5.0, 0.9), (14.0, 0.68), (28.0, 0.5)],
        },
    };
    if c == Category::Micro {
        // A light city car: quick steering, small relaxation length, slower brakes than a van.
        d.tire.relaxation_length = 0.35;
        d.steer_rate = 1.0;
        d.steer_lag = 0.04;
        d.brake_accel = 7.0;
        d.drivetrain_lag = 0.1;
        d.curve = [(0.0, 1.0), (6.0, 0.95), (14.0, 0.8), (25.0, 0.65)];
    }
    if c == Category::Bus {
        d.steer_rate = 0.45;
        d.steer_lag = 0.12;
        d.brake_accel = 6.0;
    }
    d
}

#[rustfmt::skip]
const ROWS: [Row; 19] = {
    use Category::*;
    use Split::*;
    #[allow(clippy::too_many_arguments)] // one argument per column of the table below
    const fn row(name: &'static str, category: Category, split: Split, wheelbase: f64, mass: f64, lf: f64,
        delta_max_deg: f64, length: f64, width: f64, cg_height: f64, track: (f64, f64), drive_accel: f64,
        drive_power_kw: f64, drive_front_share: f64, drag_area: (f64, f64)) -> Row {
        Row { name, category, split, wheelbase, mass, lf, delta_max_deg, length, width, cg_height, track,
              drive_accel, drive_power_kw, drive_front_share, drag_area }
    }
    [
        //   name          cat    split     L     m       lf    δmax° length width  h     tracks       a_drv  kW    front  (Cd, A)
        row("Coupe",      Sedan, Train,    3.29, 1900.0, 1.55, 30.0, 4.83, 1.87, 0.50, (1.60, 1.60), 5.5, 250.0, 0.0, (0.30, 2.2)),
        row("MKZ",        Sedan, Train,    2.87, 1730.0, 1.15, 29.0, 4.93, 1.86, 0.55, (1.60, 1.60), 4.5, 180.0, 1.0, (0.30, 2.3)),
        row("Mustang",    Sedan, Train,    2.89, 1700.0, 1.36, 26.0, 4.79, 1.92, 0.50, (1.58, 1.60), 6.0, 330.0, 0.0, (0.35, 2.2)),
        row("TT",         Sedan, Train,    2.65, 1300.0, 1.09, 27.0, 4.18, 1.83, 0.50, (1.57, 1.55), 5.5, 170.0, 0.5, (0.30, 2.0)),
        row("Model3",     Sedan, Train,    3.00, 1845.0, 1.17, 30.0, 4.69, 1.85, 0.46, (1.58, 1.58), 6.5, 250.0, 0.5, (0.23, 2.2)),
        row("Patrol",     Suv,   Train,    2.76, 2500.0, 1.33, 29.0, 5.17, 1.99, 0.75, (1.70, 1.70), 3.5, 200.0, 0.5, (0.40, 3.0)),
        row("Patrol_21",  Suv,   Train,    3.08, 2750.0, 1.45, 29.0, 5.30, 2.00, 0.78, (1.71, 1.71), 4.0, 300.0, 0.5, (0.38, 3.1)),
        row("Wrangler",   Suv,   Train,    2.31, 1700.0, 1.06, 27.0, 4.24, 1.87, 0.72, (1.60, 1.60), 3.5, 200.0, 0.5, (0.45, 2.8)),
        row("e-tron",     Suv,   Train,    2.90, 2490.0, 1.45, 29.0, 4.90, 1.94, 0.60, (1.65, 1.65), 5.0, 300.0, 0.5, (0.28, 2.7)),
        row("Ambulance",  Van,   Train,    4.01, 5000.0, 2.33, 31.0, 6.40, 2.30, 1.00, (1.90, 1.90), 2.5, 200.0, 0.0, (0.45, 5.5)),
        row("Sprinter",   Van,   Train,    3.67, 2200.0, 1.65, 33.0, 5.93, 2.02, 0.85, (1.72, 1.72), 3.0, 140.0, 0.0, (0.40, 4.5)),
        row("T2",         Van,   Train,    2.44, 1105.0, 1.39, 23.0, 4.50, 1.72, 0.80, (1.38, 1.45), 2.0,  40.0, 0.0, (0.45, 3.0)),
        row("T2_21",      Van,   Train,    2.50, 1250.0, 1.35, 25.0, 4.70, 1.80, 0.78, (1.45, 1.45), 3.0, 110.0, 0.0, (0.40, 3.2)),
        row("Euro_HGV",   Truck, Train,    4.00, 7500.0, 1.40, 32.0, 7.50, 2.50, 1.20, (2.00, 1.85), 1.8, 280.0, 0.0, (0.60, 7.0)),
        row("Firetruck",  Truck, Train,    5.00, 14000.0, 3.00, 32.0, 9.00, 2.50, 1.30, (2.05, 1.90), 1.5, 330.0, 0.0, (0.65, 8.0)),
        row("Cybertruck", Truck, Train,    3.81, 3000.0, 1.90, 38.0, 5.68, 2.03, 0.65, (1.75, 1.75), 6.0, 450.0, 0.5, (0.34, 3.2)),
        row("CarlaCola",  Truck, Train,    2.67, 6000.0, 1.20, 31.0, 5.50, 2.30, 1.10, (1.90, 1.80), 1.8, 150.0, 0.0, (0.60, 6.0)),
        row("Fusorosa",   Bus,   ZeroShot, 5.63, 10000.0, 3.66, 36.0, 10.20, 2.50, 1.20, (2.10, 2.00), 1.3, 220.0, 0.0, (0.65, 8.0)),
        row("Microlino",  Micro, ZeroShot, 1.52, 706.0, 0.84, 24.0, 2.52, 1.47, 0.55, (1.25, 1.00), 2.5, 12.5, 0.0, (0.35, 1.7)),
    ]
};

fn spec_from_row(r: &Row) -> VehicleSpec {
    let d = category_defaults(r.category, r.name);
    let lr = r.wheelbase - r.lf;
    VehicleSpec {
        name: r.name.to_string(),
        category: r.category,
        split: r.split,
        length: r.length,
        width: r.width,
        wheelbase: r.wheelbase,
        lf: r.lf,
        lr,
        mass: r.mass,
        iz: r.mass * r.lf * lr,
        cg_height: r.cg_height,
        track_front: r.track.0,
        track_rear: r.track.1,
        k_front: d.k.0,
        k_rear: d.k.1,
        tire: d.tire,
        delta_max: r.delta_max_deg.to_radians(),
        steer_rate: d.steer_rate,
        steer_lag: d.steer_lag,
        steer_curve: d
            .curve
            .iter()
            .map(|&(speed, gain)| SteerKnot { speed, gain })
            .collect(),
        drive_accel: r.drive_accel,
        drive_power: r.drive_power_kw * 1000.0,
        drive_front_share: r.drive_front_share,
        brake_accel: d.brake_accel.min(0.9 * d.tire.mu * GRAVITY),
        brake_lag: d.brake_lag,
        drivetrain_lag: d.drivetrain_lag,
        drag_coefficient: r.drag_area.0,
        frontal_area: r.drag_area.1,
        rolling_resistance: d.rolling_resistance,
    }
}

/// All 19 vehicles, training pool first, in the order of the paper's table.
pub fn fleet() -> Vec<VehicleSpec> {
    ROWS.iter().map(spec_from_row).collect()
}

/// The 17 training variants.
pub fn training_pool() -> Vec<VehicleSpec> {
    fleet()
        .into_iter()
        .filter(|v| v.split == Split::Train)
        .collect()
}

/// Range of the geometric scale s of [`scaled_pool_vehicle`], drawn log-uniformly: from a
/// city car's footprint (TT × 0.6 has a 1.6 m wheelbase) to beyond the Firetruck's (× 1.15: a
/// 5.75 m wheelbase, 10.4 m long, bus length).
pub const SCALE_RANGE: (f64, f64) = (0.6, 1.15);
/// Share of [`scaled_pool_vehicle`]'s draws that keep the training vehicle at its own size.
pub const UNSCALED_SHARE: f64 = 0.5;

/// A synthetic vehicle for a wider chassis pool (results/egodyn/README.md, the scaled pool): a
/// training-pool vehicle, kept at its size with probability [`UNSCALED_SHARE`], otherwise
/// scaled geometrically by s from [`SCALE_RANGE`] ([`VehicleSpec::scaled`]). Draws from `rng`
/// before the paper's randomisation does (whose CoM offsets stay in metres, so they weigh
/// more on a small vehicle). The zero-shot pair is never drawn, though scaled vehicles come
/// near its sizes: that is the point.
pub fn scaled_pool_vehicle(rng: &mut impl RngCore) -> VehicleSpec {
    let pool = training_pool();
    let base = &pool[(uniform(rng, 0.0, 1.0) * pool.len() as f64) as usize % pool.len()];
    if uniform(rng, 0.0, 1.0) < UNSCALED_SHARE {
        return base.clone();
    }
    let (lo, hi) = SCALE_RANGE;
    // libm, as everywhere in the simulator: the same draw natively and in wasm.
    base.scaled(libm::exp(uniform(rng, libm::log(lo), libm::log(hi))))
}

/// The two zero-shot vehicles (Fusorosa, Microlino).
pub fn zero_shot_pair() -> Vec<VehicleSpec> {
    fleet()
        .into_iter()
        .filter(|v| v.split == Split::ZeroShot)
        .collect()
}

/// Looks a vehicle up by name (case-insensitive).
pub fn vehicle(name: &str) -> Result<VehicleSpec, SpecError> {
    let all = fleet();
    match all.iter().find(|v| v.name.eq_ignore_ascii_case(name)) {
        Some(v) => Ok(v.clone()),
        None => {
            let names: Vec<&str> = all.iter().map(|v| v.name.as_str()).collect();
            Err(SpecError::UnknownVehicle(
                name.to_string(),
                names.join(", "),
            ))
        }
    }
}
