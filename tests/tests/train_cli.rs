//! `dynadreamer train`: typed `--set` overrides that reject unknown keys, and a smoke run that
//! writes its run folder.

use std::path::Path;

use dynadreamer_train::config::TrainConfig;
use dynadreamer_train::train_cmd::train;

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
    // A config saved before `run.imagination_repeats` existed reads with one rollout per start.
    let older: String = text
        .lines()
        .filter(|l| !l.starts_with("imagination_repeats"))
        .map(|l| format!("{l}\n"))
        .collect();
    assert_ne!(older, text);
    assert_eq!(
        TrainConfig::from_toml(&older)
            .unwrap()
            .run
            .imagination_repeats,
        1
    );
    // So does one saved before `run.vehicles`: the paper's training pool.
    assert_eq!(c.run.vehicles, "train-pool");
    let older: String = text
        .lines()
        .filter(|l| !l.starts_with("vehicles"))
        .map(|l| format!("{l}\n"))
        .collect();
    assert_ne!(older, text);
    assert_eq!(
        TrainConfig::from_toml(&older).unwrap().run.vehicles,
        "train-pool"
    );
    // An unknown pool is named before anything is written.
    let bus = base
        .with_overrides(&["run.vehicles=\"bus-pool\"".into()])
        .unwrap();
    let dir = std::env::temp_dir().join(format!("dd-pool-{}", std::process::id()));
    let err = format!("{:#}", train(&bus, &dir, false, |_, _| {}).unwrap_err());
    assert!(
        err.contains("run.vehicles") && err.contains("bus-pool"),
        "{err}"
    );
    assert!(!dir.exists());
    let stray = format!("{text}\n[extra]\nx = 1\n");
    assert!(TrainConfig::from_toml(&stray).is_err());
    assert!(TrainConfig::preset("huge").is_err());
}

#[test]
fn smoke_run_trains_all_three_modules_and_logs_them() {
    let dir = std::env::temp_dir().join(format!("dynadreamer-train-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let mut config = TrainConfig::preset("smoke").unwrap();
    // Two rollouts per imagination start, so the repeated starts run through the loop too.
    config.run.imagination_repeats = 2;
    let summary = train(&config, &dir, false, |_, _| {}).unwrap();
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
    // The protocol on the run: rates of each condition sum to one, metrics are finite.
    let report =
        dynadreamer_train::eval_cmd::eval_run(&dir, 2, &["S1".into(), "S3".into()], 77).unwrap();
    assert_eq!(report.conditions.len(), 2);
    for (name, m) in &report.conditions {
        let total = m.success + m.collision + m.out_of_lane + m.timeout;
        assert!((total - 1.0).abs() < 1e-9, "{name}: rates sum to {total}");
        for v in [m.reward, m.heading_error, m.speed, m.param_rel_err] {
            assert!(v.is_finite(), "{name}: {m:?}");
        }
    }
    let saved: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("eval.json")).unwrap()).unwrap();
    for key in [
        "success",
        "collision",
        "out_of_lane",
        "timeout",
        "reward",
        "heading_error",
        "lateral_deviation",
        "jerk",
        "speed",
        "psnr",
        "bev_mae",
        "kl",
        "state_mae",
        "param_rel_err",
        "param_log_mse",
        "param_consistency",
    ] {
        assert!(saved["conditions"]["S1"].get(key).is_some(), "{key}");
    }
    assert!(dynadreamer_train::eval_cmd::eval_run(&dir, 1, &["S9".into()], 1).is_err());
    // Report: SVG curves and the failure modes of the evaluation.
    let figures = dynadreamer_train::report_cmd::report(&dir).unwrap();
    assert!(
        figures.iter().any(|f| f.ends_with("failure_modes.svg")),
        "{figures:?}"
    );
    let svg = std::fs::read_to_string(dir.join("report/returns.svg")).unwrap();
    assert!(
        svg.starts_with("<svg") && svg.contains("polyline"),
        "a drawn curve"
    );
    the_export_loads_in_the_demo(&dir);
    let _ = std::fs::remove_dir_all(&dir);
}

