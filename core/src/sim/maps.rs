//! The two scenarios of the paper (Section VI-A; DESIGN.md §3 "Road network"), built in code:
//! - `urban` (Town03 class, about 400 × 400 m): a 4 × 4 grid whose interior holds three 4-way
//!   junctions of 2-lane-per-direction arterials and a 2-lane roundabout, T-junctions along
//!   the border, and curved streets round the corners;
//! - `highway` (Town04 class): a closed dual carriageway loop with 3 lanes per direction and
//!   200-250 m curves, an off-ramp and an on-ramp into a small town of four junctions.
//!
//! Right-hand traffic. Roads are built from a reference centreline; forward lanes lie to its
//! right, backward lanes run the reversed centreline. Junctions are filled with connector lanes
//! (line-arc-line fillets) for every allowed movement; the roundabout circulates
//! counter-clockwise on two ring lanes.

use glam::DVec2;

use super::road::{Lane, LaneId, MapError, Marking, Piece, RoadMap};
use crate::util::unit;
use core::f64::consts::{FRAC_PI_2, PI};

/// Lane width (m).
pub const LANE_WIDTH: f64 = 3.5;
/// Speed limits (m/s).
pub const URBAN_SPEED: f64 = 14.0;
pub const HIGHWAY_SPEED: f64 = 25.0;

fn left_normal(h: f64) -> DVec2 {
    DVec2::new(-libm::sin(h), libm::cos(h))
}

/// The piece reversed: same curve, travelled the other way.
fn reverse_piece(p: &Piece) -> Piece {
    let end = p.end();
    match *p {
        Piece::Line { length, .. } => Piece::Line {
            start: end.pos,
            heading: end.heading + PI,
            length,
        },
        Piece::Arc {
            curvature, length, ..
        } => Piece::Arc {
            start: end.pos,
            heading: end.heading + PI,
            curvature: -curvature,
            length,
        },
        Piece::Clothoid { k0, k1, length, .. } => Piece::Clothoid {
            start: end.pos,
            heading: end.heading + PI,
            k0: -k1,
            k1: -k0,
            length,
        },
    }
}

pub fn reverse_path(path: &[Piece]) -> Vec<Piece> {
    path.iter().rev().map(reverse_piece).collect()
}

/// The path shifted `d` m to the left (negative: right). Lines and arcs offset exactly.
pub fn offset_path(path: &[Piece], d: f64) -> Vec<Piece> {
    path.iter()
        .map(|p| match *p {
            Piece::Line {
                start,
                heading,
                length,
            } => Piece::Line {
                start: start + left_normal(heading) * d,
                heading,
                length,
            },
            Piece::Arc {
                start,
                heading,
                curvature,
                length,
            } => Piece::Arc {
                start: start + left_normal(heading) * d,
                heading,
                curvature: curvature / (1.0 - curvature * d),
                length: length * (1.0 - curvature * d),
            },
            Piece::Clothoid { .. } => {
                panic!("clothoids are not offset exactly; use them on single lanes")
            }
        })
        .collect()
}

/// Splits a path of lines and arcs at the given arc lengths (sorted, inside the path).
pub fn split_path(path: &[Piece], cuts: &[f64]) -> Vec<Vec<Piece>> {
    let mut sections = vec![Vec::new()];
    let mut s0 = 0.0;
    let mut cuts = cuts.iter().copied().peekable();
    for piece in path {
        let len = piece.length();
        let mut u = 0.0;
        while let Some(&cut) = cuts.peek() {
            if cut >= s0 + len - 1e-9 {
                break;
            }
            cuts.next();
            let at = cut - s0;
            if at > u + 1e-9 {
                sections.last_mut().unwrap().push(sub_piece(piece, u, at));
            }
            sections.push(Vec::new());
            u = at;
        }
        if len > u + 1e-9 {
            sections.last_mut().unwrap().push(sub_piece(piece, u, len));
        }
        s0 += len;
    }
    sections
}

fn sub_piece(p: &Piece, u0: f64, u1: f64) -> Piece {
    let c = p.point(u0);
    match *p {
        Piece::Line { .. } => Piece::Line {
            start: c.pos,
            heading: c.heading,
            length: u1 - u0,
        },
        Piece::Arc { curvature, .. } => Piece::Arc {
            start: c.pos,
            heading: c.heading,
            curvature,
            length: u1 - u0,
        },
        Piece::Clothoid { .. } => panic!("split_path handles lines and arcs"),
    }
}

