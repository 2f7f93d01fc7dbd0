//! The expert driver: route-following pure pursuit, speed control toward v_des with curve
//! speeds, IDM gap keeping to the leader on the route, and the same junction admission and
//! merge yielding as the background traffic. Used for data collection, tests, and as the
//! reference for what success rate is achievable. It reads privileged state (route, traffic,
//! the vehicle's own geometry and actuator limits), as an expert may.

use glam::DVec2;

use super::chassis::Action;
use super::env::DrivingEnv;
use super::road::LaneId;
use super::traffic::{admission_distance, approach_speed, idm_accel, Asker, Traffic, MAX_BRAKE};

/// Lateral acceleration the expert accepts in curves (m/s²), before the friction cap.
pub const EXPERT_LATERAL_ACCEL: f64 = 3.0;

/// How much earlier than the admission distance (m) the expert asks to enter a junction, so
/// that a grant often comes before it has to slow down. It holds a grant that much longer.
pub const EXPERT_EARLY_ASK: f64 = 10.0;

/// Acceleration (m/s²) that brings speed `v` to rest `room` m ahead at a constant rate, for a
/// stop line the expert has not been admitted past. IDM's stationary-obstacle term wants its
/// 5 m jam gap plus a time gap and brakes at its limit when a refusal comes at the admission
/// distance, which is where most refusals come; usually the grant follows within a second or
/// two, so a vehicle that brakes only as hard as the line needs keeps most of its speed.
pub fn stop_at(v: f64, room: f64) -> f64 {
    if room <= 0.2 {
        return -MAX_BRAKE;
    }
    -(v * v) / (2.0 * room)
}

/// State the expert carries between steps.
#[derive(Clone, Debug, Default)]
pub struct Expert {
    /// The junction lane it holds a grant for.
    granted: Option<LaneId>,
    /// Since when (traffic time, s) it has waited at a junction.
    waiting_since: Option<f64>,
}

impl Expert {
    pub fn new() -> Self {
        Self::default()
    }

    /// The action for the current state of `env` (which must be running). Updates the
    /// traffic's record of the ego's junction grant.
    pub fn act(&mut self, env: &mut DrivingEnv) -> Action {
        let assets = std::sync::Arc::clone(env.assets());
        let map = &assets.map;
        let (Some(chassis), Some(world)) = (env.chassis(), env.world()) else {
            return Action::ZERO;
        };
        let vehicle = chassis.vehicle();
        let s = chassis.state;
        let v = s.vx.max(0.0);
        let forward = crate::util::unit(s.yaw);
        let pos = DVec2::new(s.x, s.y);
        let wps = &world.route.waypoints;
        let index = world.route_state.index.min(wps.len() - 1);

        // Pure pursuit from the rear axle.
        let rear = pos - forward * vehicle.lr;
        let lookahead = (0.5 * v + 4.0 + 0.5 * vehicle.wheelbase()).clamp(5.0, 20.0);
        let target = wps[index..]
            .iter()
            .find(|w| (w.pos - rear).length() >= lookahead)
            .map_or(wps[wps.len() - 1].pos, |w| w.pos);
        let to_target = target - rear;
        let alpha = libm::atan2(forward.perp_dot(to_target), forward.dot(to_target));
        let curvature = 2.0 * libm::sin(alpha) / to_target.length().max(1.0);
        let delta = libm::atan(curvature * vehicle.wheelbase());
        let steer = delta / (vehicle.steer_gain(v) * vehicle.delta_max);

        // Desired speed: target speed, lane limit, curve speeds ahead with room to slow down.
        let lane_here = wps[index].lane;
        let friction_cap = 0.4 * vehicle.mu * super::fleet::GRAVITY;
        let a_lat = EXPERT_LATERAL_ACCEL.min(friction_cap);
        let mut v0 = env
            .config
            .reward
            .v_des
            .min(map.lanes[lane_here].speed_limit);
        let horizon = ((60.0 / super::task::WAYPOINT_SPACING) as usize).min(wps.len() - index - 1);
        let step = 4;
        let mut k = index;
        while k + step <= index + horizon {
            let (a, b) = (wps[k], wps[k + step]);
            let kappa = super::chassis::wrap_angle(b.heading - a.heading).abs()
                / (step as f64 * super::task::WAYPOINT_SPACING);
            let distance = (k - index) as f64 * super::task::WAYPOINT_SPACING;
            if kappa > 1e-3 {
                let v_curve = libm::sqrt(a_lat / kappa);
                v0 = v0.min(approach_speed(v_curve, distance));
            }
            k += step;
        }
        // Slow to a stop at the destination.
        let to_goal = (wps.len() - 1 - index) as f64 * super::task::WAYPOINT_SPACING;
        v0 = v0.min(approach_speed(0.0, to_goal) + 2.0);

        // Leader on the route lanes ahead.
        let lane = wps[index].lane;
        let lane_s = wps[index].s;
        let mut plan: Vec<LaneId> = Vec::new();
        for w in &wps[index..] {
            if w.lane != lane && plan.last() != Some(&w.lane) {
                plan.push(w.lane);
                if plan.len() == 4 {
                    break;
                }
            }
        }
        let traffic: &Traffic = &world.traffic;
        let own_length = vehicle.base.length;
        // During a route lane change the leader may be on either lane: the one on the target
        // lane is found from the ego's projection onto it, not through the lane graph.
        let here = &map.lanes[lane];
        let change_to = plan
            .first()
            .copied()
            .filter(|&n| here.left == Some(n) || here.right == Some(n));
        let leader = match change_to {
            Some(to) => {
                let (s_to, _) = map.lanes[to].local(pos);
                let current = traffic.leader(map, lane, lane_s, &[], None);
                let target = traffic.leader(map, to, s_to, &plan[1..], None);
                [current, target]
                    .into_iter()
                    .flatten()
                    .min_by(|a, b| a.0.total_cmp(&b.0))
            }
            None => traffic.leader(map, lane, lane_s, &plan, None),
        }
        .map(|(d, o)| (d - 0.5 * (own_length + o.length), o.speed));
        let mut accel = idm_accel(v, v0, leader);

        // Junction admission and merge yielding, as the traffic does it.
        if self
            .granted
            .is_some_and(|g| g == lane || !plan.contains(&g))
        {
            self.granted = None;
        }
        let mut grant = None;
        let mut waiting = None;
        if let Some((&next, stop)) = plan
            .first()
            .and_then(|n| Some((n, assets.index.stop_point(map, lane, lane_s, *n)?)))
        {
            let to_end = stop - lane_s;
            if self.granted != Some(next)
                && to_end < admission_distance(v) + 0.5 * own_length + EXPERT_EARLY_ASK
            {
                let since = *self.waiting_since.get_or_insert(traffic.time);
                if traffic.may_enter(
                    map,
                    &assets.index,
                    lane,
                    next,
                    Asker {
                        npc: None,
                        length: own_length,
                        since,
                    },
                ) {
                    grant = Some(next);
                    self.waiting_since = None;
                } else {
                    waiting = Some((next, since));
                    accel = accel.min(stop_at(v, to_end - 0.5 * own_length - 0.5));
                }
            }
        }
        if grant.is_some() {
            self.granted = grant;
        }
        let force = vehicle.mass * accel + chassis.resistance(v);
        let acc = if force >= 0.0 {
            force / chassis.drive_force_limit(v)
        } else {
            force / chassis.brake_force_limit()
        };
        env.set_ego_grant(self.granted);
        env.set_ego_waiting(waiting);
        Action::clamped(acc, steer)
    }
}
