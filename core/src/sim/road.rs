//! Lanes with a curvilinear frame and the lane graph (DESIGN.md §3 "Road network"; the
//! HighwayEnv-style lane model). A lane's centreline is a chain of tangent-continuous pieces:
//! straight lines, circular arcs and clothoid transitions (curvature linear in arc length).
//! Every lane has a frame (s along the centreline in m, r across it in m, positive to the
//! left): `position(s, r)` and its inverse `local(xy)`. Lanes link into a graph through
//! successors, predecessors and same-direction left/right neighbours; junction connectors are
//! lanes tagged with their junction. A uniform grid indexes the lanes so that "which lane is
//! here" touches only the lanes near the point.

use glam::DVec2;
use serde::{Deserialize, Serialize};

use crate::util::unit;

/// A pose on a centreline: position (m), heading (rad), curvature (1/m, positive = left).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CurvePoint {
    pub pos: DVec2,
    pub heading: f64,
    pub curvature: f64,
}

/// The point `r` m to the left of the centreline pose `c` (what `Lane::position` gives for
/// the `s` of `c`).
pub fn offset(c: &CurvePoint, r: f64) -> DVec2 {
    c.pos + DVec2::new(-libm::sin(c.heading), libm::cos(c.heading)) * r
}

/// One tangent-continuous piece of a centreline, starting at `start` with `heading`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "lowercase")]
pub enum Piece {
    Line {
        start: DVec2,
        heading: f64,
        length: f64,
    },
    /// Circular arc of signed `curvature` (1/m, positive turns left).
    Arc {
        start: DVec2,
        heading: f64,
        curvature: f64,
        length: f64,
    },
    /// Clothoid: curvature goes linearly from `k0` to `k1` over `length`.
    Clothoid {
        start: DVec2,
        heading: f64,
        k0: f64,
        k1: f64,
        length: f64,
    },
}

/// Gauss-Legendre nodes and weights on [0, 1] (8 points): exact for the clothoid's smooth
/// integrand to far below a millimetre on the pieces the maps use (length ≤ 100 m).
const GAUSS_NODES: [f64; 8] = [
    0.019_855_071_751_231_856,
    0.101_666_761_293_186_63,
    0.237_233_795_041_835_5,
    0.408_282_678_752_175_1,
    0.591_717_321_247_825,
    0.762_766_204_958_164_5,
    0.898_333_238_706_813_4,
    0.980_144_928_248_768_2,
];
const GAUSS_WEIGHTS: [f64; 8] = [
    0.050_614_268_145_188_13,
    0.111_190_517_226_687_24,
    0.156_853_322_938_943_64,
    0.181_341_891_689_181,
    0.181_341_891_689_181,
    0.156_853_322_938_943_64,
    0.111_190_517_226_687_24,
    0.050_614_268_145_188_13,
];

impl Piece {
    pub fn length(&self) -> f64 {
        match *self {
            Piece::Line { length, .. }
            | Piece::Arc { length, .. }
            | Piece::Clothoid { length, .. } => length,
        }
    }

    pub fn start(&self) -> CurvePoint {
        self.point(0.0)
    }

    pub fn end(&self) -> CurvePoint {
        self.point(self.length())
    }

