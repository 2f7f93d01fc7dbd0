//! Ground-truth vehicle dynamics (DESIGN.md §3 "Ground-truth chassis dynamics"): the simulator's
//! stand-in for CARLA's PhysX vehicles, deliberately richer than the learner's single-track ODE
//! (paper Eq. `eq:bicycle-ode`) so that chassis identification is a real problem.
//!
//! Model, per 10 ms substep (ten per 0.1 s env step):
//! - planar double-track body (vx, vy, ω in the body frame; x, y, yaw in the world frame),
//!   left-positive y and counter-clockwise-positive yaw, so a positive (left) steer turns left;
//! - four wheels with Magic-Formula lateral force Fy0 = D·sin(C·atan(Bα − E(Bα − atan Bα))),
//!   D = μ(Fz)·Fz, B = C_α(Fz)/(C·D) so the small-slip slope is the cornering stiffness, both
//!   load sensitive;
//! - quasi-static longitudinal and lateral load transfer from the CoM height (filtered
//!   accelerations stand in for suspension dynamics), roll moment shared between axles;
//! - combined slip: longitudinal slip κ from inverting a longitudinal Magic Formula with the
//!   tire's longitudinal slip stiffness, Pacejka weighting functions G_yκ, G_xα, and a final
//!   friction-ellipse cap (anti-lock/traction control hold κ at its peak);
//! - first-order tire relaxation of the slip angle over the relaxation length;
//! - steering actuator with first-order lag and rate limit, a per-vehicle speed-dependent
//!   steering curve, Ackermann geometry on the front wheels;
//! - drive force limited by force and power, with drivetrain lag; brakes with their own lag,
//!   shared by dynamic wheel load; aerodynamic drag and rolling resistance;
//! - below 1-3 m/s a blend to the kinematic single-track model keeps standstill finite; no
//!   reverse gear, so vx ≥ 0.
//!
//! Reported ego state x_t = [vx, vy, ax, ay, ω, ω̇]: velocities at the end of the step; ax, ay as
//! an IMU reads them (body-frame acceleration of the CoM, averaged over the step) and ω̇ the mean
//! yaw acceleration over the step. Every transcendental function comes from `libm`, so a
//! trajectory is bit-identical natively and in wasm.

use serde::{Deserialize, Serialize};

use super::fleet::{VehicleInstance, GRAVITY};

/// Env step (s).
pub const STEP_DT: f64 = 0.1;
/// Integration substeps per env step.
pub const SUBSTEPS: usize = 10;
/// Substep (s).
pub const SUBSTEP_DT: f64 = STEP_DT / SUBSTEPS as f64;
/// Below this speed (m/s) the body follows the kinematic single-track model exactly...
pub const KINEMATIC_BELOW: f64 = 1.0;
/// ...and above this one the dynamic model alone.
pub const DYNAMIC_ABOVE: f64 = 3.0;
/// Air density (kg/m³).
pub const AIR_DENSITY: f64 = 1.225;
/// Share of the roll moment carried by the front axle.
pub const ROLL_STIFFNESS_FRONT: f64 = 0.55;
/// Time constant (s) of the acceleration filter that drives load transfer.
pub const LOAD_TRANSFER_LAG: f64 = 0.08;
/// Longitudinal Magic-Formula shape factor.
pub const LONG_SHAPE: f64 = 1.65;
/// Combined-slip weighting: lateral force falls as 1/√(1 + (R_YK·κ)²) ...
pub const R_YK: f64 = 10.0;
/// ... and longitudinal force as 1/√(1 + (R_XA·α)²).
pub const R_XA: f64 = 8.0;
/// Speed (m/s) over which brakes and rolling resistance fade in, so they never push backwards.
const STATIC_FRICTION_SPEED: f64 = 0.3;
/// Floor of the speed used in slip-angle and relaxation formulas (m/s).
const SLIP_SPEED_FLOOR: f64 = 1.0;

/// Width of the ego state x = [vx, vy, ax, ay, ω, ω̇] ([`EgoState::to_array`]).
pub const STATE_DIM: usize = 6;
/// Width of the action a = [a_acc, a_steer] in [−1, 1].
pub const ACTION_DIM: usize = 2;

