//! DynaDreamer in the browser: a wasm-bindgen API over `dynadreamer-core`. Every export returns
//! `Result<_, JsError>`; a panic hook reports anything that slips through instead of aborting
//! silently.

use dynadreamer_core::sim::env::{self, Scenario};
use dynadreamer_core::sim::{fleet, maneuver};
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

/// The world fingerprint: `steps` expert-driven env steps of `scenario` from `seed`
/// (see `dynadreamer_core::sim::env::fingerprint`), 16 hex digits, identical natively.
#[wasm_bindgen(js_name = worldFingerprint)]
pub fn world_fingerprint(scenario: &str, seed: u32, steps: u32) -> Result<String, JsError> {
    let scenario = Scenario::parse(scenario).map_err(|e| JsError::new(&e.to_string()))?;
    env::fingerprint(scenario, u64::from(seed), steps as usize)
        .map_err(|e| JsError::new(&e.to_string()))
}

#[wasm_bindgen]
extern "C" {
    #[wasm_bindgen(js_namespace = Date)]
    fn now() -> f64;
}

/// Tokenizer speed in this runtime, as JSON: `{"candle": {decode_ms, train_step_ms}, "fast":
/// {...}}` for the `cpu` preset's 64 × 64 tokenizer on `batch` frames (median of `reps`).
#[wasm_bindgen(js_name = tokenizerSpeed)]
pub fn tokenizer_speed(batch: u32, reps: u32) -> Result<String, JsError> {
    use dynadreamer_core::nn::Kernels;
    use dynadreamer_core::wm::{model::WmConfig, tokenizer};
    let config = WmConfig::cpu().tokenizer;
    let run = |kernels| {
        tokenizer::speed(config.clone(), kernels, batch as usize, reps as usize, &now)
            .map_err(|e| JsError::new(&e.to_string()))
    };
    let (candle, fast) = (run(Kernels::Candle)?, run(Kernels::Fast)?);
    Ok(format!(
        "{{\"candle\": {{\"decode_ms\": {:.2}, \"train_step_ms\": {:.2}}}, \"fast\": {{\"decode_ms\": {:.2}, \"train_step_ms\": {:.2}}}, \"decode_speedup\": {:.2}, \"train_step_speedup\": {:.2}}}",
        candle.decode_ms,
        candle.train_step_ms,
        fast.decode_ms,
        fast.train_step_ms,
        candle.decode_ms / fast.decode_ms,
        candle.train_step_ms / fast.train_step_ms
    ))
}
