//! `dynadreamer bench wm` reports the fields the world-model issue names (smoke preset).

use dynadreamer_train::wm_cmd;

#[test]
fn bench_wm_reports_positive_figures() {
    let r = wm_cmd::bench_wm("smoke", 1).unwrap();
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
    assert!(wm_cmd::bench_wm("giant", 1)
        .unwrap_err()
        .to_string()
        .contains("unknown preset"));
}

#[test]
fn analytic_flops_grow_with_the_preset() {
    let smoke = wm_cmd::forward_flops(&wm_cmd::preset("smoke").unwrap());
    let cpu = wm_cmd::forward_flops(&wm_cmd::preset("cpu").unwrap());
    let paper = wm_cmd::forward_flops(&wm_cmd::preset("paper").unwrap());
    assert!(smoke < cpu && cpu < paper, "{smoke} {cpu} {paper}");
}
