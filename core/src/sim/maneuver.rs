//! Standard open-ground vehicle-dynamics maneuvers on the ground-truth chassis: steady-state
//! circle (ISO 4138), step steer (ISO 7401), sine sweep, straight-line braking and full-throttle
//! acceleration, plus the random driver used by robustness and determinism checks.
//!
//! Speeds are held by a PI controller on a_acc with a drag/rolling-resistance feed-forward, as a
//! test driver would. Time-based figures are read at 10 ms substep resolution.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::chassis::{Action, Chassis, ChassisState, STEP_DT, SUBSTEP_DT};
use super::fleet::{VehicleInstance, GRAVITY};
use crate::util::{uniform, TrajectoryHash};

/// The maneuvers the CLI offers.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Maneuver {
    SteadyCircle,
    StepSteer,
    SineSweep,
    Brake,
    Accel,
}

impl Maneuver {
    pub const ALL: [Maneuver; 5] = [
        Maneuver::SteadyCircle,
        Maneuver::StepSteer,
        Maneuver::SineSweep,
        Maneuver::Brake,
        Maneuver::Accel,
    ];

    pub fn name(&self) -> &'static str {
        match self {
            Maneuver::SteadyCircle => "steady-circle",
            Maneuver::StepSteer => "step-steer",
            Maneuver::SineSweep => "sine-sweep",
            Maneuver::Brake => "brake",
            Maneuver::Accel => "accel",
        }
    }

    pub fn parse(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|m| m.name() == name)
    }

    /// Speed (m/s) used when none is given: the initial speed for braking, the target speed
    /// for acceleration, the test speed otherwise.
    pub fn default_speed(&self) -> f64 {
        match self {
            Maneuver::Brake | Maneuver::Accel => 20.0,
            _ => 15.0,
        }
    }
}

/// Lateral acceleration (m/s²) the steering maneuvers aim for by default: inside the linear
/// range of every vehicle of the fleet.
pub const DEFAULT_LATERAL_ACCEL: f64 = 2.0;

/// PI speed controller on a_acc with resistance feed-forward.
struct SpeedHold {
    target: f64,
    integral: f64,
}

impl SpeedHold {
    /// Closed-loop bandwidth about 1 rad/s.
    const KP: f64 = 1.0;
    const KI: f64 = 0.3;

    fn new(target: f64) -> Self {
        Self {
            target,
            integral: 0.0,
        }
    }

    fn acc(&mut self, chassis: &Chassis) -> f64 {
        let v = chassis.state.vx;
        let error = self.target - v;
        self.integral = (self.integral + error * STEP_DT).clamp(-5.0, 5.0);
        let force = chassis.resistance(v)
            + chassis.vehicle().mass * (Self::KP * error + Self::KI * self.integral);
        let acc = if force >= 0.0 {
            force / chassis.drive_force_limit(v)
        } else {
            force / chassis.brake_force_limit()
        };
        acc.clamp(-1.0, 1.0)
    }
}

/// a_steer that gives lateral acceleration `ay` at `speed` on the kinematic model (δ = L·ay/v²),
/// clamped to full lock.
pub fn steer_for_lateral_accel(vehicle: &VehicleInstance, speed: f64, ay: f64) -> f64 {
    let delta = vehicle.wheelbase() * ay / (speed * speed);
    (delta / (vehicle.steer_gain(speed) * vehicle.delta_max)).clamp(-1.0, 1.0)
}

/// Steady-state circle result.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct SteadyCircle {
    pub speed: f64,
    pub a_steer: f64,
    /// Actual road-wheel angle at steady state (rad).
    pub steer_angle: f64,
    pub yaw_rate: f64,
    /// v·δ/L: the kinematic (Ackermann) yaw rate for the same road-wheel angle (rad/s).
    pub kinematic_yaw_rate: f64,
    pub lateral_accel: f64,
    pub radius: f64,
    /// K = (δ − L·ω/v)/a_y measured, rad per m/s².
    pub understeer_gradient: f64,
    /// The same in degrees per g.
    pub understeer_deg_per_g: f64,
    /// m/L·(lr/Cf − lf/Cr) from the instance's θ*, rad per m/s².
    pub linear_understeer_gradient: f64,
}

