//! BEV layout and colours (issue: driving world).

use dynadreamer_core::sim::bev::{self, BevRenderer, WorldBox};
use dynadreamer_core::sim::maps;
use dynadreamer_core::sim::road::{Piece, RoadMap};
use glam::DVec2;

fn pixel(frame: &[u8], size: usize, col: usize, row: usize) -> [u8; 3] {
    let k = (row * size + col) * 3;
    [frame[k], frame[k + 1], frame[k + 2]]
}

/// Pixel (col, row) of a point `ahead` m in front of the ego and `left` m to its left.
fn at(size: usize, ahead: f64, left: f64) -> (usize, usize) {
    let res = 32.0 / size as f64;
    (
        ((bev::VIEW_SIDE - left) / res) as usize,
        ((bev::VIEW_AHEAD - ahead) / res) as usize,
    )
}

/// The first straight lane of the urban map, the ego 30 m along it, the route its centreline.
fn scene(map: &RoadMap) -> (WorldBox, Vec<DVec2>) {
    let lane_id = (0..map.lanes.len())
        .find(|&i| matches!(map.lanes[i].pieces[..], [Piece::Line { length, .. }] if length > 60.0))
        .unwrap();
    let lane = &map.lanes[lane_id];
    let c = lane.center(30.0);
    let ego = WorldBox {
        center: c.pos,
        heading: c.heading,
        length: 4.6,
        width: 1.9,
    };
    let route = (0..40)
        .map(|k| lane.position(30.0 + k as f64 * 0.8, 0.0))
        .collect();
    (ego, route)
}

#[test]
fn ego_route_and_road_land_where_they_must() {
    let map = maps::urban();
    let (ego, route) = scene(&map);
    for size in [64, 128] {
        let renderer = BevRenderer::new(&map, size);
        let mut frame = Vec::new();
        renderer.render(&ego, &route, &[], &mut frame);
        assert_eq!(frame.len(), size * size * 3);
        let (c, r) = at(size, 0.0, 0.0);
        assert_eq!(
            pixel(&frame, size, c, r),
            bev::COLOR_EGO,
            "ego centre at {size}"
        );
        let (c, r) = at(size, 2.0, 0.6);
        assert_eq!(
            pixel(&frame, size, c, r),
            bev::COLOR_EGO,
            "inside the ego box at {size}"
        );
        let (c, r) = at(size, 3.3, 0.0);
        assert_eq!(
            pixel(&frame, size, c, r),
            bev::COLOR_ROUTE,
            "route just ahead at {size}"
        );
        let (c, r) = at(size, 15.0, 0.0);
        assert_eq!(
            pixel(&frame, size, c, r),
            bev::COLOR_ROUTE,
            "route far ahead at {size}"
        );
        let (c, r) = at(size, -6.0, 0.0);
        assert_eq!(
            pixel(&frame, size, c, r),
            bev::COLOR_ROAD,
            "road behind (no route) at {size}"
        );
        let (c, r) = at(size, 8.0, -1.2);
        assert_eq!(
            pixel(&frame, size, c, r),
            bev::COLOR_ROAD,
            "road beside the route at {size}"
        );
        // 15 m to the right of a lane there is no road (the map has no parallel street there).
        let (c, r) = at(size, 0.0, -15.5);
        assert_eq!(
            pixel(&frame, size, c, r),
            bev::COLOR_BACKGROUND,
            "off-road at {size}"
        );
    }
}

#[test]
fn heading_up_after_a_ninety_degree_turn() {
    // Two identical scenes, one rotated by 90°: the frames are identical.
    let lane = |heading: f64| {
        let path = vec![Piece::Line {
            start: DVec2::ZERO,
            heading,
            length: 80.0,
        }];
        let mut l = dynadreamer_core::sim::road::Lane::new(path, 3.5, 10.0);
        l.successors = vec![0];
        l
    };
    let frames: Vec<Vec<u8>> = [0.0, std::f64::consts::FRAC_PI_2]
        .iter()
        .map(|&h| {
            let mut l = lane(h);
            // A one-lane loop is not needed for rendering: drop the self link.
            l.successors.clear();
            let map = RoadMap::new("strip", vec![l], vec![0]).unwrap();
            let dir = DVec2::new(h.cos(), h.sin());
            let ego = WorldBox {
                center: dir * 40.0,
                heading: h,
                length: 4.0,
                width: 1.8,
            };
            let npc = WorldBox {
                center: dir * 50.0,
                heading: h,
                length: 4.0,
                width: 1.8,
            };
            let mut frame = Vec::new();
            BevRenderer::new(&map, 128).render(&ego, &[], &[npc], &mut frame);
            frame
        })
        .collect();
    let differing = frames[0]
        .chunks(3)
        .zip(frames[1].chunks(3))
        .filter(|(a, b)| a != b)
        .count();
    assert!(
        differing < 128 * 2,
        "{differing} pixels differ between the two headings"
    );
    // The road runs vertically through the centre column, the NPC 10 m ahead is green.
    let (c, r) = at(128, 10.0, 0.0);
    assert_eq!(pixel(&frames[1], 128, c, r), bev::COLOR_VEHICLE);
    let (c, r) = at(128, 18.0, 0.0);
    assert_eq!(pixel(&frames[1], 128, c, r), bev::COLOR_ROAD);
    let (c, r) = at(128, 0.0, 6.0);
    assert_eq!(pixel(&frames[1], 128, c, r), bev::COLOR_BACKGROUND);
}

#[test]
fn sixty_four_and_one_twenty_eight_show_the_same_field_of_view() {
    let map = maps::urban();
    let (ego, route) = scene(&map);
    let npc = WorldBox {
        center: ego.center + DVec2::new(ego.heading.cos(), ego.heading.sin()) * 12.0,
        ..ego
    };
    let shares: Vec<[f64; 3]> = [64usize, 128]
        .iter()
        .map(|&size| {
            let mut frame = Vec::new();
            BevRenderer::new(&map, size).render(&ego, &route, &[npc], &mut frame);
            let count = |color: [u8; 3]| {
                frame.chunks(3).filter(|p| *p == color).count() as f64 / (size * size) as f64
            };
            [
                count(bev::COLOR_EGO),
                count(bev::COLOR_VEHICLE),
                count(bev::COLOR_ROUTE),
            ]
        })
        .collect();
    for (k, (&a, &b)) in shares[0].iter().zip(&shares[1]).enumerate() {
        assert!(
            a > 0.0 && (a - b).abs() < 0.25 * b,
            "layer {k}: {a} at 64 vs {b} at 128"
        );
    }
}
