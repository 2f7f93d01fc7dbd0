//! `dynadreamer`: collect, train, evaluate, benchmark and export (subcommands grow per issue).

use std::path::{Path, PathBuf};

use anyhow::{bail, Result};
use clap::Parser;
use dynadreamer_train::cli::{BenchCommand, Cli, Command, DiagCommand, EgodynCommand, WmCommand};
use dynadreamer_train::cli_choices::{
    Condition, EgodynVariant, Maneuver, Pool, Preset, Scenario, WmVariant,
};
use dynadreamer_train::diag_cmd;
use dynadreamer_train::fleet_cmd::{self, VehicleSource};
use dynadreamer_train::world_cmd::{self, Policy};

fn main() -> Result<()> {
    dynadreamer_train::tune_runtime();
    let command = Cli::parse().command;
    if !matches!(
        command,
        Command::Egodyn {
            what: EgodynCommand::Train { .. }
        }
    ) {
        dynadreamer_train::pin_gemm_threads(
            std::thread::available_parallelism().map_or(1, |n| n.get()),
        );
    }
    match command {
        Command::Fleet { json } => fleet(json),
        Command::Chassis {
            vehicle,
            spec,
            maneuver,
            speed,
            json,
        } => chassis(vehicle, spec, maneuver, speed, json),
        Command::Rollout {
            scenario,
            vehicle,
            policy,
            episodes,
            seed,
            bev,
            png_dir,
            strip,
            json,
        } => rollout(
            scenario, &vehicle, policy, episodes, seed, bev, png_dir, strip, json,
        ),
        Command::Train {
            preset,
            config,
            sets,
            out,
            resume,
        } => train(preset, config, &sets, &out, resume),
        Command::Eval {
            run,
            episodes,
            conditions,
            seed,
            json,
        } => eval(&run, episodes, &conditions, seed, json),
        Command::Export { run, out, half, q8 } => export(&run, &out, half, q8),
        Command::Report { run } => report(&run),
        Command::Tables { runs, out } => tables(&runs, out),
        Command::Bench { what } => bench(what),
        Command::Wm { what } => wm(what),
        Command::Diag { what } => diag(what),
        Command::Egodyn { what } => egodyn(what),
        Command::Map { scenario, png } => map(scenario, &png),
    }
}

fn fleet(json: bool) -> Result<()> {
    if json {
        println!(
            "{}",
            serde_json::to_string_pretty(&fleet_cmd::fleet_json())?
        );
    } else {
        print!("{}", fleet_cmd::fleet_table());
    }
    Ok(())
}

fn chassis(
    vehicle: Option<String>,
    spec: Option<String>,
    maneuver: Maneuver,
    speed: Option<f64>,
    json: bool,
) -> Result<()> {
    let source = match (&vehicle, &spec) {
        (Some(name), None) => VehicleSource::Name(name),
        (None, Some(path)) => VehicleSource::SpecFile(path),
        _ => bail!("give exactly one of --vehicle NAME or --spec FILE"),
    };
    let spec = fleet_cmd::load_vehicle(source)?;
    let report = fleet_cmd::chassis_report(&spec, maneuver.as_str(), speed)?;
    if json {
        let mut value = serde_json::to_value(&report)?;
        value["vehicle"] = serde_json::Value::String(spec.name.clone());
        println!("{}", serde_json::to_string_pretty(&value)?);
    } else {
        println!("{}", fleet_cmd::format_report(&spec.name, &report));
    }
    Ok(())
}

