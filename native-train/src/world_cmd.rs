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
            let color: &[u8; 3] = if lane.junction.is_some() {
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

use dynadreamer_core::sim::env::{DrivingEnv, EnvConfig, ResetOptions, Scenario, VehicleChoice};
use dynadreamer_core::sim::expert::Expert;
use dynadreamer_core::sim::task::EndEvent;
use dynadreamer_core::util::TrajectoryHash;
use rand::{Rng, SeedableRng};
use serde::Serialize;

/// Which driver a rollout uses (`rollout --policy`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Policy {
    Expert,
    Random,
}

impl Policy {
    pub fn parse(name: &str) -> Result<Self> {
        match name {
            "expert" => Ok(Policy::Expert),
            "random" => Ok(Policy::Random),
            other => anyhow::bail!("unknown policy `{other}`; choose expert or random"),
        }
    }
}

/// What `rollout --json` prints.
#[derive(Clone, Debug, Serialize)]
pub struct RolloutReport {
    pub scenario: String,
    pub vehicle: String,
    pub policy: String,
    pub episodes: usize,
    pub success_rate: f64,
    pub collision_rate: f64,
    pub out_of_lane_rate: f64,
    pub timeout_rate: f64,
    pub mean_reward: f64,
    pub mean_length: f64,
    pub trajectory_hash: String,
    /// Per-vehicle failure counts: (vehicle, collisions, out-of-lane, timeouts).
    pub failures: Vec<(String, usize, usize, usize)>,
}

/// Runs `episodes` episodes with seeds `seed`, `seed + 1`, ...; `on_frame` sees every BEV.
pub fn rollout(
    scenario: &str,
    vehicle: &str,
    policy: Policy,
    episodes: usize,
    seed: u64,
    bev: usize,
    mut on_frame: impl FnMut(usize, u32, &[u8]),
) -> Result<RolloutReport> {
    let scenario_kind = Scenario::parse(scenario)?;
    let mut config = EnvConfig::new(scenario_kind);
    config.bev_size = bev;
    let mut env = DrivingEnv::new(config)?;
    let options = ResetOptions {
        vehicle: VehicleChoice::parse(vehicle)?,
        randomise: true,
    };
    let mut hash = TrajectoryHash::new();
    let (mut success, mut collision, mut out, mut timeout) = (0, 0, 0, 0);
    let (mut reward_sum, mut length_sum) = (0.0, 0.0);
    let mut failures: Vec<(String, usize, usize, usize)> = Vec::new();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x5eed);
    for episode in 0..episodes {
        let (obs, info) = env.reset(seed + episode as u64, &options)?;
        on_frame(episode, 0, &obs.bev);
        let mut expert = Expert::new();
        let mut total = 0.0;
        let mut smooth = [0.0f64, 0.0];
        loop {
            let action = match policy {
                Policy::Expert => {
                    let a = expert.act(&mut env);
                    [a.acc(), a.steer()]
                }
                Policy::Random => {
                    // Temporally smooth random actions.
                    for x in &mut smooth {
                        *x = (0.8 * *x + 0.2 * rng.random_range(-1.0..=1.0f64)).clamp(-1.0, 1.0);
                    }
                    smooth
                }
            };
            let step = env.step(action)?;
            dynadreamer_core::sim::fingerprint::hash_step(&mut hash, &step);
            on_frame(episode, step.info.step, &step.obs.bev);
            total += step.reward;
            if let Some(end) = step.info.end {
                length_sum += step.info.step as f64;
                let mut entry = failures.iter().position(|f| f.0 == info.vehicle);
                if entry.is_none() && end != EndEvent::Arrival {
                    failures.push((info.vehicle.clone(), 0, 0, 0));
                    entry = Some(failures.len() - 1);
                }
                match end {
                    EndEvent::Arrival => success += 1,
                    EndEvent::Collision => {
                        collision += 1;
                        failures[entry.unwrap()].1 += 1
                    }
                    EndEvent::OutOfLane => {
                        out += 1;
                        failures[entry.unwrap()].2 += 1
                    }
                    EndEvent::Timeout => {
                        timeout += 1;
                        failures[entry.unwrap()].3 += 1
                    }
                }
                break;
            }
        }
        reward_sum += total;
    }
    let n = episodes.max(1) as f64;
    Ok(RolloutReport {
        scenario: scenario.into(),
        vehicle: vehicle.into(),
        policy: format!("{policy:?}").to_lowercase(),
        episodes,
        success_rate: success as f64 / n,
        collision_rate: collision as f64 / n,
        out_of_lane_rate: out as f64 / n,
        timeout_rate: timeout as f64 / n,
        mean_reward: reward_sum / n,
        mean_length: length_sum / n,
        trajectory_hash: hash.hex(),
        failures,
    })
}

