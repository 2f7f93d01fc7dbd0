//! `dynadreamer`: collect, train, evaluate, benchmark and export (subcommands grow per issue).

use std::path::{Path, PathBuf};

use anyhow::{bail, Result};
use clap::{Parser, Subcommand};
use dynadreamer_train::cli_choices::{
    Condition, EgodynVariant, Maneuver, Pool, Preset, Scenario, Trimmed, WmVariant,
};
use dynadreamer_train::diag_cmd;
use dynadreamer_train::fleet_cmd::{self, VehicleSource};
use dynadreamer_train::world_cmd::{self, Policy};

#[derive(Parser)]
#[command(
    name = "dynadreamer",
    version,
    about = "DynaDreamer: world-model RL for driving across chassis"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Print every fleet vehicle's base spec and ground-truth θ*.
    Fleet {
        /// Print a JSON array instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// Run a standard maneuver on open ground and print the response.
    Chassis {
        /// Fleet vehicle name (see `dynadreamer fleet`).
        #[arg(long, conflicts_with = "spec")]
        vehicle: Option<String>,
        /// TOML vehicle spec file.
        #[arg(long)]
        spec: Option<String>,
        #[arg(long)]
        maneuver: Maneuver,
        /// Test speed in m/s (initial speed for brake, target speed for accel).
        #[arg(long)]
        speed: Option<f64>,
        #[arg(long)]
        json: bool,
    },
    /// Run episodes with the expert or random actions and print outcome rates.
    Rollout {
        #[arg(long, default_value = "urban")]
        scenario: Scenario,
        /// A fleet vehicle name, train-pool, scaled-pool or zero-shot.
        #[arg(long, default_value = "train-pool")]
        vehicle: String,
        #[arg(long, default_value = "expert")]
        policy: Policy,
        #[arg(long, default_value_t = 10)]
        episodes: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long, default_value_t = 64)]
        bev: usize,
        /// Write every BEV frame as PNG into this folder.
        #[arg(long)]
        png_dir: Option<String>,
        /// Write one PNG strip of the first episode's frames, every 10th step, up to 10.
        #[arg(long)]
        strip: Option<String>,
        #[arg(long)]
        json: bool,
    },
    /// Train an agent online (world model, ego-dynamics and actor-critic) into a run folder.
    Train {
        /// The base before --config and --set.
        #[arg(long, default_value = "cpu")]
        preset: Preset,
        /// A TOML config (every key; `config.toml` of a run folder is one).
        #[arg(long)]
        config: Option<std::path::PathBuf>,
        /// Typed overrides, e.g. --set run.env_steps=20000 --set wm.variant=\"storm\".
        #[arg(long = "set")]
        sets: Vec<String>,
        #[arg(long)]
        out: std::path::PathBuf,
        /// Continue the run in --out from its last checkpoint, with its saved config.toml
        /// (plus any --set, e.g. a larger run.env_steps).
        #[arg(long)]
        resume: bool,
    },
    /// Evaluate a trained run with the paper's protocol; writes DIR/eval.json.
    Eval {
        #[arg(long)]
        run: std::path::PathBuf,
        #[arg(long, default_value_t = 100)]
        episodes: usize,
        /// Comma-separated.
        #[arg(long, value_delimiter = ',', value_parser = Trimmed::<Condition>::new(),
              default_value = "S1,S2,S3")]
        conditions: Vec<Condition>,
        /// Seeds seed, seed + 1, … (disjoint from training's small seeds).
        #[arg(long, default_value_t = 1_000_000)]
        seed: u64,
        #[arg(long)]
        json: bool,
    },
    /// Write what the browser demo loads from a trained run (weights, config, eval.json).
    Export {
        #[arg(long)]
        run: std::path::PathBuf,
        #[arg(long)]
        out: std::path::PathBuf,
        /// Store weights as f16.
        #[arg(long)]
        half: bool,
        /// Store the world model's largest matrices (≥ 2^20 entries) as per-row 8-bit.
        #[arg(long)]
        q8: bool,
    },
    /// Draw a run's training curves (and failure modes, after eval) as SVG into DIR/report.
    Report {
        #[arg(long)]
        run: std::path::PathBuf,
    },
    /// Markdown tables shaped like the paper's from evaluated runs' eval.json.
    Tables {
        /// Run folders, each with an eval.json.
        #[arg(long, num_args = 1.., required = true)]
        runs: Vec<std::path::PathBuf>,
        /// Write to this file instead of stdout.
        #[arg(long)]
        out: Option<std::path::PathBuf>,
    },
    /// Benchmarks.
    Bench {
        #[command(subcommand)]
        what: BenchCommand,
    },
    /// The world model.
    Wm {
        #[command(subcommand)]
        what: WmCommand,
    },
    /// Diagnostics that isolate one part of the agent's pipeline.
    Diag {
        #[command(subcommand)]
        what: DiagCommand,
    },
    /// The ego-dynamics encoder-decoder: collect data, train, evaluate.
    Egodyn {
        #[command(subcommand)]
        what: EgodynCommand,
    },
    /// Draw a whole map (lanes, markings, directions, spawn points) as a PNG.
    Map {
        #[arg(long)]
        scenario: Scenario,
        #[arg(long)]
        png: String,
    },
}

