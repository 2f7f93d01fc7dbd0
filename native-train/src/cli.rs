//! The clap definitions of the `dynadreamer` command line: [`Cli`], its subcommands and their
//! arguments, whose doc comments are the `--help` text. The binary's `main` hands each parsed
//! subcommand to the function that runs it; the tests here check what lines parse to.

use clap::{Parser, Subcommand};

use crate::cli_choices::{
    Condition, EgodynVariant, Maneuver, Pool, Preset, Scenario, Trimmed, WmVariant,
};
use crate::world_cmd::Policy;

#[derive(Parser)]
#[command(
    name = "dynadreamer",
    version,
    about = "DynaDreamer: world-model RL for driving across chassis"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand)]
pub enum Command {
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
        /// A vehicle spec file: TOML, or JSON ending in `.json` (one `fleet --json` entry).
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
pub enum DiagCommand {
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
    /// The training's imagination on the states the exported agent drives into: how often the
    /// imagined lane rule or the continuation head ends a rollout, by the real speed it started at
    Imagination {
        /// An export folder (`dynadreamer export`) with an actor, e.g. www/weights.
        #[arg(long)]
        weights: std::path::PathBuf,
        #[arg(long, default_value_t = 20)]
        episodes: usize,
        /// Imagine from every this many steps of each episode.
        #[arg(long, default_value_t = 5)]
        every: usize,
        /// Real tokens each imagination starts from (the `cpu` preset's run.imagination_context).
        #[arg(long, default_value_t = 8)]
        context: usize,
        #[arg(long, default_value_t = 16)]
        horizon: usize,
        #[arg(long, default_value_t = 1_000_000)]
        seed: u64,
        #[arg(long)]
        json: bool,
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
pub enum EgodynCommand {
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
pub enum WmCommand {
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
pub enum BenchCommand {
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
        run: crate::demo_cmd::DemoRun,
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::diag_cmd;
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
            crate::config::TrainConfig::preset(name).unwrap();
            crate::config::preset(name).unwrap();
            diag_cmd::PerfectRunConfig::preset(name).unwrap();
            dynadreamer_core::egodyn::EgoDynConfig::preset(name).unwrap();
        }
        for p in Policy::value_variants() {
            let name = p.to_possible_value().unwrap().get_name().to_string();
            assert_eq!(Policy::parse(&name).unwrap(), *p);
        }
    }
}
