//! The demo session in a worker: exported weights (see `dynadreamer export`) driving episodes.
//!
//! A tick's read-outs (θ̂, θ*, ego state, reward terms, timing, the imagination score) come as
//! one JS object (`DemoTick.readout`, serde-wasm-bindgen) instead of a getter call and an
//! `Array.from` copy per field. Its pixels come as typed arrays, or are drawn into an
//! `OffscreenCanvas` the page handed the worker (`DemoTick.drawStrip`, web-sys), so in compare
//! mode the imagined frames never leave wasm memory.

use dynadreamer_core::demo::{
    DriverChoice, EpisodeStart, ImaginationReadout, KeyboardDriver, Models, Recording, Session,
    Tick, TickTiming,
};
use dynadreamer_core::sim::env::{Scenario, VehicleChoice};
use serde::Serialize;
use wasm_bindgen::prelude::*;
use wasm_bindgen::Clamped;
use web_sys::{ImageData, OffscreenCanvasRenderingContext2d};

use crate::{from_js, js, now, to_js};

/// RGB u8 → RGBA u8 for a canvas.
fn rgba(rgb: &[u8]) -> Vec<u8> {
    rgb.chunks(3)
        .flat_map(|p| [p[0], p[1], p[2], 255])
        .collect()
}

fn card(config: &str) -> Result<dynadreamer_core::demo::ModelCard, JsError> {
    serde_json::from_str(config).map_err(|e| js(format!("config.json: {e}")))
}