    /// The centreline at arc length `u` ∈ [0, length] (extrapolated tangentially outside).
    pub fn point(&self, u: f64) -> CurvePoint {
        match *self {
            Piece::Line { start, heading, .. } => CurvePoint {
                pos: start + unit(heading) * u,
                heading,
                curvature: 0.0,
            },
            Piece::Arc {
                start,
                heading,
                curvature,
                ..
            } => {
                if curvature.abs() < 1e-12 {
                    return CurvePoint {
                        pos: start + unit(heading) * u,
                        heading,
                        curvature,
                    };
                }
                let h = heading + curvature * u;
                let radius = 1.0 / curvature;
                let centre = start + DVec2::new(-libm::sin(heading), libm::cos(heading)) * radius;
                CurvePoint {
                    pos: centre + DVec2::new(libm::sin(h), -libm::cos(h)) * radius,
                    heading: h,
                    curvature,
                }
            }
            Piece::Clothoid {
                start,
                heading,
                k0,
                k1,
                length,
            } => {
                let u_in = u.clamp(0.0, length);
                let dk = (k1 - k0) / length;
                let theta = |t: f64| heading + k0 * t + 0.5 * dk * t * t;
                let mut pos = start;
                for (x, w) in GAUSS_NODES.iter().zip(GAUSS_WEIGHTS) {
                    pos += unit(theta(x * u_in)) * (w * u_in);
                }
                let h = theta(u_in);
                // Beyond the ends the piece continues as its tangent.
                pos += unit(h) * (u - u_in);
                CurvePoint {
                    pos,
                    heading: h,
                    curvature: k0 + dk * u_in,
                }
            }
        }
    }

    /// Curvilinear coordinates (u, r) of `p` relative to this piece: u along, r to the left.
    /// u may fall outside [0, length] when `p` lies beyond an end.
    pub fn project(&self, p: DVec2) -> (f64, f64) {
        match *self {
            Piece::Line { start, heading, .. } => {
                let d = p - start;
                let t = unit(heading);
                (d.dot(t), t.perp_dot(d))
            }
            Piece::Arc {
                start,
                heading,
                curvature,
                length,
            } => {
                if curvature.abs() < 1e-12 {
                    return Piece::Line {
                        start,
                        heading,
                        length,
                    }
                    .project(p);
                }
                let radius = 1.0 / curvature;
                let centre = start + DVec2::new(-libm::sin(heading), libm::cos(heading)) * radius;
                let d = p - centre;
                // Angle swept from the start, measured in the direction of travel.
                let start_dir = start - centre;
                let mut swept = libm::atan2(start_dir.perp_dot(d), start_dir.dot(d));
                if curvature < 0.0 {
                    swept = -swept;
                }
                // Put the far side of the circle nearer whichever end it is closer to.
                let span = length * curvature.abs();
                let gap = core::f64::consts::TAU - span;
                if swept < -0.5 * gap {
                    swept += core::f64::consts::TAU;
                } else if swept > span + 0.5 * gap {
                    swept -= core::f64::consts::TAU;
                }
                let u = swept / curvature.abs();
                (u, radius.signum() * (radius.abs() - d.length()))
            }
            Piece::Clothoid { length, .. } => {
                // Newton on the tangency condition (p − C(u))·T(u) = 0 from the best sample.
                let samples = 16;
                let mut u = (0..=samples)
                    .map(|i| length * i as f64 / samples as f64)
                    .min_by(|a, b| {
                        let da = (self.point(*a).pos - p).length_squared();
                        let db = (self.point(*b).pos - p).length_squared();
                        da.total_cmp(&db)
                    })
                    .unwrap_or(0.0);
                for _ in 0..8 {
                    let c = self.point(u);
                    let t = unit(c.heading);
                    let d = p - c.pos;
                    let along = d.dot(t);
                    let across = t.perp_dot(d);
                    let step = along / (1.0 - c.curvature * across).max(0.2);
                    u += step;
                    if step.abs() < 1e-10 {
                        break;
                    }
                }
                let c = self.point(u);
                (u, unit(c.heading).perp_dot(p - c.pos))
            }
        }
    }
}

/// Index of a lane in its [`RoadMap`].
pub type LaneId = usize;

/// Painted line on one side of a lane.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Marking {
    None,
    Dashed,
    Solid,
}