/// A validated action a = [a_acc, a_steer] ∈ [-1, 1]². a_acc > 0 is throttle as a share of the
/// drive limit, a_acc < 0 braking as a share of the brake limit; a_steer scales the
/// speed-dependent steering curve times δmax (positive steers left).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "[f64; 2]", into = "[f64; 2]")]
pub struct Action {
    acc: f64,
    steer: f64,
}

/// A rejected action: names the component and the value.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error(
    "action component `{component}` = {value} is invalid: it must be finite and within [-1, 1]"
)]
pub struct ActionError {
    pub component: &'static str,
    pub value: f64,
}

impl Action {
    pub const ZERO: Self = Self {
        acc: 0.0,
        steer: 0.0,
    };

    pub fn new(acc: f64, steer: f64) -> Result<Self, ActionError> {
        for (component, value) in [("a_acc", acc), ("a_steer", steer)] {
            if !value.is_finite() || !(-1.0..=1.0).contains(&value) {
                return Err(ActionError { component, value });
            }
        }
        Ok(Self { acc, steer })
    }

    /// Builds an action from values already known to lie in range (clamps, for controllers).
    pub fn clamped(acc: f64, steer: f64) -> Self {
        let fix = |v: f64| {
            if v.is_finite() {
                v.clamp(-1.0, 1.0)
            } else {
                0.0
            }
        };
        Self {
            acc: fix(acc),
            steer: fix(steer),
        }
    }

    pub fn acc(&self) -> f64 {
        self.acc
    }

    pub fn steer(&self) -> f64 {
        self.steer
    }
}

impl TryFrom<[f64; 2]> for Action {
    type Error = ActionError;
    fn try_from(a: [f64; 2]) -> Result<Self, ActionError> {
        Self::new(a[0], a[1])
    }
}

impl From<Action> for [f64; 2] {
    fn from(a: Action) -> Self {
        [a.acc, a.steer]
    }
}

/// Ego state x_t = [vx, vy, ax, ay, ω, ω̇] in the body frame (m/s, m/s², rad/s, rad/s²).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct EgoState {
    pub vx: f64,
    pub vy: f64,
    pub ax: f64,
    pub ay: f64,
    pub yaw_rate: f64,
    pub yaw_accel: f64,
}

impl EgoState {
    pub fn to_array(&self) -> [f64; STATE_DIM] {
        [
            self.vx,
            self.vy,
            self.ax,
            self.ay,
            self.yaw_rate,
            self.yaw_accel,
        ]
    }

    pub fn speed(&self) -> f64 {
        libm::hypot(self.vx, self.vy)
    }
}

/// Wheel order in every per-wheel array.
pub const WHEELS: [&str; 4] = ["front-left", "front-right", "rear-left", "rear-right"];

/// Complete dynamic state of one vehicle: plain data, everything a snapshot needs.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ChassisState {
    /// CoM position in the world frame (m) and heading (rad, counter-clockwise from +x).
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
    /// Body-frame velocities (m/s) and yaw rate (rad/s).
    pub vx: f64,
    pub vy: f64,
    pub yaw_rate: f64,
    /// Actual road-wheel angle of the equivalent single-track front wheel (rad).
    pub steer_angle: f64,
    /// Delivered drive force (N) and total brake force (N, ≥ 0) after their lags.
    pub drive_force: f64,
    pub brake_force: f64,
    /// Relaxed slip angle of each wheel (rad), order of [`WHEELS`].
    pub slip_angle: [f64; 4],
    /// Filtered body accelerations (m/s²) that set the load transfer.
    pub load_ax: f64,
    pub load_ay: f64,
    /// Last reported ego state.
    pub ego: EgoState,
}

/// Per-wheel quantities of the last substep, for inspection and tests.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct WheelForces {
    pub fz: [f64; 4],
    pub fx: [f64; 4],
    pub fy: [f64; 4],
    pub long_slip: [f64; 4],
}

/// Constants derived once from a vehicle instance.
#[derive(Clone, Debug, PartialEq)]
struct Derived {
    wheelbase: f64,
    /// Wheel positions relative to the CoM (m): x forward, y left.
    wheel_x: [f64; 4],
    wheel_y: [f64; 4],
    drive_force_max: f64,
    brake_force_max: f64,
    drive_share: [f64; 4],
    drag_factor: f64,
}

