//! Bird's-eye-view rasteriser in CarDreamer's layout (paper Fig. `fig:cardreamer`; DESIGN.md §3
//! "BEV"): ego at the centre column, heading up, 20 m ahead and 12 m behind, ±16 m sideways.
//! Four semantic layers composited into RGB u8, back to front: road surface (dark gray) with
//! lane markings (lighter gray), the planned route (a blue polyline about 0.9 m wide), other
//! vehicles (filled green boxes) and the ego (a filled red box). 128 × 128 is 0.25 m/px and
//! 64 × 64 is 0.5 m/px: the same field of view.
//!
//! The road layer is pre-rasterised once per map and resolution into a world-aligned class
//! grid; a frame samples it along the ego's rotated axes (one lookup per pixel) and fills the
//! route and vehicle polygons on top. Pure f64 arithmetic and `libm`: identical natively and
//! in wasm.

use glam::DVec2;

use super::road::{Marking, RoadMap};

/// Metres shown ahead of the ego, behind it, and to each side.
pub const VIEW_AHEAD: f64 = 20.0;
pub const VIEW_BEHIND: f64 = 12.0;
pub const VIEW_SIDE: f64 = 16.0;
/// Route polyline width (m).
pub const ROUTE_WIDTH: f64 = 0.9;

pub const COLOR_BACKGROUND: [u8; 3] = [0, 0, 0];
pub const COLOR_ROAD: [u8; 3] = [70, 70, 70];
pub const COLOR_MARKING: [u8; 3] = [170, 170, 170];
pub const COLOR_ROUTE: [u8; 3] = [30, 80, 255];
pub const COLOR_EGO: [u8; 3] = [230, 30, 30];
pub const COLOR_VEHICLE: [u8; 3] = [30, 200, 60];

/// Road-layer classes of the raster.
const OFF_ROAD: u8 = 0;
const ROAD: u8 = 1;
const MARKING: u8 = 2;

/// Fills the convex polygon `points` (pixel coordinates, x right, y down) into `image`
/// (`width` × `height`, `C` bytes per pixel) with `color`: every pixel whose centre is inside.
/// (`C` is a constant so that a pixel's copy is a store, not a call.)
pub fn fill_convex<const C: usize>(
    image: &mut [u8],
    width: usize,
    height: usize,
    points: &[DVec2],
    color: &[u8; C],
) {
    let (mut y_lo, mut y_hi) = (f64::MAX, f64::MIN);
    for p in points {
        y_lo = y_lo.min(p.y);
        y_hi = y_hi.max(p.y);
    }
    let row_start = (y_lo - 0.5).ceil().max(0.0) as usize;
    let row_end = ((y_hi - 0.5).floor() as i64).min(height as i64 - 1);
    if row_end < 0 || row_start >= height {
        return;
    }
    let n = points.len();
    for row in row_start..=row_end as usize {
        let yc = row as f64 + 0.5;
        let (mut x_lo, mut x_hi) = (f64::MAX, f64::MIN);
        for i in 0..n {
            let (a, b) = (points[i], points[(i + 1) % n]);
            if (a.y <= yc && b.y > yc) || (b.y <= yc && a.y > yc) {
                let x = a.x + (yc - a.y) / (b.y - a.y) * (b.x - a.x);
                x_lo = x_lo.min(x);
                x_hi = x_hi.max(x);
            }
        }
        if x_lo > x_hi {
            continue;
        }
        let col_start = (x_lo - 0.5).ceil().max(0.0) as usize;
        let col_end = ((x_hi - 0.5).floor() as i64).min(width as i64 - 1);
        if col_end < col_start as i64 {
            continue;
        }
        let span =
            &mut image[(row * width + col_start) * C..(row * width + col_end as usize + 1) * C];
        for pixel in span.chunks_exact_mut(C) {
            pixel.copy_from_slice(color);
        }
    }
}

/// The road layer of a whole map as a world-aligned class grid.
#[derive(Clone, Debug, PartialEq)]
pub struct RoadRaster {
    /// World position of the corner of cell (0, 0) (m) and cell size (m).
    pub origin: DVec2,
    pub resolution: f64,
    pub width: usize,
    pub height: usize,
    /// Classes, row-major, row 0 at the smallest y. (8 × 8 tiles of one cache line each were
    /// tried: the frame's walk touches about as many lines either way, and the tiled index
    /// costs more instructions per pixel than the misses it saves; the linear layout renders
    /// a 128 px frame 1.5 times as fast.)
    cells: Vec<u8>,
}