// One parameter per flag of `rollout`.
#[allow(clippy::too_many_arguments)]
fn rollout(
    scenario: Scenario,
    vehicle: &str,
    policy: Policy,
    episodes: usize,
    seed: u64,
    bev: usize,
    png_dir: Option<String>,
    strip: Option<String>,
    json: bool,
) -> Result<()> {
    if let Some(dir) = &png_dir {
        std::fs::create_dir_all(dir)?;
    }
    let mut write_error = None;
    let mut strip_frames: Vec<Vec<u8>> = Vec::new();
    let report = world_cmd::rollout(
        scenario.as_str(),
        vehicle,
        policy,
        episodes,
        seed,
        bev,
        |e, t, frame| {
            if e == 0 && t % 10 == 0 && strip_frames.len() < 10 {
                strip_frames.push(frame.to_vec());
            }
            if let Some(dir) = &png_dir {
                let path = format!("{dir}/ep{e:03}_t{t:03}.png");
                if let Err(err) = world_cmd::write_png(&path, bev, bev, frame) {
                    write_error.get_or_insert(err);
                }
            }
        },
    )?;
    if let Some(err) = write_error {
        return Err(err);
    }
    if let Some(path) = &strip {
        let (w, rgb) = world_cmd::strip(&strip_frames, bev);
        world_cmd::write_png(path, w, bev, &rgb)?;
    }
    if json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        println!(
            "{} {} {} over {} episodes: success {:.1}%, collision {:.1}%, out-of-lane {:.1}%, timeout {:.1}%, mean reward {:.1}, mean length {:.0} steps, hash {}",
            report.scenario, report.vehicle, report.policy, report.episodes, 100.0 * report.success_rate,
            100.0 * report.collision_rate, 100.0 * report.out_of_lane_rate, 100.0 * report.timeout_rate,
            report.mean_reward, report.mean_length, report.trajectory_hash
        );
        for (v, c, o, t) in &report.failures {
            println!("  {v}: {c} collisions, {o} out of lane, {t} timeouts");
        }
    }
    Ok(())
}

fn train(
    preset: Preset,
    config: Option<PathBuf>,
    sets: &[String],
    out: &Path,
    resume: bool,
) -> Result<()> {
    use dynadreamer_train::config::TrainConfig;
    use dynadreamer_train::train_cmd;
    let saved = out.join("config.toml");
    let base = match config {
        Some(path) => TrainConfig::from_toml(&std::fs::read_to_string(&path)?)?,
        None if resume && saved.exists() => {
            TrainConfig::from_toml(&std::fs::read_to_string(&saved)?)?
        }
        None => TrainConfig::preset(preset.as_str())?,
    };
    let config = base.with_overrides(sets)?;
    let started = std::time::Instant::now();
    let mut first = None;
    let summary = train_cmd::train(&config, out, resume, |done, total| {
        let from = *first.get_or_insert(done - 1);
        if done % 500 == 0 || done == total {
            let elapsed = started.elapsed().as_secs_f64();
            let rate = (done - from) as f64 / elapsed.max(1e-9);
            let eta = (total - done) as f64 / rate.max(1e-9);
            eprintln!(
                "train: {done}/{total} env steps, {elapsed:.0} s, {rate:.1} steps/s, ETA {:.1} h",
                eta / 3600.0
            );
        }
    })?;
    println!("{}", serde_json::to_string_pretty(&summary)?);
    Ok(())
}

fn eval(
    run: &Path,
    episodes: usize,
    conditions: &[Condition],
    seed: u64,
    json: bool,
) -> Result<()> {
    let conditions: Vec<String> = conditions.iter().map(|c| c.as_str().to_string()).collect();
    let r = dynadreamer_train::eval_cmd::eval_run(run, episodes, &conditions, seed)?;
    if json {
        println!("{}", serde_json::to_string_pretty(&r)?);
    } else {
        println!(
            "{} on {} after {} env steps, {episodes} episodes per condition",
            r.variant, r.scenario, r.env_steps
        );
        println!(
            "| cond. | succ. | coll. | OOL | T.O. | reward | PSNR | KL | H5 MAE | θ̂ rel. err |"
        );
        println!("|---|---|---|---|---|---|---|---|---|---|");
        for (name, m) in &r.conditions {
            println!(
                "| {name} | {:.2} | {:.2} | {:.2} | {:.2} | {:.1} | {:.2} | {:.2} | {:.3} | {:.3} |",
                m.success, m.collision, m.out_of_lane, m.timeout, m.reward, m.psnr, m.kl, m.state_mae.h5, m.param_rel_err
            );
        }
    }
    Ok(())
}

fn export(run: &Path, out: &Path, half: bool, q8: bool) -> Result<()> {
    let precision = dynadreamer_train::export_cmd::Precision {
        half,
        q8_min_entries: q8.then_some(dynadreamer_train::export_cmd::Q8_MIN_ENTRIES),
    };
    let r = dynadreamer_train::export_cmd::export(run, out, precision)?;
    println!("{}", serde_json::to_string_pretty(&r)?);
    Ok(())
}

fn report(run: &Path) -> Result<()> {
    for path in dynadreamer_train::report_cmd::report(run)? {
        println!("{path}");
    }
    Ok(())
}