/// The ground-truth chassis: a vehicle instance, its state, and derived constants.
#[derive(Clone, Debug, PartialEq)]
pub struct Chassis {
    vehicle: VehicleInstance,
    derived: Derived,
    pub state: ChassisState,
    /// Wheel forces of the last substep.
    pub wheels: WheelForces,
}

impl Chassis {
    /// Places the vehicle at (x, y) with heading `yaw`, driving straight at `speed` (m/s) with
    /// the drive force that holds that speed on level ground.
    pub fn new(vehicle: VehicleInstance, x: f64, y: f64, yaw: f64, speed: f64) -> Self {
        let speed = speed.max(0.0);
        let base = &vehicle.base;
        let (tf, tr) = (base.track_front / 2.0, base.track_rear / 2.0);
        let f = base.drive_front_share / 2.0;
        let r = (1.0 - base.drive_front_share) / 2.0;
        let derived = Derived {
            wheelbase: vehicle.wheelbase(),
            wheel_x: [vehicle.lf, vehicle.lf, -vehicle.lr, -vehicle.lr],
            wheel_y: [tf, -tf, tr, -tr],
            // Actuators are hardware: their force limits stay with the base vehicle, so a
            // heavier instance accelerates and brakes less (that is what makes m observable).
            drive_force_max: base.mass * base.drive_accel,
            brake_force_max: base.mass * base.brake_accel,
            drive_share: [f, f, r, r],
            drag_factor: 0.5 * AIR_DENSITY * vehicle.drag_area,
        };
        let mut chassis = Self {
            vehicle,
            derived,
            state: ChassisState {
                x,
                y,
                yaw,
                vx: speed,
                ..Default::default()
            },
            wheels: WheelForces::default(),
        };
        chassis.state.drive_force = chassis.resistance(speed);
        chassis.state.ego = EgoState {
            vx: speed,
            ..Default::default()
        };
        let (fzf, fzr) = chassis.vehicle.static_wheel_loads();
        chassis.wheels.fz = [fzf, fzf, fzr, fzr];
        chassis
    }

    pub fn vehicle(&self) -> &VehicleInstance {
        &self.vehicle
    }

    pub fn ego(&self) -> EgoState {
        self.state.ego
    }

    /// Drag plus rolling resistance at `speed` on level ground (N).
    pub fn resistance(&self, speed: f64) -> f64 {
        self.derived.drag_factor * speed * speed
            + self.vehicle.base.rolling_resistance * self.vehicle.mass * GRAVITY
    }

    /// Maximum drive force available at `speed` (N): force limit, then power limit.
    pub fn drive_force_limit(&self, speed: f64) -> f64 {
        self.derived
            .drive_force_max
            .min(self.vehicle.base.drive_power / speed.max(1.0))
    }

    /// Maximum brake force (N).
    pub fn brake_force_limit(&self) -> f64 {
        self.derived.brake_force_max
    }

    /// Commanded road-wheel angle for `steer` ∈ [-1, 1] at speed `v` (rad).
    pub fn commanded_steer_angle(&self, steer: f64, v: f64) -> f64 {
        steer * self.vehicle.steer_gain(v) * self.vehicle.delta_max
    }

    /// Advances one env step (0.1 s) and returns the new ego state.
    pub fn step(&mut self, action: Action) -> EgoState {
        self.step_with(action, |_| {})
    }

    /// As [`Chassis::step`], calling `on_substep` with the state after every 10 ms substep.
    pub fn step_with(
        &mut self,
        action: Action,
        mut on_substep: impl FnMut(&ChassisState),
    ) -> EgoState {
        let start_yaw_rate = self.state.yaw_rate;
        let (mut ax_sum, mut ay_sum) = (0.0, 0.0);
        for _ in 0..SUBSTEPS {
            let (ax, ay) = self.substep(action);
            ax_sum += ax;
            ay_sum += ay;
            on_substep(&self.state);
        }
        let s = &mut self.state;
        s.ego = EgoState {
            vx: s.vx,
            vy: s.vy,
            ax: ax_sum / SUBSTEPS as f64,
            ay: ay_sum / SUBSTEPS as f64,
            yaw_rate: s.yaw_rate,
            yaw_accel: (s.yaw_rate - start_yaw_rate) / STEP_DT,
        };
        s.ego
    }