impl RoadRaster {
    /// Rasterises every lane of `map` at `resolution` m per cell. Markings are drawn at least
    /// one cell wide so they survive sampling.
    pub fn build(map: &RoadMap, resolution: f64) -> Self {
        let (lo, hi) = map.bounds();
        let width = ((hi.x - lo.x) / resolution).ceil() as usize;
        let height = ((hi.y - lo.y) / resolution).ceil() as usize;
        let mut linear = vec![OFF_ROAD; width * height];
        let to_cell = |p: DVec2| (p - lo) / resolution;
        let step = 0.5;
        for lane in &map.lanes {
            let len = lane.length();
            let n = (len / step).ceil().max(1.0) as usize;
            let half = 0.5 * lane.width;
            for i in 0..n {
                let (s0, s1) = (len * i as f64 / n as f64, len * (i + 1) as f64 / n as f64);
                // A hair of overlap between consecutive quads keeps curves gap-free.
                let quad = [
                    to_cell(lane.position(s0, -half - 0.02)),
                    to_cell(lane.position(s1 + 0.02, -half - 0.02)),
                    to_cell(lane.position(s1 + 0.02, half + 0.02)),
                    to_cell(lane.position(s0, half + 0.02)),
                ];
                fill_convex(&mut linear, width, height, &quad, &[ROAD]);
            }
        }
        let line = 0.3f64.max(resolution * 1.05);
        for lane in &map.lanes {
            let len = lane.length();
            for (marking, side) in [(lane.marking_left, 1.0), (lane.marking_right, -1.0)] {
                if marking == Marking::None {
                    continue;
                }
                let r = side * 0.5 * lane.width;
                let n = (len / step).ceil().max(1.0) as usize;
                for i in 0..n {
                    let (s0, s1) = (len * i as f64 / n as f64, len * (i + 1) as f64 / n as f64);
                    // Dashes: 3 m painted, 3 m gap.
                    if marking == Marking::Dashed && (0.5 * (s0 + s1)) % 6.0 >= 3.0 {
                        continue;
                    }
                    let quad = [
                        to_cell(lane.position(s0, r - 0.5 * line)),
                        to_cell(lane.position(s1, r - 0.5 * line)),
                        to_cell(lane.position(s1, r + 0.5 * line)),
                        to_cell(lane.position(s0, r + 0.5 * line)),
                    ];
                    fill_convex(&mut linear, width, height, &quad, &[MARKING]);
                }
            }
        }
        Self {
            origin: lo,
            resolution,
            width,
            height,
            cells: linear,
        }
    }

    /// Class of cell (x, y), which must lie inside the raster.
    pub fn cell(&self, x: usize, y: usize) -> u8 {
        self.cells[y * self.width + x]
    }

    /// The whole map as an RGB image, north up (for `dynadreamer map`).
    pub fn to_rgb(&self) -> Vec<u8> {
        let mut rgb = vec![0u8; self.width * self.height * 3];
        for y in 0..self.height {
            // Image row 0 is the map's largest y.
            let src = self.height - 1 - y;
            for x in 0..self.width {
                let color = class_color(self.cell(x, src));
                rgb[(y * self.width + x) * 3..][..3].copy_from_slice(&color);
            }
        }
        rgb
    }
}

fn class_color(class: u8) -> [u8; 3] {
    match class {
        ROAD => COLOR_ROAD,
        MARKING => COLOR_MARKING,
        _ => COLOR_BACKGROUND,
    }
}

/// An oriented box in the world: centre (m), heading (rad), length and width (m).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct WorldBox {
    pub center: DVec2,
    pub heading: f64,
    pub length: f64,
    pub width: f64,
}

impl WorldBox {
    /// Corners, counter-clockwise from front-left... in world coordinates.
    pub fn corners(&self) -> [DVec2; 4] {
        let (sin, cos) = (libm::sin(self.heading), libm::cos(self.heading));
        let f = DVec2::new(cos, sin) * (0.5 * self.length);
        let l = DVec2::new(-sin, cos) * (0.5 * self.width);
        [
            self.center + f + l,
            self.center - f + l,
            self.center - f - l,
            self.center + f - l,
        ]
    }
}

/// Renders BEV frames of one size.
#[derive(Clone, Debug)]
pub struct BevRenderer {
    pub size: usize,
    /// Metres per pixel.
    pub resolution: f64,
    raster: RoadRaster,
}

impl BevRenderer {
    /// `size` must be 64 or 128 (other sizes work, with the same field of view).
    pub fn new(map: &RoadMap, size: usize) -> Self {
        let resolution = (VIEW_AHEAD + VIEW_BEHIND) / size as f64;
        Self {
            size,
            resolution,
            raster: RoadRaster::build(map, resolution),
        }
    }