fn tables(runs: &[PathBuf], out: Option<PathBuf>) -> Result<()> {
    let runs = dynadreamer_train::tables::load(runs)?;
    let text = dynadreamer_train::tables::tables(&runs);
    match out {
        Some(path) => std::fs::write(&path, text)?,
        None => print!("{text}"),
    }
    Ok(())
}

fn map(scenario: Scenario, png: &str) -> Result<()> {
    let scenario = scenario.as_str();
    let (w, h, rgb) = world_cmd::draw_map(scenario)?;
    world_cmd::write_png(png, w, h, &rgb)?;
    println!(
        "{scenario}: {w} × {h} px at {} m/px written to {png}",
        world_cmd::MAP_RESOLUTION
    );
    Ok(())
}

fn bench(what: BenchCommand) -> Result<()> {
    match what {
        BenchCommand::Wm {
            preset,
            updates,
            baseline,
            json,
        } => bench_wm(preset, updates, baseline, json),
        BenchCommand::Conv { batch, reps, json } => bench_conv(batch, reps, json),
        BenchCommand::Demo { weights, run, json } => bench_demo(&weights, &run, json),
        BenchCommand::Sim {
            scenario,
            bev,
            seconds,
            json,
        } => bench_sim(scenario, bev, seconds, json),
    }
}

fn bench_wm(preset: Preset, updates: usize, baseline: bool, json: bool) -> Result<()> {
    let r = dynadreamer_train::wm_cmd::bench_wm(preset.as_str(), updates, baseline)?;
    if json {
        println!("{}", serde_json::to_string_pretty(&r)?);
    } else {
        println!(
            "world model `{}` ({} params, batch {}×{}, {}², {} threads); matmul peak {:.1} GFLOP/s",
            r.preset, r.params, r.batch, r.seq_len, r.image, r.threads, r.peak_gflops_per_sec
        );
        for t in std::iter::once(&r.fast).chain(&r.baseline) {
            let p = &t.phases;
            println!(
                "  {:<6} {:.0} ms per update ({:.1} GFLOP/s), {:.0} ms per imagination batch (16 steps)",
                t.kernels, t.ms_per_update, t.gflops_per_sec, t.ms_per_imagination
            );
            for (name, ph) in [
                ("encoder", &p.encoder),
                ("decoder", &p.decoder),
                ("transformer", &p.transformer),
                ("heads", &p.heads),
                ("backward", &p.backward),
                ("optimiser", &p.optimiser),
            ] {
                println!(
                    "    {name:<12} {:7.1} ms {:6.1} GFLOP/s",
                    ph.ms, ph.gflops_per_sec
                );
            }
        }
        if let Some(x) = r.speedup {
            println!("  fast over candle: {x:.2}x per update");
        }
    }
    Ok(())
}

fn bench_conv(batch: usize, reps: usize, json: bool) -> Result<()> {
    let r = dynadreamer_train::speed_cmd::bench_conv(batch, reps)?;
    if json {
        println!("{}", serde_json::to_string_pretty(&r)?);
    } else {
        println!(
            "conv training step, batch {}, {}², channels {:?}, {} threads (median of {reps}); matmul peak {:.1} GFLOP/s",
            r.batch, r.image, r.channels, r.threads, r.peak_gflops_per_sec
        );
        for (name, c, g) in [
            ("encoder", &r.candle_encoder, &r.gemm_encoder),
            ("decoder", &r.candle_decoder, &r.gemm_decoder),
            ("encoder + decoder", &r.candle_both, &r.gemm_both),
        ] {
            println!(
                "  {name:<18} candle {:7.1} ms {:5.1} GFLOP/s | gemm {:7.1} ms {:5.1} GFLOP/s | {:.2}x",
                c.ms, c.gflops_per_sec, g.ms, g.gflops_per_sec, c.ms / g.ms
            );
        }
    }
    Ok(())
}

