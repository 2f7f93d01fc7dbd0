//! `dynadreamer report --run DIR`: SVG figures of a run into `DIR/report/` — episode return and
//! success rate (moving average over 20 episodes) against env steps, the world-model and agent
//! losses against updates, and, when `eval.json` exists, the failure modes per condition and,
//! from `eval_traces.json`, θ̂/θ* traces with a ±20 % band and the tracking errors of each
//! condition's first episode.

use std::path::Path;

use std::collections::BTreeMap;

use anyhow::{Context, Result};
use dynadreamer_core::sim::fleet::Theta;
use plotters::coord::types::RangedCoordf64;
use plotters::coord::Shift;
use plotters::prelude::*;

use dynadreamer_core::metrics::report::EpisodeTrace;

/// One curve: (x, y) points and its legend name.
struct Series {
    name: String,
    points: Vec<(f64, f64)>,
}

fn moving_average(points: &[(f64, f64)], window: usize) -> Vec<(f64, f64)> {
    (0..points.len())
        .map(|i| {
            let lo = i.saturating_sub(window - 1);
            let slice = &points[lo..=i];
            (
                points[i].0,
                slice.iter().map(|p| p.1).sum::<f64>() / slice.len() as f64,
            )
        })
        .collect()
}

fn line_chart(path: &Path, title: &str, x_label: &str, series: &[Series]) -> Result<()> {
    let all: Vec<&(f64, f64)> = series
        .iter()
        .flat_map(|s| &s.points)
        .filter(|p| p.1.is_finite())
        .collect();
    if all.is_empty() {
        return Ok(());
    }
    let (x0, x1) = all
        .iter()
        .fold((f64::MAX, f64::MIN), |(a, b), p| (a.min(p.0), b.max(p.0)));
    let (y0, y1) = all
        .iter()
        .fold((f64::MAX, f64::MIN), |(a, b), p| (a.min(p.1), b.max(p.1)));
    let pad = ((y1 - y0) * 0.05).max(1e-6);
    let root = SVGBackend::new(path, (800, 450)).into_drawing_area();
    root.fill(&WHITE)?;
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 20))
        .margin(10)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(x0..x1.max(x0 + 1.0), (y0 - pad)..(y1 + pad))?;
    chart.configure_mesh().x_desc(x_label).draw()?;
    for (i, s) in series.iter().enumerate() {
        let color = Palette99::pick(i).to_rgba();
        chart
            .draw_series(LineSeries::new(
                s.points.iter().copied(),
                color.stroke_width(2),
            ))?
            .label(&s.name)
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color));
    }
    legend_and_save(&mut chart, &root)
}

/// Both kinds of chart here: SVG, f64 by f64 axes.
type Chart<'a, 'b> = ChartContext<'a, SVGBackend<'b>, Cartesian2d<RangedCoordf64, RangedCoordf64>>;

/// Draws the legend of the labelled series and writes the SVG.
fn legend_and_save<'a, 'b: 'a>(
    chart: &mut Chart<'a, 'b>,
    root: &DrawingArea<SVGBackend<'b>, Shift>,
) -> Result<()> {
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()?;
    root.present()?;
    Ok(())
}

pub fn report(run: &Path) -> Result<Vec<String>> {
    let text = std::fs::read_to_string(run.join("metrics.jsonl"))
        .with_context(|| format!("{} has no metrics.jsonl", run.display()))?;
    let lines: Vec<serde_json::Value> = text
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect();
    let out = run.join("report");
    std::fs::create_dir_all(&out)?;
    let mut written = Vec::new();
    let episodes: Vec<&serde_json::Value> = lines
        .iter()
        .filter(|l| l.get("episode_return").is_some())
        .collect();
    let ep = |key: &str| -> Vec<(f64, f64)> {
        episodes
            .iter()
            .map(|l| {
                let y = match &l[key] {
                    serde_json::Value::Bool(b) => f64::from(u8::from(*b)),
                    v => v.as_f64().unwrap_or(f64::NAN),
                };
                (l["env_steps"].as_f64().unwrap_or(0.0), y)
            })
            .collect()
    };
    let returns = ep("episode_return");
    let path = out.join("returns.svg");
    line_chart(
        &path,
        "episode return",
        "env steps",
        &[
            Series {
                name: "return".into(),
                points: returns.clone(),
            },
            Series {
                name: "mean of 20".into(),
                points: moving_average(&returns, 20),
            },
        ],
    )?;
    written.push(path.display().to_string());
    let path = out.join("success.svg");
    line_chart(
        &path,
        "success rate (mean of 20 episodes)",
        "env steps",
        &[Series {
            name: "success".into(),
            points: moving_average(&ep("success"), 20),
        }],
    )?;
    written.push(path.display().to_string());
    let updates: Vec<&serde_json::Value> = lines
        .iter()
        .filter(|l| l.get("updates").is_some())
        .collect();
    let curve = |group: &str, key: &str| Series {
        name: format!("{group}.{key}"),
        points: updates
            .iter()
            .map(|l| {
                (
                    l["updates"].as_f64().unwrap_or(0.0),
                    l[group][key].as_f64().unwrap_or(f64::NAN),
                )
            })
            .collect(),
    };
    for (file, title, group, keys) in [
        (
            "wm.svg",
            "world model",
            "wm",
            &["dynamics", "reward", "continuation"][..],
        ),
        (
            "reconstruction.svg",
            "world model reconstruction",
            "wm",
            &["reconstruction"][..],
        ),
        (
            "agent.svg",
            "agent",
            "agent",
            &["return_mean", "value_mean", "entropy"][..],
        ),
        (
            "egodyn.svg",
            "ego-dynamics",
            "egodyn",
            &["aux", "param"][..],
        ),
    ] {
        let path = out.join(file);
        let series: Vec<Series> = keys.iter().map(|k| curve(group, k)).collect();
        line_chart(&path, title, "updates", &series)?;
        written.push(path.display().to_string());
    }
    if let Ok(eval) = std::fs::read_to_string(run.join("eval.json")) {
        let eval: serde_json::Value = serde_json::from_str(&eval)?;
        let path = out.join("failure_modes.svg");
        failure_modes(&path, &eval)?;
        written.push(path.display().to_string());
    }
    if let Ok(text) = std::fs::read_to_string(run.join("eval_traces.json")) {
        let traces: BTreeMap<String, EpisodeTrace> = serde_json::from_str(&text)
            .with_context(|| format!("{}/eval_traces.json", run.display()))?;
        for (condition, trace) in &traces {
            written.extend(episode_figures(&out, condition, trace)?);
        }
    }
    Ok(written)
}