/// The demo: one set of exported weights and the episode they drive.
#[wasm_bindgen]
pub struct Demo {
    models: Option<Models>,
    session: Option<Session>,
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
        let models = Models::from_bytes(card(config)?, wm, actor.as_deref(), egodyn.as_deref())
            .map_err(js)?;
        let driver = DriverChoice::default_for(models.actor.is_some());
        Ok(Demo {
            models: Some(models),
            session: None,
            decode_inline: true,
            driver,
        })
    }

    /// What the weights are: `{variant, envSteps, scenario, hasActor, frameSize}`.
    pub fn card(&self) -> Result<JsValue, JsError> {
        #[derive(Serialize)]
        #[serde(rename_all = "camelCase")]
        struct Card {
            variant: String,
            env_steps: usize,
            scenario: String,
            has_actor: bool,
            frame_size: usize,
        }
        let m = self
            .models()
            .ok_or_else(|| js("the demo lost its models"))?;
        to_js(&Card {
            variant: format!("{:?}", m.card.wm.variant).to_lowercase(),
            env_steps: m.card.env_steps,
            scenario: m.card.scenario.clone(),
            has_actor: m.actor.is_some(),
            frame_size: m.card.wm.tokenizer.image,
        })
    }

    /// Starts an episode from `start` = `{scenario, vehicle, spec?, seed, horizon}`
    /// (`core::demo::EpisodeStart`): `vehicle` a fleet name, `train-pool`, `scaled-pool` or
    /// `zero-shot`, or a label when `spec`, a custom vehicle spec, is given. Anything bad is
    /// refused, naming it, before the models move, so the demo goes on working.
    pub fn reset(&mut self, start: JsValue) -> Result<(), JsError> {
        let start: EpisodeStart = from_js(start, "episode start")?;
        Scenario::parse(&start.scenario).map_err(js)?;
        match &start.spec {
            Some(spec) => spec.validate().map_err(js)?,
            None => {
                VehicleChoice::parse(&start.vehicle).map_err(js)?;
            }
        }
        let models = match (self.session.take(), self.models.take()) {
            (Some(session), _) => session.into_models(),
            (None, Some(models)) => models,
            (None, None) => return Err(js("the demo lost its models in a failed reset")),
        };
        let mut session = Session::start(models, start).map_err(js)?;
        session.set_clock(now);
        session.decode_inline = self.decode_inline;
        // Kept before the driver is applied, so that an error cannot lose the models.
        self.session
            .insert(session)
            .set_driver(self.driver)
            .map_err(js)
    }

    /// Who drives from the next `reset` on: `agent` (the trained actor), `expert` (the
    /// privileged route follower) or `given` (the caller's actions, `stepWith`); the world
    /// model and the identifier run every step either way. An unknown name, or `agent` without
    /// actor weights, is an error.
    #[wasm_bindgen(js_name = setDriver)]
    pub fn set_driver(&mut self, name: &str) -> Result<(), JsError> {
        let choice = DriverChoice::parse(name).map_err(js)?;
        choice.check(self.has_actor()).map_err(js)?;
        self.driver = choice;
        Ok(())
    }

    /// Who drives the current episode (or the next one, before `reset`).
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

    fn models(&self) -> Option<&Models> {
        self.session
            .as_ref()
            .map(|s| s.models())
            .or(self.models.as_ref())
    }

    /// Whether `step` decodes the imagined frames itself (the default, and the only way the
    /// imagination is scored) or hands back the latents (`DemoTick.imaginedLatents`) for
    /// `FrameDecoder`s in other workers.
    #[wasm_bindgen(js_name = setDecodeInline)]
    pub fn set_decode_inline(&mut self, inline: bool) {
        self.decode_inline = inline;
        if let Some(session) = self.session.as_mut() {
            session.decode_inline = inline;
        }
    }

    fn session(&mut self) -> Result<&mut Session, JsError> {
        self.session.as_mut().ok_or_else(|| js("call reset first"))
    }

    fn wrap(&mut self, tick: Tick) -> Result<DemoTick, JsError> {
        let side = self.session()?.models().card.wm.tokenizer.image;
        let latent_width = self.session()?.models().card.wm.tokenizer.latent();
        Ok(DemoTick {
            tick,
            latent_width,
            side,
        })
    }

    /// One tick with the actor or the expert at the wheel; an error (not a panic) before
    /// `reset`, after the episode ended, or when the `given` driver drives.
    pub fn step(&mut self) -> Result<DemoTick, JsError> {
        let tick = self.session()?.tick().map_err(js)?;
        self.wrap(tick)
    }

    /// One tick with a_t = [acc, steer] given (the `given` driver): a person's keys, a
    /// recorded action or the driving model's in compare mode. Non-finite or out-of-range
    /// values are refused before anything moves.
    #[wasm_bindgen(js_name = stepWith)]
    pub fn step_with(&mut self, acc: f32, steer: f32) -> Result<DemoTick, JsError> {
        let tick = self.session()?.tick_with(Some([acc, steer])).map_err(js)?;
        self.wrap(tick)
    }

    /// The world fingerprint of the episode so far (16 hex digits; the same natively).
    pub fn fingerprint(&mut self) -> Result<String, JsError> {
        Ok(self.session()?.fingerprint())
    }

    /// The episode so far, `{start, actions, fingerprint}` (`core::demo::Recording`).
    pub fn recording(&mut self) -> Result<JsValue, JsError> {
        to_js(&self.session()?.recording())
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

/// Checks that a recording replays: `{start, actions, fingerprint}` is valid and its actions
/// are finite and in range (a file from elsewhere is refused with what is wrong).
#[wasm_bindgen(js_name = checkRecording)]
pub fn check_recording(recording: JsValue) -> Result<JsValue, JsError> {
    let r: Recording = from_js(recording, "recording")?;
    for (i, a) in r.actions.iter().enumerate() {
        dynadreamer_core::sim::chassis::Action::new(f64::from(a[0]), f64::from(a[1]))
            .map_err(|e| js(format!("recording: action {i}: {e}")))?;
    }
    to_js(&r)
}

/// A tick's numbers, as one JS object.
#[derive(Serialize)]
#[serde(rename_all = "camelCase")]
struct Readout<'a> {
    step: u32,
    vehicle: &'a str,
    /// θ̂ and θ* = [m, Iz, lf, lr, Cf, Cr, δmax]; θ̂ empty without an ego-dynamics module.
    theta_hat: Vec<f32>,
    theta_true: [f32; 7],
    /// x_{t+1} = [vx, vy, ax, ay, ω, ω̇] after the step, and the identifier's prediction of it.
    ego: [f64; 6],
    ego_predicted: Vec<f32>,
    action: [f32; 2],
    reward: f64,
    /// In the order of `RewardTerms::NAMES`.
    reward_terms: [f64; 7],
    /// collision | outoflane | arrival | timeout, or null while the episode runs.
    end: Option<String>,
    /// Milliseconds by phase: [identify, encode, act, imagine, decode, env].
    timing: [f64; 6],
    imagination: Option<&'a ImaginationReadout>,
    imagined_count: usize,
}

