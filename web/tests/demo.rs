//! Runs under `wasm-pack test --node web`: the demo's API as the page uses it. The committed
//! exports (`www/weights`, DynaDreamer, and `www/weights/storm`) load and drive; a custom
//! chassis with a bad field is refused by name and the demo goes on; a held key steps the
//! world; a recorded episode replays to the same world fingerprint.

use dynadreamer_core::demo::{seeded_weights, EpisodeStart, ModelCard, Recording};
use dynadreamer_core::sim::fleet;
use dynadreamer_web::demo::{Demo, Keyboard};
use dynadreamer_web::vehicles::{apply_chassis_edit, chassis_edit, vehicle_spec};
use wasm_bindgen::prelude::*;
use wasm_bindgen_test::wasm_bindgen_test;

#[wasm_bindgen(inline_js = "
const fs = require('fs');
module.exports.readFile = (path) => fs.existsSync(path) ? new Uint8Array(fs.readFileSync(path)) : undefined;
")]
extern "C" {
    /// A file's bytes under node (the test's working directory is `web/`), or None.
    #[wasm_bindgen(js_name = readFile)]
    fn read_file(path: &str) -> Option<Vec<u8>>;
}

/// As the page builds them: plain objects (serde_json maps too, not JS `Map`s).
fn js<T: serde::Serialize>(value: &T) -> JsValue {
    value
        .serialize(&serde_wasm_bindgen::Serializer::json_compatible())
        .unwrap()
}

fn json(value: JsValue) -> serde_json::Value {
    serde_wasm_bindgen::from_value(value).unwrap()
}

fn error(e: wasm_bindgen::JsError) -> String {
    let value: JsValue = e.into();
    js_sys::Error::from(value).message().into()
}

/// The smoke-sized demo with seeded weights (no trained weights needed).
fn smoke_demo() -> Demo {
    let card = ModelCard::smoke();
    let w = seeded_weights(&card, 3).unwrap();
    Demo::new(
        &serde_json::to_string(&card).unwrap(),
        &w.wm,
        Some(w.actor),
        w.egodyn,
    )
    .unwrap()
}

#[wasm_bindgen_test]
fn both_committed_exports_load_and_drive() {
    for (dir, variant) in [
        ("../www/weights", "dynadreamer"),
        ("../www/weights/storm", "storm"),
    ] {
        let config = read_file(&format!("{dir}/config.json")).expect(dir);
        let wm = read_file(&format!("{dir}/wm.safetensors")).expect(dir);
        let actor = read_file(&format!("{dir}/actor.safetensors"));
        let egodyn = read_file(&format!("{dir}/egodyn.safetensors"));
        let mut demo = Demo::new(std::str::from_utf8(&config).unwrap(), &wm, actor, egodyn)
            .map_err(error)
            .unwrap();
        let card = json(demo.card().unwrap());
        assert_eq!(card["variant"], variant, "{dir}");
        assert_eq!(card["hasActor"], true, "{dir}");
        demo.reset(js(&EpisodeStart::new("urban", "Microlino", 0, 2)))
            .unwrap();
        let tick = json(demo.step().map_err(error).unwrap().readout().unwrap());
        assert_eq!(tick["step"], 1, "{dir}");
        assert_eq!(tick["imaginedCount"], 2, "{dir}");
        assert_eq!(
            tick["thetaHat"].as_array().unwrap().len(),
            if variant == "storm" { 0 } else { 7 },
            "{dir}: θ̂ only where ψ is read"
        );
    }
}