/// One lane: centreline pieces, width, markings, and its links in the lane graph.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Lane {
    pub pieces: Vec<Piece>,
    /// Width (m).
    pub width: f64,
    pub marking_left: Marking,
    pub marking_right: Marking,
    pub successors: Vec<LaneId>,
    #[serde(default)]
    pub predecessors: Vec<LaneId>,
    /// Same-direction neighbour lanes (lane changes).
    pub left: Option<LaneId>,
    pub right: Option<LaneId>,
    /// The junction this lane crosses, for connectors.
    pub junction: Option<usize>,
    /// Speed limit (m/s).
    pub speed_limit: f64,
    /// Traffic at the end of this lane gives way to the successor's other predecessors
    /// (roundabout entries, on-ramps).
    #[serde(default)]
    pub yield_at_end: bool,
    /// A junction connector with right of way (straight on the major road).
    #[serde(default)]
    pub priority: bool,
    /// Cumulative arc length at the start of each piece (derived).
    #[serde(skip)]
    starts: Vec<f64>,
    /// Axis-aligned bounds of each piece's centreline, grown by [`PIECE_BOUNDS_MARGIN`]
    /// (derived): `local` projects only onto pieces whose bounds hold the point.
    #[serde(skip)]
    piece_bounds: Vec<(DVec2, DVec2)>,
}

/// Margin (m) around a piece's centreline bounds inside which `local` considers it.
const PIECE_BOUNDS_MARGIN: f64 = 12.0;

impl Lane {
    pub fn new(pieces: Vec<Piece>, width: f64, speed_limit: f64) -> Self {
        let mut lane = Self {
            pieces,
            width,
            marking_left: Marking::Dashed,
            marking_right: Marking::Dashed,
            successors: Vec::new(),
            predecessors: Vec::new(),
            left: None,
            right: None,
            junction: None,
            speed_limit,
            yield_at_end: false,
            priority: false,
            starts: Vec::new(),
            piece_bounds: Vec::new(),
        };
        lane.update_starts();
        lane
    }

    fn update_starts(&mut self) {
        self.piece_bounds = self
            .pieces
            .iter()
            .map(|p| {
                let n = (p.length() / 2.0).ceil().max(1.0) as usize;
                let (mut lo, mut hi) = (DVec2::splat(f64::MAX), DVec2::splat(f64::MIN));
                for i in 0..=n {
                    let q = p.point(p.length() * i as f64 / n as f64).pos;
                    lo = lo.min(q);
                    hi = hi.max(q);
                }
                (
                    lo - DVec2::splat(PIECE_BOUNDS_MARGIN),
                    hi + DVec2::splat(PIECE_BOUNDS_MARGIN),
                )
            })
            .collect();
        let mut s = 0.0;
        self.starts = self
            .pieces
            .iter()
            .map(|p| {
                let start = s;
                s += p.length();
                start
            })
            .collect();
    }

    /// Centreline length (m).
    pub fn length(&self) -> f64 {
        self.pieces.iter().map(Piece::length).sum()
    }

    fn piece_at(&self, s: f64) -> usize {
        match self.starts.binary_search_by(|start| start.total_cmp(&s)) {
            Ok(i) => i,
            Err(i) => i.saturating_sub(1),
        }
    }

    /// Centreline pose at `s` (clamped to the lane, tangent-extrapolated beyond the ends).
    pub fn center(&self, s: f64) -> CurvePoint {
        let i = self.piece_at(s);
        self.pieces[i].point(s - self.starts[i])
    }

    /// World position of the curvilinear point (s, r).
    pub fn position(&self, s: f64, r: f64) -> DVec2 {
        offset(&self.center(s), r)
    }

    /// Centreline curvature at `s` (1/m), without evaluating the position.
    pub fn curvature(&self, s: f64) -> f64 {
        let i = self.piece_at(s);
        match self.pieces[i] {
            Piece::Line { .. } => 0.0,
            Piece::Arc { curvature, .. } => curvature,
            Piece::Clothoid { k0, k1, length, .. } => {
                k0 + (k1 - k0) * ((s - self.starts[i]) / length).clamp(0.0, 1.0)
            }
        }
    }