fn bench_demo(
    weights: &Path,
    run: &dynadreamer_train::demo_cmd::DemoRun,
    json: bool,
) -> Result<()> {
    let r = dynadreamer_train::demo_cmd::bench_demo(weights, run)?;
    let (vehicle, scenario) = (&run.vehicle, &run.scenario);
    if json {
        println!("{}", serde_json::to_string_pretty(&r)?);
    } else {
        let m = &r.mean;
        println!(
            "demo, {vehicle} on {scenario} driven by the {}, {} imagined frames: {:.1} ticks/s over {} ticks ({} episodes)",
            r.driver.name(), r.horizon, r.ticks_per_sec, r.ticks, r.episodes
        );
        println!(
            "  ms per tick: identify {:.2}, encode {:.2}, act {:.2}, imagine {:.2}, decode {:.2}, env {:.2} (total {:.2})",
            m.identify, m.encode, m.act, m.imagine, m.decode, m.env, m.total()
        );
        let percentages = |names: &[&str], errors: &[f64]| {
            names
                .iter()
                .zip(errors)
                .map(|(n, e)| format!("{n} {:.0}%", 100.0 * e))
                .collect::<Vec<_>>()
                .join(", ")
        };
        use dynadreamer_core::sim::fleet::Theta;
        println!(
            "  |θ̂ − θ*|/θ* over {} episodes that lasted 5 s, first tick -> 5 s:",
            r.episodes_at_5s
        );
        println!(
            "    {}\n    -> {}",
            percentages(&Theta::NAMES, &r.theta_rel_err_start),
            percentages(&Theta::NAMES, &r.theta_rel_err_5s)
        );
        println!(
            "  identifiable combinations:\n    {}\n    -> {}",
            percentages(&Theta::COMBINATION_NAMES, &r.combination_rel_err_start),
            percentages(&Theta::COMBINATION_NAMES, &r.combination_rel_err_5s)
        );
        println!(
            "  kept its lane for 20 s (200 ticks, or arrived sooner) in {} of {} episodes",
            r.lane_kept_20s, r.episodes
        );
    }
    Ok(())
}

fn bench_sim(scenario: Scenario, bev: usize, seconds: f64, json: bool) -> Result<()> {
    let report = world_cmd::bench_sim(scenario.as_str(), bev, seconds)?;
    if json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        println!(
            "{} with {} NPCs, BEV {}: {:.0} env steps/s rendering, {:.0} without (one thread); expert {:.1} µs/step (pure pursuit, which drives the measurement: {:.1})",
            report.scenario, report.npcs, report.bev, report.steps_per_sec_render, report.steps_per_sec_no_render, report.expert_us_per_step, report.pure_pursuit_us_per_step
        );
    }
    Ok(())
}

fn wm(what: WmCommand) -> Result<()> {
    match what {
        WmCommand::TrainOffline {
            data,
            variant,
            preset,
            updates,
            egodyn,
            seed,
            out,
        } => wm_train_offline(
            &data,
            variant,
            preset,
            updates,
            egodyn.as_deref(),
            seed,
            &out,
        ),
        WmCommand::EvalOffline {
            weights,
            sequences,
            png,
            json,
        } => wm_eval_offline(&weights, sequences, png.as_deref(), json),
    }
}

fn wm_train_offline(
    data: &str,
    variant: WmVariant,
    preset: Preset,
    updates: usize,
    egodyn: Option<&str>,
    seed: u64,
    out: &str,
) -> Result<()> {
    let variant = dynadreamer_core::wm::model::WmVariant::from(variant);
    let info = dynadreamer_train::wm_cmd::train_offline(
        Path::new(data),
        variant,
        preset.as_str(),
        updates,
        egodyn.map(Path::new),
        Path::new(out),
        seed,
    )?;
    println!(
        "trained {variant:?} for {} updates in {:.1} s; weights in {out}",
        info.updates, info.seconds
    );
    Ok(())
}

fn wm_eval_offline(weights: &str, sequences: usize, png: Option<&str>, json: bool) -> Result<()> {
    if let Some(path) = png {
        let (w, h, rgb) = dynadreamer_train::wm_cmd::imagination_strip(Path::new(weights), 7)?;
        dynadreamer_train::world_cmd::write_png(path, w, h, &rgb)?;
        eprintln!("wrote {path}");
    }
    let r = dynadreamer_train::wm_cmd::eval_offline(Path::new(weights), sequences)?;
    if json {
        println!("{}", serde_json::to_string_pretty(&r)?);
    } else {
        for (name, m) in [("in-dist", &r.in_dist), ("zero-shot", &r.zero_shot)] {
            println!(
                "{} {name}: KL {:.3} (prior‖post {:.3}), PSNR {:.2} dB, MAE {:.4}, reward MAE {:.3}, imagination PSNR {:?}",
                r.variant, m.kl, m.kl_prior_posterior, m.psnr, m.mae, m.reward_mae, m.imagination_psnr
            );
        }
    }
    Ok(())
}

