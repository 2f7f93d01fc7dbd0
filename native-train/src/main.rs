//! `dynadreamer`: collect, train, evaluate, benchmark and export (subcommands grow per issue).

use anyhow::{bail, Result};
use clap::{Parser, Subcommand};
use dynadreamer_train::fleet_cmd::{self, VehicleSource};
use dynadreamer_train::world_cmd;

#[derive(Parser)]
#[command(
    name = "dynadreamer",
    version,
    about = "DynaDreamer: world-model RL for driving across chassis"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Print every fleet vehicle's base spec and ground-truth θ*.
    Fleet {
        /// Print a JSON array instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// Run a standard maneuver on open ground and print the response.
    Chassis {
        /// Fleet vehicle name (see `dynadreamer fleet`).
        #[arg(long, conflicts_with = "spec")]
        vehicle: Option<String>,
        /// TOML vehicle spec file.
        #[arg(long)]
        spec: Option<String>,
        /// steady-circle | step-steer | sine-sweep | brake | accel
        #[arg(long)]
        maneuver: String,
        /// Test speed in m/s (initial speed for brake, target speed for accel).
        #[arg(long)]
        speed: Option<f64>,
        #[arg(long)]
        json: bool,
    },
    /// Draw a whole map (lanes, markings, directions, spawn points) as a PNG.
    Map {
        /// urban | highway
        #[arg(long)]
        scenario: String,
        #[arg(long)]
        png: String,
    },
}

fn main() -> Result<()> {
    match Cli::parse().command {
        Command::Fleet { json } => {
            if json {
                println!(
                    "{}",
                    serde_json::to_string_pretty(&fleet_cmd::fleet_json())?
                );
            } else {
                print!("{}", fleet_cmd::fleet_table());
            }
        }
        Command::Chassis {
            vehicle,
            spec,
            maneuver,
            speed,
            json,
        } => {
            let source = match (&vehicle, &spec) {
                (Some(name), None) => VehicleSource::Name(name),
                (None, Some(path)) => VehicleSource::SpecFile(path),
                _ => bail!("give exactly one of --vehicle NAME or --spec FILE"),
            };
            let spec = fleet_cmd::load_vehicle(source)?;
            let report = fleet_cmd::chassis_report(&spec, &maneuver, speed)?;
            if json {
                let mut value = serde_json::to_value(&report)?;
                value["vehicle"] = serde_json::Value::String(spec.name.clone());
                println!("{}", serde_json::to_string_pretty(&value)?);
            } else {
                println!("{}", fleet_cmd::format_report(&spec.name, &report));
            }
        }
        Command::Map { scenario, png } => {
            let (w, h, rgb) = world_cmd::draw_map(&scenario)?;
            world_cmd::write_png(&png, w, h, &rgb)?;
            println!(
                "{scenario}: {w} × {h} px at {} m/px written to {png}",
                world_cmd::MAP_RESOLUTION
            );
        }
    }
    Ok(())
}
