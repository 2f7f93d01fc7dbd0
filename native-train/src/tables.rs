//! The markdown report of evaluated runs (`dynadreamer tables --runs DIR...`, and
//! `eval`'s eval.md): their `eval.json` as markdown tables shaped like the paper's: Table tab:main_results (S1/S2/S3 success, collision, out-of-lane, timeout,
//! reward), Table tab:bev (KL, PSNR, MAE pooled over S2+S3), Fig. fig:driving_metrics (driving
//! quality, pooled), Table tab:lowdim_zeroshot (ego-state MAE pooled), Table tab:param_summary
//! (θ̂ pooled) and Table tab:param_detail (θ̂ per parameter on S1). The paper's own DynaDreamer
//! and STORM rows stand beside ours for reference, marked "paper".

use std::fmt::Write;
use std::path::PathBuf;

use anyhow::{Context, Result};

use dynadreamer_core::metrics::report::{ConditionMetrics, EvalReport};

/// The paper's Table tab:main_results rows: (scenario, method, [S1, S2, S3] × [succ, coll, ool,
/// t.o., reward]).
const PAPER_MAIN: [(&str, &str, [[f64; 5]; 3]); 4] = [
    (
        "urban",
        "STORM",
        [
            [0.55, 0.38, 0.04, 0.03, 337.0],
            [0.71, 0.00, 0.20, 0.09, 540.0],
            [0.66, 0.15, 0.19, 0.00, 623.0],
        ],
    ),
    (
        "urban",
        "DynaDreamer",
        [
            [0.69, 0.31, 0.00, 0.00, 604.0],
            [0.90, 0.00, 0.04, 0.06, 816.0],
            [0.87, 0.10, 0.03, 0.00, 694.0],
        ],
    ),
    (
        "highway",
        "STORM",
        [
            [0.56, 0.22, 0.01, 0.21, 516.0],
            [0.55, 0.00, 0.37, 0.08, 524.0],
            [0.57, 0.08, 0.00, 0.35, 689.0],
        ],
    ),
    (
        "highway",
        "DynaDreamer",
        [
            [0.93, 0.04, 0.02, 0.01, 753.0],
            [0.95, 0.00, 0.00, 0.05, 718.0],
            [0.82, 0.15, 0.03, 0.00, 739.0],
        ],
    ),
];
/// Table tab:bev: KL, PSNR (dB), MAE.
const PAPER_BEV: [(&str, [f64; 3]); 2] = [
    ("STORM", [14.19, 22.53, 0.0347]),
    ("DynaDreamer", [10.62, 23.55, 0.0269]),
];
/// Table tab:lowdim_zeroshot (DynaDreamer): H1, H3, H5.
const PAPER_LOWDIM: [f64; 3] = [0.250, 0.250, 0.277];
/// Table tab:param_summary (DynaDreamer): rel. err., log-MSE, consistency.
const PAPER_PARAM: [f64; 3] = [1.481, 0.868, 0.844];
/// Table tab:param_detail (DynaDreamer, S1): parameter, truth mean ± std, predicted mean ± std,
/// rel. err., in our units (kg, kg·m², m, N/rad, rad).
const PAPER_DETAIL: [(&str, [f64; 5]); 7] = [
    ("m", [3034.0, 2710.0, 2955.0, 1759.0, 0.329]),
    ("iz", [3700.0, 6039.0, 3437.0, 3337.0, 0.509]),
    ("lf", [1.17, 0.37, 1.12, 0.24, 0.153]),
    ("lr", [2.07, 0.56, 2.25, 0.43, 0.120]),
    ("cf", [93_300.0, 62_200.0, 80_000.0, 38_600.0, 0.331]),
    ("cr", [51_100.0, 27_500.0, 40_200.0, 16_400.0, 0.255]),
    ("delta_max", [1.2217, 0.0960, 1.1240, 0.0105, 0.090]),
];

