//! Lanes, the curvilinear frame, the lane graph and the two maps (issue: driving world).

use dynadreamer_core::sim::maps;
use dynadreamer_core::sim::road::{Lane, Piece, RoadMap};
use glam::DVec2;

/// Lanes that some lane of `starts` cannot reach.
fn unreachable(map: &RoadMap, starts: impl Iterator<Item = usize>) -> Vec<usize> {
    let n = map.lanes.len();
    let mut missing = vec![false; n];
    for start in starts {
        let reach = map.reachable_from(start);
        (0..n).for_each(|i| missing[i] |= !reach[i]);
    }
    (0..n).filter(|&i| missing[i]).collect()
}

#[test]
fn both_maps_build_and_every_lane_is_reachable() {
    // Urban: strongly connected. Highway: the outer carriageway, its ramps and the town are;
    // the inner carriageway is a closed loop of its own (joining it needs an overpass).
    let highway = maps::highway();
    let inner: Vec<usize> = (0..highway.lanes.len())
        .filter(|&i| highway.lanes[i].successors == [i])
        .collect();
    assert_eq!(inner.len(), 3);
    let urban = maps::urban();
    assert_eq!(
        unreachable(&urban, 0..urban.lanes.len()),
        Vec::<usize>::new()
    );
    let outer_and_town = (0..highway.lanes.len()).filter(|i| !inner.contains(i));
    assert_eq!(unreachable(&highway, outer_and_town), inner);
    for &lane in &inner {
        assert!(highway.reachable_from(lane).iter().filter(|&&r| r).count() == 3);
    }
    for map in [maps::urban(), highway] {
        let n = map.lanes.len();
        for (id, lane) in map.lanes.iter().enumerate() {
            assert!(
                !lane.successors.is_empty(),
                "{}: lane {id} is a dead end",
                map.name
            );
        }
        let (lo, hi) = map.bounds();
        println!(
            "{}: {} lanes, {:.0} × {:.0} m",
            map.name,
            n,
            hi.x - lo.x,
            hi.y - lo.y
        );
    }
}

#[test]
fn map_description_round_trips_and_bad_files_are_rejected() {
    let map = maps::urban();
    let text = map.to_toml();
    let back = RoadMap::from_toml(&text).unwrap();
    assert_eq!(back.lanes.len(), map.lanes.len());
    assert_eq!(back.lanes[5].successors, map.lanes[5].successors);
    let err = RoadMap::from_toml("name = \"x\"\nspawn_lanes = []\nlanes = []\n")
        .unwrap_err()
        .to_string();
    assert!(err.contains("at least one lane"), "{err}");
    let err = RoadMap::from_toml(&text.replacen("width = 3.5", "width = -1.0", 1))
        .unwrap_err()
        .to_string();
    assert!(err.contains("width"), "{err}");
    let err =
        RoadMap::from_toml(&text.replacen("name = \"urban\"", "name = \"urban\"\nbogus = 1", 1))
            .unwrap_err()
            .to_string();
    assert!(err.contains("bogus"), "{err}");
}

#[test]
fn curvilinear_frame_inverts_on_every_piece_type() {
    let pieces = [
        Piece::Line {
            start: DVec2::new(3.0, -2.0),
            heading: 0.7,
            length: 40.0,
        },
        Piece::Arc {
            start: DVec2::new(0.0, 0.0),
            heading: -1.0,
            curvature: 1.0 / 25.0,
            length: 60.0,
        },
        Piece::Arc {
            start: DVec2::new(10.0, 5.0),
            heading: 2.0,
            curvature: -1.0 / 40.0,
            length: 90.0,
        },
        Piece::Clothoid {
            start: DVec2::new(-5.0, 8.0),
            heading: 0.3,
            k0: 0.0,
            k1: 1.0 / 30.0,
            length: 50.0,
        },
    ];
    for piece in pieces {
        let lane = Lane::new(vec![piece], 3.5, 10.0);
        for i in 0..=40 {
            for r in [-1.7, -0.6, 0.0, 0.9, 1.7] {
                let s = lane.length() * i as f64 / 40.0;
                let (s2, r2) = lane.local(lane.position(s, r));
                assert!(
                    (s - s2).abs() < 1e-6 && (r - r2).abs() < 1e-6,
                    "{piece:?}: ({s}, {r}) -> ({s2}, {r2})"
                );
            }
        }
    }
}

mod properties {
    use super::*;
    use proptest::prelude::*;

    fn piece() -> impl Strategy<Value = Piece> {
        let start = (-200.0..200.0f64, -200.0..200.0f64).prop_map(|(x, y)| DVec2::new(x, y));
        let heading = -3.1..3.1f64;
        prop_oneof![
            (start.clone(), heading.clone(), 1.0..120.0f64).prop_map(|(start, heading, length)| {
                Piece::Line {
                    start,
                    heading,
                    length,
                }
            }),
            // Radii from 10 m, arcs up to 300° (a roundabout ring segment is far less).
            (
                start.clone(),
                heading.clone(),
                10.0..300.0f64,
                prop::bool::ANY,
                0.05..0.83f64
            )
                .prop_map(|(start, heading, radius, left, turns)| {
                    let curvature = if left { 1.0 } else { -1.0 } / radius;
                    Piece::Arc {
                        start,
                        heading,
                        curvature,
                        length: turns * std::f64::consts::TAU * radius,
                    }
                }),
            (start, heading, -0.04..0.04f64, -0.04..0.04f64, 5.0..80.0f64).prop_map(
                |(start, heading, k0, k1, length)| Piece::Clothoid {
                    start,
                    heading,
                    k0,
                    k1,
                    length
                }
            ),
        ]
    }

    proptest! {
        #[test]
        fn local_inverts_position(piece in piece(), t in 0.0..1.0f64, r in -1.75..1.75f64) {
            let lane = Lane::new(vec![piece], 3.5, 10.0);
            let s = t * lane.length();
            let (s2, r2) = lane.local(lane.position(s, r));
            prop_assert!((s - s2).abs() < 1e-6 && (r - r2).abs() < 1e-6, "({}, {}) -> ({}, {})", s, r, s2, r2);
        }

        #[test]
        fn every_lane_of_both_maps_inverts(pick in 0usize..10_000, t in 0.0..1.0f64, r in -1.7..1.7f64) {
            for map in [maps::urban(), maps::highway()] {
                let lane = &map.lanes[pick % map.lanes.len()];
                let s = t * lane.length();
                let (s2, r2) = lane.local(lane.position(s, r));
                prop_assert!((s - s2).abs() < 1e-6 && (r - r2).abs() < 1e-6, "{} lane {}: ({}, {}) -> ({}, {})", map.name, pick % map.lanes.len(), s, r, s2, r2);
            }
        }
    }
}
