//! What traffic derives once per map about its junctions (DESIGN.md §3 "Traffic"): which
//! connector lanes conflict (crossing, or merging into the same lane), where a lane that yields
//! first meets the priority traffic, where vehicles stop, and the spawn points along the
//! ordinary lanes.

use glam::DVec2;

use super::idm::STOP_LINE_SETBACK;
use super::road::{LaneId, RoadMap};

/// Vehicles longer than this (m) sweep a wider path through junctions (buses, trucks).
pub const LONG_VEHICLE: f64 = 7.0;

/// Two junction lanes whose paths come close. A vehicle on `lane` has cleared the conflict
/// once past `clear` (arc length on `lane`, m): `clear_car` when both vehicles are cars
/// (centrelines within 3.2 m; `None` when only long vehicles conflict), `clear_wide` when one
/// is a long vehicle (centrelines within 4.8 m).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Conflict {
    pub lane: LaneId,
    pub clear_car: Option<f64>,
    pub clear_wide: f64,
}

impl Conflict {
    /// Where the conflict is cleared for a vehicle that is long (or meets a long one).
    pub fn clear(&self, long: bool) -> Option<f64> {
        if long {
            Some(self.clear_wide)
        } else {
            self.clear_car
        }
    }
}

/// Per-map data traffic derives once: junction conflicts and spawn points.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TrafficIndex {
    /// For each lane: the junction lanes it conflicts with (empty for ordinary lanes).
    pub conflicts: Vec<Vec<Conflict>>,
    /// Candidate spawn points every 5 m along every ordinary lane: (lane, s, position).
    pub spawn_points: Vec<(LaneId, f64, DVec2)>,
    /// For lanes that yield at their end: the arc length where they first come within reach
    /// of the priority traffic they merge with. The gap must be accepted before it.
    pub yield_point: Vec<Option<f64>>,
}

impl TrafficIndex {
    /// Two connectors of one junction conflict when their centrelines come within 2.5 m of
    /// each other, or when they feed the same lane; not when they leave the same lane (they
    /// diverge, and the incoming lane already orders them). Ring lanes are excluded: yielding
    /// handles them.
    pub fn new(map: &RoadMap) -> Self {
        let n = map.lanes.len();
        let mut conflicts = vec![Vec::new(); n];
        let is_ring = |id: LaneId| {
            let l = &map.lanes[id];
            l.junction.is_some() && (l.left.is_some() || l.right.is_some())
        };
        let samples: Vec<Vec<DVec2>> = map
            .lanes
            .iter()
            .map(|l| {
                let len = l.length();
                let k = (len / 1.0).ceil().max(1.0) as usize;
                (0..=k)
                    .map(|i| l.center(len * i as f64 / k as f64).pos)
                    .collect()
            })
            .collect();
        for a in 0..n {
            let Some(ja) = map.lanes[a].junction else {
                continue;
            };
            if is_ring(a) {
                continue;
            }
            for b in 0..n {
                if a == b || map.lanes[b].junction != Some(ja) || is_ring(b) {
                    continue;
                }
                let (la, lb) = (&map.lanes[a], &map.lanes[b]);
                if la.predecessors.iter().any(|p| lb.predecessors.contains(p)) {
                    continue;
                }
                let merge = la.successors.iter().any(|s| lb.successors.contains(s));
                // Last sample of b within reach of a's path: b has cleared the conflict after it.
                let clear_within = |reach: f64| {
                    if merge {
                        return Some(lb.length() + 3.0);
                    }
                    let last_close = samples[b].iter().rposition(|q| {
                        samples[a]
                            .iter()
                            .any(|p| (*p - *q).length_squared() < reach * reach)
                    });
                    last_close.map(|k| lb.length() * k as f64 / (samples[b].len() - 1) as f64 + 3.0)
                };
                if let Some(clear_wide) = clear_within(4.8) {
                    conflicts[a].push(Conflict {
                        lane: b,
                        clear_car: clear_within(3.2),
                        clear_wide,
                    });
                }
            }
        }
        let mut spawn_points = Vec::new();
        for (id, lane) in map.lanes.iter().enumerate() {
            if lane.junction.is_some() {
                continue;
            }
            let mut s = 4.0;
            while s < lane.length() - 4.0 {
                spawn_points.push((id, s, lane.center(s).pos));
                s += 5.0;
            }
        }
        let mut yield_point = vec![None; n];
        for (id, lane) in map.lanes.iter().enumerate() {
            if !lane.yield_at_end {
                continue;
            }
            let mut priority_path: Vec<DVec2> = Vec::new();
            for &succ in &lane.successors {
                priority_path.extend(samples[succ].iter().take(12));
                // Other yielding feeders (the neighbouring entry) are mutexed as junction conflicts.
                for &feeder in &map.lanes[succ].predecessors {
                    if feeder != id && !map.lanes[feeder].yield_at_end {
                        priority_path.extend(&samples[feeder]);
                    }
                }
            }
            let reach = 3.2 * 3.2;
            let first_close = samples[id].iter().position(|p| {
                priority_path
                    .iter()
                    .any(|q| (*p - *q).length_squared() < reach)
            });
            let k = first_close.unwrap_or(samples[id].len() - 1);
            yield_point[id] = Some(lane.length() * k as f64 / (samples[id].len() - 1) as f64);
        }
        Self {
            conflicts,
            spawn_points,
            yield_point,
        }
    }

    /// Where a vehicle at arc length `s` on `lane`, heading for `next`, must hold permission to
    /// go on: the lane's end before a junction, the yield point of a merging lane. `None` when
    /// no permission is needed.
    pub fn stop_point(&self, map: &RoadMap, lane: LaneId, s: f64, next: LaneId) -> Option<f64> {
        let (from, to) = (&map.lanes[lane], &map.lanes[next]);
        if to.junction.is_some() && from.junction.is_none() {
            // Stop lines sit back from the junction so turning long vehicles can sweep past.
            Some((from.length() - STOP_LINE_SETBACK).max(s.min(from.length())))
        } else if from.yield_at_end {
            // Past the point without permission (entered the lane beyond it): stop where it is.
            self.yield_point[lane].map(|p| p.max(s - 0.1))
        } else {
            None
        }
    }
}
