//! `dynadreamer train` with the agent recipe's switches: imagination starts across the replay,
//! MoDem's demonstrations and pretraining, the privileged head, DAgger's relabelling and the
//! cloning weight's schedule.

use std::path::{Path, PathBuf};

use dynadreamer_train::config::TrainConfig;
use dynadreamer_train::train_cmd::train;

/// The smoke preset with `sets` applied (`--set` syntax).
fn smoke_with(sets: &[&str]) -> TrainConfig {
    let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
    TrainConfig::preset("smoke")
        .unwrap()
        .with_overrides(&sets)
        .unwrap()
}

/// An empty folder under the system's temp dir, unique to this test process.
fn fresh_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

/// Every line of a run's `metrics.jsonl`, parsed.
fn metrics_lines(dir: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(dir.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

/// `run.imagination_starts` tops the batch's own windows up with windows of cached posterior
/// samples from the whole replay, and DreamerV3's continuation weights train on them.
#[test]
fn extra_imagination_starts_come_from_across_the_replay() {
    let dir = fresh_dir("dd-starts");
    let base = TrainConfig::preset("smoke").unwrap();
    let config = base
        .with_overrides(&[
            "run.imagination_starts=48".into(),
            "agent.imagination_weights=\"continuation\"".into(),
        ])
        .unwrap();
    train(&config, &dir, false, |_, _| {}).unwrap();
    let lines: Vec<serde_json::Value> = metrics_lines(&dir)
        .into_iter()
        .filter(|l| l.get("updates").is_some())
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
    for l in metrics_lines(&dir) {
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
    let root = fresh_dir("dd-demos");
    let config = smoke_with(&[
        "run.env_steps=700",
        "run.demonstrations.steps=100",
        "run.demonstrations.noise=0.2",
        "run.demonstrations.pretrain_updates=40",
        "run.demonstrations.cloning_weight=1.0",
        "run.demonstrations.cloning_decay_updates=4",
    ]);
    let whole = root.join("whole");
    train(&config, &whole, false, |_, _| {}).unwrap();
    let log = metrics_lines(&whole);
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
    assert!(metrics_lines(&resumed)
        .iter()
        .all(|l| l.get("pretrain_updates").is_none()));
    train(&config, &resumed, true, |_, _| {}).unwrap();
    let pretrain_of = |log: &[serde_json::Value]| -> Vec<serde_json::Value> {
        log.iter()
            .filter(|l| l.get("pretrain_updates").is_some())
            .cloned()
            .collect()
    };
    assert_eq!(pretrain_of(&metrics_lines(&resumed)), pretrain_of(&log));

    // Pretraining or cloning without demonstrations is a named error.
    let bad = smoke_with(&["run.demonstrations.pretrain_updates=5"]);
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
    let root = fresh_dir("dd-privileged");
    let config = smoke_with(&[
        // Pretraining waits for the end of the first (the expert's) episode.
        "run.env_steps=400",
        "run.demonstrations.steps=100",
        "run.demonstrations.pretrain_updates=40",
        "run.demonstrations.cloning_weight=1.0",
        "wm.privileged_weight=1.0",
    ]);
    train(&config, &root, false, |_, _| {}).unwrap();
    let privileged: Vec<f64> = metrics_lines(&root)
        .into_iter()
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
    let root = fresh_dir("dd-relabel");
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
    // The cpu recipe: the term decays from 1 over 2,000 updates and stays at 0.1, beside the
    // privileged head and imagination's lane rule at 1.5 m.
    let cpu = TrainConfig::preset("cpu").unwrap();
    let dc = &cpu.run.demonstrations;
    assert_eq!(dc.cloning_weight_at(0), 1.0);
    assert!((dc.cloning_weight_at(1_000) - 0.55).abs() < 1e-12);
    assert_eq!(dc.cloning_weight_at(2_000), 0.1);
    assert_eq!(
        (cpu.wm.privileged_weight, cpu.wm.imagined_lane_limit),
        (10.0, 0.6)
    );
    assert_eq!(cpu.agent.learning_rate, 3e-4);
    // The module presets themselves stay without the recipe's switches.
    assert_eq!(
        dynadreamer_core::wm::model::WmConfig::cpu().privileged_weight,
        0.0
    );
}
