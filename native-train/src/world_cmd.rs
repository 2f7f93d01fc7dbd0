//! `dynadreamer map`: the whole map as a PNG, with lanes, markings and spawn points.

use anyhow::{Context, Result};
use dynadreamer_core::sim::bev::{fill_convex, RoadRaster};
use dynadreamer_core::sim::maps;
use glam::DVec2;

/// Writes an RGB8 image as PNG.
pub fn write_png(path: &str, width: usize, height: usize, rgb: &[u8]) -> Result<()> {
    let file = std::fs::File::create(path).with_context(|| format!("creating {path}"))?;
    let mut encoder = png::Encoder::new(std::io::BufWriter::new(file), width as u32, height as u32);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    let mut writer = encoder
        .write_header()
        .with_context(|| format!("writing {path}"))?;
    writer
        .write_image_data(rgb)
        .with_context(|| format!("writing {path}"))?;
    Ok(())
}

/// Map drawing resolution (m per pixel).
pub const MAP_RESOLUTION: f64 = 0.5;

/// Renders scenario `scenario` at [`MAP_RESOLUTION`]: road and markings as the BEV draws them,
/// lane directions as small arrows, spawn points as yellow dots. Returns (width, height, rgb).
pub fn draw_map(scenario: &str) -> Result<(usize, usize, Vec<u8>)> {
    let map = maps::by_name(scenario)?;
    let raster = RoadRaster::build(&map, MAP_RESOLUTION);
    let (w, h) = (raster.width, raster.height);
    let mut rgb = raster.to_rgb();
    let to_px = |p: DVec2| {
        let c = (p - raster.origin) / MAP_RESOLUTION;
        DVec2::new(c.x, h as f64 - c.y)
    };
    for (id, lane) in map.lanes.iter().enumerate() {
        let len = lane.length();
        let spawn = map.spawn_lanes.contains(&id);
        let mut s = 10.0;
        while s < len - 5.0 {
            let c = lane.center(s);
            let f = DVec2::new(c.heading.cos(), c.heading.sin());
            let l = DVec2::new(-f.y, f.x);
            // Direction arrow: a small triangle pointing along the lane.
            let tri = [
                c.pos + f * 1.5,
                c.pos - f * 1.0 + l * 0.9,
                c.pos - f * 1.0 - l * 0.9,
            ]
            .map(to_px);
            let color: &[u8] = if lane.junction.is_some() {
                &[120, 200, 255]
            } else {
                &[255, 255, 255]
            };
            fill_convex(&mut rgb, w, h, &tri, color);
            s += 25.0;
        }
        if spawn {
            let c = lane.center(0.5 * len).pos;
            let dot = [
                DVec2::new(1.2, 0.0),
                DVec2::new(0.0, 1.2),
                DVec2::new(-1.2, 0.0),
                DVec2::new(0.0, -1.2),
            ]
            .map(|d| to_px(c + d));
            fill_convex(&mut rgb, w, h, &dot, &[255, 210, 0]);
        }
    }
    Ok((w, h, rgb))
}