fn diag(what: DiagCommand) -> Result<()> {
    match what {
        DiagCommand::PerfectModel { preset, sets, out } => {
            diag_perfect_model(preset, &sets, out.as_deref())
        }
        DiagCommand::Probe {
            weights,
            episodes,
            steer_sigma,
            json,
        } => diag_probe(&weights, episodes, steer_sigma, json),
        DiagCommand::Clone {
            steps,
            noise,
            updates,
            batch,
            episodes,
            no_traffic,
        } => diag_clone(steps, noise, updates, batch, episodes, no_traffic),
        DiagCommand::Noise {
            scenario,
            sigma,
            episodes,
            json,
        } => diag_noise(scenario, &sigma, episodes, json),
        DiagCommand::Imagination {
            weights,
            episodes,
            every,
            context,
            horizon,
            seed,
            json,
        } => {
            let r = diag_cmd::imagination_cmd(&weights, episodes, every, context, horizon, seed)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&r)?);
            } else {
                println!(
                    "{} ({}): {} episodes, imagining {} steps from {} real tokens every {} steps",
                    r.weights, r.variant, r.episodes, r.horizon, r.context, r.every
                );
                println!("| real speed | rollouts | ended | by the lane rule | by the head | ended at step | imagined return | real speed at the start (m/s) | read speed, first / last imagined step (m/s) | read speed, mean (m/s) | sampled acc, mean |");
                println!("|---|---|---|---|---|---|---|---|---|---|---|");
                for row in &r.rows {
                    println!(
                        "| {} | {} | {:.2} | {:.2} | {:.2} | {:.1} | {:.2} | {:.1} | {:.1} / {:.1} | {:.1} | {:.2} |",
                        row.speed,
                        row.rollouts,
                        row.ended,
                        row.ended_by_rule,
                        row.ended_by_head,
                        row.ended_at,
                        row.imagined_return,
                        row.start_speed,
                        row.first_speed,
                        row.last_speed,
                        row.imagined_speed,
                        row.imagined_acc
                    );
                }
            }
            Ok(())
        }
    }
}

fn diag_perfect_model(preset: Preset, sets: &[String], out: Option<&Path>) -> Result<()> {
    let r = diag_cmd::perfect_model_cmd(preset.as_str(), sets, out)?;
    let last = &r.evaluations.last().expect("at least one evaluation").2;
    println!(
        "perfect model ({} updates, {:.0} s): greedy actor drove {:.2} of {} episodes (arrival {:.2}, out of lane {:.2}, collision {:.2}), return {:.1}; expert drove {:.2}, return {:.1}",
        r.evaluations.last().map_or(0, |e| e.0),
        r.seconds,
        last.drove,
        last.episodes,
        last.arrival,
        last.out_of_lane,
        last.collision,
        last.mean_return,
        r.expert.drove,
        r.expert.mean_return
    );
    Ok(())
}

fn diag_probe(weights: &Path, episodes: usize, steer_sigma: f64, json: bool) -> Result<()> {
    let r = diag_cmd::probe_cmd(weights, episodes, steer_sigma)?;
    if json {
        println!("{}", serde_json::to_string_pretty(&r)?);
    } else {
        println!(
            "{}: {} training and {} held-out frames of {} episodes",
            r.weights, r.train_frames, r.test_frames, r.episodes
        );
        println!("| inputs | target | probe RMSE | mean's RMSE | λ |");
        println!("|---|---|---|---|---|");
        for row in &r.rows {
            println!(
                "| {} | {} | {:.3} | {:.3} | {} |",
                row.inputs, row.target, row.rmse, row.mean_rmse, row.lambda
            );
        }
    }
    Ok(())
}

fn diag_clone(
    steps: usize,
    noise: f64,
    updates: usize,
    batch: usize,
    episodes: usize,
    no_traffic: bool,
) -> Result<()> {
    let r = diag_cmd::clone_cmd(steps, noise, updates, batch, episodes, !no_traffic)?;
    println!("{}", serde_json::to_string_pretty(&r)?);
    Ok(())
}

