//! The ego's clearance to traffic: how far it could drive straight on before its box, widened
//! by a side margin, meets another vehicle's box, and, at a collision, where the other vehicle
//! was. The world model's clearance head regresses the first (`wm::model`, DEVIATIONS.md #21)
//! and imagination's collision rule reads that head, as the lane rule reads the lateral
//! deviation; evaluation reports the second (`eval`, "collision geometry").

use glam::DVec2;

use crate::sim::bev::WorldBox;
use crate::sim::env::{ego_box, DrivingEnv};
use crate::sim::traffic::boxes_overlap;

/// The farthest clearance measured (m); anything beyond reads as this. Within the BEV's 20 m
/// ahead of the ego's centre, and the distance it needs to stop from 11 m/s (the urban v_des)
/// at 4 m/s².
pub const CLEARANCE_RANGE: f64 = 15.0;
/// Widening of the ego's swept box on each side (m), so that a vehicle about to cut in counts
/// while one passing in the next lane (about 1.7 m away) does not.
pub const SIDE_MARGIN: f64 = 0.25;
/// The precision the world model's head is wanted to read the clearance at, in units of the
/// range: a metre, which costs as much as a quarter metre of lateral deviation.
pub const CLEARANCE_PRECISION: f32 = 1.0 / 15.0;
/// Bisection steps of [`clearance_ahead`]: 15 m / 2¹² ≈ 3.7 mm.
const BISECTIONS: usize = 12;

/// The ego's box lengthened forwards by `reach` m and widened by [`SIDE_MARGIN`] each side.
fn swept(ego: &WorldBox, reach: f64) -> WorldBox {
    let forward = crate::util::unit(ego.heading);
    WorldBox {
        center: ego.center + forward * (0.5 * reach),
        heading: ego.heading,
        length: ego.length + reach,
        width: ego.width + 2.0 * SIDE_MARGIN,
    }
}

/// The distance (m, in [0, [`CLEARANCE_RANGE`]]) the ego's widened box can sweep straight
/// ahead before it overlaps one of `others`: 0 when it already does, the range when nothing is
/// in the way. The swept boxes are nested, so the first contact is found by bisection.
pub fn clearance_ahead(ego: &WorldBox, others: &[WorldBox]) -> f64 {
    let far = swept(ego, CLEARANCE_RANGE);
    others
        .iter()
        .filter(|other| boxes_overlap(&far, other))
        .map(|other| {
            if boxes_overlap(&swept(ego, 0.0), other) {
                return 0.0;
            }
            let (mut clear, mut blocked) = (0.0, CLEARANCE_RANGE);
            for _ in 0..BISECTIONS {
                let mid = 0.5 * (clear + blocked);
                if boxes_overlap(&swept(ego, mid), other) {
                    blocked = mid;
                } else {
                    clear = mid;
                }
            }
            clear
        })
        .fold(CLEARANCE_RANGE, f64::min)
}

/// The clearance of a running `env` divided by [`CLEARANCE_RANGE`] (in [0, 1]); None before
/// `reset`.
pub fn clearance_feature(env: &DrivingEnv) -> Option<f32> {
    let (chassis, world) = (env.chassis()?, env.world()?);
    let others = world.traffic.boxes(env.map());
    Some((clearance_ahead(&ego_box(chassis), &others) / CLEARANCE_RANGE) as f32)
}

/// Where the other vehicle of a collision was, seen from the ego.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CollisionSide {
    /// Its centre within 45° of the ego's heading: the ego ran into it.
    Front,
    /// Its centre more than 135° from the ego's heading: it ran into the ego.
    Rear,
    /// Anything else: a crossing or cutting-in vehicle.
    Side,
}

/// The side of the first of `others` that overlaps `ego`, from the bearing of its centre;
/// None when none overlaps.
pub fn collision_side(ego: &WorldBox, others: &[WorldBox]) -> Option<CollisionSide> {
    let other = others.iter().find(|other| boxes_overlap(ego, other))?;
    let offset =
        (other.center - ego.center).rotate(DVec2::new(ego.heading.cos(), -ego.heading.sin()));
    let bearing = offset.y.atan2(offset.x).abs();
    Some(if bearing < std::f64::consts::FRAC_PI_4 {
        CollisionSide::Front
    } else if bearing > 3.0 * std::f64::consts::FRAC_PI_4 {
        CollisionSide::Rear
    } else {
        CollisionSide::Side
    })
}

/// [`collision_side`] in a running `env`.
pub fn env_collision_side(env: &DrivingEnv) -> Option<CollisionSide> {
    let (chassis, world) = (env.chassis()?, env.world()?);
    collision_side(&ego_box(chassis), &world.traffic.boxes(env.map()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn car(x: f64, y: f64, heading: f64) -> WorldBox {
        WorldBox {
            center: DVec2::new(x, y),
            heading,
            length: 4.0,
            width: 1.8,
        }
    }

    #[test]
    fn clearance_is_the_gap_between_bumpers_for_a_car_straight_ahead() {
        let ego = car(0.0, 0.0, 0.0);
        // Bumpers at x = 2 and x = 8 − 2 = 6: a 4 m gap.
        let gap = clearance_ahead(&ego, &[car(8.0, 0.0, 0.0)]);
        assert!((gap - 4.0).abs() < 0.01, "{gap}");
        // Rotating the whole scene changes nothing.
        let turn = 0.7_f64;
        let rotate = |b: WorldBox| WorldBox {
            center: b.center.rotate(DVec2::new(turn.cos(), turn.sin())),
            heading: b.heading + turn,
            ..b
        };
        let turned = clearance_ahead(&rotate(ego), &[rotate(car(8.0, 0.0, 0.0))]);
        assert!((turned - gap).abs() < 0.01, "{turned} vs {gap}");
    }

    #[test]
    fn clearance_ignores_the_next_lane_and_traffic_behind_and_reads_zero_at_contact() {
        let ego = car(0.0, 0.0, 0.0);
        let next_lane = car(5.0, 3.5, std::f64::consts::PI);
        let behind = car(-7.0, 0.0, 0.0);
        let far = car(30.0, 0.0, 0.0);
        const { assert!(30.0 - 4.0 > CLEARANCE_RANGE) };
        assert_eq!(
            clearance_ahead(&ego, &[next_lane, behind, far]),
            CLEARANCE_RANGE
        );
        // A car 0.2 m beside the ego is inside the side margin.
        assert_eq!(clearance_ahead(&ego, &[car(0.0, 2.0, 0.0)]), 0.0);
        // The nearest of several counts.
        let gap = clearance_ahead(&ego, &[car(12.0, 0.0, 0.0), car(9.0, 0.5, 0.0)]);
        assert!((gap - 5.0).abs() < 0.01, "{gap}");
    }

    #[test]
    fn collision_side_reads_the_bearing_of_the_other_vehicle() {
        let ego = car(0.0, 0.0, 1.0);
        let at = |forward: f64, left: f64| {
            let (s, c) = (1.0_f64.sin(), 1.0_f64.cos());
            car(forward * c - left * s, forward * s + left * c, 1.0)
        };
        assert_eq!(
            collision_side(&ego, &[at(3.5, 0.3)]),
            Some(CollisionSide::Front)
        );
        assert_eq!(
            collision_side(&ego, &[at(-3.5, -0.3)]),
            Some(CollisionSide::Rear)
        );
        assert_eq!(
            collision_side(&ego, &[at(1.0, 1.7)]),
            Some(CollisionSide::Side)
        );
        assert_eq!(collision_side(&ego, &[at(6.0, 0.0)]), None);
    }
}
