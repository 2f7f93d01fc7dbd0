//! Background traffic (paper Section VI-A: "background traffic flow governed by the IDM and
//! MOBIL models"; DESIGN.md §3 "Traffic").
//!
//! - IDM car following and MOBIL lane changes (the models and constants: [`super::idm`]).
//! - Junctions: a vehicle may enter a connector only when no vehicle is on, or has been
//!   granted, a conflicting connector (crossing, or merging into the same lane), first come
//!   first served, and when its exit has room. Lanes marked `yield_at_end` (roundabout entries,
//!   on-ramps) give way to the other lanes feeding their successor: circulating traffic has
//!   priority. The per-map conflicts and stop points: [`super::junction`].
//! - Vehicles spawn around the ego, out of its view, and are recycled when far away, so the
//!   density stays constant; collisions are oriented-rectangle (SAT) tests after a distance
//!   broad phase.

use glam::DVec2;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::bev::WorldBox;
use super::chassis::STEP_DT;
use super::idm::*;
use super::junction::{TrafficIndex, LONG_VEHICLE};
use super::road::{LaneId, RoadMap};
use crate::util::uniform;

/// Traffic configuration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrafficConfig {
    /// Number of background vehicles kept around the ego.
    pub vehicles: usize,
    /// Vehicles spawn between these distances from the ego (m)...
    pub spawn_min: f64,
    pub spawn_max: f64,
    /// ...and are recycled beyond this one.
    pub recycle: f64,
}

impl Default for TrafficConfig {
    fn default() -> Self {
        Self {
            vehicles: 30,
            spawn_min: 45.0,
            spawn_max: 240.0,
            recycle: 260.0,
        }
    }
}

/// One background vehicle.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Npc {
    pub lane: LaneId,
    /// Arc length along the lane (m) and lateral offset from its centre (m, during changes).
    pub s: f64,
    pub lateral: f64,
    pub speed: f64,
    pub accel: f64,
    pub length: f64,
    pub width: f64,
    /// Share of the speed limit this driver aims for.
    pub speed_factor: f64,
    /// Lanes it will take next, nearest first.
    pub plan: Vec<LaneId>,
    /// Permission to enter the junction lane `plan[0]`.
    pub granted: bool,
    /// Time it started waiting at a junction (s), for first-come-first-served.
    pub waiting_since: Option<f64>,
    /// Lane it is leaving during a lane change.
    pub leaving: Option<LaneId>,
    pub next_decision: f64,
}

/// What occupies a lane at arc length `s`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Occupant {
    pub s: f64,
    pub speed: f64,
    pub length: f64,
    /// Index into `npcs`, or `None` for the ego.
    pub npc: Option<usize>,
}

/// Who asks to enter a junction lane: an NPC (by index) or the ego (`npc: None`), its body
/// length (m), and since when it has waited (s; now, if it is not waiting).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Asker {
    pub npc: Option<usize>,
    pub length: f64,
    pub since: f64,
}

/// The ego as traffic sees it.
#[derive(Clone, Copy, Debug)]
pub struct EgoView {
    pub bounds: WorldBox,
    pub speed: f64,
}

impl EgoView {
    /// A standing point ego: for background traffic alone, where the ego only anchors
    /// spawning and recycling (pass no ego lanes to `step`, and nothing sees it).
    pub fn ghost(center: DVec2, heading: f64) -> Self {
        Self {
            bounds: WorldBox {
                center,
                heading,
                length: 1.0,
                width: 1.0,
            },
            speed: 0.0,
        }
    }
}