/// Kill at a checkpoint boundary and resume: counters, optimiser state, replay and the rest of
/// the run continue; the resumed run ends where an uninterrupted one does. A checkpoint whose
/// state file is missing or truncated is not used.
#[test]
fn killed_run_resumes_from_its_last_checkpoint() {
    let root = std::env::temp_dir().join(format!("dynadreamer-resume-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let full = TrainConfig::preset("smoke").unwrap();
    let whole = train(&full, &root.join("whole"), false, |_, _| {}).unwrap();
    // "Killed" after 150 env steps (checkpoints every 64).
    let short = full.with_overrides(&["run.env_steps=150".into()]).unwrap();
    let dir = root.join("resumed");
    train(&short, &dir, false, |_, _| {}).unwrap();
    let state: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("checkpoint/state.json")).unwrap()).unwrap();
    let saved_steps = state["env_steps"].as_u64().unwrap() as usize;
    assert!(saved_steps > 0 && saved_steps <= 150, "{saved_steps}");
    assert!(state["wm_adam_step"].as_u64().unwrap() > 0);
    let replay = std::fs::read(dir.join("checkpoint/replay.safetensors")).unwrap();
    let replay = dynadreamer_core::replay::Dataset::from_safetensors(&replay).unwrap();
    let closed = replay.episodes.iter().map(|e| e.len).sum::<usize>();
    // Each closed episode holds its steps and its final state.
    let closed_steps = closed - replay.episodes.len();
    assert!(
        replay.len() == closed && closed_steps <= saved_steps && closed_steps > 0,
        "closed episodes only: {closed_steps} of {saved_steps} steps"
    );
    let mut first_step = None;
    let resumed = train(&full, &dir, true, |done, _| {
        first_step.get_or_insert(done);
    })
    .unwrap();
    assert_eq!(
        first_step,
        Some(saved_steps + 1),
        "resumes right after the checkpoint"
    );
    assert_eq!(resumed.env_steps, whole.env_steps);
    assert_eq!(resumed.updates, whole.updates, "update counter continues");
    // No metric line is duplicated by the resume.
    let steps: Vec<u64> = std::fs::read_to_string(dir.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|v| v.get("updates").is_some())
        .map(|v| v["updates"].as_u64().unwrap())
        .collect();
    let mut sorted = steps.clone();
    sorted.dedup();
    assert_eq!(steps, sorted, "update lines strictly increase");
    // A truncated newest checkpoint is reported and the previous one is used; with both
    // damaged the resume is an error naming the file.
    let prev: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("checkpoint.prev/state.json")).unwrap())
            .unwrap();
    let prev_steps = prev["env_steps"].as_u64().unwrap() as usize;
    let truncate = |name: &str| {
        let path = dir.join(name);
        let bytes = std::fs::read(&path).unwrap();
        std::fs::write(&path, &bytes[..bytes.len() / 2]).unwrap();
    };
    truncate("checkpoint/replay.safetensors");
    let mut first_step = None;
    train(&full, &dir, true, |done, _| {
        first_step.get_or_insert(done);
    })
    .unwrap();
    assert_eq!(
        first_step,
        Some(prev_steps + 1),
        "resumed from checkpoint.prev"
    );
    truncate("checkpoint/state.json");
    truncate("checkpoint.prev/state.json");
    let err = format!("{:#}", train(&full, &dir, true, |_, _| {}).unwrap_err());
    assert!(err.contains("state.json"), "{err}");
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn a_pretrained_ego_dynamics_module_is_used_frozen() {
    let dir = std::env::temp_dir().join(format!("dynadreamer-train-pre-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let data = dir.join("ego.safetensors");
    dynadreamer_train::egodyn_cmd::collect_cmd(4, &data, 3, None, None, "train-pool", 1.0).unwrap();
    let ego_dir = dir.join("egodyn");
    let info = dynadreamer_train::egodyn_cmd::train_cmd(
        std::slice::from_ref(&data),
        dynadreamer_core::egodyn::Variant::Full,
        "smoke",
        Some(5),
        1,
        &["action_history=2".into()],
        &ego_dir,
    )
    .unwrap();
    let mut config = TrainConfig::preset("smoke").unwrap();
    config.run.pretrained_egodyn = ego_dir.display().to_string();
    let run = dir.join("run");
    let summary = train(&config, &run, false, |_, _| {}).unwrap();
    assert!(summary.updates >= 1, "{summary:?}");
    // The run records the module's own config, and never updates it.
    let saved =
        TrainConfig::from_toml(&std::fs::read_to_string(run.join("config.toml")).unwrap()).unwrap();
    assert_eq!(saved.egodyn, info.config);
    assert_eq!(saved.egodyn.action_history, 2);
    let lines = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    let updates: Vec<serde_json::Value> = lines
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .filter(|l| l.get("updates").is_some())
        .collect();
    assert!(!updates.is_empty());
    assert!(updates
        .iter()
        .all(|l| l["egodyn"].is_null() && !l["wm"].is_null()));
    let load = |path: std::path::PathBuf| {
        candle_core::safetensors::load(path, &candle_core::Device::Cpu).unwrap()
    };
    let before = load(ego_dir.join("weights.safetensors"));
    let after = load(run.join("checkpoint").join("egodyn.safetensors"));
    assert_eq!(
        before.keys().collect::<std::collections::BTreeSet<_>>(),
        after.keys().collect::<std::collections::BTreeSet<_>>()
    );
    for (name, t) in &before {
        let values = |t: &candle_core::Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(values(t), values(&after[name]), "{name} moved");
    }
    a_trained_agent_collects_identifier_data(&dir, &run, &data);
    distil_adds_an_imagination_encoder(&dir, &ego_dir);

    // A folder without weights is an error naming it.
    config.run.pretrained_egodyn = dir.join("nothing").display().to_string();
    let err = format!(
        "{:#}",
        train(&config, &dir.join("run2"), false, |_, _| {}).unwrap_err()
    );
    assert!(err.contains("nothing"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Export: world model, actor only, ego-dynamics, config and eval; f16 halves the weights, and
/// the demo's session drives with the export, in f16 and in 8 bits.
fn the_export_loads_in_the_demo(dir: &Path) {
    let web = dir.join("web");
    let f16 = dynadreamer_train::export_cmd::Precision {
        half: true,
        q8_min_entries: None,
    };
    let report = dynadreamer_train::export_cmd::export(dir, &web, f16).unwrap();
    let names: Vec<&str> = report.files.iter().map(|(n, _)| n.as_str()).collect();
    for f in [
        "actor.safetensors",
        "config.json",
        "egodyn.safetensors",
        "eval.json",
        "wm.safetensors",
    ] {
        assert!(names.contains(&f), "{f} in {names:?}");
    }
    let actor =
        candle_core::safetensors::load(web.join("actor.safetensors"), &candle_core::Device::Cpu)
            .unwrap();
    assert!(actor.keys().all(|k| k.starts_with("actor.")) && !actor.is_empty());
    assert!(actor.values().all(|t| t.dtype() == candle_core::DType::F16));
    let full = std::fs::metadata(dir.join("checkpoint/wm.safetensors"))
        .unwrap()
        .len();
    let half = std::fs::metadata(web.join("wm.safetensors")).unwrap().len();
    assert!(half < full * 6 / 10, "{half} vs {full}");
    // The demo loads the export: its session drives with the exported actor.
    use dynadreamer_core::demo::{ModelCard, Models, Session};
    let card_of = |export: &std::path::Path| -> ModelCard {
        serde_json::from_str(&std::fs::read_to_string(export.join("config.json")).unwrap()).unwrap()
    };
    let models_of = |export: &std::path::Path| -> Models {
        let read = |f: &str| std::fs::read(export.join(f)).unwrap();
        Models::from_bytes(
            card_of(export),
            &read("wm.safetensors"),
            Some(&read("actor.safetensors")),
            Some(&read("egodyn.safetensors")),
        )
        .unwrap()
    };
    let wm_bytes = |export: &std::path::Path| std::fs::read(export.join("wm.safetensors")).unwrap();
    let mut session = Session::new(models_of(&web), "urban", "Microlino", 5, 3).unwrap();
    let tick = session.tick().unwrap();
    assert_eq!(tick.imagined.len(), 3);
    // 8-bit matrices (a low threshold: the smoke preset's matrices are small) load in place of
    // the f16 ones, make the file smaller, and the same tick imagines nearly the same frames.
    let web_q8 = dir.join("web-q8");
    let q8 = dynadreamer_train::export_cmd::Precision {
        half: true,
        q8_min_entries: Some(2048),
    };
    dynadreamer_train::export_cmd::export(dir, &web_q8, q8).unwrap();
    let stored =
        candle_core::safetensors::load(web_q8.join("wm.safetensors"), &candle_core::Device::Cpu)
            .unwrap();
    let quantised: Vec<&String> = stored.keys().filter(|k| k.ends_with(".q8")).collect();
    assert!(!quantised.is_empty(), "{:?}", stored.keys());
    assert!(wm_bytes(&web_q8).len() < wm_bytes(&web).len());
    let tick_q8 = Session::new(models_of(&web_q8), "urban", "Microlino", 5, 3)
        .unwrap()
        .tick()
        .unwrap();
    let mean_abs = |a: &[u8], b: &[u8]| -> f64 {
        a.iter()
            .zip(b)
            .map(|(x, y)| (f64::from(*x) - f64::from(*y)).abs())
            .sum::<f64>()
            / a.len() as f64
    };
    for (a, b) in tick.imagined.iter().zip(&tick_q8.imagined) {
        let d = mean_abs(a, b);
        assert!(d < 2.0, "imagined frames differ by {d} grey levels");
    }
    // A truncated 8-bit file is refused with an error naming the weights.
    let bytes = wm_bytes(&web_q8);
    let e = Models::from_bytes(card_of(&web_q8), &bytes[..bytes.len() / 2], None, None)
        .err()
        .expect("truncated");
    assert!(e.to_string().contains("world-model"), "{e}");
}

/// The trained agent of `run` can drive the ego-dynamics collection (deterministically, on any
/// number of threads), and a module trains on that file and `data` at once, with its
/// imagination encoder after the identifier.
fn a_trained_agent_collects_identifier_data(dir: &Path, run: &Path, data: &Path) {
    let agent_data = dir.join("agent.safetensors");
    let report = dynadreamer_train::egodyn_cmd::collect_cmd(
        3,
        &agent_data,
        7,
        None,
        Some(run),
        "train-pool",
        1.0,
    )
    .unwrap();
    let counts: Vec<usize> = report.files.iter().map(|f| f.1).collect();
    assert_eq!(counts, [3, 1, 1], "{report:?}");
    let read = |path: &std::path::Path| dynadreamer_train::run_dir::load_data(path).unwrap();
    let driven = read(&agent_data);
    assert!(
        driven.episodes.iter().all(|e| e.len > 1),
        "{:?}",
        driven.episodes
    );
    let (_, zero_path) = dynadreamer_train::run_dir::eval_paths(&agent_data);
    let zero = read(&zero_path);
    assert!(["Fusorosa", "Microlino"].contains(&zero.episodes[0].vehicle.as_str()));
    let again = dir.join("again.safetensors");
    dynadreamer_train::egodyn_cmd::collect_cmd(3, &again, 7, None, Some(run), "train-pool", 1.0)
        .unwrap();
    assert_eq!(
        read(&again),
        driven,
        "the same seed drives the same episodes"
    );
    let on_threads = |threads: usize| {
        dynadreamer_train::egodyn_cmd::collect_with_agent(
            run,
            &dynadreamer_core::sim::env::VehicleChoice::TrainPool,
            3,
            7,
            true,
            threads,
            |_| {},
        )
        .unwrap()
    };
    let one = on_threads(1);
    assert_eq!(
        one.episodes, driven.episodes,
        "the training file's episodes"
    );
    assert_eq!(
        one,
        on_threads(3),
        "one thread and three drive the same episodes"
    );
    let err = dynadreamer_train::egodyn_cmd::collect_cmd(
        3,
        &again,
        7,
        Some(64),
        Some(run),
        "train-pool",
        1.0,
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("--bev"), "{err}");
    let both_dir = dir.join("egodyn-both");
    let both = dynadreamer_train::egodyn_cmd::train_cmd(
        &[data.to_path_buf(), agent_data.clone()],
        dynadreamer_core::egodyn::Variant::Full,
        "smoke",
        Some(2),
        1,
        &["imagination_updates=3".into()],
        &both_dir,
    )
    .unwrap();
    assert_eq!(both.data, data.display().to_string());
    assert_eq!(both.more_data, [agent_data.display().to_string()]);
    // The imagination encoder's updates follow the identifier's, in the same log and weights.
    let phases: Vec<String> = std::fs::read_to_string(both_dir.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["phase"].to_string())
        .collect();
    assert_eq!(phases.first().map(String::as_str), Some("\"full\""));
    assert_eq!(
        phases.last().map(String::as_str),
        Some("\"imagination encoder\"")
    );
    let (loaded, _) = dynadreamer_train::run_dir::load_egodyn_run(&both_dir).unwrap();
    assert!(loaded.imagination.is_some());
}

/// `egodyn distil` adds an imagination encoder to the trained module of `ego_dir`, and refuses
/// to change its networks.
fn distil_adds_an_imagination_encoder(dir: &Path, ego_dir: &Path) {
    let distilled = dir.join("egodyn-distilled");
    let err = dynadreamer_train::egodyn_cmd::distil_cmd(
        ego_dir,
        &[],
        2,
        &["window=4".into()],
        &distilled,
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("window=4"), "{err}");
    let info = dynadreamer_train::egodyn_cmd::distil_cmd(
        ego_dir,
        &[],
        2,
        &["imagination_learning_rate=1e-3".into()],
        &distilled,
    )
    .unwrap();
    assert_eq!(info.config.imagination_updates, 2);
    assert_eq!(info.config.imagination_learning_rate, 1e-3);
    let (loaded, _) = dynadreamer_train::run_dir::load_egodyn_run(&distilled).unwrap();
    assert!(loaded.imagination.is_some());
}