/// Reads `eval.json` of each run folder.
pub fn load(runs: &[PathBuf]) -> Result<Vec<(String, EvalReport)>> {
    runs.iter()
        .map(|dir| {
            let path = dir.join("eval.json");
            let text = std::fs::read_to_string(&path)
                .with_context(|| format!("{}: run `dynadreamer eval` first", path.display()))?;
            let report: EvalReport =
                serde_json::from_str(&text).with_context(|| format!("{}", path.display()))?;
            Ok((dir.display().to_string(), report))
        })
        .collect()
}

fn method(variant: &str) -> &str {
    match variant {
        "dynadreamer" => "DynaDreamer",
        "storm" => "STORM",
        "sac" => "SAC (Stable-Baselines3)",
        "no-modulation" => "w/o Modulation",
        other => other,
    }
}

/// A number with `digits` decimals, or a dash where it could not be measured.
fn cell(x: f64, digits: usize) -> String {
    if x.is_finite() {
        format!("{x:.digits$}")
    } else {
        "–".into()
    }
}

/// The episode-weighted mean of `field` over the zero-shot conditions that measured it.
fn pooled(report: &EvalReport, field: impl Fn(&ConditionMetrics) -> f64) -> f64 {
    let (mut sum, mut weight) = (0.0, 0.0);
    for name in ["S2", "S3"] {
        if let Some(m) = report.conditions.get(name) {
            let x = field(m);
            if x.is_finite() {
                sum += x * m.episodes as f64;
                weight += m.episodes as f64;
            }
        }
    }
    if weight > 0.0 {
        sum / weight
    } else {
        f64::NAN
    }
}

fn row(cells: &[String]) -> String {
    format!("| {} |\n", cells.join(" | "))
}

/// A run as the tables name it: method, env steps and the run folder's name (not its path:
/// the tables are committed and read elsewhere).
fn label((dir, r): &(String, EvalReport)) -> String {
    let run = std::path::Path::new(dir)
        .file_name()
        .map_or(dir.clone(), |n| n.to_string_lossy().into_owned());
    format!(
        "{} ({} env steps, `{run}`)",
        method(&r.variant),
        r.env_steps
    )
}

/// The markdown tables of `runs` (label, report).
pub fn tables(runs: &[(String, EvalReport)]) -> String {
    let mut out = String::new();
    main_results(&mut out, runs);
    let paper_bev: Vec<(&str, &[f64])> = PAPER_BEV.iter().map(|(n, v)| (*n, &v[..])).collect();
    pooled_table(
        &mut out,
        "World-model quality, pooled zero-shot S2+S3 (Table tab:bev)",
        &[
            ("KL(prior‖post)↓", |m| m.kl, 2),
            ("BEV PSNR (dB)↑", |m| m.psnr, 2),
            ("BEV MAE↓", |m| m.bev_mae, 4),
        ],
        runs,
        &paper_bev,
    );
    heads(&mut out, runs);
    pooled_table(
        &mut out,
        "Driving quality, pooled zero-shot S2+S3 (Fig. fig:driving_metrics)",
        &[
            ("lateral deviation (m)↓", |m| m.lateral_deviation, 3),
            ("heading error (rad)↓", |m| m.heading_error, 3),
            ("jerk (m/s³)↓", |m| m.jerk, 2),
            ("speed (m/s)", |m| m.speed, 2),
        ],
        runs,
        &[],
    );
    pooled_table(
        &mut out,
        "Zero-shot ego-state prediction MAE, pooled S2+S3 (Table tab:lowdim_zeroshot)",
        &[
            ("H1↓", |m| m.state_mae.h1, 3),
            ("H3↓", |m| m.state_mae.h3, 3),
            ("H5↓", |m| m.state_mae.h5, 3),
        ],
        runs,
        &[("DynaDreamer", &PAPER_LOWDIM)],
    );
    out += "\nOur MAE is normalised per component by the fleet's state spread; the paper does not say how it normalises, so compare ratios (H5/H1), not levels.\n";
    pooled_table(
        &mut out,
        "Chassis identification, pooled zero-shot S2+S3 (Table tab:param_summary)",
        &[
            ("Rel. Err.↓", |m| m.param_rel_err, 3),
            ("Log MSE↓", |m| m.param_log_mse, 3),
            ("Consist.↓", |m| m.param_consistency, 3),
        ],
        runs,
        &[("DynaDreamer", &PAPER_PARAM)],
    );
    for run in runs {
        param_detail(&mut out, run);
    }
    out
}