/// Follows a chain of (kind, value) instructions from a start pose: `line(length)` and
/// `arc(radius, angle)` with a signed angle (positive turns left).
pub struct PathBuilder {
    pieces: Vec<Piece>,
    pos: DVec2,
    heading: f64,
}

impl PathBuilder {
    pub fn new(pos: DVec2, heading: f64) -> Self {
        Self {
            pieces: Vec::new(),
            pos,
            heading,
        }
    }

    pub fn line(self, length: f64) -> Self {
        if length > 1e-9 {
            let p = Piece::Line {
                start: self.pos,
                heading: self.heading,
                length,
            };
            self.advance(p)
        } else {
            self
        }
    }

    pub fn arc(self, radius: f64, angle: f64) -> Self {
        if angle.abs() > 1e-12 {
            let p = Piece::Arc {
                start: self.pos,
                heading: self.heading,
                curvature: angle.signum() / radius,
                length: radius * angle.abs(),
            };
            self.advance(p)
        } else {
            self
        }
    }

    /// A reverse-curve lateral shift of `shift` m (positive left) on arcs of `radius`.
    pub fn shift(self, shift: f64, radius: f64) -> Self {
        let angle = libm::acos(1.0 - shift.abs() / (2.0 * radius));
        let sign = shift.signum();
        self.arc(radius, sign * angle).arc(radius, -sign * angle)
    }

    fn advance(mut self, p: Piece) -> Self {
        let end = p.end();
        self.pos = end.pos;
        self.heading = end.heading;
        self.pieces.push(p);
        self
    }

    pub fn end(&self) -> (DVec2, f64) {
        (self.pos, self.heading)
    }

    pub fn build(self) -> Vec<Piece> {
        self.pieces
    }
}

/// Line-arc-line fillet from pose (p0, h0) to pose (p1, h1): the connector of a junction
/// movement. Straight when the headings agree.
pub fn fillet(p0: DVec2, h0: f64, p1: DVec2, h1: f64) -> Vec<Piece> {
    let turn = super::chassis::wrap_angle(h1 - h0);
    if turn.abs() < 1e-3 {
        let length = (p1 - p0).length();
        return vec![Piece::Line {
            start: p0,
            heading: h0,
            length,
        }];
    }
    let (d0, d1) = (unit(h0), unit(h1));
    // Intersection Q = p0 + t·d0 = p1 − u·d1.
    let denom = d0.perp_dot(d1);
    let w = p1 - p0;
    let t = w.perp_dot(d1) / denom;
    let u = d0.perp_dot(w) / denom;
    let tan_half = libm::tan(0.5 * turn.abs());
    let radius = t.min(u) / tan_half;
    let tangent = radius * tan_half;
    PathBuilder::new(p0, h0)
        .line(t - tangent)
        .arc(radius, turn)
        .line(u - tangent)
        .build()
}

/// The lanes of one road arm where it meets a junction.
#[derive(Clone, Debug, Default)]
struct Arm {
    /// Lanes arriving at the junction, innermost (leftmost) first.
    incoming: Vec<LaneId>,
    /// Lanes leaving it, innermost first.
    outgoing: Vec<LaneId>,
}

/// Builds a lane graph road by road.
struct Builder {
    lanes: Vec<Lane>,
    arms: Vec<Vec<Arm>>,
    junctions: usize,
}

impl Builder {
    fn new(nodes: usize) -> Self {
        Self {
            lanes: Vec::new(),
            arms: vec![Vec::new(); nodes],
            junctions: 0,
        }
    }

    fn push(&mut self, lane: Lane) -> LaneId {
        self.lanes.push(lane);
        self.lanes.len() - 1
    }

    /// Adds the lanes of one carriageway along `path`, `count` lanes to the right of it starting
    /// `inset` m from it. Returns the lane ids, innermost first.
    /// The innermost lane's left line (centre line or median edge) and the outermost lane's
    /// right line (road edge) are solid, lines between lanes dashed.
    fn carriageway(&mut self, path: &[Piece], count: usize, inset: f64, speed: f64) -> Vec<LaneId> {
        let ids: Vec<LaneId> = (0..count)
            .map(|i| {
                let mut lane = Lane::new(
                    offset_path(path, -(inset + (i as f64 + 0.5) * LANE_WIDTH)),
                    LANE_WIDTH,
                    speed,
                );
                lane.marking_left = if i == 0 {
                    Marking::Solid
                } else {
                    Marking::Dashed
                };
                lane.marking_right = if i + 1 == count {
                    Marking::Solid
                } else {
                    Marking::Dashed
                };
                self.push(lane)
            })
            .collect();
        for pair in ids.windows(2) {
            self.lanes[pair[0]].right = Some(pair[1]);
            self.lanes[pair[1]].left = Some(pair[0]);
        }
        ids
    }

