//! `dynadreamer bench wm` reports the fields the world-model issue names (smoke preset).

use dynadreamer_train::config;
use dynadreamer_train::wm_cmd;

#[test]
fn bench_wm_reports_positive_figures() {
    let r = wm_cmd::bench_wm("smoke", 1, true).unwrap();
    let json = serde_json::to_value(&r).unwrap();
    for key in [
        "ms_per_update",
        "ms_per_imagination",
        "gflops_per_sec",
        "peak_gflops_per_sec",
    ] {
        assert!(json[key].as_f64().unwrap() > 0.0, "{key}");
    }
    assert!(json["params"].as_u64().unwrap() > 10_000);
    assert_eq!(json["preset"], "smoke");
    let phases = &json["fast"]["phases"];
    for phase in [
        "encoder",
        "decoder",
        "transformer",
        "heads",
        "backward",
        "optimiser",
    ] {
        assert!(phases[phase]["ms"].as_f64().unwrap() > 0.0, "{phase}");
    }
    assert_eq!(json["baseline"]["kernels"], "candle");
    assert!(json["speedup"].as_f64().unwrap() > 0.0);
    assert!(wm_cmd::bench_wm("giant", 1, false)
        .unwrap_err()
        .to_string()
        .contains("unknown preset"));
}

#[test]
fn analytic_flops_grow_with_the_preset() {
    let smoke = wm_cmd::forward_flops(&config::preset("smoke").unwrap());
    let cpu = wm_cmd::forward_flops(&config::preset("cpu").unwrap());
    let paper = wm_cmd::forward_flops(&config::preset("paper").unwrap());
    assert!(smoke < cpu && cpu < paper, "{smoke} {cpu} {paper}");
}

#[test]
fn train_offline_runs_on_logged_bev_episodes_with_psi_from_an_egodyn_run() {
    use dynadreamer_core::egodyn::Variant;
    use dynadreamer_core::wm::model::WmVariant;
    use dynadreamer_train::egodyn_cmd;
    let dir = std::env::temp_dir().join(format!("dynadreamer-wm-offline-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let data = dir.join("d.safetensors");
    egodyn_cmd::collect_cmd(4, &data, 9, Some(64), None, "train-pool", 1.0).unwrap();
    let ego = dir.join("ego");
    egodyn_cmd::train_cmd(
        std::slice::from_ref(&data),
        Variant::Full,
        "smoke",
        Some(2),
        0,
        &[],
        &ego,
    )
    .unwrap();
    // A variant that reads ψ without an ego-dynamics run is an error naming the flag.
    let err = wm_cmd::train_offline(
        &data,
        WmVariant::Dynadreamer,
        "smoke",
        2,
        None,
        &dir.join("x"),
        0,
    )
    .unwrap_err();
    assert!(err.to_string().contains("--egodyn"), "{err}");
    for variant in [WmVariant::Dynadreamer, WmVariant::Storm] {
        let out = dir.join(format!("{variant:?}"));
        let info = wm_cmd::train_offline(&data, variant, "smoke", 3, Some(&ego), &out, 0).unwrap();
        assert_eq!(info.updates, 3);
        assert!(out.join("weights.safetensors").exists());
        let lines = std::fs::read_to_string(out.join("metrics.jsonl")).unwrap();
        assert_eq!(lines.lines().count(), 3);
        let first: serde_json::Value = serde_json::from_str(lines.lines().next().unwrap()).unwrap();
        for key in [
            "total",
            "reconstruction",
            "reward",
            "continuation",
            "dynamics",
            "representation",
            "kl",
        ] {
            assert!(first[key].as_f64().is_some_and(f64::is_finite), "{key}");
        }
    }
    // Data without frames is refused with the command that makes them.
    let bare = dir.join("bare.safetensors");
    egodyn_cmd::collect_cmd(2, &bare, 1, None, None, "train-pool", 1.0).unwrap();
    let err = wm_cmd::train_offline(&bare, WmVariant::Storm, "smoke", 1, None, &dir.join("y"), 0)
        .unwrap_err();
    assert!(err.to_string().contains("--bev 64"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// `dynadreamer bench demo` on the committed weights with the expert driving, cut into
/// episodes of 6 ticks: the episodes, the driver and every θ̂ error are reported.
#[test]
fn bench_demo_cuts_episodes_and_names_its_driver() {
    use dynadreamer_core::demo::DriverChoice;
    use dynadreamer_train::demo_cmd::{bench_demo, DemoRun};
    let weights = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../www/weights");
    let run = |driver| DemoRun {
        scenario: "urban".into(),
        vehicle: "Fusorosa".into(),
        spec: None,
        horizon: 0,
        ticks: 12,
        seed: 3,
        driver,
        episode_ticks: Some(6),
        episodes: None,
    };
    let r = bench_demo(&weights, &run(Some(DriverChoice::Expert))).unwrap();
    assert_eq!(r.driver, DriverChoice::Expert);
    assert_eq!((r.ticks, r.episodes), (12, 2));
    // No episode reached 5 s (50 steps): no error is reported, not a made-up one.
    assert_eq!(r.episodes_at_5s, 0);
    assert!(r.theta_rel_err_5s.iter().all(|e| e.is_nan()));
    assert!(r.theta_rel_err_start.iter().all(|e| e.is_nan()));
    let r = bench_demo(&weights, &run(None)).unwrap();
    assert_eq!(r.driver, DriverChoice::Agent, "the export has an actor");
    // One expert episode past 5 s: the errors at its first tick and at 5 s are both read, and
    // the identifiable combinations are closer to the truth at 5 s than at the start.
    let long = DemoRun {
        ticks: 51,
        episode_ticks: None,
        ..run(Some(DriverChoice::Expert))
    };
    let r = bench_demo(&weights, &long).unwrap();
    assert_eq!((r.episodes, r.episodes_at_5s), (1, 1));
    let mean = |e: &[f64]| e.iter().sum::<f64>() / e.len() as f64;
    assert!(r.theta_rel_err_start.iter().all(|e| e.is_finite()));
    assert!(
        mean(&r.combination_rel_err_5s) < mean(&r.combination_rel_err_start),
        "{:?} at 5 s against {:?} at the start",
        r.combination_rel_err_5s,
        r.combination_rel_err_start
    );
    assert_eq!((r.episode_ticks.clone(), r.lane_kept_20s), (vec![51], 0));
    assert_eq!(r.episode_ends, ["running"], "cut by the tick budget");
    // Whole episodes: the expert keeps the bus in its lane in both, to their ends.
    let whole = DemoRun {
        episodes: Some(2),
        episode_ticks: None,
        ..run(Some(DriverChoice::Expert))
    };
    let r = bench_demo(&weights, &whole).unwrap();
    assert_eq!(r.episodes, 2);
    assert_eq!(r.ticks, r.episode_ticks.iter().sum::<usize>());
    assert!(
        r.episode_ends.iter().all(|e| e != "running"),
        "{:?}",
        r.episode_ends
    );
    assert_eq!(
        r.lane_kept_20s, 2,
        "{:?} {:?}",
        r.episode_ticks, r.episode_ends
    );
}