    pub fn heading(&self, s: f64) -> f64 {
        self.center(s).heading
    }

    /// Curvilinear coordinates (s, r) of a world point: the projection onto the piece whose
    /// range contains it (the nearest such one), or onto the nearer end.
    pub fn local(&self, p: DVec2) -> (f64, f64) {
        // The piece whose range holds the projection wins; beyond a piece's ends its cost
        // grows with the overshoot, so a closed loop's seam picks the right side.
        let mut best: Option<(f64, f64, f64)> = None;
        let inside = |i: usize| {
            let (lo, hi) = self.piece_bounds[i];
            p.x >= lo.x && p.y >= lo.y && p.x <= hi.x && p.y <= hi.y
        };
        let any_inside = (0..self.pieces.len()).any(inside);
        for (i, piece) in self.pieces.iter().enumerate() {
            if any_inside && !inside(i) {
                continue;
            }
            let (u, r) = piece.project(p);
            let overshoot = (-u).max(u - piece.length()).max(0.0);
            let cost = libm::hypot(r, overshoot);
            if best.is_none_or(|b| cost < b.2) {
                best = Some((self.starts[i] + u, r, cost));
            }
        }
        let (s, r, _) = best.expect("a lane has at least one piece");
        (s, r)
    }

    /// Whether world point `p` lies on the lane surface (with `margin` m of slack across).
    pub fn contains(&self, p: DVec2, margin: f64) -> bool {
        let (s, r) = self.local(p);
        (-margin..=self.length() + margin).contains(&s) && r.abs() <= 0.5 * self.width + margin
    }

    /// Axis-aligned bounds of the lane surface (min, max).
    pub fn bounds(&self) -> (DVec2, DVec2) {
        let mut lo = DVec2::splat(f64::MAX);
        let mut hi = DVec2::splat(f64::MIN);
        let len = self.length();
        let n = (len / 2.0).ceil().max(1.0) as usize;
        for i in 0..=n {
            let s = len * i as f64 / n as f64;
            for r in [-0.5 * self.width, 0.5 * self.width] {
                let p = self.position(s, r);
                lo = lo.min(p);
                hi = hi.max(p);
            }
        }
        // Chords of 2 m miss at most l²/(8R) of an arc of radius ≥ 5 m.
        (lo - DVec2::splat(0.2), hi + DVec2::splat(0.2))
    }
}

/// Error in a map description; names what is wrong.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MapError {
    #[error("map description: {0}")]
    Parse(String),
    #[error("lane {lane}: {problem}")]
    Lane { lane: LaneId, problem: String },
    #[error("map: {0}")]
    Map(String),
}

/// Uniform grid over the map: each cell lists the lanes whose bounds overlap it.
#[derive(Clone, Debug, Default, PartialEq)]
struct LaneGrid {
    origin: DVec2,
    cell: f64,
    nx: usize,
    ny: usize,
    cells: Vec<Vec<LaneId>>,
}

impl LaneGrid {
    const CELL: f64 = 16.0;