/// Drives a circle at constant `speed` and `a_steer` for 40 s and averages the last 5 s.
pub fn steady_circle(vehicle: &VehicleInstance, speed: f64, a_steer: f64) -> SteadyCircle {
    let mut chassis = Chassis::new(vehicle.clone(), 0.0, 0.0, 0.0, speed);
    let mut hold = SpeedHold::new(speed);
    let (steps, averaged) = (400, 50);
    let (mut v, mut delta, mut r, mut ay) = (0.0, 0.0, 0.0, 0.0);
    for k in 0..steps {
        let acc = hold.acc(&chassis);
        let ego = chassis.step(Action::clamped(acc, a_steer));
        if k >= steps - averaged {
            v += ego.vx;
            delta += chassis.state.steer_angle;
            r += ego.yaw_rate;
            ay += ego.ay;
        }
    }
    let n = averaged as f64;
    let (v, delta, r, ay) = (v / n, delta / n, r / n, ay / n);
    let wheelbase = vehicle.wheelbase();
    let understeer = (delta - wheelbase * r / v) / ay;
    SteadyCircle {
        speed: v,
        a_steer,
        steer_angle: delta,
        yaw_rate: r,
        kinematic_yaw_rate: v * delta / wheelbase,
        lateral_accel: ay,
        radius: v / r,
        understeer_gradient: understeer,
        understeer_deg_per_g: understeer.to_degrees() * GRAVITY,
        linear_understeer_gradient: vehicle.linear_understeer_gradient(),
    }
}

/// Step-steer result (ISO 7401 style, times from the instant the step is commanded).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct StepSteer {
    pub speed: f64,
    pub a_steer: f64,
    pub yaw_rate_steady: f64,
    pub yaw_rate_peak: f64,
    /// Peak over steady state, minus one (0 when the response does not overshoot).
    pub overshoot: f64,
    /// Time to reach 90% of the steady-state yaw rate (s).
    pub response_time: f64,
    /// Time of the yaw-rate peak (s).
    pub peak_time: f64,
}

/// First time (s, linear interpolation between samples `dt` apart) at which `trace` reaches
/// `level` (same sign as `level`), if it does.
fn crossing_time(trace: &[f64], level: f64, dt: f64) -> Option<f64> {
    let sign = level.signum();
    let reached = |x: f64| x * sign >= level * sign;
    if trace.first().copied().is_some_and(reached) {
        return Some(0.0);
    }
    trace.windows(2).position(|w| reached(w[1])).map(|i| {
        let (a, b) = (trace[i], trace[i + 1]);
        let t = if b != a { (level - a) / (b - a) } else { 1.0 };
        (i as f64 + t.clamp(0.0, 1.0)) * dt
    })
}

/// Straight at `speed` for 2 s, then a step of `a_steer` held for 8 s with the speed held.
pub fn step_steer(vehicle: &VehicleInstance, speed: f64, a_steer: f64) -> StepSteer {
    let mut chassis = Chassis::new(vehicle.clone(), 0.0, 0.0, 0.0, speed);
    let mut hold = SpeedHold::new(speed);
    for _ in 0..20 {
        let acc = hold.acc(&chassis);
        chassis.step(Action::clamped(acc, 0.0));
    }
    // Substep-resolution yaw-rate trace from the instant of the step.
    let mut trace = vec![chassis.state.yaw_rate];
    for _ in 0..80 {
        let acc = hold.acc(&chassis);
        chassis.step_with(Action::clamped(acc, a_steer), |s| trace.push(s.yaw_rate));
    }
    let tail = &trace[trace.len() - 100..];
    let steady = tail.iter().sum::<f64>() / tail.len() as f64;
    let (peak_index, peak) = trace
        .iter()
        .copied()
        .enumerate()
        .fold((0, 0.0), |best, (i, x)| {
            if x * steady.signum() > best.1 * steady.signum() {
                (i, x)
            } else {
                best
            }
        });
    StepSteer {
        speed,
        a_steer,
        yaw_rate_steady: steady,
        yaw_rate_peak: peak,
        overshoot: (peak / steady - 1.0).max(0.0),
        response_time: crossing_time(&trace, 0.9 * steady, SUBSTEP_DT).unwrap_or(f64::NAN),
        peak_time: peak_index as f64 * SUBSTEP_DT,
    }
}