fn phases(t: &TickTiming) -> [f64; 6] {
    [t.identify, t.encode, t.act, t.imagine, t.decode, t.env]
}

/// What one tick shows.
#[wasm_bindgen]
pub struct DemoTick {
    tick: Tick,
    latent_width: usize,
    side: usize,
}

#[wasm_bindgen]
impl DemoTick {
    /// Every number of the tick as one object (see `Readout`).
    pub fn readout(&self) -> Result<JsValue, JsError> {
        let t = &self.tick;
        let r = &t.reward_terms;
        to_js(&Readout {
            step: t.step,
            vehicle: &t.vehicle,
            theta_hat: t.theta_hat.map(|x| x.to_vec()).unwrap_or_default(),
            theta_true: t.theta_true,
            ego: t.ego,
            ego_predicted: t.ego_predicted.map(|x| x.to_vec()).unwrap_or_default(),
            action: t.action,
            reward: t.reward,
            reward_terms: [
                r.speed,
                r.lateral,
                r.heading,
                r.waypoint,
                r.stability,
                r.collision,
                r.destination,
            ],
            end: t.end.map(|e| format!("{e:?}").to_lowercase()),
            timing: phases(&t.timing),
            imagination: t.imagination.as_ref(),
            imagined_count: self.imagined_count(),
        })
    }

    /// The real BEV as RGBA.
    pub fn bev(&self) -> Vec<u8> {
        rgba(&self.tick.bev)
    }

    /// All imagined frames as RGBA, one after the other (inline decoding).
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

    /// Draws the imagined frames side by side into `ctx` (a worker's OffscreenCanvas, at
    /// least count·side × side pixels), from wasm memory: the frames are never copied into JS
    /// arrays or posted to the page. Returns how many it drew.
    #[wasm_bindgen(js_name = drawStrip)]
    pub fn draw_strip(&self, ctx: &OffscreenCanvasRenderingContext2d) -> Result<usize, JsError> {
        let side = self.side as u32;
        for (i, frame) in self.tick.imagined.iter().enumerate() {
            let pixels = rgba(frame);
            let image = ImageData::new_with_u8_clamped_array_and_sh(Clamped(&pixels), side, side)
                .map_err(|e| js(format!("ImageData: {e:?}")))?;
            ctx.put_image_data(&image, f64::from(side) * i as f64, 0.0)
                .map_err(|e| js(format!("putImageData: {e:?}")))?;
        }
        Ok(self.tick.imagined.len())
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
        Ok(FrameDecoder {
            decoder: dynadreamer_core::demo::FrameDecoder::from_bytes(&card(config)?, wm)
                .map_err(js)?,
        })
    }

    /// count × latent floats to count RGBA frames, one after the other.
    pub fn decode(&self, latents: &[f32]) -> Result<Vec<u8>, JsError> {
        let frames = self.decoder.decode(latents).map_err(js)?;
        Ok(frames.iter().flat_map(|f| rgba(f)).collect())
    }
}

/// A keyboard driver for a worker: held keys to a smoothed action (`core::demo::driver`).
#[wasm_bindgen]
pub struct Keyboard {
    driver: KeyboardDriver,
}

#[wasm_bindgen]
impl Keyboard {
    #[wasm_bindgen(constructor)]
    pub fn new() -> Keyboard {
        Keyboard {
            driver: KeyboardDriver::new(),
        }
    }

    /// The action [acc, steer] after `dt` seconds with `keys` =
    /// `{throttle, brake, left, right}` held.
    pub fn update(&mut self, keys: JsValue, dt: f32) -> Result<Vec<f32>, JsError> {
        let keys = from_js(keys, "held keys")?;
        Ok(self.driver.update(keys, dt).map_err(js)?.to_vec())
    }
}

impl Default for Keyboard {
    fn default() -> Self {
        Self::new()
    }
}