#[derive(Subcommand)]
enum DiagCommand {
    /// The unchanged actor-critic update trained on rollouts of the simulator itself, on
    /// privileged low-dimensional state: can it learn to drive with a perfect model?
    PerfectModel {
        /// The base before --set.
        #[arg(long, default_value = "cpu")]
        preset: Preset,
        /// Override a config key, `perfect.starts=512` or `agent.entropy=1e-3` (repeatable).
        #[arg(long = "set")]
        sets: Vec<String>,
        /// Folder for config.json, metrics.jsonl, result.json and the actor-critic's weights.
        #[arg(long)]
        out: Option<std::path::PathBuf>,
    },
    /// Ridge probes from the world model's [z, h] and from z to lateral deviation, heading
    /// error and speed, on held-out episodes driven by the expert through exported networks.
    Probe {
        /// An export folder (`dynadreamer export`), e.g. www/weights.
        #[arg(long)]
        weights: std::path::PathBuf,
        #[arg(long, default_value_t = 40)]
        episodes: usize,
        /// i.i.d. steering noise added to the expert.
        #[arg(long, default_value_t = 0.1)]
        steer_sigma: f64,
        #[arg(long)]
        json: bool,
    },
    /// Behaviour cloning of the expert on privileged features (no world model): does the
    /// recipe's cloning drive when the state is known exactly?
    Clone {
        /// Demonstration env steps (urban, training pool).
        #[arg(long, default_value_t = 10_000)]
        steps: usize,
        /// Largest σ of the demonstrations' Ornstein-Uhlenbeck noise.
        #[arg(long, default_value_t = 0.3)]
        noise: f64,
        #[arg(long, default_value_t = 2_000)]
        updates: usize,
        #[arg(long, default_value_t = 96)]
        batch: usize,
        #[arg(long, default_value_t = 100)]
        episodes: usize,
        /// Without the urban traffic.
        #[arg(long)]
        no_traffic: bool,
    },
    /// The expert with i.i.d. steering noise: its out-of-lane rate per σ.
    Noise {
        #[arg(long, default_value = "urban")]
        scenario: Scenario,
        /// Steering noise standard deviations, comma-separated.
        #[arg(long, value_delimiter = ',', default_value = "0,0.05,0.1,0.3")]
        sigma: Vec<f64>,
        #[arg(long, default_value_t = 100)]
        episodes: usize,
        #[arg(long)]
        json: bool,
    },
}