    /// Lists each lane in every cell its surface touches (sampled every 2 m along it, with
    /// the half-width plus a margin around each sample), not in its whole bounding box: a
    /// loop road would otherwise sit in every cell of the map.
    fn build(lanes: &[Lane]) -> Self {
        let bounds: Vec<(DVec2, DVec2)> = lanes.iter().map(Lane::bounds).collect();
        let lo = bounds
            .iter()
            .fold(DVec2::splat(f64::MAX), |a, b| a.min(b.0))
            - DVec2::splat(1.0);
        let hi = bounds
            .iter()
            .fold(DVec2::splat(f64::MIN), |a, b| a.max(b.1))
            + DVec2::splat(1.0);
        let nx = ((hi.x - lo.x) / Self::CELL).ceil().max(1.0) as usize;
        let ny = ((hi.y - lo.y) / Self::CELL).ceil().max(1.0) as usize;
        let mut grid = Self {
            origin: lo,
            cell: Self::CELL,
            nx,
            ny,
            cells: vec![Vec::new(); nx * ny],
        };
        for (id, lane) in lanes.iter().enumerate() {
            let len = lane.length();
            let n = (len / 2.0).ceil().max(1.0) as usize;
            let reach = DVec2::splat(0.5 * lane.width + 2.0);
            for i in 0..=n {
                let p = lane.center(len * i as f64 / n as f64).pos;
                let (x0, y0) = grid.cell_of(p - reach);
                let (x1, y1) = grid.cell_of(p + reach);
                for y in y0..=y1 {
                    for x in x0..=x1 {
                        let cell = &mut grid.cells[y * nx + x];
                        if cell.last() != Some(&id) && !cell.contains(&id) {
                            cell.push(id);
                        }
                    }
                }
            }
        }
        grid
    }

    fn cell_of(&self, p: DVec2) -> (usize, usize) {
        let x = ((p.x - self.origin.x) / self.cell)
            .floor()
            .clamp(0.0, (self.nx - 1) as f64) as usize;
        let y = ((p.y - self.origin.y) / self.cell)
            .floor()
            .clamp(0.0, (self.ny - 1) as f64) as usize;
        (x, y)
    }

    fn near(&self, p: DVec2) -> &[LaneId] {
        if p.x < self.origin.x
            || p.y < self.origin.y
            || p.x > self.origin.x + self.cell * self.nx as f64
            || p.y > self.origin.y + self.cell * self.ny as f64
        {
            return &[];
        }
        let (x, y) = self.cell_of(p);
        &self.cells[y * self.nx + x]
    }
}

/// A lane graph with its spatial index.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RoadMap {
    pub name: String,
    pub lanes: Vec<Lane>,
    /// Lanes where episodes and traffic may start.
    pub spawn_lanes: Vec<LaneId>,
    #[serde(skip)]
    grid: LaneGrid,
}

/// Where a world point lies relative to a lane.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LanePoint {
    pub lane: LaneId,
    pub s: f64,
    pub r: f64,
}

impl RoadMap {
    /// Checks and indexes a lane graph: derives predecessors, lane starts, the grid.
    pub fn new(
        name: impl Into<String>,
        mut lanes: Vec<Lane>,
        spawn_lanes: Vec<LaneId>,
    ) -> Result<Self, MapError> {
        let n = lanes.len();
        if n == 0 {
            return Err(MapError::Map("a map needs at least one lane".into()));
        }
        for lane in &mut lanes {
            lane.update_starts();
            lane.predecessors.clear();
        }
        for id in 0..n {
            let lane = &lanes[id];
            let bad = |problem: String| MapError::Lane { lane: id, problem };
            if lane.pieces.is_empty() {
                return Err(bad("has no centreline pieces".into()));
            }
            if !(lane.width.is_finite() && lane.width > 0.5) {
                return Err(bad(format!(
                    "width {} m must be a finite number above 0.5",
                    lane.width
                )));
            }
            if !(lane.speed_limit.is_finite() && lane.speed_limit > 0.0) {
                return Err(bad(format!(
                    "speed_limit {} must be positive",
                    lane.speed_limit
                )));
            }
            for piece in &lane.pieces {
                if !(piece.length().is_finite() && piece.length() > 0.0) {
                    return Err(bad(format!("a piece has length {}", piece.length())));
                }
            }
            for pair in lane.pieces.windows(2) {
                let (a, b) = (pair[0].end(), pair[1].start());
                if (a.pos - b.pos).length() > 0.05
                    || super::chassis::wrap_angle(a.heading - b.heading).abs() > 0.02
                {
                    return Err(bad(format!(
                        "pieces do not join: {:?} then {:?}",
                        a.pos, b.pos
                    )));
                }
            }
            let links = lane.successors.iter().chain(&lane.left).chain(&lane.right);
            for &other in links {
                if other >= n {
                    return Err(bad(format!(
                        "links to lane {other}, but the map has {n} lanes"
                    )));
                }
            }
            let end = lane.center(lane.length());
            for &succ in &lane.successors {
                let start = lanes[succ].center(0.0);
                if (end.pos - start.pos).length() > 0.1 {
                    return Err(bad(format!(
                        "ends {:.2} m from the start of its successor {succ}",
                        (end.pos - start.pos).length()
                    )));
                }
            }
        }
        for &spawn in &spawn_lanes {
            if spawn >= n {
                return Err(MapError::Map(format!("spawn lane {spawn} does not exist")));
            }
        }
        for id in 0..n {
            for succ in lanes[id].successors.clone() {
                lanes[succ].predecessors.push(id);
            }
        }
        let grid = LaneGrid::build(&lanes);
        Ok(Self {
            name: name.into(),
            lanes,
            spawn_lanes,
            grid,
        })
    }

