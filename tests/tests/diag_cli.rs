//! `dynadreamer diag`: the perfect-model diagnostic writes its run folder and names bad
//! settings; the noise diagnostic refuses a bad σ; the cloning diagnostic runs at toy size; the
//! imagination diagnostic counts every rollout on the committed export.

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

/// `diag clone` at toy size: the demonstrations reach the asked length, the cloning loss is
/// reported, the expert drives the evaluation episodes to their end, and bad settings are named.
#[test]
fn clone_diagnostic_clones_the_expert_and_names_bad_settings() {
    use dynadreamer_train::diag_cmd::clone_cmd;
    let r = clone_cmd(300, 0.3, 30, 32, 2, false).unwrap();
    assert!(
        r.demonstration_steps >= 300 && r.demonstration_episodes >= 1,
        "{r:?}"
    );
    assert_eq!(
        (r.traffic_vehicles, r.cloned.episodes, r.expert.episodes),
        (0, 2, 2)
    );
    assert!(r.final_loss.is_finite());
    assert!(
        r.expert.arrival > 0.99,
        "the expert arrives without traffic: {:?}",
        r.expert
    );
    for (steps, noise, batch) in [(0, 0.3, 8), (10, -1.0, 8), (10, f64::NAN, 8), (10, 0.3, 0)] {
        let err = clone_cmd(steps, noise, 1, batch, 1, false)
            .unwrap_err()
            .to_string();
        assert!(err.contains("diag clone"), "{err}");
    }
}

/// `diag imagination` on the committed DynaDreamer export, one episode: every rollout lands in
/// one speed bin and in "all", the shares are shares, and the privileged head's speed in the
/// first imagined state follows the real speed it starts from (ψ carries the ego state).
#[test]
fn imagination_diagnostic_counts_every_rollout_on_the_committed_export() {
    use dynadreamer_train::diag_cmd::{imagination_cmd, SPEED_BINS};
    let weights = std::path::Path::new("../www/weights");
    let r = imagination_cmd(weights, 1, 10, 8, 4, 1_000_000).unwrap();
    assert_eq!(r.rows.len(), SPEED_BINS.len() + 2);
    let (bins, all) = r.rows.split_at(SPEED_BINS.len() + 1);
    let all = &all[0];
    assert_eq!(all.speed, "all");
    assert!(all.rollouts > 0);
    assert_eq!(bins.iter().map(|b| b.rollouts).sum::<usize>(), all.rollouts);
    for row in &r.rows {
        if row.rollouts > 0 {
            for share in [row.ended, row.ended_by_rule, row.ended_by_head] {
                assert!((0.0..=1.0).contains(&share), "{row:?}");
            }
            assert!(row.ended_by_rule <= row.ended && row.ended_by_head <= row.ended);
        }
    }
    assert!(
        (all.first_speed - all.start_speed).abs() < 2.0,
        "imagined {} m/s from {} m/s",
        all.first_speed,
        all.start_speed
    );
    let err = imagination_cmd(weights, 1, 0, 8, 4, 0)
        .unwrap_err()
        .to_string();
    assert!(err.contains("--every"), "{err}");
    let err = imagination_cmd(weights, 1, 5, 16, 16, 0)
        .unwrap_err()
        .to_string();
    assert!(err.contains("past the 24 tokens"), "{err}");
}