/// Yaw-rate frequency response at one frequency.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct FrequencyPoint {
    pub frequency_hz: f64,
    /// Yaw-rate amplitude over commanded road-wheel angle amplitude (1/s).
    pub yaw_rate_gain: f64,
    /// Phase of the yaw rate behind the steering command (degrees, positive = lag).
    pub phase_lag_deg: f64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SineSweep {
    pub speed: f64,
    pub a_steer_amplitude: f64,
    pub points: Vec<FrequencyPoint>,
}

/// Frequencies (Hz) of the sine sweep.
pub const SWEEP_FREQUENCIES: [f64; 6] = [0.2, 0.5, 1.0, 1.5, 2.0, 3.0];

/// Sinusoidal steering at each frequency of [`SWEEP_FREQUENCIES`]: two periods to settle, then
/// a least-squares fit of a sine and cosine to four periods of the yaw rate.
pub fn sine_sweep(vehicle: &VehicleInstance, speed: f64, amplitude: f64) -> SineSweep {
    use core::f64::consts::TAU;
    let delta_amplitude = amplitude * vehicle.steer_gain(speed) * vehicle.delta_max;
    let points = SWEEP_FREQUENCIES
        .iter()
        .map(|&f| {
            let mut chassis = Chassis::new(vehicle.clone(), 0.0, 0.0, 0.0, speed);
            let mut hold = SpeedHold::new(speed);
            let period_steps = (1.0 / (f * STEP_DT)).round() as usize;
            let (settle, measure) = (2 * period_steps, 4 * period_steps);
            let (mut s_sum, mut c_sum, mut t) = (0.0, 0.0, 0.0);
            let mut n = 0usize;
            for k in 0..settle + measure {
                // The command is held over each 0.1 s step (zero-order hold at its midpoint).
                let phase = TAU * f * (k as f64 + 0.5) * STEP_DT;
                let acc = hold.acc(&chassis);
                chassis.step_with(Action::clamped(acc, amplitude * libm::sin(phase)), |s| {
                    t += SUBSTEP_DT;
                    if k >= settle {
                        let p = TAU * f * t;
                        s_sum += s.yaw_rate * libm::sin(p);
                        c_sum += s.yaw_rate * libm::cos(p);
                        n += 1;
                    }
                });
            }
            let (a, b) = (2.0 * s_sum / n as f64, 2.0 * c_sum / n as f64);
            FrequencyPoint {
                frequency_hz: f,
                yaw_rate_gain: libm::hypot(a, b) / delta_amplitude,
                phase_lag_deg: (-libm::atan2(b, a)).to_degrees(),
            }
        })
        .collect();
    SineSweep {
        speed,
        a_steer_amplitude: amplitude,
        points,
    }
}

/// Straight-line full braking from `initial_speed` to standstill.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Braking {
    pub initial_speed: f64,
    pub stopping_distance: f64,
    pub stopping_time: f64,
    /// min(brake limit / m, μ·g): the deceleration the brakes can apply, friction permitting.
    pub decel_limit: f64,
    /// v²/(2·decel_limit).
    pub ideal_distance: f64,
}

pub fn brake(vehicle: &VehicleInstance, initial_speed: f64) -> Braking {
    let mut chassis = Chassis::new(vehicle.clone(), 0.0, 0.0, 0.0, initial_speed);
    let mut time = 0.0;
    let mut stopped_at: Option<(f64, f64)> = None;
    for _ in 0..600 {
        chassis.step_with(Action::clamped(-1.0, 0.0), |s: &ChassisState| {
            time += SUBSTEP_DT;
            if stopped_at.is_none() && s.vx <= 1e-9 {
                stopped_at = Some((time, libm::hypot(s.x, s.y)));
            }
        });
        if stopped_at.is_some() {
            break;
        }
    }
    let (stopping_time, stopping_distance) = stopped_at.unwrap_or((f64::NAN, f64::NAN));
    let decel_limit = (chassis.brake_force_limit() / vehicle.mass).min(vehicle.mu * GRAVITY);
    Braking {
        initial_speed,
        stopping_distance,
        stopping_time,
        decel_limit,
        ideal_distance: initial_speed * initial_speed / (2.0 * decel_limit),
    }
}

/// Full-throttle acceleration from standstill.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Acceleration {
    pub target_speed: f64,
    /// Time to reach the target speed (s); NaN when not reached within 120 s.
    pub time: f64,
    pub distance: f64,
    /// Speed after 120 s or at the target (m/s).
    pub final_speed: f64,
}