/// Background traffic: vehicles, their RNG, and scratch buffers.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Traffic {
    pub config: TrafficConfig,
    pub npcs: Vec<Npc>,
    pub time: f64,
    rng: ChaCha8Rng,
    /// NPC-NPC collisions seen so far (overlapping pairs, counted every step).
    pub npc_collisions: u64,
    /// The connector the ego driver holds a grant for (set by the expert, never by the agent).
    pub ego_grant: Option<LaneId>,
    /// The ego's next lane on its route, the distance to it (m) and the ego's speed: traffic
    /// without right of way gives way to an ego arriving on a priority connector.
    pub ego_intent: Option<(LaneId, f64, f64)>,
    /// The junction lane the ego's driver is waiting to enter and since when (s): traffic
    /// without right of way lets an ego that waited longer go first (set by the expert).
    pub ego_waiting: Option<(LaneId, f64)>,
    /// Length of the ego's body (m), as of the last step.
    pub ego_length: f64,
    #[serde(skip)]
    occupancy: Vec<Vec<Occupant>>,
    #[serde(skip)]
    cached_boxes: Vec<WorldBox>,
}

/// Lanes the ego occupies (for NPCs' leader search), with its arc length on each.
pub fn ego_lanes(map: &RoadMap, ego: &WorldBox) -> Vec<(LaneId, f64)> {
    map.lanes_at(ego.center, 0.5)
        .into_iter()
        .filter(|lp| {
            super::chassis::wrap_angle(map.lanes[lp.lane].heading(lp.s) - ego.heading).abs() < 1.0
        })
        .map(|lp| (lp.lane, lp.s))
        .collect()
}

impl Traffic {
    pub fn new(config: TrafficConfig, seed: u64) -> Self {
        Self {
            config,
            npcs: Vec::new(),
            time: 0.0,
            rng: ChaCha8Rng::seed_from_u64(seed),
            npc_collisions: 0,
            ego_grant: None,
            ego_intent: None,
            ego_waiting: None,
            ego_length: 0.0,
            occupancy: Vec::new(),
            cached_boxes: Vec::new(),
        }
    }

    /// World pose (box) of NPC `i`.
    pub fn npc_box(&self, map: &RoadMap, i: usize) -> WorldBox {
        let n = &self.npcs[i];
        let lane = &map.lanes[n.lane];
        let c = lane.center(n.s);
        let pos = super::road::offset(&c, n.lateral);
        // During a lane change the body yaws toward the new lane.
        let yaw = if n.lateral != 0.0 && n.speed > 0.5 {
            -libm::atan(n.lateral.signum() * LANE_CHANGE_RATE / n.speed)
        } else {
            0.0
        };
        WorldBox {
            center: pos,
            heading: c.heading + yaw,
            length: n.length,
            width: n.width,
        }
    }