    /// A two-way road from node `a` to node `b` along `path`.
    fn road(
        &mut self,
        a: usize,
        b: usize,
        path: &[Piece],
        forward: usize,
        backward: usize,
        speed: f64,
    ) {
        let fwd = self.carriageway(path, forward, 0.0, speed);
        let bwd = self.carriageway(&reverse_path(path), backward, 0.0, speed);
        self.arms[b].push(Arm {
            incoming: fwd.clone(),
            outgoing: bwd.clone(),
        });
        self.arms[a].push(Arm {
            incoming: bwd,
            outgoing: fwd,
        });
    }

    fn link(&mut self, from: LaneId, to: LaneId) {
        if !self.lanes[from].successors.contains(&to) {
            self.lanes[from].successors.push(to);
        }
    }

    fn connector(&mut self, from: LaneId, to: LaneId, junction: usize) -> LaneId {
        let a = self.lanes[from].center(self.lanes[from].length());
        let b = self.lanes[to].center(0.0);
        let speed = self.lanes[from].speed_limit.min(self.lanes[to].speed_limit);
        let mut lane = Lane::new(
            fillet(a.pos, a.heading, b.pos, b.heading),
            LANE_WIDTH,
            speed,
        );
        lane.marking_left = Marking::None;
        lane.marking_right = Marking::None;
        lane.junction = Some(junction);
        let id = self.push(lane);
        self.link(from, id);
        self.link(id, to);
        id
    }

    /// Fills node `node` with connectors: straight lane i → lane i, right turns from the
    /// outermost lane, left turns from the innermost, no U-turns. Straight movements on the
    /// major road have right of way: the road with more lanes, or at a tie the one closer to
    /// the x axis; at a T-junction only the through road goes straight.
    fn junction(&mut self, node: usize) {
        let junction = self.junctions;
        self.junctions += 1;
        let arms = self.arms[node].clone();
        let first = self.lanes.len();
        for (i, from) in arms.iter().enumerate() {
            let Some(&first_in) = from.incoming.first() else {
                continue;
            };
            let lane_in = &self.lanes[first_in];
            let h_in = lane_in.heading(lane_in.length());
            for (j, to) in arms.iter().enumerate() {
                if i == j || to.outgoing.is_empty() {
                    continue;
                }
                let h_out = self.lanes[to.outgoing[0]].heading(0.0);
                let turn = super::chassis::wrap_angle(h_out - h_in);
                let (n_in, n_out) = (from.incoming.len(), to.outgoing.len());
                if turn.abs() < 0.5 {
                    for k in 0..n_in {
                        self.connector(from.incoming[k], to.outgoing[k.min(n_out - 1)], junction);
                    }
                } else if turn < 0.0 {
                    self.connector(from.incoming[n_in - 1], to.outgoing[n_out - 1], junction);
                } else {
                    self.connector(from.incoming[0], to.outgoing[0], junction);
                }
            }
        }
        let straight = |b: &Self, id: LaneId| {
            let l = &b.lanes[id];
            super::chassis::wrap_angle(l.heading(l.length()) - l.heading(0.0)).abs() < 0.5
        };
        let lanes_in = |b: &Self, id: LaneId| {
            let from = (0..b.lanes.len()).find(|&p| b.lanes[p].successors.contains(&id));
            arms.iter()
                .find(|a| from.is_some_and(|f| a.incoming.contains(&f)))
                .map_or(0, |a| a.incoming.len())
        };
        let straights: Vec<LaneId> = (first..self.lanes.len())
            .filter(|&id| straight(self, id))
            .collect();
        let most = straights
            .iter()
            .map(|&id| lanes_in(self, id))
            .max()
            .unwrap_or(0);
        let x_aligned = |b: &Self, id: LaneId| libm::cos(b.lanes[id].heading(0.0)).abs() > 0.7;
        let majors: Vec<LaneId> = straights
            .iter()
            .copied()
            .filter(|&id| lanes_in(self, id) == most)
            .collect();
        let any_x = majors.iter().any(|&id| x_aligned(self, id));
        let any_y = majors.iter().any(|&id| !x_aligned(self, id));
        for id in majors {
            self.lanes[id].priority = !(any_x && any_y) || x_aligned(self, id);
        }
    }

