//! DynaDreamer in the browser: a wasm-bindgen API over `dynadreamer-core`. Every export returns
//! `Result<_, JsError>`; a panic hook reports anything that slips through instead of aborting
//! silently.
//!
//! - [`demo`]: the demo session (`Demo`, its ticks, recordings and replays) and the decoder for
//!   other workers;
//! - [`vehicles`]: vehicle specs, the chassis editor and the keyboard driver.
//!
//! Structured values cross the boundary as JS objects through `serde-wasm-bindgen`; pixels
//! cross as typed arrays, or are drawn into a worker's `OffscreenCanvas` (`web-sys`) without
//! leaving wasm memory.

pub mod demo;
pub mod vehicles;

use dynadreamer_core::sim::env::Scenario;
use dynadreamer_core::sim::{fingerprint, fleet};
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
    fingerprint::vehicle(vehicle, u64::from(seed), steps as usize)
        .map_err(|e| JsError::new(&e.to_string()))
}

/// The world fingerprint: `steps` expert-driven env steps of `scenario` from `seed`
/// (see `dynadreamer_core::sim::fingerprint::world`), 16 hex digits, identical natively.
#[wasm_bindgen(js_name = worldFingerprint)]
pub fn world_fingerprint(scenario: &str, seed: u32, steps: u32) -> Result<String, JsError> {
    fingerprint_frames(scenario, seed, steps, None)
}

/// The world fingerprint with `bev` × `bev` frames rendered and their pixels hashed
/// (`dynadreamer_core::sim::fingerprint::world_frames`), identical natively.
#[wasm_bindgen(js_name = bevFingerprint)]
pub fn bev_fingerprint(scenario: &str, seed: u32, steps: u32, bev: u32) -> Result<String, JsError> {
    fingerprint_frames(scenario, seed, steps, Some(bev as usize))
}

fn fingerprint_frames(
    scenario: &str,
    seed: u32,
    steps: u32,
    bev: Option<usize>,
) -> Result<String, JsError> {
    let scenario = Scenario::parse(scenario).map_err(|e| JsError::new(&e.to_string()))?;
    fingerprint::world_frames(scenario, u64::from(seed), steps as usize, bev)
        .map_err(|e| JsError::new(&e.to_string()))
}

#[wasm_bindgen]
extern "C" {
    /// Milliseconds with sub-millisecond resolution, in pages, workers and node alike.
    #[wasm_bindgen(js_namespace = performance)]
    pub(crate) fn now() -> f64;
}

/// Tokenizer speed in this runtime, as JSON: `{"candle": {decode_ms, sampled_decode_ms,
/// train_step_ms}, "fast": {...}, integer_decode_ms, ...}` for the `cpu` preset's 64 × 64
/// tokenizer on `batch` frames (median of `reps`); `integer_decode_speedup` is the float
/// sampled decode's time over the integer decoder's (the demo's).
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
        "{{\"candle\": {{\"decode_ms\": {:.2}, \"sampled_decode_ms\": {:.2}, \"train_step_ms\": {:.2}}}, \"fast\": {{\"decode_ms\": {:.2}, \"sampled_decode_ms\": {:.2}, \"train_step_ms\": {:.2}}}, \"integer_decode_ms\": {:.2}, \"decode_speedup\": {:.2}, \"train_step_speedup\": {:.2}, \"integer_decode_speedup\": {:.2}}}",
        candle.decode_ms,
        candle.sampled_decode_ms,
        candle.train_step_ms,
        fast.decode_ms,
        fast.sampled_decode_ms,
        fast.train_step_ms,
        fast.integer_decode_ms,
        candle.decode_ms / fast.decode_ms,
        candle.train_step_ms / fast.train_step_ms,
        fast.sampled_decode_ms / fast.integer_decode_ms
    ))
}

pub(crate) fn js(e: impl std::fmt::Display) -> JsError {
    JsError::new(&e.to_string())
}

/// A Rust value as a JS object.
pub(crate) fn to_js<T: serde::Serialize>(value: &T) -> Result<JsValue, JsError> {
    value
        .serialize(&serde_wasm_bindgen::Serializer::json_compatible())
        .map_err(js)
}

/// A JS object as a Rust value; `what` names it in the error, and serde names an unknown,
/// missing or mistyped field. The value goes through `serde_json::Value` because
/// serde-wasm-bindgen reads only a struct's own fields, so `deny_unknown_fields` would never
/// see a misspelt key.
pub(crate) fn from_js<T: serde::de::DeserializeOwned>(
    value: JsValue,
    what: &str,
) -> Result<T, JsError> {
    let bad = |e: &dyn std::fmt::Display| js(format!("{what}: {e}"));
    let tree: serde_json::Value = serde_wasm_bindgen::from_value(value).map_err(|e| bad(&e))?;
    serde_json::from_value(tree).map_err(|e| bad(&e))
}
