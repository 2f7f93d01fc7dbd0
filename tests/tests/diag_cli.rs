//! `dynadreamer diag`: the perfect-model diagnostic writes its run folder and names bad
//! settings; the noise diagnostic refuses a bad σ.

use dynadreamer_core::sim::env::Scenario;
use dynadreamer_train::diag_cmd::{noise_cmd, perfect_model_cmd};

#[test]
fn perfect_model_writes_its_folder_and_names_bad_settings() {
    let dir = std::env::temp_dir().join(format!("dd-perfect-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let r = perfect_model_cmd(
        "smoke",
        &[
            "perfect.env_steps=400".into(),
            "perfect.final_eval_episodes=2".into(),
            "perfect.eval_episodes=1".into(),
        ],
        Some(&dir),
    )
    .unwrap();
    // The untrained actor first, the final evaluation last, on the episodes asked for.
    assert_eq!(r.evaluations.first().unwrap().0, 0);
    assert_eq!(r.evaluations.last().unwrap().2.episodes, 2);
    assert_eq!(r.expert.episodes, 2);
    let total = |o: &dynadreamer_core::agent::perfect::DriveOutcomes| {
        o.arrival + o.collision + o.out_of_lane + o.timeout
    };
    assert!((total(&r.expert) - 1.0).abs() < 1e-9);
    for name in [
        "config.json",
        "metrics.jsonl",
        "result.json",
        "actor-critic.safetensors",
    ] {
        assert!(dir.join(name).exists(), "{name}");
    }
    let lines = std::fs::read_to_string(dir.join("metrics.jsonl")).unwrap();
    let updates = lines.lines().count();
    // One update at the end of the 128-step warm-up, then one per 4 env steps up to 400,
    // one line each.
    assert_eq!(updates, (400 - 128) / 4 + 1);
    let _ = std::fs::remove_dir_all(&dir);

    let err = format!(
        "{:#}",
        perfect_model_cmd("smoke", &["perfect.startz=3".into()], None).unwrap_err()
    );
    assert!(err.contains("perfect.startz"), "{err}");
    let err = format!("{:#}", perfect_model_cmd("fast", &[], None).unwrap_err());
    assert!(err.contains("fast"), "{err}");
    let err = format!(
        "{:#}",
        perfect_model_cmd("smoke", &["perfect.starts=0".into()], None).unwrap_err()
    );
    assert!(err.contains("starts"), "{err}");
}

#[test]
fn noise_refuses_a_negative_or_non_finite_sigma() {
    for bad in [-0.1, f64::NAN] {
        let err = noise_cmd(Scenario::Urban, &[0.1, bad], 1)
            .unwrap_err()
            .to_string();
        assert!(err.contains("--sigma"), "{err}");
    }
}