/// θ̂/θ* over the condition's first evaluation episode with the ±20 % band, and its lateral
/// deviation and heading error (the paper's Figs. fig:case_traj and its θ̂ case study).
fn episode_figures(out: &Path, condition: &str, trace: &EpisodeTrace) -> Result<Vec<String>> {
    let seconds = |i: usize| (i + 1) as f64 * dynadreamer_core::sim::chassis::STEP_DT;
    let mut written = Vec::new();
    if !trace.theta_hat.is_empty() {
        let mut series: Vec<Series> = Theta::NAMES
            .iter()
            .enumerate()
            .map(|(k, name)| Series {
                name: format!("{name} θ̂/θ*"),
                points: trace
                    .theta_hat
                    .iter()
                    .enumerate()
                    .map(|(i, t)| (seconds(i), (t[k] / trace.theta_true[k]) as f64))
                    .collect(),
            })
            .collect();
        let end = seconds(trace.theta_hat.len().saturating_sub(1));
        for (name, level) in [("−20 %", 0.8), ("+20 %", 1.2)] {
            series.push(Series {
                name: name.into(),
                points: vec![(seconds(0), level), (end, level)],
            });
        }
        let path = out.join(format!("theta_{condition}.svg"));
        line_chart(
            &path,
            &format!(
                "{condition}: θ̂ / θ* over one episode ({}, {})",
                trace.vehicle, trace.end
            ),
            "time (s)",
            &series,
        )?;
        written.push(path.display().to_string());
    }
    let along = |values: &[f64], scale: f64| -> Vec<(f64, f64)> {
        values
            .iter()
            .enumerate()
            .map(|(i, v)| (seconds(i), v * scale))
            .collect()
    };
    let path = out.join(format!("tracking_{condition}.svg"));
    line_chart(
        &path,
        &format!(
            "{condition}: tracking over one episode ({}, {})",
            trace.vehicle, trace.end
        ),
        "time (s)",
        &[
            Series {
                name: "lateral deviation (m)".into(),
                points: along(&trace.lateral_deviation, 1.0),
            },
            Series {
                name: "heading error (deg / 10)".into(),
                points: along(&trace.heading_error, 1f64.to_degrees() / 10.0),
            },
        ],
    )?;
    written.push(path.display().to_string());
    Ok(written)
}

/// Stacked outcome rates (success, collision, out of lane, timeout) per condition.
fn failure_modes(path: &Path, eval: &serde_json::Value) -> Result<()> {
    let conditions: Vec<(String, serde_json::Value)> = eval["conditions"]
        .as_object()
        .map(|m| m.iter().map(|(k, v)| (k.clone(), v.clone())).collect())
        .unwrap_or_default();
    let root = SVGBackend::new(path, (600, 400)).into_drawing_area();
    root.fill(&WHITE)?;
    let mut chart = ChartBuilder::on(&root)
        .caption("outcomes per condition", ("sans-serif", 20))
        .margin(10)
        .x_label_area_size(40)
        .y_label_area_size(50)
        .build_cartesian_2d(0f64..conditions.len().max(1) as f64, 0f64..1f64)?;
    let names: Vec<String> = conditions.iter().map(|c| c.0.clone()).collect();
    chart
        .configure_mesh()
        .x_labels(names.len().max(1))
        .x_label_formatter(&|x| names.get(*x as usize).cloned().unwrap_or_default())
        .draw()?;
    let kinds = ["success", "collision", "out_of_lane", "timeout"];
    for (k, kind) in kinds.iter().enumerate() {
        let color = Palette99::pick(k).to_rgba();
        let bars = conditions.iter().enumerate().map(|(i, (_, m))| {
            let below: f64 = kinds[..k]
                .iter()
                .map(|q| m[*q].as_f64().unwrap_or(0.0))
                .sum();
            let top = below + m[*kind].as_f64().unwrap_or(0.0);
            Rectangle::new(
                [(i as f64 + 0.15, below), (i as f64 + 0.85, top)],
                color.filled(),
            )
        });
        chart
            .draw_series(bars)?
            .label(*kind)
            .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 10, y + 5)], color.filled()));
    }
    legend_and_save(&mut chart, &root)
}
