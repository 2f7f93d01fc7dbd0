//! `core/presets.toml`: every preset of every config reads, the overlays change only keys that
//! `paper` has (a misspelt key would otherwise be a silent no-op), and some of the values the
//! runs depend on.

use dynadreamer_core::agent::perfect::PerfectModelConfig;
use dynadreamer_core::agent::AgentConfig;
use dynadreamer_core::egodyn::EgoDynConfig;
use dynadreamer_core::presets::{section, table, FILE, NAMES};
use dynadreamer_core::wm::model::WmConfig;

#[test]
fn every_preset_of_every_config_reads() {
    for name in NAMES {
        section::<WmConfig>(name, "wm").unwrap();
        section::<EgoDynConfig>(name, "egodyn").unwrap();
        section::<AgentConfig>(name, "agent").unwrap();
        section::<PerfectModelConfig>(name, "perfect").unwrap();
    }
    let err = table("huge", None).unwrap_err();
    assert!(
        err.contains("huge") && err.contains("paper, cpu, smoke"),
        "{err}"
    );
}

/// Every key path of `overlay` below `path` exists in `paper`; returns the paths that do not.
fn unknown_keys(overlay: &toml::Table, paper: &toml::Table, path: &str) -> Vec<String> {
    let mut out = Vec::new();
    for (key, value) in overlay {
        let here = format!("{path}.{key}");
        match (value, paper.get(key)) {
            (_, None) => out.push(here),
            (toml::Value::Table(o), Some(toml::Value::Table(p))) => {
                out.extend(unknown_keys(o, p, &here))
            }
            _ => {}
        }
    }
    out
}

#[test]
fn overlays_only_change_keys_the_paper_preset_has() {
    let file: toml::Table = FILE.parse().unwrap();
    let paper = file["paper"].as_table().unwrap();
    let mut unknown = Vec::new();
    for name in ["cpu", "smoke"] {
        unknown.extend(unknown_keys(file[name].as_table().unwrap(), paper, name));
    }
    for (name, overlay) in file["train"].as_table().unwrap() {
        unknown.extend(unknown_keys(
            overlay.as_table().unwrap(),
            paper,
            &format!("train.{name}"),
        ));
    }
    assert!(unknown.is_empty(), "keys `paper` lacks: {unknown:?}");
    // A misspelt overlay key is caught by the check above.
    let typo: toml::Table = "[wm]\nwidht = 3\n".parse().unwrap();
    assert_eq!(unknown_keys(&typo, paper, "cpu"), ["cpu.wm.widht"]);
}

#[test]
fn presets_hold_the_sizes_the_runs_were_made_with() {
    let (paper, cpu, smoke) = (WmConfig::paper(), WmConfig::cpu(), WmConfig::smoke());
    assert_eq!(
        (paper.width, paper.seq_len, paper.tokenizer.image),
        (512, 64, 128)
    );
    assert_eq!(
        (cpu.width, cpu.seq_len, cpu.batch, cpu.tokenizer.image),
        (256, 24, 4, 64)
    );
    assert_eq!(cpu.layers, paper.layers, "cpu keeps what it does not name");
    assert_eq!((smoke.width, smoke.tokenizer.channels), (32, 4));
    let ego = EgoDynConfig::cpu();
    assert_eq!((ego.k_pred, ego.action_history, ego.updates), (12, 8, 4500));
    assert!(ego.actuator_lags && !EgoDynConfig::paper().actuator_lags);
    assert_eq!(AgentConfig::paper().learning_rate, 3e-5);
    assert_eq!(AgentConfig::cpu().hidden, 256);
    assert_eq!(PerfectModelConfig::cpu().starts, 256);
    assert_eq!(PerfectModelConfig::paper().starts, 1024);
}
