//! `dynadreamer train`: typed `--set` overrides that reject unknown keys, and a smoke run that
//! writes its run folder.

use dynadreamer_train::train_cmd::{train, TrainConfig};

#[test]
fn overrides_are_typed_and_unknown_keys_are_named() {
    let base = TrainConfig::preset("smoke").unwrap();
    let c = base
        .with_overrides(&[
            "wm.layers=2".into(),
            "run.scenario=\"highway\"".into(),
            "agent.entropy=0.001".into(),
            // An integer where a float is expected is accepted.
            "agent.gamma=1".into(),
            "wm.variant=storm".into(),
        ])
        .unwrap();
    assert_eq!(c.wm.layers, 2);
    assert_eq!(c.run.scenario, "highway");
    assert_eq!(c.agent.entropy, 0.001);
    assert_eq!(c.agent.gamma, 1.0);
    assert_eq!(c.wm.variant, dynadreamer_core::wm::model::WmVariant::Storm);
    let unknown = base
        .with_overrides(&["wm.layrs=2".into()])
        .unwrap_err()
        .to_string();
    assert!(unknown.contains("wm.layrs"), "{unknown}");
    let typed = base
        .with_overrides(&["wm.layers=two".into()])
        .unwrap_err()
        .to_string();
    assert!(
        typed.contains("wm.layers") && typed.contains("integer"),
        "{typed}"
    );
    let variant = format!(
        "{:#}",
        base.with_overrides(&["wm.variant=\"dreamer\"".into()])
            .unwrap_err()
    );
    assert!(variant.contains("dreamer"), "{variant}");
    // The saved config reads back to the same value; a stray key in a file is refused.
    let text = c.to_toml().unwrap();
    assert_eq!(TrainConfig::from_toml(&text).unwrap(), c);
    let stray = format!("{text}\n[extra]\nx = 1\n");
    assert!(TrainConfig::from_toml(&stray).is_err());
    assert!(TrainConfig::preset("huge").is_err());
}

#[test]
fn smoke_run_trains_all_three_modules_and_logs_them() {
    let dir = std::env::temp_dir().join(format!("dynadreamer-train-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let config = TrainConfig::preset("smoke").unwrap();
    let summary = train(&config, &dir, |_, _| {}).unwrap();
    assert_eq!(summary.env_steps, config.run.env_steps);
    assert!(summary.updates >= 1, "{summary:?}");
    let saved = std::fs::read_to_string(dir.join("config.toml")).unwrap();
    assert_eq!(TrainConfig::from_toml(&saved).unwrap(), config);
    let lines: Vec<serde_json::Value> = std::fs::read_to_string(dir.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let update = lines
        .iter()
        .find(|l| l.get("updates").is_some())
        .expect("an update line");
    for key in ["wm", "egodyn", "agent", "env_steps_per_sec", "seconds"] {
        assert!(!update[key].is_null(), "{key} in {update}");
    }
    assert!(update["wm"]["reconstruction"].as_f64().unwrap().is_finite());
    assert!(update["agent"]["critic"].as_f64().unwrap().is_finite());
    assert!(lines.iter().any(|l| l.get("episode_return").is_some()));
    let _ = std::fs::remove_dir_all(&dir);
}
