//! The presets of every config (DESIGN.md §10), one file read at compile time:
//! `core/presets.toml`. `paper` is complete; `cpu` and `smoke` overlay it with what they change;
//! a command's own table (`train.cpu`) overlays the preset of the same name once more. Each
//! config's `paper()`, `cpu()` and `smoke()` read their section from here.

use serde::de::DeserializeOwned;

/// The presets file as compiled in.
pub const FILE: &str = include_str!("../presets.toml");
/// The presets every config has.
pub const NAMES: [&str; 3] = ["paper", "cpu", "smoke"];

/// Table `overlay` merged into `base`, key by key, recursing into tables.
pub fn merge(base: &mut toml::Table, overlay: &toml::Table) {
    for (key, value) in overlay {
        match (base.get_mut(key), value) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge(b, o),
            _ => {
                base.insert(key.clone(), value.clone());
            }
        }
    }
}

fn file() -> Result<toml::Table, String> {
    FILE.parse::<toml::Table>()
        .map_err(|e| format!("core/presets.toml: {e}"))
}

/// Preset `name` as one table (sections wm, egodyn, agent, perfect, run): `paper`, overlaid by
/// `name`'s table, then by `command`'s table of `name` where given and present.
pub fn table(name: &str, command: Option<&str>) -> Result<toml::Table, String> {
    if !NAMES.contains(&name) {
        return Err(format!(
            "unknown preset `{name}`; choose {}",
            NAMES.join(", ")
        ));
    }
    let file = file()?;
    let section = |path: &[&str]| -> Option<toml::Table> {
        let mut t = &file;
        for key in path {
            t = t.get(*key)?.as_table()?;
        }
        Some(t.clone())
    };
    let mut merged = section(&["paper"]).ok_or("core/presets.toml has no [paper]")?;
    if name != "paper" {
        merge(&mut merged, &section(&[name]).unwrap_or_default());
    }
    if let Some(command) = command {
        merge(&mut merged, &section(&[command, name]).unwrap_or_default());
    }
    Ok(merged)
}

/// Section `module` of preset `name` as a config.
pub fn section<T: DeserializeOwned>(name: &str, module: &str) -> Result<T, String> {
    let mut t = table(name, None)?;
    let value = t
        .remove(module)
        .ok_or_else(|| format!("core/presets.toml: preset `{name}` has no [{module}]"))?;
    value
        .try_into()
        .map_err(|e| format!("core/presets.toml: [{name}.{module}]: {e}"))
}

/// [`section`] of a preset that must exist: the compiled-in file is checked by the tests, so a
/// failure here is a broken build, never bad input.
pub fn builtin<T: DeserializeOwned>(name: &str, module: &str) -> T {
    section(name, module).unwrap_or_else(|e| panic!("{e}"))
}
