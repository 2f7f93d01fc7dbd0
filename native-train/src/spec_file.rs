//! Vehicle spec files: TOML, or JSON such as one entry of `dynadreamer fleet --json`
//! (`VehicleSpec::from_text`), validated, so a bad field is an error naming it.

use std::path::Path;

use anyhow::{Context, Result};
use dynadreamer_core::sim::fleet::VehicleSpec;

pub fn read_spec(path: &Path) -> Result<VehicleSpec> {
    let shown = path.display();
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading vehicle spec {shown}"))?;
    VehicleSpec::from_text(&text).with_context(|| format!("in vehicle spec {shown}"))
}