#[wasm_bindgen_test]
fn a_custom_chassis_with_a_bad_field_is_refused_by_name() {
    let mut demo = smoke_demo();
    let base = vehicle_spec("Microlino").unwrap();
    let mut edit = json(chassis_edit(base.clone()).unwrap());
    edit["lf_share"] = serde_json::json!(1.4);
    let refused = error(apply_chassis_edit(base.clone(), js(&edit)).unwrap_err());
    assert!(refused.contains("`lf_share`"), "{refused}");
    edit["lf_share"] = serde_json::json!(0.5);
    edit["mass"] = serde_json::json!(-10.0);
    let refused = error(apply_chassis_edit(base.clone(), js(&edit)).unwrap_err());
    assert!(refused.contains("`mass`"), "{refused}");
    edit["mass"] = serde_json::json!(900.0);
    edit["turbo"] = serde_json::json!(true);
    let refused = error(apply_chassis_edit(base.clone(), js(&edit)).unwrap_err());
    assert!(refused.contains("turbo"), "{refused}");

    // A spec that bypasses the editor is validated at the reset, and the models survive.
    let mut spec = fleet::vehicle("Microlino").unwrap();
    spec.delta_max = -0.2;
    let start = EpisodeStart {
        spec: Some(spec.clone()),
        ..EpisodeStart::new("urban", "Microlino", 1, 1)
    };
    let refused = error(demo.reset(js(&start)).err().unwrap());
    assert!(refused.contains("`delta_max`"), "{refused}");
    spec.delta_max = 0.4;
    demo.reset(js(&EpisodeStart {
        spec: Some(spec),
        ..start
    }))
    .map_err(error)
    .unwrap();
    let tick = json(demo.step().unwrap().readout().unwrap());
    assert!((tick["thetaTrue"][6].as_f64().unwrap() - 0.4).abs() < 1e-6);
    assert_eq!(tick["vehicle"], "Microlino");
}

#[wasm_bindgen_test]
fn a_held_key_steps_the_world() {
    let mut demo = smoke_demo();
    demo.set_driver("given").unwrap();
    let speed_after = |demo: &mut Demo, throttle: bool| {
        demo.reset(js(&EpisodeStart::new("highway", "T2", 5, 0)))
            .unwrap();
        let mut keyboard = Keyboard::new();
        let keys = js(&dynadreamer_core::demo::HeldKeys {
            throttle,
            ..Default::default()
        });
        let mut fingerprints = Vec::new();
        let mut vx = 0.0;
        for _ in 0..15 {
            let a = keyboard.update(keys.clone(), 0.1).unwrap();
            let tick = json(demo.step_with(a[0], a[1]).unwrap().readout().unwrap());
            assert_eq!(tick["action"][0].as_f64().unwrap() as f32, a[0]);
            vx = tick["ego"][0].as_f64().unwrap();
            fingerprints.push(demo.fingerprint().unwrap());
        }
        fingerprints.dedup();
        assert_eq!(fingerprints.len(), 15, "every tick moves the world");
        vx
    };
    let (held, coasting) = (speed_after(&mut demo, true), speed_after(&mut demo, false));
    assert!(
        held > coasting + 0.5,
        "throttle held: {held} m/s, none: {coasting} m/s"
    );
    let refused = error(demo.step_with(f32::NAN, 0.0).err().unwrap());
    assert!(
        refused.contains("action") || refused.contains("finite"),
        "{refused}"
    );
    assert!(demo.step().is_err(), "the given driver needs an action");
}

#[wasm_bindgen_test]
fn a_recorded_episode_replays_to_the_same_world_fingerprint() {
    let mut demo = smoke_demo();
    demo.reset(js(&EpisodeStart::new("urban", "Fusorosa", 8, 1)))
        .unwrap();
    for _ in 0..20 {
        if demo.step().unwrap().readout().is_err() {
            break;
        }
    }
    let recorded: Recording = serde_wasm_bindgen::from_value(demo.recording().unwrap()).unwrap();
    assert_eq!(recorded.actions.len(), 20);
    let checked = dynadreamer_web::demo::check_recording(js(&recorded)).unwrap();
    demo.set_driver("given").unwrap();
    let recording: Recording = serde_wasm_bindgen::from_value(checked).unwrap();
    demo.reset(js(&recording.start)).unwrap();
    for a in &recording.actions {
        demo.step_with(a[0], a[1]).unwrap();
    }
    assert_eq!(demo.fingerprint().unwrap(), recorded.fingerprint);
    let mut tampered = recorded.clone();
    tampered.actions[3] = [2.0, 0.0];
    let refused = error(dynadreamer_web::demo::check_recording(js(&tampered)).unwrap_err());
    assert!(refused.contains("action 3"), "{refused}");
}