#[derive(Subcommand)]
enum EgodynCommand {
    /// Log expert driving with exploratory noise: FILE (training pool, both maps) plus
    /// FILE.eval (training pool, other seeds) and FILE.zero-shot (Fusorosa, Microlino).
    Collect {
        #[arg(long, default_value_t = 400)]
        episodes: usize,
        #[arg(long)]
        out: String,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Also record the BEV at this size (64 or 128), for the world model.
        #[arg(long)]
        bev: Option<usize>,
        /// Drive with the trained agent of this run folder (`train --out`), its actions sampled
        /// as in training, instead of the expert with exploratory noise.
        #[arg(long)]
        agent: Option<String>,
        /// The training file's vehicles. The evaluation files always hold the training pool and
        /// the zero-shot pair.
        #[arg(long, default_value = "train-pool")]
        pool: Pool,
        /// The expert's exploration noise × this factor, in every file (0: the expert alone, as
        /// the demo's Driver picker drives).
        #[arg(long, default_value_t = 1.0)]
        noise: f64,
    },
    /// Train the module; writes weights.safetensors, metrics.jsonl and run.json into DIR.
    Train {
        /// Logged driving (`egodyn collect`); repeat it to train on several files.
        #[arg(long, required = true)]
        data: Vec<String>,
        #[arg(long, default_value = "full")]
        variant: EgodynVariant,
        /// The base before --updates and --set.
        #[arg(long, default_value = "cpu")]
        preset: Preset,
        /// Override the preset's number of updates.
        #[arg(long)]
        updates: Option<usize>,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Typed overrides of the preset, e.g. --set alpha_param=0.5 --set action_history=0.
        #[arg(long = "set")]
        sets: Vec<String>,
        #[arg(long)]
        out: String,
    },
    /// Give a trained module an imagination encoder: a copy of its identifier trained alone on
    /// the refreshed rollout's L_aux, plus L_cons if the module's alpha_consistency (or
    /// --set alpha_consistency=…) is above 0, to read imagined windows (identifier and
    /// predictor unchanged); writes weights.safetensors, metrics.jsonl and run.json into DIR.
    Distil {
        /// The trained module's folder (`egodyn train --out`).
        #[arg(long)]
        weights: String,
        /// Logged driving; repeat for several files (default: the files the module trained on).
        #[arg(long)]
        data: Vec<String>,
        #[arg(long, default_value_t = 1000)]
        updates: usize,
        /// Training settings only, e.g. --set imagination_learning_rate=1e-3 --set alpha_consistency=0.
        #[arg(long = "set")]
        sets: Vec<String>,
        #[arg(long)]
        out: String,
    },
    /// Identification and prediction metrics on the held-out and zero-shot files.
    Eval {
        #[arg(long)]
        weights: String,
        /// The training file the evaluation files sit next to (default: the run's).
        #[arg(long)]
        data: Option<String>,
        #[arg(long)]
        json: bool,
        /// Write θ̂ over one zero-shot episode as CSV.
        #[arg(long)]
        trace: Option<String>,
        /// Vehicle of the trace episode.
        #[arg(long, default_value = "Microlino")]
        trace_vehicle: String,
    },
}

#[derive(Subcommand)]
enum WmCommand {
    /// Train on logged episodes with BEV frames (`egodyn collect --bev 64`).
    TrainOffline {
        #[arg(long)]
        data: String,
        #[arg(long, default_value = "dynadreamer")]
        variant: WmVariant,
        #[arg(long, default_value = "cpu")]
        preset: Preset,
        #[arg(long, default_value_t = 1000)]
        updates: usize,
        /// A trained ego-dynamics run (frozen) that supplies ψ.
        #[arg(long)]
        egodyn: Option<String>,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long)]
        out: String,
    },
    /// KL, reconstruction PSNR/MAE, reward error and open-loop imagination PSNR on the held-out
    /// training-pool and zero-shot files next to the run's data.
    EvalOffline {
        #[arg(long)]
        weights: String,
        /// Sequences (8 context + 16 imagined steps) per evaluation file.
        #[arg(long, default_value_t = 64)]
        sequences: usize,
        /// Also write a PNG strip of one zero-shot sequence: true | model | error.
        #[arg(long)]
        png: Option<String>,
        #[arg(long)]
        json: bool,
    },
}