    /// Every NPC's box: the cache kept in step with `npcs`, or computed when the cache is
    /// missing (after deserialising).
    pub fn boxes(&self, map: &RoadMap) -> std::borrow::Cow<'_, [WorldBox]> {
        if self.cached_boxes.len() == self.npcs.len() {
            std::borrow::Cow::Borrowed(&self.cached_boxes)
        } else {
            std::borrow::Cow::Owned((0..self.npcs.len()).map(|i| self.npc_box(map, i)).collect())
        }
    }

    fn refresh_boxes(&mut self, map: &RoadMap) {
        self.cached_boxes = (0..self.npcs.len()).map(|i| self.npc_box(map, i)).collect();
    }

    /// Extends `plan` to three lanes by random successor choice.
    fn extend_plan(rng: &mut ChaCha8Rng, map: &RoadMap, lane: LaneId, plan: &mut Vec<LaneId>) {
        while plan.len() < 3 {
            let last = *plan.last().unwrap_or(&lane);
            let succ = &map.lanes[last].successors;
            if succ.is_empty() {
                break;
            }
            plan.push(succ[rng.random_range(0..succ.len() as u32) as usize]);
        }
    }

    /// Places a new vehicle on a random spawn point between `min_dist` and `spawn_max` from the
    /// ego, clear of every other vehicle. Returns whether it found one.
    fn try_spawn(
        &mut self,
        map: &RoadMap,
        index: &TrafficIndex,
        ego: &EgoView,
        min_dist: f64,
    ) -> bool {
        let ego_pos = ego.bounds.center;
        let (lo, hi) = (
            min_dist * min_dist,
            self.config.spawn_max * self.config.spawn_max,
        );
        let candidates: Vec<usize> = (0..index.spawn_points.len())
            .filter(|&k| (lo..hi).contains(&(index.spawn_points[k].2 - ego_pos).length_squared()))
            .collect();
        if candidates.is_empty() {
            return false;
        }
        let boxes = self.boxes(map).into_owned();
        for _ in 0..20 {
            let k = candidates[self.rng.random_range(0..candidates.len() as u32) as usize];
            let (lane_id, s, pos) = index.spawn_points[k];
            if boxes
                .iter()
                .any(|b| (b.center - pos).length_squared() < 14.0 * 14.0)
            {
                continue;
            }
            let lane = &map.lanes[lane_id];
            let length = uniform(&mut self.rng, 4.2, 5.2);
            let speed_factor = uniform(&mut self.rng, 0.75, 1.0);
            let mut npc = Npc {
                lane: lane_id,
                s,
                lateral: 0.0,
                speed: lane.speed_limit * speed_factor * 0.8,
                accel: 0.0,
                length,
                width: uniform(&mut self.rng, 1.8, 2.1),
                speed_factor,
                plan: Vec::new(),
                granted: false,
                waiting_since: None,
                leaving: None,
                next_decision: self.time + uniform(&mut self.rng, 0.0, MOBIL_PERIOD),
            };
            Self::extend_plan(&mut self.rng, map, lane_id, &mut npc.plan);
            self.npcs.push(npc);
            let new_box = self.npc_box(map, self.npcs.len() - 1);
            self.cached_boxes.push(new_box);
            return true;
        }
        false
    }

    /// Fills the traffic around a freshly placed ego.
    pub fn populate(&mut self, map: &RoadMap, index: &TrafficIndex, ego: &EgoView) {
        self.npcs.clear();
        self.cached_boxes.clear();
        for _ in 0..self.config.vehicles {
            self.try_spawn(map, index, ego, 35.0);
        }
    }

    fn build_occupancy(&mut self, map: &RoadMap, ego: &EgoView, ego_lanes: &[(LaneId, f64)]) {
        self.occupancy.resize(map.lanes.len(), Vec::new());
        for lane in &mut self.occupancy {
            lane.clear();
        }
        for (i, n) in self.npcs.iter().enumerate() {
            let occupant = Occupant {
                s: n.s,
                speed: n.speed,
                length: n.length,
                npc: Some(i),
            };
            self.occupancy[n.lane].push(occupant);
            if let Some(old) = n.leaving {
                // Still half in the old lane: project onto it.
                let (s, _) = map.lanes[old].local(map.lanes[n.lane].position(n.s, n.lateral));
                self.occupancy[old].push(Occupant { s, ..occupant });
            }
        }
        for &(lane, s) in ego_lanes {
            self.occupancy[lane].push(Occupant {
                s,
                speed: ego.speed,
                length: ego.bounds.length,
                npc: None,
            });
        }
    }

    /// Who is on lane `l` as of the last step (nothing before the first step).
    pub fn occupants(&self, l: LaneId) -> &[Occupant] {
        self.occupancy.get(l).map_or(&[], Vec::as_slice)
    }

    /// Whether nobody but `me` is ahead of arc length `s` on `lane`: only the front vehicle of
    /// a queue asks to enter the junction. A follower granted while its leader waits would
    /// hold the grant from behind it and refuse that very leader, and neither would move.
    pub fn heads_its_queue(&self, lane: LaneId, s: f64, me: Option<usize>) -> bool {
        self.occupants(lane).iter().all(|o| o.npc == me || o.s <= s)
    }

    /// Nearest occupant ahead of arc length `s` on `lane` then along `plan`, within
    /// [`LOOKAHEAD`]: (distance between centres along the path, occupant). `me` is excluded.
    pub fn leader(
        &self,
        map: &RoadMap,
        lane: LaneId,
        s: f64,
        plan: &[LaneId],
        me: Option<usize>,
    ) -> Option<(f64, Occupant)> {
        let mut offset = 0.0;
        let mut from = s;
        for &l in core::iter::once(&lane).chain(plan) {
            let best = self
                .occupants(l)
                .iter()
                .filter(|o| o.npc != me && o.s > from)
                .min_by(|a, b| a.s.total_cmp(&b.s));
            if let Some(o) = best {
                return Some((offset + o.s - s, *o));
            }
            offset += map.lanes[l].length();
            from = f64::MIN;
            if offset - s > LOOKAHEAD {
                break;
            }
        }
        None
    }

    /// Nearest occupant behind arc length `s` on `lane` (same lane only).
    fn follower(&self, lane: LaneId, s: f64, me: Option<usize>) -> Option<Occupant> {
        self.occupants(lane)
            .iter()
            .filter(|o| o.npc != me && o.s <= s)
            .max_by(|a, b| a.s.total_cmp(&b.s))
            .copied()
    }

    /// Whether a vehicle at the end of `lane` may go on into `next` now: junction admission
    /// (no vehicle on or granted a conflicting connector, room at the exit) and, for lanes
    /// that yield at their end, a gap in the priority traffic. Anyone who has waited longer
    /// than the asker for a conflicting connector goes first.
    pub fn may_enter(
        &self,
        map: &RoadMap,
        index: &TrafficIndex,
        lane: LaneId,
        next: LaneId,
        asker: Asker,
    ) -> bool {
        let Asker {
            npc: me,
            length: my_length,
            since,
        } = asker;
        let from = &map.lanes[lane];
        let to = &map.lanes[next];
        let others = |l: LaneId| self.occupants(l).iter().filter(move |o| o.npc != me);
        let impatient = |t: f64| self.time - t > JUNCTION_PATIENCE;
        if to.junction.is_some() && from.junction.is_none() {
            let i_am_long = my_length > LONG_VEHICLE;
            for conflict in &index.conflicts[next] {
                let c = conflict.lane;
                let in_the_way = |o: &Occupant| {
                    let long = i_am_long || o.length > LONG_VEHICLE;
                    conflict
                        .clear(long)
                        .is_some_and(|clear| o.s < clear + 0.5 * o.length)
                };
                if others(c).any(in_the_way) {
                    return false;
                }
                let ego_long = self.ego_length > LONG_VEHICLE;
                if me.is_some()
                    && self.ego_grant == Some(c)
                    && conflict.clear(i_am_long || ego_long).is_some()
                {
                    return false;
                }
                let conflict_has_priority = map.lanes[c].priority;
                // A waiting ego counts with its own (wider, if long) conflict set.
                if let (Some(_), Some((wanted, t))) = (me, self.ego_waiting) {
                    let would_yield = !to.priority && !conflict_has_priority;
                    if wanted == c
                        && t < since
                        && (would_yield || impatient(t))
                        && conflict.clear(i_am_long || ego_long).is_some()
                    {
                        return false;
                    }
                }
                // Grants and queues below are between cars unless the asker is long.
                if conflict.clear(i_am_long).is_none() {
                    continue;
                }
                for (i, n) in self.npcs.iter().enumerate() {
                    if Some(i) == me || n.plan.first() != Some(&c) {
                        continue;
                    }
                    if n.granted {
                        return false;
                    }
                    if n.waiting_since.is_some_and(|t| impatient(t) && t < since) {
                        return false;
                    }
                    if to.priority {
                        continue;
                    }
                    // Without right of way: give way to priority traffic arriving within a
                    // time gap (after the patience runs out, only to traffic that could no
                    // longer stop), and to anyone who has waited longer.
                    let to_end = map.lanes[n.lane].length() - n.s;
                    let window = if impatient(since) {
                        n.speed * n.speed / (2.0 * COMFORT_DECEL) + 0.5 * n.length + 3.0
                    } else {
                        JUNCTION_TIME_GAP * n.speed + 5.0
                    };
                    let arriving = conflict_has_priority && to_end < window;
                    let earlier = n
                        .waiting_since
                        .is_some_and(|t| t < since || (t == since && me.is_none_or(|m| i < m)));
                    if arriving || (!conflict_has_priority && earlier) {
                        return false;
                    }
                }
                // An ego still approaching with right of way: a waiting ego is ordered by the
                // waiting rule above, or a standing ego a few metres from its line would hold
                // back the traffic it yields to, and each would wait for the other.
                if let (Some(_), Some((ego_next, to_end, speed)), None) =
                    (me, self.ego_intent, self.ego_waiting)
                {
                    if ego_next == c
                        && !to.priority
                        && conflict_has_priority
                        && to_end < JUNCTION_TIME_GAP * speed + 5.0
                    {
                        return false;
                    }
                }
            }
            let room = |l: LaneId| others(l).all(|o| o.s > o.length + 3.0);
            // A connector that yields at its end holds its vehicle at the yield point, not in
            // the junction: only its own start needs room.
            let exits_clear = to.yield_at_end || to.successors.iter().all(|&exit| room(exit));
            if !room(next) || !exits_clear {
                return false;
            }
        }
        if from.yield_at_end {
            // Priority traffic on the other feeders of `next`, and on their feeders, up to 60 m
            // before the merge, must be more than the merge time gap away.
            let mut frontier: Vec<(LaneId, f64)> = to
                .predecessors
                .iter()
                .filter(|&&f| f != lane)
                .map(|&f| (f, 0.0))
                .collect();
            let mut seen: Vec<LaneId> = vec![lane];
            while let Some((feeder, offset)) = frontier.pop() {
                if seen.contains(&feeder) || offset > 60.0 {
                    continue;
                }
                seen.push(feeder);
                let feeder_len = map.lanes[feeder].length();
                let near = others(feeder).any(|o| {
                    let to_merge = offset + feeder_len - o.s;
                    to_merge < 60.0 && to_merge < MERGE_TIME_GAP * o.speed.max(1.0) + 6.0
                });
                if near {
                    return false;
                }
                frontier.extend(
                    map.lanes[feeder]
                        .predecessors
                        .iter()
                        .map(|&p| (p, offset + feeder_len)),
                );
            }
            if others(next).any(|o| o.s < 4.0 + o.length) {
                return false;
            }
        }
        true
    }

    /// Desired speed at (lane, s) looking along `plan`: the driver's share of the speed limit,
    /// capped so that it can slow at [`COMFORT_DECEL`] to the curve speed √(a_lat/κ) of every
    /// point within 40 m.
    pub fn desired_speed(map: &RoadMap, lane: LaneId, s: f64, plan: &[LaneId], factor: f64) -> f64 {
        let mut v0 = map.lanes[lane].speed_limit * factor;
        for k in 0..=4 {
            let d = k as f64 * 10.0;
            let (l, s_at) = point_ahead(map, lane, s, plan, d);
            let kappa = map.lanes[l].curvature(s_at).abs();
            if kappa > 1e-4 {
                let v_curve = libm::sqrt(CURVE_LATERAL_ACCEL / kappa);
                v0 = v0.min(approach_speed(v_curve, d));
            }
        }
        v0
    }

    /// Advances every NPC by one 0.1 s step; the ego is seen through `ego` and `ego_lanes`.
    pub fn step(
        &mut self,
        map: &RoadMap,
        index: &TrafficIndex,
        ego: &EgoView,
        ego_lanes: &[(LaneId, f64)],
    ) {
        let dt = STEP_DT;
        self.ego_length = ego.bounds.length;
        self.build_occupancy(map, ego, ego_lanes);
        let n = self.npcs.len();
        let mut order: Vec<usize> = (0..n).collect();
        order.sort_by(|&a, &b| {
            let key = |i: usize| self.npcs[i].waiting_since.unwrap_or(f64::MAX);
            key(a).total_cmp(&key(b)).then(a.cmp(&b))
        });
        let mut accels = vec![0.0; n];
        for &i in &order {
            let npc = &self.npcs[i];
            let v = npc.speed;
            let v0 = Self::desired_speed(map, npc.lane, npc.s, &npc.plan, npc.speed_factor);
            let leader = self
                .leader(map, npc.lane, npc.s, &npc.plan, Some(i))
                .map(|(d, o)| (d - 0.5 * (npc.length + o.length), o.speed));
            let mut a = idm_accel(v, v0, leader);
            if let Some((&next, stop)) = npc
                .plan
                .first()
                .and_then(|n| Some((n, index.stop_point(map, npc.lane, npc.s, *n)?)))
            {
                let to_end = stop - npc.s;
                if !npc.granted
                    && to_end < admission_distance(v) + 0.5 * npc.length
                    && self.heads_its_queue(npc.lane, npc.s, Some(i))
                {
                    let since = npc.waiting_since.unwrap_or(self.time);
                    if self.may_enter(
                        map,
                        index,
                        npc.lane,
                        next,
                        Asker {
                            npc: Some(i),
                            length: npc.length,
                            since,
                        },
                    ) {
                        let npc = &mut self.npcs[i];
                        npc.granted = true;
                        npc.waiting_since = None;
                    } else {
                        let stop = idm_accel(v, v0, Some((to_end - 0.5 * npc.length - 0.5, 0.0)));
                        a = a.min(stop);
                        let time = self.time;
                        self.npcs[i].waiting_since.get_or_insert(time);
                    }
                }
            }
            accels[i] = a.clamp(-MAX_BRAKE, IDM_ACCEL);
        }
        for (i, &accel) in accels.iter().enumerate() {
            self.decide_lane_change(map, i, accel);
        }
        for (i, &accel) in accels.iter().enumerate() {
            let npc = &mut self.npcs[i];
            npc.accel = accel;
            let v_new = (npc.speed + accel * dt).max(0.0);
            npc.s += 0.5 * (npc.speed + v_new) * dt;
            npc.speed = v_new;
            let shift = LANE_CHANGE_RATE * dt;
            npc.lateral = if npc.lateral.abs() <= shift {
                0.0
            } else {
                npc.lateral - shift * npc.lateral.signum()
            };
            if npc.lateral.abs() < 1.0 {
                npc.leaving = None;
            }
            while npc.s > map.lanes[npc.lane].length() && !npc.plan.is_empty() {
                npc.s -= map.lanes[npc.lane].length();
                npc.lane = npc.plan.remove(0);
                npc.granted = false;
                npc.waiting_since = None;
                npc.leaving = None;
                Self::extend_plan(&mut self.rng, map, npc.lane, &mut npc.plan);
            }
        }
        self.time += dt;
        self.refresh_boxes(map);
        self.count_npc_collisions();
        // Recycle vehicles far from the ego (or stuck at a dead end), then top the count up.
        let ego_pos = ego.bounds.center;
        let keep: Vec<bool> = (0..n)
            .map(|i| {
                let npc = &self.npcs[i];
                (self.cached_boxes[i].center - ego_pos).length() < self.config.recycle
                    && !(npc.plan.is_empty() && npc.s >= map.lanes[npc.lane].length())
            })
            .collect();
        let mut k = 0;
        self.npcs.retain(|_| {
            k += 1;
            keep[k - 1]
        });
        let mut k = 0;
        self.cached_boxes.retain(|_| {
            k += 1;
            keep[k - 1]
        });
        while self.npcs.len() < self.config.vehicles {
            let min = self.config.spawn_min;
            if !self.try_spawn(map, index, ego, min) {
                break;
            }
        }
        // Occupancy as of the end of the step: the ego's driver decides on it before the next.
        self.build_occupancy(map, ego, ego_lanes);
    }

    /// MOBIL, every [`MOBIL_PERIOD`] per vehicle, on ordinary lanes away from their end.
    fn decide_lane_change(&mut self, map: &RoadMap, i: usize, accel: f64) {
        let npc = &self.npcs[i];
        if self.time < npc.next_decision {
            return;
        }
        self.npcs[i].next_decision = self.time + MOBIL_PERIOD;
        let npc = &self.npcs[i];
        let lane = &map.lanes[npc.lane];
        if lane.junction.is_some()
            || npc.leaving.is_some()
            || npc.speed < 2.0
            || lane.length() - npc.s < 40.0
        {
            return;
        }
        let pos = lane.position(npc.s, npc.lateral);
        for target in [lane.left, lane.right].into_iter().flatten() {
            let target_lane = &map.lanes[target];
            let (s_new, r_new) = target_lane.local(pos);
            if s_new < 5.0 || target_lane.length() - s_new < 40.0 {
                continue;
            }
            let v0 = Self::desired_speed(map, target, s_new, &[], npc.speed_factor);
            let leader = self
                .leader(map, target, s_new, &[], Some(i))
                .map(|(d, o)| (d - 0.5 * (npc.length + o.length), o.speed));
            if leader.is_some_and(|(gap, _)| gap < 2.0) {
                continue;
            }
            let a_new = idm_accel(npc.speed, v0, leader);
            let follower_after = match self.follower(target, s_new, Some(i)) {
                Some(f) => {
                    let gap = s_new - f.s - 0.5 * (npc.length + f.length);
                    if gap < 2.0 {
                        continue;
                    }
                    idm_accel(f.speed, target_lane.speed_limit, Some((gap, npc.speed)))
                }
                None => 0.0,
            };
            if mobil_accepts(accel, a_new, follower_after, 0.0) {
                let old = npc.lane;
                let npc = &mut self.npcs[i];
                npc.lane = target;
                npc.s = s_new;
                npc.lateral = r_new;
                npc.leaving = Some(old);
                npc.granted = false;
                npc.waiting_since = None;
                npc.plan.clear();
                Self::extend_plan(&mut self.rng, map, target, &mut npc.plan);
                return;
            }
        }
    }

    fn count_npc_collisions(&mut self) {
        let boxes = &self.cached_boxes;
        for a in 0..boxes.len() {
            for b in a + 1..boxes.len() {
                if boxes_overlap(&boxes[a], &boxes[b]) {
                    self.npc_collisions += 1;
                }
            }
        }
    }
}

