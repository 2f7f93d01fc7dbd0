//! `dynadreamer`: collect, train, evaluate, benchmark and export (subcommands grow per issue).

use anyhow::{bail, Result};
use clap::{Parser, Subcommand};
use dynadreamer_train::diag_cmd;
use dynadreamer_train::fleet_cmd::{self, VehicleSource};
use dynadreamer_train::world_cmd;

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
        /// steady-circle | step-steer | sine-sweep | brake | accel
        #[arg(long)]
        maneuver: String,
        /// Test speed in m/s (initial speed for brake, target speed for accel).
        #[arg(long)]
        speed: Option<f64>,
        #[arg(long)]
        json: bool,
    },
    /// Run episodes with the expert or random actions and print outcome rates.
    Rollout {
        #[arg(long, default_value = "urban")]
        scenario: String,
        /// A fleet vehicle name, train-pool, scaled-pool or zero-shot.
        #[arg(long, default_value = "train-pool")]
        vehicle: String,
        #[arg(long, default_value = "expert")]
        policy: String,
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
        /// paper | cpu | smoke (the base before --config and --set)
        #[arg(long, default_value = "cpu")]
        preset: String,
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
        /// Comma-separated: S1 (training pool), S2 (Fusorosa), S3 (Microlino).
        #[arg(long, default_value = "S1,S2,S3")]
        conditions: String,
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
        /// urban | highway
        #[arg(long)]
        scenario: String,
        #[arg(long)]
        png: String,
    },
}

