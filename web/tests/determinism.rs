//! Runs under `wasm-pack test --node web`: the chassis and the whole driving world are
//! bit-identical in wasm and natively.

use dynadreamer_web::{chassis_fingerprint, vehicle_names, world_fingerprint};
use wasm_bindgen_test::wasm_bindgen_test;

const GOLDEN_FINGERPRINT: &str =
    include_str!("../../core/tests/golden/chassis_model3_seed7_500.hex");

#[wasm_bindgen_test]
fn chassis_fingerprint_matches_the_native_golden_value() {
    assert_eq!(
        chassis_fingerprint("Model3", 7, 500).unwrap(),
        GOLDEN_FINGERPRINT.trim()
    );
}

#[wasm_bindgen_test]
fn fleet_has_nineteen_vehicles() {
    let names = vehicle_names();
    assert_eq!(names.len(), 19);
    assert!(names.iter().any(|n| n == "Microlino") && names.iter().any(|n| n == "Fusorosa"));
}

const GOLDEN_WORLD: &str = include_str!("../../core/tests/golden/world_urban_seed11_500.hex");

#[wasm_bindgen_test]
fn world_fingerprint_matches_the_native_golden_value() {
    assert_eq!(
        world_fingerprint("urban", 11, 500).unwrap(),
        GOLDEN_WORLD.trim()
    );
}

#[wasm_bindgen_test]
fn bad_scenario_is_an_error_not_a_panic() {
    assert!(world_fingerprint("moon", 1, 10).is_err());
}
