//! DynaDreamer in the browser: a wasm-bindgen API over `dynadreamer-core`. Every export returns
//! `Result<_, JsError>`; a panic hook reports anything that slips through instead of aborting
//! silently.

use dynadreamer_core::demo::DriverChoice;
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

fn js(e: impl std::fmt::Display) -> JsError {
    JsError::new(&e.to_string())
}

/// RGB u8 → RGBA u8 for a canvas.
fn rgba(rgb: &[u8]) -> Vec<u8> {
    rgb.chunks(3)
        .flat_map(|p| [p[0], p[1], p[2], 255])
        .collect()
}

/// The demo: exported weights (see `dynadreamer export`) driving episodes in the browser.
#[wasm_bindgen]
pub struct Demo {
    models: Option<dynadreamer_core::demo::Models>,
    session: Option<dynadreamer_core::demo::Session>,
    decode_inline: bool,
    /// Who drives the next episode (the agent when there are actor weights, until `setDriver`).
    driver: DriverChoice,
}

#[wasm_bindgen]
impl Demo {
    /// `config` is the export's config.json; `wm`, `actor` and `egodyn` its safetensors bytes
    /// (no actor: the expert drives; no egodyn: only for `storm`).
    #[wasm_bindgen(constructor)]
    pub fn new(
        config: &str,
        wm: &[u8],
        actor: Option<Vec<u8>>,
        egodyn: Option<Vec<u8>>,
    ) -> Result<Demo, JsError> {
        let card: dynadreamer_core::demo::ModelCard =
            serde_json::from_str(config).map_err(|e| js(format!("config.json: {e}")))?;
        let models = dynadreamer_core::demo::Models::from_bytes(
            card,
            wm,
            actor.as_deref(),
            egodyn.as_deref(),
        )
        .map_err(js)?;
        let driver = DriverChoice::default_for(models.actor.is_some());
        Ok(Demo {
            models: Some(models),
            session: None,
            decode_inline: true,
            driver,
        })
    }

    /// Starts an episode: `scenario` urban | highway, `vehicle` a fleet name, `train-pool`,
    /// `scaled-pool` or `zero-shot`, `horizon` imagined frames per tick.
    pub fn reset(
        &mut self,
        scenario: &str,
        vehicle: &str,
        seed: u32,
        horizon: u32,
    ) -> Result<(), JsError> {
        // Bad names are refused before the models move into a session, so they survive.
        Scenario::parse(scenario).map_err(js)?;
        dynadreamer_core::sim::env::VehicleChoice::parse(vehicle).map_err(js)?;
        let models = match (self.session.take(), self.models.take()) {
            (Some(session), _) => session.into_models(),
            (None, Some(models)) => models,
            (None, None) => return Err(js("the demo lost its models in a failed reset")),
        };
        let mut session = dynadreamer_core::demo::Session::new(
            models,
            scenario,
            vehicle,
            u64::from(seed),
            horizon as usize,
        )
        .map_err(js)?;
        session.set_clock(now);
        session.decode_inline = self.decode_inline;
        // Kept before the driver is applied, so that an error cannot lose the models.
        self.session
            .insert(session)
            .set_driver(self.driver)
            .map_err(js)
    }

    /// Who drives from the next `reset` on: `agent` (the trained actor) or `expert` (the
    /// privileged route follower; the world model and the identifier still run every step).
    /// An unknown name, or `agent` without actor weights, is an error.
    #[wasm_bindgen(js_name = setDriver)]
    pub fn set_driver(&mut self, name: &str) -> Result<(), JsError> {
        let choice = DriverChoice::parse(name).map_err(js)?;
        choice.check(self.has_actor()).map_err(js)?;
        self.driver = choice;
        Ok(())
    }

    /// `agent` or `expert`: who drives the current episode (or the next one, before `reset`).
    pub fn driver(&self) -> String {
        self.session
            .as_ref()
            .map_or(self.driver, |s| s.driver())
            .name()
            .into()
    }

    fn has_actor(&self) -> bool {
        self.models().is_some_and(|m| m.actor.is_some())
    }

    fn models(&self) -> Option<&dynadreamer_core::demo::Models> {
        self.session
            .as_ref()
            .map(|s| s.models())
            .or(self.models.as_ref())
    }

    /// Whether `step` decodes the imagined frames itself (the default) or hands back the
    /// latents (`DemoTick.imaginedLatents`) for `FrameDecoder`s in other workers.
    #[wasm_bindgen(js_name = setDecodeInline)]
    pub fn set_decode_inline(&mut self, inline: bool) {
        self.decode_inline = inline;
        if let Some(session) = self.session.as_mut() {
            session.decode_inline = inline;
        }
    }

    /// One tick; an error (not a panic) before `reset` or after the episode ended.
    pub fn step(&mut self) -> Result<DemoTick, JsError> {
        let session = self
            .session
            .as_mut()
            .ok_or_else(|| js("call reset first"))?;
        let tick = session.tick().map_err(js)?;
        let latent_width = session.models().card.wm.tokenizer.latent();
        Ok(DemoTick { tick, latent_width })
    }

