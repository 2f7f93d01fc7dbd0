//! Driving tasks (paper Section VI-A): random routes through the lane graph turned into
//! waypoints 0.8 m apart, route tracking, the composite reward of Eq. (`eq:reward`) with every
//! term by name, and the termination rules (collision, out-of-lane, arrival; 500-step limit as
//! truncation).
//!
//! Reward, with φ = clip(v∥/v_des, 0, 1):
//!   r_spd = w_v·φ − w_v·max(0, (v∥ − v_des)/v_des) − ½·min(v⊥, 1)
//!   r_lat = w_d·φ·exp(−d⊥²/σ²)
//!   r_hdg = w_θ·[φ·max(cos Δθ, 0) + min(cos Δθ, 0)]
//!   r_wpt = w_wpt·1[Δn_wpt > 0]
//!   r_stb = −w_s·[max(|a_y| − 1.5, 0) + 0.05·max(|ω̇| − 8, 0)]
//!   r_col = −w_c·max(v, 1)·1[collision]
//!   r_dst = w_dst·1[goal reached]

use glam::DVec2;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::chassis::wrap_angle;
use super::road::{LaneId, RoadMap};
use crate::util::uniform;

/// Spacing of route waypoints (m).
pub const WAYPOINT_SPACING: f64 = 0.8;
/// Length over which a route's lane change moves across (m).
pub const LANE_CHANGE_LENGTH: f64 = 35.0;

/// One route waypoint: where, which way, and which lane it belongs to.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Waypoint {
    pub pos: DVec2,
    pub heading: f64,
    pub lane: LaneId,
    pub s: f64,
}

/// A task: the route from the spawn to the destination.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Route {
    pub waypoints: Vec<Waypoint>,
    /// Lanes in driving order (a lane change lists both lanes).
    pub lanes: Vec<LaneId>,
    /// Route length (m).
    pub length: f64,
    pub lane_changes: usize,
}

/// Route length range (m).
pub const ROUTE_LENGTH: (f64, f64) = (150.0, 400.0);