#[derive(Subcommand)]
enum BenchCommand {
    /// Milliseconds per world-model update and imagination batch, parameters, GFLOP/s.
    Wm {
        #[arg(long, default_value = "cpu")]
        preset: Preset,
        #[arg(long, default_value_t = 3)]
        updates: usize,
        /// Also time candle's built-in kernels on the same model and batch.
        #[arg(long)]
        baseline: bool,
        #[arg(long)]
        json: bool,
    },
    /// The tokenizer's conv encoder and decoder training steps: candle's kernels and gemm.
    Conv {
        #[arg(long, default_value_t = 16)]
        batch: usize,
        #[arg(long, default_value_t = 5)]
        reps: usize,
        #[arg(long)]
        json: bool,
    },
    /// The browser demo's session natively: ticks per second and milliseconds by phase.
    Demo {
        /// An export folder (`dynadreamer export`), e.g. www/weights.
        #[arg(long, default_value = "www/weights")]
        weights: std::path::PathBuf,
        #[command(flatten)]
        run: dynadreamer_train::demo_cmd::DemoRun,
        #[arg(long)]
        json: bool,
    },
    /// Env steps per second on one thread, with and without BEV rendering.
    Sim {
        #[arg(long, default_value = "urban")]
        scenario: Scenario,
        #[arg(long, default_value_t = 128)]
        bev: usize,
        #[arg(long, default_value_t = 10.0)]
        seconds: f64,
        #[arg(long)]
        json: bool,
    },
}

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

#[cfg(test)]
mod tests {
    use super::*;
    use clap::{CommandFactory, ValueEnum};
    use dynadreamer_core::demo::DriverChoice;

    fn parse(line: &str) -> Command {
        match Cli::try_parse_from(line.split_whitespace()) {
            Ok(cli) => cli.command,
            Err(e) => panic!("`{line}`: {e}"),
        }
    }

    fn rejection(line: &str) -> String {
        let e = Cli::try_parse_from(line.split_whitespace())
            .err()
            .unwrap_or_else(|| panic!("`{line}` parsed"));
        assert_eq!(e.kind(), clap::error::ErrorKind::InvalidValue, "{e}");
        e.to_string()
    }

    #[test]
    fn the_command_line_is_consistent() {
        Cli::command().debug_assert();
    }

    #[test]
    fn defaults_are_the_old_strings() {
        let Command::Rollout {
            scenario,
            vehicle,
            policy,
            ..
        } = parse("dynadreamer rollout")
        else {
            unreachable!()
        };
        assert_eq!(
            (scenario, vehicle.as_str(), policy),
            (Scenario::Urban, "train-pool", Policy::Expert)
        );
        let Command::Train { preset, .. } = parse("dynadreamer train --out o") else {
            unreachable!()
        };
        assert_eq!(preset, Preset::Cpu);
        let Command::Eval { conditions, .. } = parse("dynadreamer eval --run r") else {
            unreachable!()
        };
        assert_eq!(conditions, [Condition::S1, Condition::S2, Condition::S3]);
        let Command::Egodyn {
            what: EgodynCommand::Collect { pool, .. },
        } = parse("dynadreamer egodyn collect --out f")
        else {
            unreachable!()
        };
        assert_eq!(pool, Pool::TrainPool);
        let Command::Egodyn {
            what: EgodynCommand::Train {
                variant, preset, ..
            },
        } = parse("dynadreamer egodyn train --data d --out o")
        else {
            unreachable!()
        };
        assert_eq!((variant, preset), (EgodynVariant::Full, Preset::Cpu));
        let Command::Wm {
            what: WmCommand::TrainOffline {
                variant, preset, ..
            },
        } = parse("dynadreamer wm train-offline --data d --out o")
        else {
            unreachable!()
        };
        assert_eq!((variant, preset), (WmVariant::Dynadreamer, Preset::Cpu));
        let Command::Diag {
            what: DiagCommand::Noise { scenario, .. },
        } = parse("dynadreamer diag noise")
        else {
            unreachable!()
        };
        assert_eq!(scenario, Scenario::Urban);
        let Command::Bench {
            what: BenchCommand::Demo { run, .. },
        } = parse("dynadreamer bench demo")
        else {
            unreachable!()
        };
        assert_eq!((run.scenario.as_str(), run.driver), ("urban", None));
    }

