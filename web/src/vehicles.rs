//! Vehicle specs for the page: the fleet's, a file's (TOML or `fleet --json`), and the chassis
//! editor's (`core::demo::chassis`), all validated as natively so a bad value is refused with
//! its field's name. Specs and edits cross as JS objects.

use dynadreamer_core::demo::chassis::ChassisEdit;
use dynadreamer_core::sim::fleet::{self, VehicleInstance, VehicleSpec};
use wasm_bindgen::prelude::*;

use crate::{from_js, js, to_js};

/// The fleet vehicle `name`'s base spec, as an object.
#[wasm_bindgen(js_name = vehicleSpec)]
pub fn vehicle_spec(name: &str) -> Result<JsValue, JsError> {
    to_js(&fleet::vehicle(name).map_err(js)?)
}

/// A spec file's text (TOML, or JSON as `dynadreamer fleet --json` prints a vehicle), parsed
/// and validated, as an object.
#[wasm_bindgen(js_name = parseVehicleSpec)]
pub fn parse_vehicle_spec(text: &str) -> Result<JsValue, JsError> {
    to_js(&VehicleSpec::from_text(text).map_err(js)?)
}

fn spec_of(value: JsValue) -> Result<VehicleSpec, JsError> {
    let spec: VehicleSpec = from_js(value, "vehicle spec")?;
    spec.validate().map_err(js)?;
    Ok(spec)
}

/// The editor's values that leave `spec` as it is: `{scale, mass, lf_share, cornering,
/// delta_max}`.
#[wasm_bindgen(js_name = chassisEdit)]
pub fn chassis_edit(spec: JsValue) -> Result<JsValue, JsError> {
    to_js(&ChassisEdit::of(&spec_of(spec)?))
}

/// `spec` with the editor's values `edit` applied, validated: the error names the field.
#[wasm_bindgen(js_name = applyChassisEdit)]
pub fn apply_chassis_edit(spec: JsValue, edit: JsValue) -> Result<JsValue, JsError> {
    let edit: ChassisEdit = from_js(edit, "chassis edit")?;
    to_js(&edit.apply(&spec_of(spec)?).map_err(js)?)
}

/// θ* = [m, Iz, lf, lr, Cf, Cr, δmax] of `spec` as driven without randomisation.
#[wasm_bindgen(js_name = specTheta)]
pub fn spec_theta(spec: JsValue) -> Result<Vec<f64>, JsError> {
    Ok(VehicleInstance::nominal(&spec_of(spec)?)
        .theta()
        .to_array()
        .to_vec())
}
