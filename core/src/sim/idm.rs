//! The background drivers' models (paper Section VI-A: "background traffic flow governed by the
//! IDM and MOBIL models"; DESIGN.md §3 "Traffic"), with highway-env's constants:
//!
//! - IDM car following: a = a_max·[1 − (v/v0)^δ − (s*/s)²], s* = s0 + v·T + v·Δv/(2√(a_max·b)),
//!   a_max 3 m/s², b 5 m/s², δ 4, T 1.5 s, s0 5 m gap.
//! - MOBIL lane changes, re-decided every second: change when the own acceleration gain
//!   (politeness 0) passes 0.2 m/s² and the new follower would not have to brake harder than
//!   2 m/s².
//! - The speeds and gaps of approaching a stop point, a bend or a junction, which the expert
//!   shares.

/// IDM and MOBIL constants (DESIGN.md §3, from highway-env).
pub const IDM_ACCEL: f64 = 3.0;
pub const IDM_DECEL: f64 = 5.0;
pub const IDM_DELTA: f64 = 4.0;
pub const IDM_TIME_GAP: f64 = 1.5;
pub const IDM_MIN_GAP: f64 = 5.0;
pub const MOBIL_POLITENESS: f64 = 0.0;
pub const MOBIL_THRESHOLD: f64 = 0.2;
pub const MOBIL_SAFE_DECEL: f64 = 2.0;
pub const MOBIL_PERIOD: f64 = 1.0;
/// Hardest braking an NPC applies (m/s²).
pub const MAX_BRAKE: f64 = 9.0;
/// Lateral acceleration NPCs accept in curves (m/s²): sets their curve speed.
pub const CURVE_LATERAL_ACCEL: f64 = 2.5;
/// How far ahead (m) vehicles look for leaders and stop lines.
pub const LOOKAHEAD: f64 = 80.0;
/// Lateral speed of a lane change (m/s).
pub const LANE_CHANGE_RATE: f64 = 1.2;
/// Distance (m) of a junction's stop line before the end of the approach lane.
pub const STOP_LINE_SETBACK: f64 = 3.0;
/// Gap (s) a yielding vehicle needs before the priority traffic reaches the merge.
pub const MERGE_TIME_GAP: f64 = 4.0;
/// Gap (s) a vehicle without right of way needs before priority traffic reaches the junction.
pub const JUNCTION_TIME_GAP: f64 = 2.5;
/// Wait (s) at a junction after which a vehicle without right of way is let in: priority
/// traffic that can still stop gives way to it, so no one waits forever behind a busy stream.
pub const JUNCTION_PATIENCE: f64 = 8.0;

/// Deceleration (m/s²) drivers plan with when slowing for curves ahead and stops.
pub const COMFORT_DECEL: f64 = 2.0;

/// Highest speed (m/s) from which a driver can slow at [`COMFORT_DECEL`] to `target` within
/// `distance` m: √(target² + 2·b·d).
pub fn approach_speed(target: f64, distance: f64) -> f64 {
    libm::sqrt(target * target + 2.0 * COMFORT_DECEL * distance)
}

/// Distance (m) before a guarded lane end at which a vehicle at speed `v` asks to go on: the
/// braking distance at 3.5 m/s² plus 3 m, so grants are held no longer than needed.
pub fn admission_distance(v: f64) -> f64 {
    3.0 + v * v / (2.0 * 3.5)
}

/// IDM acceleration for speed `v`, desired speed `v0`, and a leader `gap` m ahead (bumper to
/// bumper) moving at `leader_speed` (None: free road).
pub fn idm_accel(v: f64, v0: f64, leader: Option<(f64, f64)>) -> f64 {
    let v0 = v0.max(0.1);
    let ratio = v / v0;
    let free = 1.0 - ratio * ratio * ratio * ratio;
    let interaction = match leader {
        Some((gap, leader_speed)) => {
            let dv = v - leader_speed;
            let s_star = IDM_MIN_GAP
                + (v * IDM_TIME_GAP + v * dv / (2.0 * libm::sqrt(IDM_ACCEL * IDM_DECEL))).max(0.0);
            let g = gap.max(0.1);
            (s_star / g) * (s_star / g)
        }
        None => 0.0,
    };
    IDM_ACCEL * (free - interaction)
}

/// MOBIL decision: change when `gain` = a_new − a_old + p·(follower terms) passes the
/// threshold and the new follower's acceleration stays above −b_safe.
pub fn mobil_accepts(
    a_old: f64,
    a_new: f64,
    new_follower_accel_after: f64,
    follower_gain: f64,
) -> bool {
    new_follower_accel_after >= -MOBIL_SAFE_DECEL
        && a_new - a_old + MOBIL_POLITENESS * follower_gain > MOBIL_THRESHOLD
}