    /// The ego-dynamics head's θ̂ range: 7 lowest then 7 highest values (empty without it).
    #[wasm_bindgen(js_name = thetaRange)]
    pub fn theta_range(&self) -> Vec<f32> {
        match self.models().and_then(|m| m.ego.as_ref()) {
            Some(ego) => {
                let (lo, hi) = ego.theta_range();
                lo.iter().chain(&hi).copied().collect()
            }
            None => Vec::new(),
        }
    }

    /// Side of the BEV frames in pixels.
    #[wasm_bindgen(js_name = frameSize)]
    pub fn frame_size(&self) -> usize {
        self.models().map_or(0, |m| m.card.wm.tokenizer.image)
    }
}

/// What one tick shows.
#[wasm_bindgen]
pub struct DemoTick {
    tick: dynadreamer_core::demo::Tick,
    latent_width: usize,
}

#[wasm_bindgen]
impl DemoTick {
    /// The real BEV as RGBA.
    pub fn bev(&self) -> Vec<u8> {
        rgba(&self.tick.bev)
    }

    /// All imagined frames as RGBA, one after the other.
    pub fn imagined(&self) -> Vec<u8> {
        self.tick.imagined.iter().flat_map(|f| rgba(f)).collect()
    }

    /// Imagined frames of this tick, decoded here or not.
    #[wasm_bindgen(js_name = imaginedCount)]
    pub fn imagined_count(&self) -> usize {
        let latent = self.tick.imagined_latents.len();
        self.tick
            .imagined
            .len()
            .max(latent / self.latent_width.max(1))
    }

    /// The imagined latents (count × latent), when the demo does not decode inline.
    #[wasm_bindgen(js_name = imaginedLatents)]
    pub fn imagined_latents(&self) -> Vec<f32> {
        self.tick.imagined_latents.clone()
    }

    /// θ̂ = [m, Iz, lf, lr, Cf, Cr, δmax] (empty without an ego-dynamics module).
    #[wasm_bindgen(js_name = thetaHat)]
    pub fn theta_hat(&self) -> Vec<f32> {
        self.tick.theta_hat.map(|t| t.to_vec()).unwrap_or_default()
    }

    #[wasm_bindgen(js_name = thetaTrue)]
    pub fn theta_true(&self) -> Vec<f32> {
        self.tick.theta_true.to_vec()
    }

    /// x_{t+1} = [vx, vy, ax, ay, ω, ω̇] after the step.
    pub fn ego(&self) -> Vec<f64> {
        self.tick.ego.to_vec()
    }

    /// The ego-dynamics prediction x̂ of `ego` made before the step (empty without the module).
    #[wasm_bindgen(js_name = egoPredicted)]
    pub fn ego_predicted(&self) -> Vec<f32> {
        self.tick
            .ego_predicted
            .map(|x| x.to_vec())
            .unwrap_or_default()
    }

    pub fn action(&self) -> Vec<f32> {
        self.tick.action.to_vec()
    }

    pub fn reward(&self) -> f64 {
        self.tick.reward
    }

    /// The reward terms in the order of `RewardTerms::NAMES`.
    #[wasm_bindgen(js_name = rewardTerms)]
    pub fn reward_terms(&self) -> Vec<f64> {
        let r = &self.tick.reward_terms;
        vec![
            r.speed,
            r.lateral,
            r.heading,
            r.waypoint,
            r.stability,
            r.collision,
            r.destination,
        ]
    }

    /// collision | outoflane | arrival | timeout, or undefined while the episode runs.
    pub fn end(&self) -> Option<String> {
        self.tick.end.map(|e| format!("{e:?}").to_lowercase())
    }

    pub fn step(&self) -> u32 {
        self.tick.step
    }

    /// Milliseconds of this tick by phase: [identify, encode, act, imagine, decode, env].
    pub fn timing(&self) -> Vec<f64> {
        let t = &self.tick.timing;
        vec![t.identify, t.encode, t.act, t.imagine, t.decode, t.env]
    }

    pub fn vehicle(&self) -> String {
        self.tick.vehicle.clone()
    }
}

/// The world model's BEV decoder alone: decodes a `Demo`'s imagined latents in another worker.
#[wasm_bindgen]
pub struct FrameDecoder {
    decoder: dynadreamer_core::demo::FrameDecoder,
}

#[wasm_bindgen]
impl FrameDecoder {
    /// From the export's config.json and wm.safetensors bytes.
    #[wasm_bindgen(constructor)]
    pub fn new(config: &str, wm: &[u8]) -> Result<FrameDecoder, JsError> {
        let card: dynadreamer_core::demo::ModelCard =
            serde_json::from_str(config).map_err(|e| js(format!("config.json: {e}")))?;
        Ok(FrameDecoder {
            decoder: dynadreamer_core::demo::FrameDecoder::from_bytes(&card, wm).map_err(js)?,
        })
    }

    /// count × latent floats to count RGBA frames, one after the other.
    pub fn decode(&self, latents: &[f32]) -> Result<Vec<u8>, JsError> {
        let frames = self.decoder.decode(latents).map_err(js)?;
        Ok(frames.iter().flat_map(|f| rgba(f)).collect())
    }
}
