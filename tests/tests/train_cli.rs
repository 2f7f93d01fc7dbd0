//! `dynadreamer train`: typed `--set` overrides that reject unknown keys, and a smoke run that
//! writes its run folder.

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
    // Export: world model, actor only, ego-dynamics, config and eval; f16 halves the weights.
    let web = dir.join("web");
    let f16 = dynadreamer_train::export_cmd::Precision {
        half: true,
        q8_min_entries: None,
    };
    let report = dynadreamer_train::export_cmd::export(&dir, &web, f16).unwrap();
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
    dynadreamer_train::export_cmd::export(&dir, &web_q8, q8).unwrap();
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
    // The trained agent can drive the ego-dynamics collection, and a module trains on both
    // files at once.
    let agent_data = dir.join("agent.safetensors");
    let report = dynadreamer_train::egodyn_cmd::collect_cmd(
        3,
        &agent_data,
        7,
        None,
        Some(&run),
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
    dynadreamer_train::egodyn_cmd::collect_cmd(3, &again, 7, None, Some(&run), "train-pool", 1.0)
        .unwrap();
    assert_eq!(
        read(&again),
        driven,
        "the same seed drives the same episodes"
    );
    let on_threads = |threads: usize| {
        dynadreamer_train::egodyn_cmd::collect_with_agent(
            &run,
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
        Some(&run),
        "train-pool",
        1.0,
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("--bev"), "{err}");
    let both_dir = dir.join("egodyn-both");
    let both = dynadreamer_train::egodyn_cmd::train_cmd(
        &[data.clone(), agent_data.clone()],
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
    // `egodyn distil` adds one to a trained module, and refuses to change its networks.
    let distilled = dir.join("egodyn-distilled");
    let err = dynadreamer_train::egodyn_cmd::distil_cmd(
        &ego_dir,
        &[],
        2,
        &["window=4".into()],
        &distilled,
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("window=4"), "{err}");
    let info = dynadreamer_train::egodyn_cmd::distil_cmd(
        &ego_dir,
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

    // A folder without weights is an error naming it.
    config.run.pretrained_egodyn = dir.join("nothing").display().to_string();
    let err = format!(
        "{:#}",
        train(&config, &dir.join("run2"), false, |_, _| {}).unwrap_err()
    );
    assert!(err.contains("nothing"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// `run.imagination_starts` tops the batch's own windows up with windows of cached posterior
/// samples from the whole replay, and DreamerV3's continuation weights train on them.
#[test]
fn extra_imagination_starts_come_from_across_the_replay() {
    let dir = std::env::temp_dir().join(format!("dd-starts-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let base = TrainConfig::preset("smoke").unwrap();
    let config = base
        .with_overrides(&[
            "run.imagination_starts=48".into(),
            "agent.imagination_weights=\"continuation\"".into(),
        ])
        .unwrap();
    train(&config, &dir, false, |_, _| {}).unwrap();
    let lines: Vec<serde_json::Value> = std::fs::read_to_string(dir.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .filter(|l: &serde_json::Value| l.get("updates").is_some())
        .collect();
    assert!(!lines.is_empty());
    let batch_windows = config.wm.batch * (config.wm.seq_len - config.run.imagination_context + 1);
    assert!(
        batch_windows < 48,
        "the smoke batch alone has {batch_windows} windows"
    );
    let mut most_episodes = 0;
    for l in &lines {
        let starts = l["imagination"]["starts"].as_u64().unwrap();
        assert_eq!(starts, 48, "{l}");
        assert!(l["agent"]["critic"].as_f64().unwrap().is_finite(), "{l}");
        most_episodes = most_episodes.max(l["imagination"]["episodes"].as_u64().unwrap());
    }
    // The batch holds `wm.batch` sequences; the cache reaches episodes beyond them.
    assert!(
        most_episodes > config.wm.batch as u64,
        "at most {most_episodes} episodes"
    );
    // Without the option the starts are the batch's windows only.
    let _ = std::fs::remove_dir_all(&dir);
    train(&base, &dir, false, |_, _| {}).unwrap();
    let text = std::fs::read_to_string(dir.join("metrics.jsonl")).unwrap();
    for l in text
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
    {
        if let Some(starts) = l["imagination"]["starts"].as_u64() {
            assert!(starts as usize <= batch_windows, "{l}");
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// MoDem's recipe: expert-plus-noise episodes seed the replay with the expert's own actions as
/// labels, the world model pretrains on them while the actor clones the expert (its loss
/// falls), the cloning term then decays over the online updates, and a run stopped at the end
/// of its demonstrations resumes into the very same pretraining.
#[test]
fn demonstrations_seed_the_replay_pretrain_and_clone() {
    let root = std::env::temp_dir().join(format!("dd-demos-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let config = TrainConfig::preset("smoke")
        .unwrap()
        .with_overrides(&[
            "run.env_steps=700".into(),
            "run.demonstrations.steps=100".into(),
            "run.demonstrations.noise=0.2".into(),
            "run.demonstrations.pretrain_updates=40".into(),
            "run.demonstrations.cloning_weight=1.0".into(),
            "run.demonstrations.cloning_decay_updates=4".into(),
        ])
        .unwrap();
    let lines = |dir: &std::path::Path| -> Vec<serde_json::Value> {
        std::fs::read_to_string(dir.join("metrics.jsonl"))
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect()
    };
    let whole = root.join("whole");
    train(&config, &whole, false, |_, _| {}).unwrap();
    let log = lines(&whole);
    // The first episode is the expert's (the demonstrations run past step 100 to its end).
    let first = log
        .iter()
        .find(|l| l.get("episode_return").is_some())
        .unwrap();
    let demo_end = first["env_steps"].as_u64().unwrap();
    assert!(demo_end >= 100, "{first}");
    assert!(first["episode_length"].as_u64().unwrap() > 50, "{first}");
    let pretrain: Vec<&serde_json::Value> = log
        .iter()
        .filter(|l| l.get("pretrain_updates").is_some())
        .collect();
    assert_eq!(pretrain.len(), 40);
    assert!(pretrain.iter().all(|l| l["env_steps"] == demo_end));
    let cloning: Vec<f64> = pretrain
        .iter()
        .map(|l| l["behaviour_cloning"].as_f64().unwrap())
        .collect();
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    assert!(
        mean(&cloning[30..]) < mean(&cloning[..10]) - 0.1,
        "cloning loss {:.3} -> {:.3}",
        mean(&cloning[..10]),
        mean(&cloning[30..])
    );
    // Online updates carry a cloning term decaying 1, 0.75, 0.5, 0.25, 0.
    let weights: Vec<f64> = log
        .iter()
        .filter_map(|l| l["behaviour_cloning_weight"].as_f64())
        .collect();
    assert!(weights.len() > 5, "{} online updates", weights.len());
    assert_eq!(weights[..5], [1.0, 0.75, 0.5, 0.25, 0.0]);
    assert!(weights[5..].iter().all(|&w| w == 0.0));

    // Stopped where the demonstrations end: the checkpoint holds one label per replay step.
    let resumed = root.join("resumed");
    let stopped = config
        .with_overrides(&[format!("run.env_steps={demo_end}")])
        .unwrap();
    train(&stopped, &resumed, false, |_, _| {}).unwrap();
    let checkpoint = resumed.join("checkpoint");
    let replay = dynadreamer_core::replay::Dataset::from_safetensors(
        &std::fs::read(checkpoint.join("replay.safetensors")).unwrap(),
    )
    .unwrap();
    let labels = candle_core::safetensors::load(
        checkpoint.join("demonstrations.safetensors"),
        &candle_core::Device::Cpu,
    )
    .unwrap();
    assert_eq!(labels["labels"].dims(), [replay.len(), 2]);
    // And one privileged row per step: the world model's auxiliary targets, were they asked for.
    assert!(replay.has_privileged(), "{} rows", replay.privileged.len());
    assert!(lines(&resumed)
        .iter()
        .all(|l| l.get("pretrain_updates").is_none()));
    train(&config, &resumed, true, |_, _| {}).unwrap();
    let pretrain_of = |log: &[serde_json::Value]| -> Vec<serde_json::Value> {
        log.iter()
            .filter(|l| l.get("pretrain_updates").is_some())
            .cloned()
            .collect()
    };
    assert_eq!(pretrain_of(&lines(&resumed)), pretrain_of(&log));

    // Pretraining or cloning without demonstrations is a named error.
    let bad = TrainConfig::preset("smoke")
        .unwrap()
        .with_overrides(&["run.demonstrations.pretrain_updates=5".into()])
        .unwrap();
    let err = format!(
        "{:#}",
        train(&bad, &root.join("bad"), false, |_, _| {}).unwrap_err()
    );
    assert!(err.contains("run.demonstrations"), "{err}");
    let _ = std::fs::remove_dir_all(&root);
}

/// With `wm.privileged_weight` the world model regresses the replay's privileged state from
/// [z_t, h_{t−1}]: the term is logged by name and falls over the pretraining updates.
#[test]
fn privileged_targets_train_the_world_model_from_the_replay() {
    let root = std::env::temp_dir().join(format!("dd-privileged-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let config = TrainConfig::preset("smoke")
        .unwrap()
        .with_overrides(&[
            // Pretraining waits for the end of the first (the expert's) episode.
            "run.env_steps=400".into(),
            "run.demonstrations.steps=100".into(),
            "run.demonstrations.pretrain_updates=40".into(),
            "run.demonstrations.cloning_weight=1.0".into(),
            "wm.privileged_weight=1.0".into(),
        ])
        .unwrap();
    train(&config, &root, false, |_, _| {}).unwrap();
    let privileged: Vec<f64> = std::fs::read_to_string(root.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .filter(|l| l.get("pretrain_updates").is_some())
        .map(|l| l["wm"]["privileged"].as_f64().unwrap())
        .collect();
    assert_eq!(privileged.len(), 40);
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    // Measured: 74 over the first ten updates, about 25 over the last ten.
    assert!(
        mean(&privileged[30..]) < 0.6 * mean(&privileged[..10]),
        "privileged loss {:.1} -> {:.1}",
        mean(&privileged[..10]),
        mean(&privileged[30..])
    );
    let bad = config
        .with_overrides(&["wm.privileged_weight=-1.0".into()])
        .unwrap();
    let err = format!(
        "{:#}",
        train(&bad, &root.join("bad"), false, |_, _| {}).unwrap_err()
    );
    assert!(err.contains("wm.privileged_weight"), "{err}");
    let _ = std::fs::remove_dir_all(&root);
}

/// DAgger's relabelling: with `run.demonstrations.relabel` the expert labels the agent's own
/// steps too, so every replay step has a label; a run whose agent drove without labels cannot
/// switch it on (its labels would not line up with the replay).
#[test]
fn relabelling_labels_every_step_the_agent_drives() {
    let root = std::env::temp_dir().join(format!("dd-relabel-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let sets = |relabel: bool| -> Vec<String> {
        vec![
            "run.env_steps=600".into(),
            "run.demonstrations.steps=100".into(),
            "run.demonstrations.pretrain_updates=4".into(),
            "run.demonstrations.cloning_weight=1.0".into(),
            "run.demonstrations.cloning_decay_updates=100".into(),
            format!("run.demonstrations.relabel={relabel}"),
        ]
    };
    let smoke = TrainConfig::preset("smoke").unwrap();
    let labelled = |dir: &std::path::Path| {
        let checkpoint = dir.join("checkpoint");
        let replay = dynadreamer_core::replay::Dataset::from_safetensors(
            &std::fs::read(checkpoint.join("replay.safetensors")).unwrap(),
        )
        .unwrap();
        let labels = candle_core::safetensors::load(
            checkpoint.join("demonstrations.safetensors"),
            &candle_core::Device::Cpu,
        )
        .unwrap();
        (
            labels["labels"].dim(0).unwrap(),
            replay.len(),
            replay.episodes[0].len,
        )
    };
    let relabelled = root.join("relabel");
    train(
        &smoke.with_overrides(&sets(true)).unwrap(),
        &relabelled,
        false,
        |_, _| {},
    )
    .unwrap();
    let (labels, steps, demo) = labelled(&relabelled);
    assert!(steps > demo + 20, "the agent drove {} steps", steps - demo);
    assert_eq!(labels, steps, "every step labelled");
    let plain = root.join("plain");
    train(
        &smoke.with_overrides(&sets(false)).unwrap(),
        &plain,
        false,
        |_, _| {},
    )
    .unwrap();
    let (labels, steps, demo) = labelled(&plain);
    assert!(
        labels == demo && steps > demo,
        "{labels} labels, {steps} steps, {demo} demonstrated"
    );
    let switched = smoke
        .with_overrides(&sets(true))
        .unwrap()
        .with_overrides(&["run.env_steps=700".into()])
        .unwrap();
    let err = format!(
        "{:#}",
        train(&switched, &plain, true, |_, _| {}).unwrap_err()
    );
    assert!(err.contains("run.demonstrations.relabel"), "{err}");
    let _ = std::fs::remove_dir_all(&root);
}

/// The online cloning weight falls linearly from `cloning_weight` to `cloning_final_weight`
/// over `cloning_decay_updates` updates, then stays; without a decay it is the final weight.
#[test]
fn cloning_weight_decays_to_its_final_value() {
    use dynadreamer_train::config::DemonstrationConfig;
    let c = DemonstrationConfig {
        steps: 100,
        cloning_weight: 1.0,
        cloning_decay_updates: 4,
        cloning_final_weight: 0.2,
        ..DemonstrationConfig::default()
    };
    let at: Vec<f64> = [0, 1, 2, 4, 10].map(|u| c.cloning_weight_at(u)).to_vec();
    let expected = [1.0, 0.8, 0.6, 0.2, 0.2];
    assert!(
        at.iter().zip(expected).all(|(a, e)| (a - e).abs() < 1e-12),
        "{at:?}"
    );
    let constant = DemonstrationConfig {
        cloning_decay_updates: 0,
        ..c
    };
    assert_eq!(constant.cloning_weight_at(0), 0.2);
    assert_eq!(DemonstrationConfig::cpu().cloning_weight_at(2_000), 0.0);
}