    /// A counter-clockwise two-lane roundabout at `centre` whose ring centreline has radius
    /// `radius`; arms must already be registered at `node`, pointing at the centre.
    fn roundabout(&mut self, node: usize, centre: DVec2, radius: f64, speed: f64) {
        let junction = self.junctions;
        self.junctions += 1;
        let arms = self.arms[node].clone();
        // Each arm splits the ring at an exit angle (before the arm) and an entry angle (after).
        let mut cuts: Vec<(f64, usize, bool)> = Vec::new();
        let spread = 0.42;
        for (k, arm) in arms.iter().enumerate() {
            let lane = &self.lanes[arm.incoming[0]];
            let end = lane.center(lane.length()).pos;
            let angle = libm::atan2(end.y - centre.y, end.x - centre.x);
            // The incoming lanes lie counter-clockwise of the arm's axis.
            let axis = angle - 0.5 * LANE_WIDTH / (end - centre).length();
            cuts.push((axis - spread, k, false));
            cuts.push((axis + spread, k, true));
        }
        cuts.sort_by(|a, b| a.0.total_cmp(&b.0));
        let n = cuts.len();
        // ring[c] = [inner, outer] lanes from cut c to cut c+1.
        let mut ring: Vec<[LaneId; 2]> = Vec::new();
        for c in 0..n {
            let (a0, a1) = (
                cuts[c].0,
                if c + 1 < n {
                    cuts[c + 1].0
                } else {
                    cuts[0].0 + 2.0 * PI
                },
            );
            let ids = [radius - 0.5 * LANE_WIDTH, radius + 0.5 * LANE_WIDTH].map(|r| {
                let start = centre + unit(a0) * r;
                let mut lane = Lane::new(
                    vec![Piece::Arc {
                        start,
                        heading: a0 + FRAC_PI_2,
                        curvature: 1.0 / r,
                        length: r * (a1 - a0),
                    }],
                    LANE_WIDTH,
                    speed,
                );
                lane.junction = Some(junction);
                lane.marking_left = Marking::Dashed;
                lane.marking_right = Marking::Dashed;
                self.push(lane)
            });
            self.lanes[ids[0]].right = Some(ids[1]);
            self.lanes[ids[1]].left = Some(ids[0]);
            self.lanes[ids[0]].marking_left = Marking::Solid;
            self.lanes[ids[1]].marking_right = Marking::Solid;
            ring.push(ids);
        }
        for c in 0..n {
            let next = (c + 1) % n;
            self.link(ring[c][0], ring[next][0]);
            self.link(ring[c][1], ring[next][1]);
        }
        for (c, &(_, k, entry)) in cuts.iter().enumerate() {
            let arm = &arms[k];
            if entry {
                // Entering traffic joins the outer ring lane that starts at this cut.
                for &lane in &arm.incoming {
                    let entry = self.connector(lane, ring[c][1], junction);
                    self.lanes[entry].yield_at_end = true;
                }
            } else {
                // Exits leave from the outer ring lane that ends at this cut.
                let before = ring[(c + n - 1) % n][1];
                for &lane in arm.outgoing.iter().take(1) {
                    self.connector(before, lane, junction);
                }
            }
        }
    }

    fn finish(self, name: &str) -> Result<RoadMap, MapError> {
        let spawn: Vec<LaneId> = (0..self.lanes.len())
            .filter(|&i| self.lanes[i].junction.is_none())
            .collect();
        RoadMap::new(name, self.lanes, spawn)
    }
}

/// How far the urban map's border T-junctions reach along their arms (m; 12 elsewhere). An
/// arterial ends at each of them, so its outer lane must turn right, onto a one-lane street
/// whose oncoming traffic stands at the junction's edge. A 12 m reach leaves that turn a
/// 6.75 m radius, tighter than a bus can steer (the Fusorosa's 5.63 m wheelbase at its 36°
/// lock turns on 7.7 m): it swings into the oncoming lane. 18 m gives 12.75 m.
pub const BORDER_JUNCTION_REACH: f64 = 18.0;

