//! `dynadreamer fleet` and `dynadreamer chassis`: the fleet read-out and open-ground maneuvers.

use anyhow::{bail, Result};

use crate::spec_file::read_spec;
use dynadreamer_core::sim::fleet::{self, VehicleInstance, VehicleSpec};
use dynadreamer_core::sim::maneuver::{self, Maneuver, ManeuverReport};
use serde_json::{json, Value};

/// One fleet entry as `fleet --json` prints it: the base spec, its θ*, and the derived
/// linear understeer gradient.
pub fn fleet_entry(spec: &VehicleSpec) -> Value {
    let instance = VehicleInstance::nominal(spec);
    let mut entry = serde_json::to_value(spec).expect("specs serialise");
    let object = entry.as_object_mut().expect("a spec is an object");
    let [theta, understeer] = VehicleSpec::DERIVED_KEYS;
    object.insert(
        theta.into(),
        serde_json::to_value(instance.theta()).expect("theta serialises"),
    );
    object.insert(
        understeer.into(),
        json!(instance.linear_understeer_gradient().to_degrees() * fleet::GRAVITY),
    );
    entry
}

/// `fleet --json`: every vehicle of the fleet.
pub fn fleet_json() -> Value {
    Value::Array(fleet::fleet().iter().map(fleet_entry).collect())
}

/// `fleet` as a table.
pub fn fleet_table() -> String {
    let mut out = format!(
        "{:<11} {:<6} {:<9} {:>5} {:>6} {:>5} {:>5} {:>7} {:>6} {:>6} {:>5} {:>6}\n",
        "vehicle",
        "cat",
        "split",
        "L m",
        "m kg",
        "lf m",
        "lr m",
        "Iz",
        "Cf kN",
        "Cr kN",
        "δmax°",
        "Kus°/g"
    );
    for spec in fleet::fleet() {
        let instance = VehicleInstance::nominal(&spec);
        let t = instance.theta();
        let category = serde_json::to_value(spec.category).expect("category serialises");
        let split = serde_json::to_value(spec.split).expect("split serialises");
        out += &format!(
            "{:<11} {:<6} {:<9} {:>5.2} {:>6.0} {:>5.2} {:>5.2} {:>7.0} {:>6.1} {:>6.1} {:>5.1} {:>6.2}\n",
            spec.name,
            category.as_str().unwrap_or("?"),
            split.as_str().unwrap_or("?"),
            spec.wheelbase,
            t.m,
            t.lf,
            t.lr,
            t.iz,
            t.cf / 1000.0,
            t.cr / 1000.0,
            t.delta_max.to_degrees(),
            instance.linear_understeer_gradient().to_degrees() * fleet::GRAVITY,
        );
    }
    out
}

/// Where the vehicle of a `chassis` run comes from.
pub enum VehicleSource<'a> {
    Name(&'a str),
    SpecFile(&'a str),
}

pub fn load_vehicle(source: VehicleSource) -> Result<VehicleSpec> {
    Ok(match source {
        VehicleSource::Name(name) => fleet::vehicle(name)?,
        VehicleSource::SpecFile(path) => read_spec(std::path::Path::new(path))?,
    })
}

/// `chassis --maneuver M`: runs the maneuver on the base vehicle.
pub fn chassis_report(
    spec: &VehicleSpec,
    maneuver: &str,
    speed: Option<f64>,
) -> Result<ManeuverReport> {
    let Some(maneuver) = Maneuver::parse(maneuver) else {
        let names: Vec<&str> = Maneuver::ALL.iter().map(|m| m.name()).collect();
        bail!(
            "unknown maneuver `{maneuver}`; choose one of {}",
            names.join(", ")
        );
    };
    let speed = speed.unwrap_or(maneuver.default_speed());
    if !(speed.is_finite() && speed > 0.0 && speed <= 60.0) {
        bail!("--speed {speed} is out of range: give a speed in (0, 60] m/s");
    }
    Ok(maneuver::run(
        &VehicleInstance::nominal(spec),
        maneuver,
        speed,
    ))
}

/// Human-readable form of a maneuver report.
pub fn format_report(name: &str, report: &ManeuverReport) -> String {
    match report {
        ManeuverReport::SteadyCircle(r) => format!(
            "{name} steady circle at {:.2} m/s, a_steer {:.3}: δ {:.2}°, yaw rate {:.4} rad/s (kinematic v·δ/L {:.4}), \
             a_y {:.2} m/s², R {:.1} m, understeer gradient {:.2}°/g (linear θ* model {:.2}°/g)",
            r.speed,
            r.a_steer,
            r.steer_angle.to_degrees(),
            r.yaw_rate,
            r.kinematic_yaw_rate,
            r.lateral_accel,
            r.radius,
            r.understeer_deg_per_g,
            r.linear_understeer_gradient.to_degrees() * fleet::GRAVITY
        ),
        ManeuverReport::StepSteer(r) => format!(
            "{name} step steer at {:.1} m/s, a_steer {:.3}: steady yaw rate {:.4} rad/s, peak {:.4} (overshoot {:.1}%) \
             at {:.2} s, 90% response time {:.3} s",
            r.speed,
            r.a_steer,
            r.yaw_rate_steady,
            r.yaw_rate_peak,
            100.0 * r.overshoot,
            r.peak_time,
            r.response_time
        ),
        ManeuverReport::SineSweep(r) => {
            let mut s = format!("{name} sine sweep at {:.1} m/s, a_steer amplitude {:.3}:\n", r.speed, r.a_steer_amplitude);
            for p in &r.points {
                s += &format!(
                    "  {:>4.1} Hz: yaw-rate gain {:.3} 1/s, phase lag {:.1}°\n",
                    p.frequency_hz, p.yaw_rate_gain, p.phase_lag_deg
                );
            }
            s.trim_end().to_string()
        }
        ManeuverReport::Brake(r) => format!(
            "{name} braking from {:.1} m/s: {:.2} m in {:.2} s (ideal v²/2a {:.2} m at {:.2} m/s²)",
            r.initial_speed, r.stopping_distance, r.stopping_time, r.ideal_distance, r.decel_limit
        ),
        ManeuverReport::Accel(r) => format!(
            "{name} full throttle 0-{:.0} m/s: {:.2} s over {:.1} m (final speed {:.2} m/s)",
            r.target_speed, r.time, r.distance, r.final_speed
        ),
    }
}