/// What `bench sim --json` prints.
#[derive(Clone, Debug, Serialize)]
pub struct SimBench {
    pub scenario: String,
    pub bev: usize,
    pub npcs: usize,
    pub seconds: f64,
    /// Env steps per second (one thread) with and without rendering the BEV.
    pub steps_per_sec_render: f64,
    pub steps_per_sec_no_render: f64,
    /// Microseconds per step of the expert driver (model-predictive steering), measured apart
    /// from the env.
    pub expert_us_per_step: f64,
    /// The same for the pure-pursuit expert that drives the measurement.
    pub pure_pursuit_us_per_step: f64,
}

/// Times `DrivingEnv::step` alone for `seconds` with and then without rendering, driven by
/// the expert with pure-pursuit steering (the predictive expert costs about 200 times an env
/// step, so a 10 s measurement of the env would take half an hour of wall time), resetting on
/// episode end. The expert's own cost per step, predictive and pure pursuit, is measured
/// apart.
pub fn bench_sim(scenario: &str, bev: usize, seconds: f64) -> Result<SimBench> {
    use std::time::Duration;
    let per_step_us = |time: Duration, calls: u64| time.as_secs_f64() * 1e6 / calls.max(1) as f64;
    let mut results = [0.0; 2];
    let mut pure_pursuit_us = 0.0;
    let mut npcs = 0;
    let mut last_env = None;
    for (k, render) in [true, false].into_iter().enumerate() {
        let mut config = EnvConfig::new(Scenario::parse(scenario)?);
        config.bev_size = bev;
        config.render = render;
        npcs = config.traffic.vehicles;
        let mut env = DrivingEnv::new(config)?;
        let (stepping, steps, expert_time) =
            drive_timed(&mut env, Expert::pure_pursuit, |stepping, _| {
                stepping.as_secs_f64() < seconds
            })?;
        results[k] = steps as f64 / stepping.as_secs_f64();
        pure_pursuit_us = per_step_us(expert_time, steps);
        last_env = Some(env);
    }
    // The predictive expert on the unrendered env, for at most 5 s of its own time.
    let mut env = last_env.expect("two passes ran");
    let budget = Duration::from_secs_f64(seconds.min(5.0));
    let (_, calls, expert_time) = drive_timed(&mut env, Expert::new, |_, expert| expert < budget)?;
    Ok(SimBench {
        scenario: scenario.into(),
        bev,
        npcs,
        seconds,
        steps_per_sec_render: results[0],
        steps_per_sec_no_render: results[1],
        expert_us_per_step: per_step_us(expert_time, calls),
        pure_pursuit_us_per_step: pure_pursuit_us,
    })
}

/// Drives `env` from seed 0 with a fresh `make_expert()` per episode while `go(env time,
/// expert time)` holds: (time in `DrivingEnv::step`, steps, time in the expert).
fn drive_timed(
    env: &mut DrivingEnv,
    make_expert: fn() -> Expert,
    go: impl Fn(std::time::Duration, std::time::Duration) -> bool,
) -> Result<(std::time::Duration, u64, std::time::Duration)> {
    use std::time::{Duration, Instant};
    let options = ResetOptions::default();
    let mut seed = 0;
    env.reset(seed, &options)?;
    let mut expert = make_expert();
    let (mut stepping, mut steps, mut expert_time) = (Duration::ZERO, 0u64, Duration::ZERO);
    while go(stepping, expert_time) {
        let t0 = Instant::now();
        let action = expert.act(env);
        expert_time += t0.elapsed();
        let t1 = Instant::now();
        let step = env.step_action(action)?;
        stepping += t1.elapsed();
        steps += 1;
        if step.terminated || step.truncated {
            seed += 1;
            env.reset(seed, &options)?;
            expert = make_expert();
        }
    }
    Ok((stepping, steps, expert_time))
}

/// Frames (each `size` × `size` RGB) side by side with a 2-pixel white gap: (width, rgb).
pub fn strip(frames: &[Vec<u8>], size: usize) -> (usize, Vec<u8>) {
    let gap = 2;
    let width = frames.len() * (size + gap);
    let mut rgb = vec![255u8; width * size * 3];
    for (k, frame) in frames.iter().enumerate() {
        for row in 0..size {
            let dst = (row * width + k * (size + gap)) * 3;
            rgb[dst..dst + size * 3].copy_from_slice(&frame[row * size * 3..(row + 1) * size * 3]);
        }
    }
    (width, rgb)
}