    /// One 10 ms substep. Returns the IMU accelerations (ax, ay) of the substep.
    fn substep(&mut self, action: Action) -> (f64, f64) {
        let dt = SUBSTEP_DT;
        let v = &self.vehicle;
        let d = &self.derived;
        let s = &mut self.state;

        // Steering actuator: lag toward the command, then the rate limit.
        let target = action.steer() * v.steer_gain(s.vx) * v.delta_max;
        let max_step = v.base.steer_rate * dt;
        let lagged = (target - s.steer_angle) * dt / (v.base.steer_lag + dt);
        s.steer_angle += lagged.clamp(-max_step, max_step);

        // Powertrain and brakes.
        let (drive_cmd, brake_cmd) = if action.acc() >= 0.0 {
            let limit = d.drive_force_max.min(v.base.drive_power / s.vx.max(1.0));
            (action.acc() * limit, 0.0)
        } else {
            (0.0, -action.acc() * d.brake_force_max)
        };
        s.drive_force += (drive_cmd - s.drive_force) * dt / (v.drivetrain_lag + dt);
        s.brake_force += (brake_cmd - s.brake_force) * dt / (v.base.brake_lag + dt);

        // Quasi-static load transfer from the filtered accelerations.
        let m = v.mass;
        let h = v.cg_height;
        let axle_front = m * (GRAVITY * v.lr - s.load_ax * h) / d.wheelbase;
        let axle_rear = m * (GRAVITY * v.lf + s.load_ax * h) / d.wheelbase;
        let roll = m * s.load_ay * h;
        let lat_front = ROLL_STIFFNESS_FRONT * roll / v.base.track_front;
        let lat_rear = (1.0 - ROLL_STIFFNESS_FRONT) * roll / v.base.track_rear;
        // A left (positive) lateral acceleration loads the right wheels.
        let min_load = 0.01 * m * GRAVITY / 4.0;
        let fz = [
            (axle_front / 2.0 - lat_front).max(min_load),
            (axle_front / 2.0 + lat_front).max(min_load),
            (axle_rear / 2.0 - lat_rear).max(min_load),
            (axle_rear / 2.0 + lat_rear).max(min_load),
        ];
        let fz_total: f64 = fz.iter().sum();

        // Ackermann: inner wheel steers more. tan δ_side = L·tanδ / (L ∓ (t/2)·tanδ).
        let tan_delta = libm::tan(s.steer_angle);
        let half_track = v.base.track_front / 2.0;
        let delta_fl = libm::atan(d.wheelbase * tan_delta / (d.wheelbase - half_track * tan_delta));
        let delta_fr = libm::atan(d.wheelbase * tan_delta / (d.wheelbase + half_track * tan_delta));
        let wheel_delta = [delta_fl, delta_fr, 0.0, 0.0];

        let (mut fx_body, mut fy_body, mut mz) = (0.0, 0.0, 0.0);
        for i in 0..4 {
            let front = i < 2;
            let (sin_d, cos_d) = (libm::sin(wheel_delta[i]), libm::cos(wheel_delta[i]));
            // Wheel-centre velocity in the body frame, then in the wheel frame.
            let u = s.vx - d.wheel_y[i] * s.yaw_rate;
            let w = s.vy + d.wheel_x[i] * s.yaw_rate;
            let v_long = u * cos_d + w * sin_d;
            let v_lat = -u * sin_d + w * cos_d;
            let slip_target = -libm::atan2(v_lat, v_long.abs().max(SLIP_SPEED_FLOOR));
            let relax = dt * v_long.abs().max(SLIP_SPEED_FLOOR) / v.relaxation_length;
            s.slip_angle[i] += (slip_target - s.slip_angle[i]) * relax / (1.0 + relax);
            let alpha = s.slip_angle[i];

            // Lateral Magic Formula with load-sensitive stiffness and friction.
            let peak = v.wheel_peak_force(front, fz[i]);
            let c_alpha = v.wheel_cornering_stiffness(front, fz[i]);
            let shape = v.base.tire.c;
            let b = c_alpha / (shape * peak);
            let ba = b * alpha;
            let fy_pure =
                peak * libm::sin(shape * libm::atan(ba - v.base.tire.e * (ba - libm::atan(ba))));

            // Longitudinal request: drive share, brakes by dynamic load, rolling resistance.
            let motion = (v_long / STATIC_FRICTION_SPEED).clamp(-1.0, 1.0);
            let brake = s.brake_force * fz[i] / fz_total;
            let rolling = v.base.rolling_resistance * fz[i];
            let fx_request = s.drive_force * d.drive_share[i] - (brake + rolling) * motion;

            // Combined slip: invert Fx0 = D·sin(Cx·atan(Bx·κ)) for the slip κ that delivers the
            // request after the α weighting, capped at the peak (ABS / traction control).
            let g_x_alpha = 1.0 / libm::sqrt(1.0 + (R_XA * alpha) * (R_XA * alpha));
            let bx = v.long_stiffness * fz[i] / (LONG_SHAPE * peak);
            let fx_pure_needed = fx_request / g_x_alpha;
            let (fx_pure, kappa) = if fx_pure_needed.abs() >= 0.999 * peak {
                let kappa_peak = libm::tan(core::f64::consts::FRAC_PI_2 / LONG_SHAPE) / bx;
                (
                    peak.copysign(fx_pure_needed),
                    kappa_peak.copysign(fx_pure_needed),
                )
            } else {
                let kappa = libm::tan(libm::asin(fx_pure_needed / peak) / LONG_SHAPE) / bx;
                (fx_pure_needed, kappa)
            };
            let fx_tire = fx_pure * g_x_alpha;
            let mut fy_tire = fy_pure / libm::sqrt(1.0 + (R_YK * kappa) * (R_YK * kappa));
            let cap_sq = peak * peak - fx_tire * fx_tire;
            if fy_tire * fy_tire > cap_sq {
                fy_tire = libm::sqrt(cap_sq.max(0.0)).copysign(fy_tire);
            }

            let fxb = fx_tire * cos_d - fy_tire * sin_d;
            let fyb = fx_tire * sin_d + fy_tire * cos_d;
            fx_body += fxb;
            fy_body += fyb;
            mz += d.wheel_x[i] * fyb - d.wheel_y[i] * fxb;
            self.wheels.fz[i] = fz[i];
            self.wheels.fx[i] = fx_tire;
            self.wheels.fy[i] = fy_tire;
            self.wheels.long_slip[i] = kappa;
        }
        fx_body -= d.drag_factor * s.vx * s.vx.abs();

        // Semi-implicit Euler on the body, then the low-speed kinematic blend.
        let (vx0, vy0, r0) = (s.vx, s.vy, s.yaw_rate);
        let mut vx = vx0 + dt * (fx_body / m + vy0 * r0);
        let mut vy = vy0 + dt * (fy_body / m - vx0 * r0);
        let mut r = r0 + dt * mz / v.iz;
        vx = vx.max(0.0);
        let blend = ((vx - KINEMATIC_BELOW) / (DYNAMIC_ABOVE - KINEMATIC_BELOW)).clamp(0.0, 1.0);
        let blend = blend * blend * (3.0 - 2.0 * blend);
        if blend < 1.0 {
            let r_kin = vx * tan_delta / d.wheelbase;
            let vy_kin = v.lr * r_kin;
            vy = blend * vy + (1.0 - blend) * vy_kin;
            r = blend * r + (1.0 - blend) * r_kin;
        }
        // IMU accelerations consistent with the integration: a = dv/dt ∓ (cross term).
        let ax = (vx - vx0) / dt - vy0 * r0;
        let ay = (vy - vy0) / dt + vx0 * r0;
        s.vx = vx;
        s.vy = vy;
        s.yaw_rate = r;
        s.yaw = wrap_angle(s.yaw + r * dt);
        let (sin_y, cos_y) = (libm::sin(s.yaw), libm::cos(s.yaw));
        s.x += (vx * cos_y - vy * sin_y) * dt;
        s.y += (vx * sin_y + vy * cos_y) * dt;
        let filter = dt / (LOAD_TRANSFER_LAG + dt);
        s.load_ax += (ax - s.load_ax) * filter;
        s.load_ay += (ay - s.load_ay) * filter;
        (ax, ay)
    }
}

/// Wraps an angle to (-π, π].
pub fn wrap_angle(a: f64) -> f64 {
    use core::f64::consts::{PI, TAU};
    let mut a = a % TAU;
    if a > PI {
        a -= TAU;
    } else if a <= -PI {
        a += TAU;
    }
    a
}
