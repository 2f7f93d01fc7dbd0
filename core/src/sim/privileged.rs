//! Privileged low-dimensional state of a running episode: where the ego is relative to its
//! route (lateral deviation, heading error), how it moves (speed, yaw rate, road-wheel angle)
//! and how the route bends ahead. The perfect-model diagnostic's actor reads it
//! (`agent::perfect`), `diag clone` clones on it, and the replay stores it per step as the
//! world model's auxiliary targets (`wm::model`; a deviation, README "Design"). Not an
//! observation: the agent itself only ever sees the BEV and the ego state.

use crate::sim::chassis::wrap_angle;
use crate::sim::env::{DrivingEnv, WorldState};
use crate::sim::task::WAYPOINT_SPACING;

/// Number of privileged features.
pub const FEATURES: usize = 8;
/// Distances ahead along the route (m) at which the features read its curvature.
pub const CURVATURE_AHEAD: [f64; 3] = [10.0, 20.0, 30.0];
/// Half-width (waypoints) of the heading difference a curvature is read from (±2.4 m).
const CURVATURE_HALF_WINDOW: usize = 3;
/// The precision each feature is wanted to (in its own units above): the world model's
/// auxiliary regression divides its errors by these, so a quarter metre of lateral deviation
/// (0.1 × 2.5 m) or 0.05 rad of heading costs as much as a tenth of v_des.
pub const PRECISION: [f32; FEATURES] = [0.1, 0.05, 0.1, 0.1, 0.2, 0.2, 0.2, 0.1];

/// Route curvature (1/m, positive to the left) around `distance` m ahead of waypoint `index`;
/// 0 past the route's end.
pub fn route_curvature(world: &WorldState, index: usize, distance: f64) -> f64 {
    let wps = &world.route.waypoints;
    let centre = index + (distance / WAYPOINT_SPACING).round() as usize;
    let (lo, hi) = (
        centre.saturating_sub(CURVATURE_HALF_WINDOW),
        centre + CURVATURE_HALF_WINDOW,
    );
    if hi >= wps.len() || lo >= hi {
        return 0.0;
    }
    wrap_angle(wps[hi].heading - wps[lo].heading) / ((hi - lo) as f64 * WAYPOINT_SPACING)
}

/// The privileged state of a running `env`, each feature of order 1: lateral deviation / 2.5 m
/// (the out-of-lane limit), heading error (rad), speed / v_des, yaw rate (rad/s), curvature
/// × 10 m at [`CURVATURE_AHEAD`], road-wheel angle / δ_max. None before `reset`.
pub fn privileged_features(env: &DrivingEnv) -> Option<[f32; FEATURES]> {
    let (chassis, world) = (env.chassis()?, env.world()?);
    let rs = world.route_state;
    let s = &chassis.state;
    let curvature = CURVATURE_AHEAD.map(|d| 10.0 * route_curvature(world, rs.index, d));
    Some(
        [
            rs.lateral_deviation / env.config.max_lateral_deviation,
            rs.heading_error,
            chassis.ego().speed() / env.config.reward.v_des,
            s.yaw_rate,
            curvature[0],
            curvature[1],
            curvature[2],
            s.steer_angle / chassis.vehicle().delta_max,
        ]
        .map(|x| x as f32),
    )
}