#[derive(Subcommand)]
enum DiagCommand {
    /// The unchanged actor-critic update trained on rollouts of the simulator itself, on
    /// privileged low-dimensional state: can it learn to drive with a perfect model?
    PerfectModel {
        /// paper | cpu | smoke
        #[arg(long, default_value = "cpu")]
        preset: String,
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
        /// urban | highway
        #[arg(long, default_value = "urban")]
        scenario: String,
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
        /// The training file's vehicles: `train-pool` (the paper's 17 randomised variants) or
        /// `scaled-pool` (half the draws also scaled geometrically, x0.6-1.15: a wider
        /// chassis pool). The evaluation files always hold the training pool and the zero-shot pair.
        #[arg(long, default_value = "train-pool")]
        pool: String,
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
        /// full | no-ode | single-step
        #[arg(long, default_value = "full")]
        variant: String,
        /// paper | cpu | smoke
        #[arg(long, default_value = "cpu")]
        preset: String,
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
        /// dynadreamer | storm | no-modulation | vd-storm
        #[arg(long, default_value = "dynadreamer")]
        variant: String,
        /// paper | cpu | smoke
        #[arg(long, default_value = "cpu")]
        preset: String,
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
        /// paper | cpu | smoke
        #[arg(long, default_value = "cpu")]
        preset: String,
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
        scenario: String,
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
        Command::Fleet { json } => {
            if json {
                println!(
                    "{}",
                    serde_json::to_string_pretty(&fleet_cmd::fleet_json())?
                );
            } else {
                print!("{}", fleet_cmd::fleet_table());
            }
        }
        Command::Chassis {
            vehicle,
            spec,
            maneuver,
            speed,
            json,
        } => {
            let source = match (&vehicle, &spec) {
                (Some(name), None) => VehicleSource::Name(name),
                (None, Some(path)) => VehicleSource::SpecFile(path),
                _ => bail!("give exactly one of --vehicle NAME or --spec FILE"),
            };
            let spec = fleet_cmd::load_vehicle(source)?;
            let report = fleet_cmd::chassis_report(&spec, &maneuver, speed)?;
            if json {
                let mut value = serde_json::to_value(&report)?;
                value["vehicle"] = serde_json::Value::String(spec.name.clone());
                println!("{}", serde_json::to_string_pretty(&value)?);
            } else {
                println!("{}", fleet_cmd::format_report(&spec.name, &report));
            }
        }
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
        } => {
            if let Some(dir) = &png_dir {
                std::fs::create_dir_all(dir)?;
            }
            let mut write_error = None;
            let mut strip_frames: Vec<Vec<u8>> = Vec::new();
            let report = world_cmd::rollout(
                &scenario,
                &vehicle,
                world_cmd::Policy::parse(&policy)?,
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
        }
        Command::Bench {
            what:
                BenchCommand::Wm {
                    preset,
                    updates,
                    baseline,
                    json,
                },
        } => {
            let r = dynadreamer_train::wm_cmd::bench_wm(&preset, updates, baseline)?;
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
        }
        Command::Train {
            preset,
            config,
            sets,
            out,
            resume,
        } => {
            use dynadreamer_train::config::TrainConfig;
            use dynadreamer_train::train_cmd::train;
            let saved = out.join("config.toml");
            let base = match config {
                Some(path) => TrainConfig::from_toml(&std::fs::read_to_string(&path)?)?,
                None if resume && saved.exists() => {
                    TrainConfig::from_toml(&std::fs::read_to_string(&saved)?)?
                }
                None => TrainConfig::preset(&preset)?,
            };
            let config = base.with_overrides(&sets)?;
            let started = std::time::Instant::now();
            let mut first = None;
            let summary = train(&config, &out, resume, |done, total| {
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
        }
        Command::Eval {
            run,
            episodes,
            conditions,
            seed,
            json,
        } => {
            let conditions: Vec<String> = conditions
                .split(',')
                .map(|c| c.trim().to_string())
                .collect();
            let r = dynadreamer_train::eval_cmd::eval_run(&run, episodes, &conditions, seed)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&r)?);
            } else {
                println!(
                    "{} on {} after {} env steps, {episodes} episodes per condition",
                    r.variant, r.scenario, r.env_steps
                );
                println!("| cond. | succ. | coll. | OOL | T.O. | reward | PSNR | KL | H5 MAE | θ̂ rel. err |");
                println!("|---|---|---|---|---|---|---|---|---|---|");
                for (name, m) in &r.conditions {
                    println!(
                        "| {name} | {:.2} | {:.2} | {:.2} | {:.2} | {:.1} | {:.2} | {:.2} | {:.3} | {:.3} |",
                        m.success, m.collision, m.out_of_lane, m.timeout, m.reward, m.psnr, m.kl, m.state_mae.h5, m.param_rel_err
                    );
                }
            }
        }
        Command::Report { run } => {
            for path in dynadreamer_train::report_cmd::report(&run)? {
                println!("{path}");
            }
        }
        Command::Tables { runs, out } => {
            let runs = dynadreamer_train::tables::load(&runs)?;
            let text = dynadreamer_train::tables::tables(&runs);
            match out {
                Some(path) => std::fs::write(&path, text)?,
                None => print!("{text}"),
            }
        }
        Command::Export { run, out, half, q8 } => {
            let precision = dynadreamer_train::export_cmd::Precision {
                half,
                q8_min_entries: q8.then_some(dynadreamer_train::export_cmd::Q8_MIN_ENTRIES),
            };
            let r = dynadreamer_train::export_cmd::export(&run, &out, precision)?;
            println!("{}", serde_json::to_string_pretty(&r)?);
        }
        Command::Bench {
            what: BenchCommand::Demo { weights, run, json },
        } => {
            let r = dynadreamer_train::demo_cmd::bench_demo(&weights, &run)?;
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
        }
        Command::Bench {
            what: BenchCommand::Conv { batch, reps, json },
        } => {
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
        }
        Command::Bench {
            what:
                BenchCommand::Sim {
                    scenario,
                    bev,
                    seconds,
                    json,
                },
        } => {
            let report = world_cmd::bench_sim(&scenario, bev, seconds)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&report)?);
            } else {
                println!(
                    "{} with {} NPCs, BEV {}: {:.0} env steps/s rendering, {:.0} without (one thread); expert {:.1} µs/step (pure pursuit, which drives the measurement: {:.1})",
                    report.scenario, report.npcs, report.bev, report.steps_per_sec_render, report.steps_per_sec_no_render, report.expert_us_per_step, report.pure_pursuit_us_per_step
                );
            }
        }
        Command::Egodyn { what } => egodyn(what)?,
        Command::Diag {
            what: DiagCommand::PerfectModel { preset, sets, out },
        } => {
            let r = diag_cmd::perfect_model_cmd(&preset, &sets, out.as_deref())?;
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
        }
        Command::Diag {
            what:
                DiagCommand::Probe {
                    weights,
                    episodes,
                    steer_sigma,
                    json,
                },
        } => {
            let r = diag_cmd::probe_cmd(&weights, episodes, steer_sigma)?;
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
        }
        Command::Diag {
            what:
                DiagCommand::Clone {
                    steps,
                    noise,
                    updates,
                    batch,
                    episodes,
                    no_traffic,
                },
        } => {
            let r = diag_cmd::clone_cmd(steps, noise, updates, batch, episodes, !no_traffic)?;
            println!("{}", serde_json::to_string_pretty(&r)?);
        }
        Command::Diag {
            what:
                DiagCommand::Noise {
                    scenario,
                    sigma,
                    episodes,
                    json,
                },
        } => {
            let scenario = dynadreamer_core::sim::env::Scenario::parse(&scenario)?;
            let rows = diag_cmd::noise_cmd(scenario, &sigma, episodes)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&rows)?);
            } else {
                println!("| steer σ | traffic | drove | arrival | out of lane | collision | timeout | length |");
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
        }
        Command::Wm {
            what:
                WmCommand::TrainOffline {
                    data,
                    variant,
                    preset,
                    updates,
                    egodyn,
                    seed,
                    out,
                },
        } => {
            let variant = dynadreamer_core::wm::model::WmVariant::parse(&variant)
                .map_err(anyhow::Error::msg)?;
            let info = dynadreamer_train::wm_cmd::train_offline(
                std::path::Path::new(&data),
                variant,
                &preset,
                updates,
                egodyn.as_deref().map(std::path::Path::new),
                std::path::Path::new(&out),
                seed,
            )?;
            println!(
                "trained {variant:?} for {} updates in {:.1} s; weights in {out}",
                info.updates, info.seconds
            );
        }
        Command::Wm {
            what:
                WmCommand::EvalOffline {
                    weights,
                    sequences,
                    png,
                    json,
                },
        } => {
            if let Some(path) = &png {
                let (w, h, rgb) = dynadreamer_train::wm_cmd::imagination_strip(
                    std::path::Path::new(&weights),
                    7,
                )?;
                dynadreamer_train::world_cmd::write_png(path, w, h, &rgb)?;
                eprintln!("wrote {path}");
            }
            let r =
                dynadreamer_train::wm_cmd::eval_offline(std::path::Path::new(&weights), sequences)?;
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
        }
        Command::Map { scenario, png } => {
            let (w, h, rgb) = world_cmd::draw_map(&scenario)?;
            world_cmd::write_png(&png, w, h, &rgb)?;
            println!(
                "{scenario}: {w} × {h} px at {} m/px written to {png}",
                world_cmd::MAP_RESOLUTION
            );
        }
    }
    Ok(())
}