impl Route {
    /// A random route from (lane, s): at each lane end a random successor; on multi-lane
    /// roads, with probability `lane_change_chance` per stretch of at least 100 m, a lane
    /// change to a random neighbour.
    pub fn random(
        map: &RoadMap,
        rng: &mut ChaCha8Rng,
        lane: LaneId,
        s: f64,
        lane_change_chance: f64,
    ) -> Self {
        let target = uniform(rng, ROUTE_LENGTH.0, ROUTE_LENGTH.1);
        let mut waypoints = Vec::new();
        let mut lanes = vec![lane];
        let (mut l, mut s) = (lane, s);
        let mut travelled = 0.0;
        let mut lane_changes = 0;
        let push = |waypoints: &mut Vec<Waypoint>, l: LaneId, s: f64, pos: DVec2, heading: f64| {
            waypoints.push(Waypoint {
                pos,
                heading,
                lane: l,
                s,
            });
        };
        while travelled < target {
            let lane_ref = &map.lanes[l];
            let remaining_here = lane_ref.length() - s;
            let neighbours: Vec<LaneId> = [lane_ref.left, lane_ref.right]
                .into_iter()
                .flatten()
                .collect();
            let change_here = lane_ref.junction.is_none()
                && !neighbours.is_empty()
                && remaining_here > LANE_CHANGE_LENGTH + 40.0
                && target - travelled > LANE_CHANGE_LENGTH + 20.0
                && rng.random::<f64>() < lane_change_chance;
            if change_here {
                // Drive a random stretch, then move across to the neighbour over LANE_CHANGE_LENGTH.
                let room = (remaining_here - LANE_CHANGE_LENGTH - 20.0)
                    .min(target - travelled - LANE_CHANGE_LENGTH - 10.0);
                let before = uniform(rng, 5.0, room.max(5.0));
                let end = s + before;
                while s < end {
                    let c = lane_ref.center(s);
                    push(&mut waypoints, l, s, c.pos, c.heading);
                    s += WAYPOINT_SPACING;
                    travelled += WAYPOINT_SPACING;
                }
                let to = neighbours[rng.random_range(0..neighbours.len() as u32) as usize];
                let to_ref = &map.lanes[to];
                let (s_to, _) = to_ref.local(lane_ref.position(s, 0.0));
                let mut d = 0.0;
                while d < LANE_CHANGE_LENGTH {
                    let t = d / LANE_CHANGE_LENGTH;
                    let w = t * t * (3.0 - 2.0 * t);
                    let a = lane_ref.center(s + d);
                    let b = to_ref.center(s_to + d);
                    let pos = a.pos * (1.0 - w) + b.pos * w;
                    // Heading of the blended path: the lanes' heading plus the lateral drift.
                    let drift = libm::atan(
                        (b.pos - a.pos).length() * 6.0 * t * (1.0 - t) / LANE_CHANGE_LENGTH,
                    );
                    let side = if Some(to) == lane_ref.left { 1.0 } else { -1.0 };
                    let (lane_at, s_at) = if w < 0.5 { (l, s + d) } else { (to, s_to + d) };
                    push(&mut waypoints, lane_at, s_at, pos, a.heading + side * drift);
                    d += WAYPOINT_SPACING;
                    travelled += WAYPOINT_SPACING;
                }
                l = to;
                s = s_to + d;
                lanes.push(to);
                lane_changes += 1;
                continue;
            }
            let end = lane_ref.length().min(s + (target - travelled));
            while s < end {
                let c = lane_ref.center(s);
                push(&mut waypoints, l, s, c.pos, c.heading);
                s += WAYPOINT_SPACING;
                travelled += WAYPOINT_SPACING;
            }
            if travelled >= target {
                break;
            }
            let succ = &lane_ref.successors;
            if succ.is_empty() {
                break;
            }
            s -= lane_ref.length();
            l = succ[rng.random_range(0..succ.len() as u32) as usize];
            lanes.push(l);
        }
        let length = waypoints.len() as f64 * WAYPOINT_SPACING;
        Self {
            waypoints,
            lanes,
            length,
            lane_changes,
        }
    }

    pub fn destination(&self) -> DVec2 {
        self.waypoints.last().map(|w| w.pos).unwrap_or_default()
    }

    /// Polyline of every `stride`-th waypoint position from index `from` on, at most `count`
    /// of them, always ending with the last waypoint in that range.
    pub fn polyline(&self, from: usize, count: usize, stride: usize) -> Vec<DVec2> {
        let last = self.waypoints.len().saturating_sub(1);
        let from = from.min(last);
        let end = (from + count.saturating_sub(1) * stride).min(last);
        let mut points: Vec<DVec2> = (from..=end)
            .step_by(stride)
            .map(|i| self.waypoints[i].pos)
            .collect();
        if !(end - from).is_multiple_of(stride) {
            points.push(self.waypoints[end].pos);
        }
        points
    }
}

/// Where the ego stands relative to its route.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RouteState {
    /// Index of the nearest waypoint.
    pub index: usize,
    /// Signed cross-track deviation (m, positive = ego left of the route).
    pub lateral_deviation: f64,
    /// Ego heading minus route heading (rad).
    pub heading_error: f64,
    /// Speed along and across the route (m/s; across as a magnitude).
    pub v_parallel: f64,
    pub v_perpendicular: f64,
}

impl Route {
    /// Tracks the ego from the previous nearest index: searches 60 waypoints around it.
    pub fn track(
        &self,
        previous: usize,
        pos: DVec2,
        yaw: f64,
        velocity_world: DVec2,
    ) -> RouteState {
        let n = self.waypoints.len();
        let lo = previous.saturating_sub(5);
        let hi = (previous + 60).min(n);
        let index = (lo..hi)
            .min_by(|&a, &b| {
                let da = (self.waypoints[a].pos - pos).length_squared();
                let db = (self.waypoints[b].pos - pos).length_squared();
                da.total_cmp(&db)
            })
            .unwrap_or(previous)
            .max(previous);
        let w = self.waypoints[index.min(n - 1)];
        let tangent = DVec2::new(libm::cos(w.heading), libm::sin(w.heading));
        let d = pos - w.pos;
        RouteState {
            index,
            lateral_deviation: tangent.perp_dot(d),
            heading_error: wrap_angle(yaw - w.heading),
            v_parallel: velocity_world.dot(tangent),
            v_perpendicular: tangent.perp_dot(velocity_world).abs(),
        }
    }
}

