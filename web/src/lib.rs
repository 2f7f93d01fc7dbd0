//! DynaDreamer in the browser: a wasm-bindgen API over `dynadreamer-core`. Every export returns
//! `Result<_, JsError>`; a panic hook reports anything that slips through instead of aborting
//! silently.

use dynadreamer_core::sim::env::{hash_step, DrivingEnv, EnvConfig, ResetOptions, Scenario};
use dynadreamer_core::sim::expert::Expert;
use dynadreamer_core::sim::{fleet, maneuver};
use dynadreamer_core::util::TrajectoryHash;
use wasm_bindgen::prelude::*;

/// Installs the panic hook that forwards panic messages to the JS console.
#[wasm_bindgen(start)]
pub fn start() {
    console_error_panic_hook::set_once();
}

/// Names of every fleet vehicle, training pool first.
#[wasm_bindgen(js_name = vehicleNames)]
pub fn vehicle_names() -> Vec<String> {
    fleet::fleet().into_iter().map(|v| v.name).collect()
}

/// The determinism fingerprint of `vehicle` (randomised with `seed`, driven randomly for
/// `steps` steps): 16 hex digits, identical natively and in wasm.
#[wasm_bindgen(js_name = chassisFingerprint)]
pub fn chassis_fingerprint(vehicle: &str, seed: u32, steps: u32) -> Result<String, JsError> {
    maneuver::fingerprint(vehicle, u64::from(seed), steps as usize)
        .map_err(|e| JsError::new(&e.to_string()))
}

/// The world fingerprint: one expert episode of `scenario` with `seed` (training pool,
/// randomised, no rendering), hashed over every step's ego state, reward and position.
#[wasm_bindgen(js_name = worldFingerprint)]
pub fn world_fingerprint(scenario: &str, seed: u32) -> Result<String, JsError> {
    let js = |e: &dyn std::fmt::Display| JsError::new(&e.to_string());
    let mut config = EnvConfig::new(Scenario::parse(scenario).map_err(|e| js(&e))?);
    config.render = false;
    let mut env = DrivingEnv::new(config).map_err(|e| js(&e))?;
    env.reset(u64::from(seed), &ResetOptions::default())
        .map_err(|e| js(&e))?;
    let mut expert = Expert::new();
    let mut hash = TrajectoryHash::new();
    loop {
        let action = expert.act(&mut env);
        let step = env.step_action(action).map_err(|e| js(&e))?;
        hash_step(&mut hash, &step);
        if step.terminated || step.truncated {
            return Ok(hash.hex());
        }
    }
}
