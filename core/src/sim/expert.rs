//! The expert driver: route following by model-predictive steering around a pure-pursuit
//! guess, speed control toward v_des with curve speeds, IDM gap keeping to the leader on the
//! route, and the same junction admission and merge yielding as the background traffic. Used
//! for data collection, tests, and as the reference for what success rate is achievable. It reads privileged state (route, traffic,
//! the vehicle's own geometry and actuator limits), as an expert may.

use glam::DVec2;

use super::chassis::{Action, Chassis};
use super::env::DrivingEnv;
use super::idm::{admission_distance, approach_speed, idm_accel, MAX_BRAKE};
use super::road::LaneId;
use super::task::Waypoint;
use super::traffic::{Asker, Traffic};

/// Lateral acceleration the expert accepts in curves (m/s²), before the friction cap.
pub const EXPERT_LATERAL_ACCEL: f64 = 3.0;

/// How much earlier than the admission distance (m) the expert asks to enter a junction, so
/// that a grant often comes before it has to slow down. It holds a grant that much longer.
/// With 10 m, the urban timeouts of slow-accelerating vehicles went up by a third.
pub const EXPERT_EARLY_ASK: f64 = 30.0;

/// Env steps (0.1 s) over which the expert's steering rolls its own chassis forward.
pub const STEER_PREVIEW_STEPS: usize = 15;
/// Of those, the steps the first candidate command is held before the second takes over.
pub const STEER_HOLD_STEPS: usize = 5;
/// Route deviation (m) of the body past which a previewed path is penalised steeply: inside a
/// junction's inner corner the road ends about that far from the connector's centreline.
pub const STEER_BODY_BAND: f64 = 1.0;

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
#[derive(Clone, Debug)]
pub struct Expert {
    /// The junction lane it holds a grant for.
    granted: Option<LaneId>,
    /// Since when (traffic time, s) it has waited at a junction.
    waiting_since: Option<f64>,
    /// The steering command of the last step.
    last_steer: f64,
    /// Whether steering is model-predictive (`predictive_steer`) or the pure-pursuit guess.
    predictive: bool,
}

impl Default for Expert {
    fn default() -> Self {
        Self::new()
    }
}

impl Expert {
    /// The expert as it collects data and sets the success reference.
    pub fn new() -> Self {
        Self {
            granted: None,
            waiting_since: None,
            last_steer: 0.0,
            predictive: true,
        }
    }

    /// The expert with pure-pursuit steering only: about 200 times cheaper per step, for
    /// benchmarks of the simulator that need a vehicle driving its route, not the best driver
    /// (it fails more turns with long vehicles).
    pub fn pure_pursuit() -> Self {
        Self {
            predictive: false,
            ..Self::new()
        }
    }

    /// The action the expert would take in the current state of `env` while someone else
    /// drives (a label, as DAgger asks for): the traffic's record of the ego's junction grant
    /// and wait is left as it was, so the advice does not change how the traffic treats the
    /// car. The expert's own state (its grant, the steering it last advised) advances as if it
    /// drove.
    pub fn advise(&mut self, env: &mut DrivingEnv) -> Action {
        let record = env
            .world()
            .map(|w| (w.traffic.ego_grant, w.traffic.ego_waiting));
        let action = self.act(env);
        if let Some((grant, waiting)) = record {
            env.set_ego_grant(grant);
            env.set_ego_waiting(waiting);
        }
        action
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

        // Pure pursuit from the rear axle: the guess the predictive steering starts from.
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
                && traffic.heads_its_queue(lane, lane_s, None)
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
        let guess = steer.clamp(-1.0, 1.0);
        let steer = if self.predictive {
            predictive_steer(chassis, wps, index, acc, guess, self.last_steer)
        } else {
            guess
        };
        self.last_steer = steer;
        env.set_ego_grant(self.granted);
        env.set_ego_waiting(waiting);
        Action::clamped(acc, steer)
    }
}

/// Signed deviation (m, positive left) of `p` from the route, at the nearest waypoint within
/// 40 of `hint`, which is advanced to it.
fn route_offset(wps: &[Waypoint], hint: &mut usize, p: DVec2) -> f64 {
    let end = (*hint + 40).min(wps.len());
    let nearest = (*hint..end)
        .min_by(|&a, &b| {
            (wps[a].pos - p)
                .length_squared()
                .total_cmp(&(wps[b].pos - p).length_squared())
        })
        .unwrap_or(*hint);
    *hint = nearest;
    let w = wps[nearest];
    crate::util::unit(w.heading).perp_dot(p - w.pos)
}

/// Model-predictive steering. Pure pursuit alone lets a long vehicle with a slow steering
/// actuator fall behind in a tight turn (the Fusorosa ran 10° short of the route's heading
/// through a 12.75 m corner) and leave it with its front in the oncoming lane. So the expert
/// rolls its own chassis (privileged: the exact vehicle, actuator lags and tires) forward
/// STEER_PREVIEW_STEPS steps for candidate commands, each held for STEER_HOLD_STEPS and then
/// followed by a second one, at the throttle `acc`, and keeps the first command of the
/// sequence that keeps the body and the front of the vehicle closest to the route, with a
/// small price on changing the command from `last`.
fn predictive_steer(
    chassis: &Chassis,
    wps: &[Waypoint],
    index: usize,
    acc: f64,
    guess: f64,
    last: f64,
) -> f64 {
    let vehicle = chassis.vehicle();
    let front_reach = vehicle.lf + 0.5 * (vehicle.base.length - vehicle.wheelbase());
    let mut sim = chassis.clone();
    let (state, wheels) = (chassis.state, chassis.wheels);
    let mut cost = |first: f64, then: f64| -> f64 {
        sim.state = state;
        sim.wheels = wheels;
        let (mut body_hint, mut front_hint) = (index, index);
        let mut total = 10.0 * (first - last) * (first - last);
        for k in 0..STEER_PREVIEW_STEPS {
            let command = if k < STEER_HOLD_STEPS { first } else { then };
            sim.step(Action::clamped(acc, command));
            let pos = DVec2::new(sim.state.x, sim.state.y);
            let front = pos + crate::util::unit(sim.state.yaw) * front_reach;
            let body = route_offset(wps, &mut body_hint, pos);
            let nose = route_offset(wps, &mut front_hint, front);
            let outside = (body.abs() - STEER_BODY_BAND).max(0.0);
            total += body * body + nose * nose + 100.0 * outside * outside;
        }
        total
    };
    let grid: Vec<f64> = (0..=20).map(|i| -1.0 + 0.1 * f64::from(i)).collect();
    // Held commands first, then the second phase around the best of them.
    let mut best = (guess, cost(guess, guess));
    for &u in &grid {
        let c = cost(u, u);
        if c < best.1 {
            best = (u, c);
        }
    }
    let held = best.0;
    for offset in [-0.15, -0.05, 0.0, 0.05, 0.15] {
        let first = (held + offset).clamp(-1.0, 1.0);
        for &then in &grid {
            let c = cost(first, then);
            if c < best.1 {
                best = (first, c);
            }
        }
    }
    best.0
}