/// Weights of Eq. (`eq:reward`) and the target speed.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RewardConfig {
    pub w_v: f64,
    pub w_d: f64,
    pub w_theta: f64,
    pub w_wpt: f64,
    pub w_s: f64,
    pub w_c: f64,
    pub w_dst: f64,
    /// Cross-track scale σ (m).
    pub sigma: f64,
    /// Target speed v_des (m/s).
    pub v_des: f64,
}

impl RewardConfig {
    /// The paper's weights with a scenario's target speed.
    pub fn paper(v_des: f64) -> Self {
        Self {
            w_v: 2.0,
            w_d: 1.0,
            w_theta: 0.5,
            w_wpt: 2.0,
            w_s: 0.02,
            w_c: 30.0,
            w_dst: 20.0,
            sigma: 1.5,
            v_des,
        }
    }
}

/// What one step's reward depends on.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RewardInput {
    pub v_parallel: f64,
    pub v_perpendicular: f64,
    pub lateral_deviation: f64,
    pub heading_error: f64,
    pub waypoints_completed: usize,
    pub lateral_accel: f64,
    pub yaw_accel: f64,
    /// Ego speed (m/s), for the collision term.
    pub speed: f64,
    pub collision: bool,
    pub goal_reached: bool,
}

/// Every term of the reward, by name.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RewardTerms {
    pub speed: f64,
    pub lateral: f64,
    pub heading: f64,
    pub waypoint: f64,
    pub stability: f64,
    pub collision: f64,
    pub destination: f64,
}

impl RewardTerms {
    pub const NAMES: [&'static str; 7] = [
        "r_spd", "r_lat", "r_hdg", "r_wpt", "r_stb", "r_col", "r_dst",
    ];

    pub fn total(&self) -> f64 {
        self.speed
            + self.lateral
            + self.heading
            + self.waypoint
            + self.stability
            + self.collision
            + self.destination
    }

    pub fn to_array(&self) -> [f64; 7] {
        [
            self.speed,
            self.lateral,
            self.heading,
            self.waypoint,
            self.stability,
            self.collision,
            self.destination,
        ]
    }
}

/// Eq. (`eq:reward`).
pub fn reward(c: &RewardConfig, x: &RewardInput) -> RewardTerms {
    let phi = (x.v_parallel / c.v_des).clamp(0.0, 1.0);
    let cos = libm::cos(x.heading_error);
    RewardTerms {
        speed: c.w_v * phi
            - c.w_v * ((x.v_parallel - c.v_des) / c.v_des).max(0.0)
            - 0.5 * x.v_perpendicular.min(1.0),
        lateral: c.w_d
            * phi
            * libm::exp(-(x.lateral_deviation * x.lateral_deviation) / (c.sigma * c.sigma)),
        heading: c.w_theta * (phi * cos.max(0.0) + cos.min(0.0)),
        waypoint: if x.waypoints_completed > 0 {
            c.w_wpt
        } else {
            0.0
        },
        stability: -c.w_s
            * ((x.lateral_accel.abs() - 1.5).max(0.0) + 0.05 * (x.yaw_accel.abs() - 8.0).max(0.0)),
        collision: if x.collision {
            -c.w_c * x.speed.max(1.0)
        } else {
            0.0
        },
        destination: if x.goal_reached { c.w_dst } else { 0.0 },
    }
}

/// Why an episode ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum EndEvent {
    Collision,
    OutOfLane,
    Arrival,
    /// The step limit: truncated, not terminated (bootstrap from it).
    Timeout,
}

impl EndEvent {
    pub fn terminated(&self) -> bool {
        !matches!(self, EndEvent::Timeout)
    }
}