/// Follows `lane` then `plan` for `distance` m from arc length `s`: the lane and arc length
/// reached (clamped to the end of the last lane).
pub fn point_ahead(
    map: &RoadMap,
    lane: LaneId,
    s: f64,
    plan: &[LaneId],
    distance: f64,
) -> (LaneId, f64) {
    let mut l = lane;
    let mut at = s + distance;
    for &next in plan {
        let len = map.lanes[l].length();
        if at <= len {
            break;
        }
        at -= len;
        l = next;
    }
    (l, at.min(map.lanes[l].length()))
}

/// Separating-axis test of two oriented rectangles, after a bounding-circle broad phase
/// (half of length + width bounds each box's circumradius).
pub fn boxes_overlap(a: &WorldBox, b: &WorldBox) -> bool {
    let reach = 0.5 * (a.length + a.width + b.length + b.width);
    if (a.center - b.center).length_squared() > reach * reach {
        return false;
    }
    let (ca, cb) = (a.corners(), b.corners());
    let axes = [ca[0] - ca[1], ca[0] - ca[3], cb[0] - cb[1], cb[0] - cb[3]];
    axes.iter().all(|axis| {
        let project = |c: &[DVec2; 4]| {
            c.iter().fold((f64::MAX, f64::MIN), |(lo, hi), p| {
                let x = p.dot(*axis);
                (lo.min(x), hi.max(x))
            })
        };
        let (a_lo, a_hi) = project(&ca);
        let (b_lo, b_hi) = project(&cb);
        a_hi >= b_lo && b_hi >= a_lo
    })
}
