//! `dynadreamer egodyn collect / train / eval` end to end on a tiny run (issue: ego-dynamics):
//! the files it writes, the JSON keys the issue names, and errors for bad input.

use std::path::PathBuf;

use dynadreamer_core::egodyn::Variant;
use dynadreamer_train::egodyn_cmd;
use dynadreamer_train::run_dir;
use serde_json::Value;

fn scratch(name: &str) -> PathBuf {
    let dir =
        std::env::temp_dir().join(format!("dynadreamer-egodyn-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

#[test]
fn collect_train_eval_writes_what_the_issue_names() {
    let dir = scratch("e2e");
    let data = dir.join("d.safetensors");
    let report = egodyn_cmd::collect_cmd(8, &data, 5, Some(64), None, "train-pool", 1.0).unwrap();
    assert_eq!(report.files.len(), 3);
    let (eval, zero) = run_dir::eval_paths(&data);
    assert!(data.exists() && eval.exists() && zero.exists());
    // The zero-shot file holds only the two zero-shot vehicles, the others only training ones.
    let zero_data = run_dir::load_data(&zero).unwrap();
    assert!(zero_data
        .episodes
        .iter()
        .all(|e| e.vehicle == "Fusorosa" || e.vehicle == "Microlino"));
    let train_data = run_dir::load_data(&data).unwrap();
    // The BEV of every step is recorded for the world model, and rewards beside it.
    assert_eq!(train_data.frame_size, 64);
    assert_eq!(train_data.frames.len(), train_data.len() * 64 * 64 * 3);
    assert_eq!(train_data.rewards.len(), train_data.len());
    assert!(train_data.rewards.iter().any(|r| *r != 0.0));
    assert!(train_data
        .episodes
        .iter()
        .all(|e| e.vehicle != "Fusorosa" && e.vehicle != "Microlino"));

    let run = dir.join("run");
    let info = egodyn_cmd::train_cmd(
        std::slice::from_ref(&data),
        Variant::Full,
        "smoke",
        Some(12),
        1,
        &[],
        &run,
    )
    .unwrap();
    assert_eq!(info.config.updates, 12);
    assert!(run.join("weights.safetensors").exists());
    let lines = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    assert!(lines.lines().count() >= 2);

    let report = egodyn_cmd::eval_cmd(&run, None).unwrap();
    let json: Value = serde_json::to_value(&report).unwrap();
    assert_eq!(json["variant"], "full");
    for key in ["m", "iz", "lf", "lr", "cf", "cr", "delta_max"] {
        assert!(
            json["in_dist"]["rel_err_per_param"][key].as_f64().unwrap() >= 0.0,
            "{key}"
        );
    }
    for path in [
        "/in_dist/rel_err_mean",
        "/zero_shot/rel_err",
        "/zero_shot/log_mse",
        "/zero_shot/consistency",
        "/mae/in_dist/h1",
        "/mae/in_dist/h3",
        "/mae/in_dist/h5",
        "/mae/zero_shot/h1",
        "/mae/zero_shot/h5",
        "/mae_fixed_context/in_dist/h5",
        "/mae_fixed_context/zero_shot/h5",
    ] {
        let v = json.pointer(path).and_then(Value::as_f64);
        assert!(v.is_some_and(f64::is_finite), "{path}: {v:?}");
    }
    // The vehicles alone add up to the pool: their episodes, and the per-episode mean error.
    let by_vehicle = json["zero_shot_by_vehicle"].as_object().unwrap();
    assert!(by_vehicle
        .keys()
        .all(|v| v == "Fusorosa" || v == "Microlino"));
    let count = |m: &Value| m["episodes"].as_f64().unwrap();
    let episodes: f64 = by_vehicle.values().map(count).sum();
    assert_eq!(episodes, count(&json["zero_shot"]));
    let weighted: f64 = by_vehicle
        .values()
        .map(|m| count(m) * m["rel_err"].as_f64().unwrap())
        .sum::<f64>()
        / episodes;
    let pooled = json["zero_shot"]["rel_err"].as_f64().unwrap();
    assert!(
        (weighted - pooled).abs() < 1e-9,
        "{weighted} against {pooled}"
    );
    // Both protocols share the first step: ψ_t and θ̂_t of the real window.
    for split in ["in_dist", "zero_shot"] {
        let h1 = |key: &str| json[key][split]["h1"].as_f64().unwrap();
        assert!(
            (h1("mae") - h1("mae_fixed_context")).abs() <= 1e-6 * h1("mae"),
            "{split}: H1 {} against {}",
            h1("mae"),
            h1("mae_fixed_context")
        );
    }
    let csv = egodyn_cmd::trace_csv(&run, None, "Microlino").unwrap();
    let header = csv.lines().next().unwrap();
    assert!(header.starts_with("step,time_s,m_hat"), "{header}");
    assert!(csv.lines().count() > 10);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn the_scaled_pool_fills_the_training_file_only() {
    let dir = scratch("scaled");
    let data = dir.join("s.safetensors");
    egodyn_cmd::collect_cmd(3, &data, 2, None, None, "scaled-pool", 1.0).unwrap();
    let names = |path: &std::path::Path| -> Vec<String> {
        let d = run_dir::load_data(path).unwrap();
        d.episodes.into_iter().map(|e| e.vehicle).collect()
    };
    let train = names(&data);
    assert!(train.iter().any(|v| v.contains('*')), "{train:?}");
    let (eval, zero) = run_dir::eval_paths(&data);
    for path in [eval, zero] {
        let held_out = names(&path);
        assert!(held_out.iter().all(|v| !v.contains('*')), "{held_out:?}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn bad_inputs_are_clear_errors() {
    let dir = scratch("bad");
    assert!(Variant::parse("tiny")
        .unwrap_err()
        .contains("full, no-ode or single-step"));
    let pool = dir.join("pool.safetensors");
    let err = egodyn_cmd::collect_cmd(1, &pool, 0, None, None, "Microlino", 1.0).unwrap_err();
    assert!(format!("{err:#}").contains("--pool `Microlino`"), "{err:#}");
    for noise in [-0.5, f64::NAN] {
        let err =
            egodyn_cmd::collect_cmd(1, &pool, 0, None, None, "train-pool", noise).unwrap_err();
        assert!(format!("{err:#}").contains("--noise"), "{err:#}");
    }
    assert!(!pool.exists());
    let missing = run_dir::load_data(&dir.join("nope.safetensors")).unwrap_err();
    assert!(format!("{missing:#}").contains("nope.safetensors"));
    let broken = dir.join("broken.safetensors");
    std::fs::write(&broken, b"not a safetensors file").unwrap();
    let err = run_dir::load_data(&broken).unwrap_err();
    assert!(format!("{err:#}").contains("driving data"), "{err:#}");
    // `egodyn eval --weights` given the weights file instead of its run folder.
    let err = egodyn_cmd::eval_cmd(&broken, None).unwrap_err();
    assert!(format!("{err:#}").contains("is a file"), "{err:#}");
    let err = egodyn_cmd::train_cmd(
        std::slice::from_ref(&broken),
        Variant::Full,
        "huge",
        None,
        0,
        &[],
        &dir.join("r"),
    )
    .unwrap_err();
    assert!(
        format!("{err:#}").contains("unknown preset `huge`"),
        "{err:#}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