    /// Renders one RGB frame (size × size × 3, row-major, top row = farthest ahead) into `out`.
    pub fn render(&self, ego: &WorldBox, route: &[DVec2], others: &[WorldBox], out: &mut Vec<u8>) {
        let n = self.size;
        out.clear();
        out.resize(n * n * 3, 0);
        let frame = Frame::new(self, ego.center, ego.heading);
        self.draw_road(&frame, out);
        let view_radius = VIEW_AHEAD.max(VIEW_SIDE) * 1.5;
        let near = |p: DVec2| (p - ego.center).length_squared() < view_radius * view_radius;
        for pair in route.windows(2) {
            let (a, b) = (pair[0], pair[1]);
            if !near(a) && !near(b) {
                continue;
            }
            let along = b - a;
            let length = along.length();
            if length < 1e-9 {
                continue;
            }
            // Segments overlap by half a width so joints stay filled on curves.
            let t = along / length * (0.5 * ROUTE_WIDTH);
            let w = DVec2::new(-t.y, t.x);
            let quad = [a - t + w, b + t + w, b + t - w, a - t - w].map(|p| frame.pixel(p));
            fill_convex(out, n, n, &quad, &COLOR_ROUTE);
        }
        for other in others {
            let reach = view_radius + other.length;
            if (other.center - ego.center).length_squared() > reach * reach {
                continue;
            }
            let corners = other.corners().map(|p| frame.pixel(p));
            fill_convex(out, n, n, &corners, &COLOR_VEHICLE);
        }
        let corners = ego.corners().map(|p| frame.pixel(p));
        fill_convex(out, n, n, &corners, &COLOR_EGO);
    }

    /// The road layer: each pixel centre sampled from the raster along the ego's axes. The
    /// raster coordinates step in 44.20 fixed point (exact and identical on every platform);
    /// when the whole frame lies inside the raster no per-pixel bounds test is needed.
    fn draw_road(&self, frame: &Frame, out: &mut [u8]) {
        const FRACTION: f64 = (1u64 << 20) as f64;
        let n = self.size;
        let raster = &self.raster;
        let res = self.resolution;
        let inv = 1.0 / raster.resolution;
        // Raster-cell coordinates of pixel (0, 0)'s centre and the steps per column and row.
        let origin = frame.ego
            + frame.forward * (VIEW_AHEAD - 0.5 * res)
            + frame.left * (VIEW_SIDE - 0.5 * res);
        let start = (origin - raster.origin) * inv;
        let col_step = -frame.left * (res * inv);
        let row_step = -frame.forward * (res * inv);
        let fixed = |v: f64| libm::floor(v * FRACTION) as i64;
        let (sx, sy) = (fixed(start.x), fixed(start.y));
        let (cx, cy) = (fixed(col_step.x), fixed(col_step.y));
        let (rx, ry) = (fixed(row_step.x), fixed(row_step.y));
        let last = n as i64 - 1;
        let corners = [(0, 0), (last, 0), (0, last), (last, last)]
            .map(|(c, r)| (sx + c * cx + r * rx, sy + c * cy + r * ry));
        let limit_x = (raster.width as i64) << 20;
        let limit_y = (raster.height as i64) << 20;
        let inside = corners
            .iter()
            .all(|&(x, y)| x >= 0 && y >= 0 && x < limit_x && y < limit_y);
        // Four entries, indexed by the class masked to 2 bits: no bounds check per pixel.
        let mut palette = [[0u8; 3]; 4];
        palette[..3].copy_from_slice(&[COLOR_BACKGROUND, COLOR_ROAD, COLOR_MARKING]);
        let class_at = |x: i64, y: i64| raster.cell((x >> 20) as usize, (y >> 20) as usize);
        for (row, pixels) in out[..n * n * 3].chunks_exact_mut(n * 3).enumerate() {
            let (mut x, mut y) = (sx + row as i64 * rx, sy + row as i64 * ry);
            if inside {
                for pixel in pixels.chunks_exact_mut(3) {
                    pixel.copy_from_slice(&palette[usize::from(class_at(x, y) & 3)]);
                    x += cx;
                    y += cy;
                }
            } else {
                for pixel in pixels.chunks_exact_mut(3) {
                    if x >= 0 && y >= 0 && x < limit_x && y < limit_y {
                        pixel.copy_from_slice(&palette[usize::from(class_at(x, y) & 3)]);
                    }
                    x += cx;
                    y += cy;
                }
            }
        }
    }
}

/// The ego's axes for one frame, computed once.
struct Frame {
    ego: DVec2,
    forward: DVec2,
    left: DVec2,
    inv_resolution: f64,
}

impl Frame {
    fn new(renderer: &BevRenderer, ego: DVec2, heading: f64) -> Self {
        let (sin, cos) = (libm::sin(heading), libm::cos(heading));
        Self {
            ego,
            forward: DVec2::new(cos, sin),
            left: DVec2::new(-sin, cos),
            inv_resolution: 1.0 / renderer.resolution,
        }
    }

    fn pixel(&self, p: DVec2) -> DVec2 {
        let d = p - self.ego;
        DVec2::new(
            (VIEW_SIDE - d.dot(self.left)) * self.inv_resolution,
            (VIEW_AHEAD - d.dot(self.forward)) * self.inv_resolution,
        )
    }
}