fn diag_noise(scenario: Scenario, sigma: &[f64], episodes: usize, json: bool) -> Result<()> {
    let scenario = dynadreamer_core::sim::env::Scenario::from(scenario);
    let rows = diag_cmd::noise_cmd(scenario, sigma, episodes)?;
    if json {
        println!("{}", serde_json::to_string_pretty(&rows)?);
    } else {
        println!(
            "| steer σ | traffic | drove | arrival | out of lane | collision | timeout | length |"
        );
        println!("|---|---|---|---|---|---|---|---|");
        for r in &rows {
            let o = &r.outcomes;
            println!(
                "| {} | {} | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} | {:.0} |",
                r.steer_sigma,
                r.traffic_vehicles,
                o.drove,
                o.arrival,
                o.out_of_lane,
                o.collision,
                o.timeout,
                o.mean_length
            );
        }
    }
    Ok(())
}

fn egodyn(what: EgodynCommand) -> Result<()> {
    match what {
        EgodynCommand::Collect {
            episodes,
            out,
            seed,
            bev,
            agent,
            pool,
            noise,
        } => egodyn_collect(episodes, &out, seed, bev, agent.as_deref(), pool, noise),
        EgodynCommand::Train {
            data,
            variant,
            preset,
            updates,
            seed,
            sets,
            out,
        } => egodyn_train(&data, variant, preset, updates, seed, &sets, &out),
        EgodynCommand::Distil {
            weights,
            data,
            updates,
            sets,
            out,
        } => egodyn_distil(&weights, &data, updates, &sets, &out),
        EgodynCommand::Eval {
            weights,
            data,
            json,
            trace,
            trace_vehicle,
        } => egodyn_eval(&weights, data.as_deref(), json, trace, &trace_vehicle),
    }
}

fn egodyn_collect(
    episodes: usize,
    out: &str,
    seed: u64,
    bev: Option<usize>,
    agent: Option<&str>,
    pool: Pool,
    noise: f64,
) -> Result<()> {
    let report = dynadreamer_train::egodyn_cmd::collect_cmd(
        episodes,
        Path::new(out),
        seed,
        bev,
        agent.map(Path::new),
        pool.as_str(),
        noise,
    )?;
    for (path, episodes, steps) in &report.files {
        println!("{path}: {episodes} episodes, {steps} steps");
    }
    println!("collected in {:.1} s", report.seconds);
    Ok(())
}

fn egodyn_train(
    data: &[String],
    variant: EgodynVariant,
    preset: Preset,
    updates: Option<usize>,
    seed: u64,
    sets: &[String],
    out: &str,
) -> Result<()> {
    let variant = dynadreamer_core::egodyn::Variant::from(variant);
    let data: Vec<PathBuf> = data.iter().map(Into::into).collect();
    let info = dynadreamer_train::egodyn_cmd::train_cmd(
        &data,
        variant,
        preset.as_str(),
        updates,
        seed,
        sets,
        Path::new(out),
    )?;
    println!(
        "trained {} for {} updates in {:.1} s: L_aux {:.4}, L_param {:.4}; weights in {out}",
        info.config.variant.name(),
        info.config.updates,
        info.seconds,
        info.final_aux,
        info.final_param
    );
    Ok(())
}

fn egodyn_distil(
    weights: &str,
    data: &[String],
    updates: usize,
    sets: &[String],
    out: &str,
) -> Result<()> {
    let data: Vec<PathBuf> = data.iter().map(Into::into).collect();
    let info = dynadreamer_train::egodyn_cmd::distil_cmd(
        Path::new(weights),
        &data,
        updates,
        sets,
        Path::new(out),
    )?;
    println!(
        "distilled the imagination encoder for {} updates in {:.1} s; weights in {out}",
        info.config.imagination_updates, info.seconds
    );
    Ok(())
}

fn egodyn_eval(
    weights: &str,
    data: Option<&str>,
    json: bool,
    trace: Option<String>,
    trace_vehicle: &str,
) -> Result<()> {
    use dynadreamer_train::egodyn_cmd;
    let data = data.map(Path::new);
    if let Some(file) = trace {
        let csv = egodyn_cmd::trace_csv(Path::new(weights), data, trace_vehicle)?;
        std::fs::write(&file, csv)?;
        eprintln!("θ̂ trace of {trace_vehicle} written to {file}");
    }
    let report = egodyn_cmd::eval_cmd(Path::new(weights), data)?;
    if json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{}", egodyn_cmd::format_eval(&report));
    }
    Ok(())
}