pub fn accelerate(vehicle: &VehicleInstance, target_speed: f64) -> Acceleration {
    let mut chassis = Chassis::new(vehicle.clone(), 0.0, 0.0, 0.0, 0.0);
    let mut trace = vec![0.0];
    let mut distance = vec![0.0];
    for _ in 0..1200 {
        chassis.step_with(Action::clamped(1.0, 0.0), |s| {
            trace.push(s.vx);
            distance.push(s.x);
        });
        if chassis.state.vx >= target_speed {
            break;
        }
    }
    let time = crossing_time(&trace, target_speed, SUBSTEP_DT).unwrap_or(f64::NAN);
    let index = ((time / SUBSTEP_DT).ceil() as usize).min(distance.len() - 1);
    Acceleration {
        target_speed,
        time,
        distance: distance[index],
        final_speed: chassis.state.vx,
    }
}

/// Result of any maneuver, for the CLI.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "maneuver", rename_all = "kebab-case")]
pub enum ManeuverReport {
    SteadyCircle(SteadyCircle),
    StepSteer(StepSteer),
    SineSweep(SineSweep),
    Brake(Braking),
    Accel(Acceleration),
}

/// Runs `maneuver` at `speed` (m/s); steering maneuvers aim for [`DEFAULT_LATERAL_ACCEL`].
pub fn run(vehicle: &VehicleInstance, maneuver: Maneuver, speed: f64) -> ManeuverReport {
    let a_steer = steer_for_lateral_accel(vehicle, speed, DEFAULT_LATERAL_ACCEL);
    match maneuver {
        Maneuver::SteadyCircle => {
            ManeuverReport::SteadyCircle(steady_circle(vehicle, speed, a_steer))
        }
        Maneuver::StepSteer => ManeuverReport::StepSteer(step_steer(vehicle, speed, a_steer)),
        Maneuver::SineSweep => ManeuverReport::SineSweep(sine_sweep(vehicle, speed, a_steer)),
        Maneuver::Brake => ManeuverReport::Brake(brake(vehicle, speed)),
        Maneuver::Accel => ManeuverReport::Accel(accelerate(vehicle, speed)),
    }
}

/// Temporally structured random actions that visit the corners of the action space: held
/// random actions, full lock, hard braking to standstill, and full-throttle launches at full
/// lock from standstill.
pub struct RandomDriver {
    rng: ChaCha8Rng,
    action: Action,
    target: Action,
    steps_left: u32,
}

impl RandomDriver {
    pub fn new(seed: u64) -> Self {
        Self {
            rng: ChaCha8Rng::seed_from_u64(seed),
            action: Action::ZERO,
            target: Action::ZERO,
            steps_left: 0,
        }
    }

    pub fn next_action(&mut self) -> Action {
        if self.steps_left == 0 {
            let side = if self.rng.random::<bool>() { 1.0 } else { -1.0 };
            let r = &mut self.rng;
            self.target = match r.random_range(0..5u32) {
                0 => Action::clamped(uniform(r, -1.0, 1.0), uniform(r, -1.0, 1.0)),
                1 => Action::clamped(uniform(r, 0.0, 1.0), side),
                2 => Action::clamped(-1.0, uniform(r, -1.0, 1.0)),
                3 => Action::clamped(1.0, side),
                _ => Action::clamped(uniform(r, 0.2, 1.0), uniform(r, -0.3, 0.3)),
            };
            self.steps_left = self.rng.random_range(5..40);
        }
        self.steps_left -= 1;
        // Move halfway toward the target each step: smooth but fast.
        self.action = Action::clamped(
            0.5 * (self.action.acc() + self.target.acc()),
            0.5 * (self.action.steer() + self.target.steer()),
        );
        self.action
    }
}

/// Drives `vehicle` from standstill with [`RandomDriver`] for `steps` env steps and hashes
/// every step's ego state and pose: the cross-platform determinism fingerprint.
pub fn random_drive_hash(vehicle: &VehicleInstance, seed: u64, steps: usize) -> TrajectoryHash {
    let mut chassis = Chassis::new(vehicle.clone(), 0.0, 0.0, 0.0, 0.0);
    let mut driver = RandomDriver::new(seed);
    let mut hash = TrajectoryHash::new();
    for _ in 0..steps {
        let ego = chassis.step(driver.next_action());
        hash.f64s(&ego.to_array());
        hash.f64s(&[chassis.state.x, chassis.state.y, chassis.state.yaw]);
    }
    hash
}