/// The urban map (Town03 class).
pub fn urban() -> RoadMap {
    // Node grid: 4 × 4 at 120 m spacing, corners replaced by curved streets.
    let coords = [-180.0, -60.0, 60.0, 180.0];
    let node = |i: usize, j: usize| i * 4 + j;
    let pos = |i: usize, j: usize| DVec2::new(coords[i], coords[j]);
    let roundabout = node(2, 2);
    let ring_radius = 22.0;
    let is_corner = |i: usize, j: usize| (i == 0 || i == 3) && (j == 0 || j == 3);
    let on_border = |n: usize| [n / 4, n % 4].iter().any(|&k| k == 0 || k == 3);
    // How far from a node its junction area extends along each arm.
    let reach = |n: usize| {
        if n == roundabout {
            ring_radius + LANE_WIDTH + 14.0
        } else if on_border(n) {
            BORDER_JUNCTION_REACH
        } else {
            12.0
        }
    };
    let arterial = |i: usize, j: usize, horizontal: bool| {
        if horizontal {
            j == 1 || j == 2
        } else {
            i == 1 || i == 2
        }
    };
    let mut b = Builder::new(16);
    // Straight roads between neighbouring non-corner nodes.
    for i in 0..4 {
        for j in 0..4 {
            for (di, dj) in [(1usize, 0usize), (0, 1)] {
                let (i2, j2) = (i + di, j + dj);
                if i2 > 3 || j2 > 3 || is_corner(i, j) || is_corner(i2, j2) {
                    continue;
                }
                let (a, c) = (node(i, j), node(i2, j2));
                let (pa, pc) = (pos(i, j), pos(i2, j2));
                let h = libm::atan2(pc.y - pa.y, pc.x - pa.x);
                let start = pa + unit(h) * reach(a);
                let length = (pc - pa).length() - reach(a) - reach(c);
                let lanes = if arterial(i, j, dj == 0) { 2 } else { 1 };
                let path = PathBuilder::new(start, h).line(length).build();
                b.road(a, c, &path, lanes, lanes, URBAN_SPEED);
            }
        }
    }
    // Curved streets round the four corners, between the border T-junctions.
    for (ci, cj) in [(0usize, 0usize), (3, 0), (3, 3), (0, 3)] {
        let (ni, nj) = (if ci == 0 { 1 } else { 2 }, cj);
        let (mi, mj) = (ci, if cj == 0 { 1 } else { 2 });
        let (a, c) = (node(ni, nj), node(mi, mj));
        let (pa, corner, pc) = (pos(ni, nj), pos(ci, cj), pos(mi, mj));
        let h0 = libm::atan2(corner.y - pa.y, corner.x - pa.x);
        let h1 = libm::atan2(pc.y - corner.y, pc.x - corner.x);
        let turn = super::chassis::wrap_angle(h1 - h0);
        let radius = 45.0;
        let leg = 120.0 - reach(a) - radius;
        let path = PathBuilder::new(pa + unit(h0) * reach(a), h0)
            .line(leg)
            .arc(radius, turn)
            .line(leg)
            .build();
        b.road(a, c, &path, 1, 1, URBAN_SPEED);
    }
    for i in 0..4 {
        for j in 0..4 {
            let n = node(i, j);
            if n == roundabout {
                b.roundabout(n, pos(i, j), ring_radius, 8.0);
            } else if !is_corner(i, j) {
                b.junction(n);
            }
        }
    }
    b.finish("urban").expect("the built-in urban map is valid")
}

