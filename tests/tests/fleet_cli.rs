//! What `dynadreamer fleet --json` and `dynadreamer chassis` print (issue: foundation).

use dynadreamer_core::sim::fleet;
use dynadreamer_train::fleet_cmd::{self, VehicleSource};
use serde_json::Value;

fn entries() -> Vec<Value> {
    fleet_cmd::fleet_json().as_array().unwrap().clone()
}

fn by_name(name: &str) -> Value {
    entries().into_iter().find(|e| e["name"] == name).unwrap()
}

#[test]
fn fleet_json_lists_the_papers_nineteen_vehicles() {
    let all = entries();
    assert_eq!(all.len(), 19);
    let train: Vec<&Value> = all.iter().filter(|e| e["split"] == "train").collect();
    assert_eq!(train.len(), 17);
    let mut categories: Vec<&str> = train
        .iter()
        .map(|e| e["category"].as_str().unwrap())
        .collect();
    categories.sort();
    categories.dedup();
    assert_eq!(categories, ["sedan", "suv", "truck", "van"]);
    let wheelbases: Vec<f64> = train
        .iter()
        .map(|e| e["wheelbase"].as_f64().unwrap())
        .collect();
    let lightest = train
        .iter()
        .map(|e| e["mass"].as_f64().unwrap())
        .fold(f64::MAX, f64::min);
    assert_eq!(wheelbases.iter().copied().fold(f64::MAX, f64::min), 2.31);
    assert_eq!(wheelbases.iter().copied().fold(f64::MIN, f64::max), 5.0);
    assert_eq!(lightest, 1105.0);

    let bus = by_name("Fusorosa");
    assert_eq!(
        (bus["split"].as_str(), bus["category"].as_str()),
        (Some("zero-shot"), Some("bus"))
    );
    assert_eq!(bus["wheelbase"], 5.63);
    let micro = by_name("Microlino");
    assert_eq!(
        (micro["split"].as_str(), micro["category"].as_str()),
        (Some("zero-shot"), Some("micro"))
    );
    assert_eq!(
        (micro["wheelbase"].as_f64(), micro["mass"].as_f64()),
        (Some(1.52), Some(706.0))
    );
}

#[test]
fn fleet_json_theta_has_every_parameter_in_si_units() {
    for e in entries() {
        let theta = e["theta"].as_object().unwrap();
        for key in fleet::Theta::NAMES {
            let value = theta[key].as_f64().unwrap();
            assert!(value > 0.0, "{} {key} = {value}", e["name"]);
        }
        // Radians, not degrees: every road wheel locks below 40°.
        assert!(theta["delta_max"].as_f64().unwrap() < 40f64.to_radians());
        assert_eq!(theta["m"], e["mass"]);
    }
}

#[test]
fn chassis_command_reports_every_maneuver() {
    let spec = fleet_cmd::load_vehicle(VehicleSource::Name("MKZ")).unwrap();
    for name in [
        "steady-circle",
        "step-steer",
        "sine-sweep",
        "brake",
        "accel",
    ] {
        let report = fleet_cmd::chassis_report(&spec, name, None).unwrap();
        let json = serde_json::to_value(&report).unwrap();
        assert_eq!(json["maneuver"], name);
        let text = fleet_cmd::format_report(&spec.name, &report);
        assert!(text.starts_with("MKZ") && !text.contains("NaN"), "{text}");
    }
}

#[test]
fn chassis_command_rejects_bad_input_by_name() {
    let spec = fleet_cmd::load_vehicle(VehicleSource::Name("MKZ")).unwrap();
    let err = fleet_cmd::chassis_report(&spec, "donut", None)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("donut") && err.contains("steady-circle"),
        "{err}"
    );
    let err = fleet_cmd::chassis_report(&spec, "brake", Some(f64::NAN))
        .unwrap_err()
        .to_string();
    assert!(err.contains("--speed"), "{err}");
    let err = fleet_cmd::load_vehicle(VehicleSource::Name("Tardis"))
        .unwrap_err()
        .to_string();
    assert!(err.contains("Tardis"), "{err}");
    let err =
        fleet_cmd::load_vehicle(VehicleSource::SpecFile("/nonexistent/spec.toml")).unwrap_err();
    assert!(
        format!("{err:#}").contains("/nonexistent/spec.toml"),
        "{err:#}"
    );
}