    #[test]
    fn the_old_spellings_parse() {
        let Command::Chassis { maneuver, .. } =
            parse("dynadreamer chassis --vehicle Microlino --maneuver steady-circle")
        else {
            unreachable!()
        };
        assert_eq!(maneuver, Maneuver::SteadyCircle);
        let Command::Rollout {
            scenario, policy, ..
        } = parse("dynadreamer rollout --scenario highway --policy random")
        else {
            unreachable!()
        };
        assert_eq!((scenario, policy), (Scenario::Highway, Policy::Random));
        let Command::Eval { conditions, .. } = parse("dynadreamer eval --run r --conditions S3,S1")
        else {
            unreachable!()
        };
        assert_eq!(conditions, [Condition::S3, Condition::S1]);
        // The hand-written split trimmed each name.
        let Ok(Cli {
            command: Command::Eval { conditions, .. },
        }) = Cli::try_parse_from([
            "dynadreamer",
            "eval",
            "--run",
            "r",
            "--conditions",
            "S2, S3",
        ])
        else {
            unreachable!()
        };
        assert_eq!(conditions, [Condition::S2, Condition::S3]);
        let Command::Egodyn {
            what: EgodynCommand::Collect { pool, .. },
        } = parse("dynadreamer egodyn collect --out f --pool scaled-pool")
        else {
            unreachable!()
        };
        assert_eq!(pool, Pool::ScaledPool);
        let Command::Egodyn {
            what: EgodynCommand::Train {
                variant, preset, ..
            },
        } = parse("dynadreamer egodyn train --data d --out o --variant single-step --preset smoke")
        else {
            unreachable!()
        };
        assert_eq!(
            (variant, preset),
            (EgodynVariant::SingleStep, Preset::Smoke)
        );
        let Command::Wm {
            what: WmCommand::TrainOffline { variant, .. },
        } = parse("dynadreamer wm train-offline --data d --out o --variant vd-storm")
        else {
            unreachable!()
        };
        assert_eq!(variant, WmVariant::VdStorm);
        let Command::Bench {
            what: BenchCommand::Demo { run, .. },
        } = parse("dynadreamer bench demo --scenario highway --driver expert")
        else {
            unreachable!()
        };
        assert_eq!(
            (run.scenario.as_str(), run.driver),
            ("highway", Some(DriverChoice::Expert))
        );
        let Command::Map { scenario, .. } = parse("dynadreamer map --scenario highway --png p")
        else {
            unreachable!()
        };
        assert_eq!(scenario, Scenario::Highway);
    }

    #[test]
    fn clap_rejects_other_values_with_the_list() {
        assert!(rejection("dynadreamer rollout --scenario mars").contains("urban, highway"));
        assert!(rejection("dynadreamer rollout --policy lazy").contains("expert, random"));
        assert!(rejection("dynadreamer train --out o --preset big").contains("paper, cpu, smoke"));
        assert!(rejection("dynadreamer eval --run r --conditions S1,S4").contains("S1, S2, S3"));
        assert!(rejection("dynadreamer eval --run r --conditions s1").contains("S1, S2, S3"));
        assert!(
            rejection("dynadreamer egodyn collect --out f --pool zero-shot")
                .contains("train-pool, scaled-pool")
        );
        assert!(rejection("dynadreamer bench demo --driver human").contains("agent, expert"));
        assert!(rejection("dynadreamer bench demo --scenario mars").contains("urban, highway"));
        assert!(
            rejection("dynadreamer chassis --vehicle V --maneuver drift")
                .contains("steady-circle, step-steer, sine-sweep, brake, accel")
        );
    }

    #[test]
    fn every_value_is_one_the_commands_accept() {
        for p in Preset::value_variants() {
            let name = p.as_str();
            dynadreamer_train::config::TrainConfig::preset(name).unwrap();
            dynadreamer_train::config::preset(name).unwrap();
            diag_cmd::PerfectRunConfig::preset(name).unwrap();
            dynadreamer_core::egodyn::EgoDynConfig::preset(name).unwrap();
        }
        for p in Policy::value_variants() {
            let name = p.to_possible_value().unwrap().get_name().to_string();
            assert_eq!(Policy::parse(&name).unwrap(), *p);
        }
    }
}