/// One column of a pooled table: its header, the metric, its decimals.
type Column = (&'static str, fn(&ConditionMetrics) -> f64, usize);

/// A table of metrics pooled over S2+S3, one row per run, then the paper's rows (name, values
/// in the columns' order).
fn pooled_table(
    out: &mut String,
    title: &str,
    columns: &[Column],
    runs: &[(String, EvalReport)],
    paper: &[(&str, &[f64])],
) {
    let _ = writeln!(out, "\n## {title}\n");
    let names: Vec<&str> = columns.iter().map(|c| c.0).collect();
    let _ = writeln!(out, "| Method | {} |", names.join(" | "));
    let _ = writeln!(out, "|---|{}", "---|".repeat(columns.len()));
    for run in runs {
        let mut cells = vec![label(run)];
        cells.extend(
            (columns.iter()).map(|&(_, metric, digits)| cell(pooled(&run.1, metric), digits)),
        );
        *out += &row(&cells);
    }
    for (name, values) in paper {
        let mut cells = vec![format!("paper: {name}")];
        cells.extend((columns.iter().zip(*values)).map(|(c, &x)| cell(x, c.2)));
        *out += &row(&cells);
    }
}

/// Table tab:main_results: S1/S2/S3 success, collision, out of lane, timeout, reward.
fn main_results(out: &mut String, runs: &[(String, EvalReport)]) {
    let _ = writeln!(out, "## Task performance (Table tab:main_results)\n");
    let mut head = vec!["Scenario".to_string(), "Method".into()];
    for c in ["S1", "S2", "S3"] {
        for m in ["Succ.↑", "Coll.↓", "OOL↓", "T.O.↓", "Rew.↑"] {
            head.push(format!("{c} {m}"));
        }
    }
    *out += &row(&head);
    *out += &row(&vec!["---".to_string(); head.len()]);
    for run in runs {
        let r = &run.1;
        let mut cells = vec![r.scenario.clone(), label(run)];
        for c in ["S1", "S2", "S3"] {
            match r.conditions.get(c) {
                Some(m) => {
                    for (x, d) in [
                        (m.success, 2),
                        (m.collision, 2),
                        (m.out_of_lane, 2),
                        (m.timeout, 2),
                        (m.reward, 0),
                    ] {
                        cells.push(cell(x, d));
                    }
                }
                None => cells.extend(std::iter::repeat_n("–".to_string(), 5)),
            }
        }
        *out += &row(&cells);
    }
    for (scenario, name, values) in PAPER_MAIN {
        let mut cells = vec![scenario.to_string(), format!("paper: {name}")];
        for v in values {
            for (i, x) in v.iter().enumerate() {
                cells.push(cell(*x, if i == 4 { 0 } else { 2 }));
            }
        }
        *out += &row(&cells);
    }
}

/// The continuation and reward heads on the driven episodes, per condition (not in the paper).
fn heads(out: &mut String, runs: &[(String, EvalReport)]) {
    let _ = writeln!(
        out,
        "\n## World-model heads on the driven episodes (not in the paper)\n\n\
         ĉ is the continuation head's P(next state not terminal): at the transitions into a \
         terminal state it should be near 0, elsewhere near 1; imagined returns see an episode \
         end only through it. r̂ MAE is the reward head's mean absolute error per step.\n"
    );
    let mut head = vec!["Method".to_string()];
    for c in ["S1", "S2", "S3"] {
        for m in ["ĉ at end↓", "ĉ elsewhere↑", "r̂ MAE↓"] {
            head.push(format!("{c} {m}"));
        }
    }
    *out += &row(&head);
    *out += &row(&vec!["---".to_string(); head.len()]);
    for run in runs {
        let mut cells = vec![label(run)];
        for c in ["S1", "S2", "S3"] {
            match run.1.conditions.get(c) {
                Some(m) => {
                    for x in [m.continue_at_end, m.continue_elsewhere, m.reward_error] {
                        cells.push(cell(x, 3));
                    }
                }
                None => cells.extend(std::iter::repeat_n("–".to_string(), 3)),
            }
        }
        *out += &row(&cells);
    }
}

/// Table tab:param_detail for one run: θ* and θ̂ per parameter on S1, beside the paper's.
fn param_detail(out: &mut String, run: &(String, EvalReport)) {
    let Some(s1) = (run.1.conditions.get("S1")).filter(|m| !m.param_truth.is_empty()) else {
        return;
    };
    let _ = writeln!(
        out,
        "\n## Per-parameter identification on S1, {} (Table tab:param_detail)\n",
        label(run)
    );
    *out += "| Parameter | θ* (mean ± std) | θ̂ (mean ± std) | Rel. Err. | paper θ* | paper θ̂ | paper Rel. Err. |\n|---|---|---|---|---|---|---|\n";
    for (name, p) in PAPER_DETAIL {
        let [tm, ts] = s1.param_truth.get(name).copied().unwrap_or([f64::NAN; 2]);
        let [pm, ps] = (s1.param_predicted.get(name).copied()).unwrap_or([f64::NAN; 2]);
        let rel = (s1.param_rel_err_per_param.get(name).copied()).unwrap_or(f64::NAN);
        let d = if tm.abs() >= 100.0 { 0 } else { 3 };
        *out += &row(&[
            name.to_string(),
            format!("{} ± {}", cell(tm, d), cell(ts, d)),
            format!("{} ± {}", cell(pm, d), cell(ps, d)),
            cell(rel, 3),
            format!("{} ± {}", cell(p[0], d), cell(p[1], d)),
            format!("{} ± {}", cell(p[2], d), cell(p[3], d)),
            cell(p[4], 3),
        ]);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn report() -> EvalReport {
        let condition = |episodes, kl, psnr| ConditionMetrics {
            episodes,
            kl,
            psnr,
            ..Default::default()
        };
        EvalReport {
            variant: "storm".into(),
            scenario: "urban".into(),
            env_steps: 1000,
            seed: 0,
            conditions: [
                ("S1".to_string(), condition(10, 1.0, 20.0)),
                ("S2".to_string(), condition(30, 2.0, f64::NAN)),
                ("S3".to_string(), condition(10, 6.0, f64::NAN)),
            ]
            .into_iter()
            .collect(),
        }
    }

    #[test]
    fn pooling_weights_by_episodes_and_skips_unmeasured_figures() {
        let r = report();
        assert!((pooled(&r, |m| m.kl) - 3.0).abs() < 1e-12);
        assert!(pooled(&r, |m| m.psnr).is_nan());
    }

    #[test]
    fn unmeasured_figures_survive_eval_json_as_null_and_print_as_dashes() {
        let json = serde_json::to_string(&report()).unwrap();
        assert!(json.contains("\"psnr\":null"), "{json}");
        let back: EvalReport = serde_json::from_str(&json).unwrap();
        assert!(back.conditions["S2"].psnr.is_nan());
        assert_eq!(back.conditions["S3"].kl, 6.0);
        let text = tables(&[("runs/storm".into(), back)]);
        let bev = text
            .lines()
            .find(|l| l.starts_with("| STORM (1000 env steps"))
            .filter(|l| l.contains("3.00"))
            .expect("the pooled KL row");
        assert!(bev.contains("| – |"), "{bev}");
        assert!(text.contains("paper: DynaDreamer"));
    }

    #[test]
    fn an_eval_json_from_before_the_head_diagnostics_reads_them_as_unmeasured() {
        let mut value = serde_json::to_value(report()).unwrap();
        for (_, m) in value["conditions"].as_object_mut().unwrap() {
            let m = m.as_object_mut().unwrap();
            for key in ["continue_at_end", "continue_elsewhere", "reward_error"] {
                assert!(m.remove(key).is_some(), "{key} is written");
            }
        }
        let back: EvalReport = serde_json::from_value(value).unwrap();
        assert!(back.conditions["S1"].continue_at_end.is_nan());
        assert!(back.conditions["S3"].reward_error.is_nan());
        assert_eq!(back.conditions["S3"].kl, 6.0);
    }
}