fn egodyn(what: EgodynCommand) -> Result<()> {
    use dynadreamer_core::egodyn::Variant;
    use dynadreamer_train::egodyn_cmd;
    use std::path::Path;
    match what {
        EgodynCommand::Collect {
            episodes,
            out,
            seed,
            bev,
            agent,
            pool,
            noise,
        } => {
            let report = egodyn_cmd::collect_cmd(
                episodes,
                Path::new(&out),
                seed,
                bev,
                agent.as_deref().map(Path::new),
                &pool,
                noise,
            )?;
            for (path, episodes, steps) in &report.files {
                println!("{path}: {episodes} episodes, {steps} steps");
            }
            println!("collected in {:.1} s", report.seconds);
        }
        EgodynCommand::Train {
            data,
            variant,
            preset,
            updates,
            seed,
            sets,
            out,
        } => {
            let variant = Variant::parse(&variant).map_err(anyhow::Error::msg)?;
            let data: Vec<std::path::PathBuf> = data.iter().map(Into::into).collect();
            let info = egodyn_cmd::train_cmd(
                &data,
                variant,
                &preset,
                updates,
                seed,
                &sets,
                Path::new(&out),
            )?;
            println!(
                "trained {} for {} updates in {:.1} s: L_aux {:.4}, L_param {:.4}; weights in {out}",
                info.config.variant.name(),
                info.config.updates,
                info.seconds,
                info.final_aux,
                info.final_param
            );
        }
        EgodynCommand::Distil {
            weights,
            data,
            updates,
            sets,
            out,
        } => {
            let data: Vec<std::path::PathBuf> = data.iter().map(Into::into).collect();
            let info = egodyn_cmd::distil_cmd(
                Path::new(&weights),
                &data,
                updates,
                &sets,
                Path::new(&out),
            )?;
            println!(
                "distilled the imagination encoder for {} updates in {:.1} s; weights in {out}",
                info.config.imagination_updates, info.seconds
            );
        }
        EgodynCommand::Eval {
            weights,
            data,
            json,
            trace,
            trace_vehicle,
        } => {
            let data = data.as_deref().map(Path::new);
            if let Some(file) = trace {
                let csv = egodyn_cmd::trace_csv(Path::new(&weights), data, &trace_vehicle)?;
                std::fs::write(&file, csv)?;
                eprintln!("θ̂ trace of {trace_vehicle} written to {file}");
            }
            let report = egodyn_cmd::eval_cmd(Path::new(&weights), data)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&report)?);
            } else {
                print!("{}", egodyn_cmd::format_eval(&report));
            }
        }
    }
    Ok(())
}