    /// Loads and validates a TOML map description (as [`RoadMap::to_toml`] writes it).
    pub fn from_toml(text: &str) -> Result<Self, MapError> {
        let raw: RoadMap = toml::from_str(text).map_err(|e| MapError::Parse(e.to_string()))?;
        Self::new(raw.name, raw.lanes, raw.spawn_lanes)
    }

    /// The map as a TOML description.
    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("a road map always serialises")
    }

    pub fn lane(&self, id: LaneId) -> &Lane {
        &self.lanes[id]
    }

    /// Lanes whose index cell holds `p`.
    pub fn lanes_near(&self, p: DVec2) -> &[LaneId] {
        self.grid.near(p)
    }

    /// Every lane whose surface holds `p` (within `margin` m), with the coordinates there.
    pub fn lanes_at(&self, p: DVec2, margin: f64) -> Vec<LanePoint> {
        self.lanes_near(p)
            .iter()
            .filter_map(|&lane| {
                let l = &self.lanes[lane];
                let (s, r) = l.local(p);
                let inside = (-margin..=l.length() + margin).contains(&s)
                    && r.abs() <= 0.5 * l.width + margin;
                inside.then_some(LanePoint { lane, s, r })
            })
            .collect()
    }

    /// The lane at `p` whose heading best matches `heading` (ties: the smaller |r|).
    pub fn locate(&self, p: DVec2, heading: f64) -> Option<LanePoint> {
        self.lanes_at(p, 0.0).into_iter().min_by(|a, b| {
            let score = |lp: &LanePoint| {
                let dh =
                    super::chassis::wrap_angle(self.lanes[lp.lane].heading(lp.s) - heading).abs();
                dh + 0.05 * lp.r.abs()
            };
            score(a).total_cmp(&score(b))
        })
    }

    /// Whether `p` lies on any lane.
    pub fn on_road(&self, p: DVec2) -> bool {
        self.lanes_near(p)
            .iter()
            .any(|&l| self.lanes[l].contains(p, 0.0))
    }

    /// Axis-aligned bounds of the whole map.
    pub fn bounds(&self) -> (DVec2, DVec2) {
        (
            self.grid.origin,
            self.grid.origin
                + DVec2::new(self.grid.nx as f64, self.grid.ny as f64) * self.grid.cell,
        )
    }

    /// Lanes reachable from `start` through successors and lane changes.
    pub fn reachable_from(&self, start: LaneId) -> Vec<bool> {
        let mut seen = vec![false; self.lanes.len()];
        let mut stack = vec![start];
        while let Some(id) = stack.pop() {
            if std::mem::replace(&mut seen[id], true) {
                continue;
            }
            let lane = &self.lanes[id];
            stack.extend(
                lane.successors
                    .iter()
                    .chain(&lane.left)
                    .chain(&lane.right)
                    .filter(|&&n| !seen[n]),
            );
        }
        seen
    }
}