/// The highway map (Town04 class).
pub fn highway() -> RoadMap {
    let (straight_x, straight_y, radius) = (520.0, 260.0, 230.0);
    // Median reference line: a rounded rectangle travelled counter-clockwise, starting at the
    // west end of the south straight.
    let start = DVec2::new(-0.5 * straight_x, -0.5 * straight_y - radius);
    let loop_path = PathBuilder::new(start, 0.0)
        .line(straight_x)
        .arc(radius, FRAC_PI_2)
        .line(straight_y)
        .arc(radius, FRAC_PI_2)
        .line(straight_x)
        .arc(radius, FRAC_PI_2)
        .line(straight_y)
        .arc(radius, FRAC_PI_2)
        .build();
    let lanes = 3;
    let median = 1.0;
    // Ramps leave and join the outer (counter-clockwise) carriageway on the south straight.
    let (diverge, merge) = (80.0, 440.0);
    let sections = split_path(&loop_path, &[diverge, merge]);
    // Town: four junctions south of the loop.
    let town_y = [start.y - 120.0, start.y - 220.0];
    let town_x = [-20.0, 60.0];
    let town_node = |i: usize, j: usize| i * 2 + j;
    let town_pos = |i: usize, j: usize| DVec2::new(town_x[i], town_y[j]);
    let reach = 12.0;
    let mut b = Builder::new(4);
    let outer: Vec<Vec<LaneId>> = sections
        .iter()
        .map(|p| b.carriageway(p, lanes, median, HIGHWAY_SPEED))
        .collect();
    let inner_path = reverse_path(&loop_path);
    let inner = b.carriageway(&inner_path, lanes, median, HIGHWAY_SPEED);
    for k in 0..lanes {
        b.link(inner[k], inner[k]);
        for s in 0..outer.len() {
            let next = (s + 1) % outer.len();
            b.link(outer[s][k], outer[next][k]);
        }
    }
    let outermost = lanes - 1;
    // Off-ramp: from the end of section 0's outer lane, shift right, curve south to the town.
    let off_from = outer[0][outermost];
    let off_start = b.lanes[off_from].center(b.lanes[off_from].length());
    let ramp = PathBuilder::new(off_start.pos, off_start.heading)
        .shift(-4.5, 140.0)
        .line(10.0);
    let (p, _) = ramp.end();
    let ramp_radius = 50.0;
    // Southbound lanes keep to the west of a street's axis, northbound to the east.
    let target_x = town_x[0] - 0.5 * LANE_WIDTH;
    let pre = target_x - ramp_radius - p.x;
    let ramp = ramp.line(pre).arc(ramp_radius, -FRAC_PI_2);
    let (p, _) = ramp.end();
    let off_path = ramp.line(p.y - (town_y[0] + reach)).build();
    let off = b.push(Lane::new(off_path, LANE_WIDTH, URBAN_SPEED + 4.0));
    b.link(off_from, off);
    b.arms[town_node(0, 0)].push(Arm {
        incoming: vec![off],
        outgoing: vec![],
    });
    // On-ramp: from the town north-east junction up to the loop, joining section 2's outer lane.
    let on_to = outer[2][outermost];
    let join = b.lanes[on_to].center(0.0);
    let on_start_x = town_x[1] + 0.5 * LANE_WIDTH;
    // Build it backwards from the join point: reverse-shift, straight, curve down to the town.
    let back = PathBuilder::new(join.pos, join.heading + PI)
        .shift(4.5, 140.0)
        .line(10.0);
    let (p, _) = back.end();
    let pre = p.x - (on_start_x + ramp_radius);
    let back = back.line(pre).arc(ramp_radius, FRAC_PI_2);
    let (p, _) = back.end();
    let back_path = back.line(p.y - (town_y[0] + reach)).build();
    let on = b.push(Lane::new(
        reverse_path(&back_path),
        LANE_WIDTH,
        URBAN_SPEED + 4.0,
    ));
    b.link(on, on_to);
    b.arms[town_node(1, 0)].push(Arm {
        incoming: vec![],
        outgoing: vec![on],
    });
    // Town streets: one lane each way.
    for (a, c) in [
        ((0, 0), (1, 0)),
        ((0, 1), (1, 1)),
        ((0, 0), (0, 1)),
        ((1, 0), (1, 1)),
    ] {
        let (pa, pc) = (town_pos(a.0, a.1), town_pos(c.0, c.1));
        let h = libm::atan2(pc.y - pa.y, pc.x - pa.x);
        let path = PathBuilder::new(pa + unit(h) * reach, h)
            .line((pc - pa).length() - 2.0 * reach)
            .build();
        b.road(
            town_node(a.0, a.1),
            town_node(c.0, c.1),
            &path,
            1,
            1,
            URBAN_SPEED,
        );
    }
    for n in 0..4 {
        b.junction(n);
    }
    b.finish("highway")
        .expect("the built-in highway map is valid")
}

/// A map by scenario name.
pub fn by_name(name: &str) -> Result<RoadMap, MapError> {
    match name {
        "urban" => Ok(urban()),
        "highway" => Ok(highway()),
        other => Err(MapError::Map(format!(
            "unknown scenario `{other}`; choose urban or highway"
        ))),
    }
}
