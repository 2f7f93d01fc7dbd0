//! `dynadreamer bench demo --weights DIR`: the browser demo's session (`core::demo`) driven
//! natively on one thread, with the milliseconds of each tick's phases. The same code runs in
//! the page's worker, so this says where a tick's time goes before a browser is opened.

use crate::cli_choices::{Driver, Scenario};
use crate::run_dir::load_export;
use crate::spec_file::read_spec;
use std::path::Path;
use std::time::Instant;

use anyhow::Result;
use clap::builder::{EnumValueParser, TypedValueParser};
use dynadreamer_core::demo::{DriverChoice, EpisodeStart, Session, TickTiming};
use dynadreamer_core::metrics::relative_errors;
use dynadreamer_core::sim::fleet::Theta;
use serde::Serialize;

#[derive(Debug, Serialize)]
pub struct DemoBench {
    pub driver: DriverChoice,
    pub ticks: usize,
    pub horizon: usize,
    pub ticks_per_sec: f64,
    /// Mean milliseconds per tick by phase.
    pub mean: TickTiming,
    pub episodes: usize,
    /// |θ̂ − θ*| / θ* per parameter 5 s (50 steps) into an episode, averaged over the episodes
    /// that lasted that long (how many: `episodes_at_5s`).
    pub theta_rel_err_5s: [f64; 7],
    /// The same for the combinations the ODE identifies (`Theta::COMBINATION_NAMES`: Cf/m,
    /// Cr/m, lf·Cf/Iz, lr·Cr/Iz), which the motion pins where m, Iz, Cf and Cr alone are not.
    pub combination_rel_err_5s: [f64; 4],
    /// θ̂ and θ* themselves at 5 s, averaged over the same episodes ([m, Iz, lf, lr, Cf, Cr,
    /// δmax], SI units): what a chassis edit moves.
    pub theta_hat_5s: [f64; 7],
    pub theta_true_5s: [f64; 7],
    /// The same errors at the episode's first tick (θ̂ from a window of one state, repeated),
    /// over the same episodes: the starting point that θ̂ at 5 s converges from.
    pub theta_rel_err_start: [f64; 7],
    pub combination_rel_err_start: [f64; 4],
    pub episodes_at_5s: usize,
    /// Each episode's ticks and how it ended (`running` where the tick budget or
    /// `episode_ticks` cut it).
    pub episode_ticks: Vec<usize>,
    pub episode_ends: Vec<String>,
    /// Episodes that kept their lane for 20 s: 200 ticks without an out-of-lane or collision
    /// end, or an arrival sooner.
    pub lane_kept_20s: usize,
}

/// Ticks in 20 s at the simulator's 10 Hz.
const TICKS_20S: usize = 200;

/// |θ̂ − θ*| / θ* per parameter and per identifiable combination (or sums of them).
#[derive(Clone, Copy, Debug, Default)]
struct ThetaErrors {
    theta: [f64; 7],
    combination: [f64; 4],
}

impl ThetaErrors {
    fn of(hat: &[f32; 7], truth: &[f32; 7]) -> Self {
        Self {
            theta: relative_errors(hat, truth),
            combination: relative_errors(&Theta::combinations(hat), &Theta::combinations(truth)),
        }
    }

    fn add(&mut self, other: &Self) {
        for (s, e) in self.theta.iter_mut().zip(other.theta) {
            *s += e;
        }
        for (s, e) in self.combination.iter_mut().zip(other.combination) {
            *s += e;
        }
    }
}

/// What `bench demo` runs.
#[derive(clap::Args, Clone, Debug)]
pub struct DemoRun {
    #[arg(long, default_value = "urban",
          value_parser = EnumValueParser::<Scenario>::new().map(|s| s.as_str().to_owned()))]
    pub scenario: String,
    #[arg(long, default_value = "Microlino")]
    pub vehicle: String,
    /// A custom ground-truth chassis instead (a vehicle spec file, see `spec_file`), driven
    /// without randomisation.
    #[arg(long)]
    pub spec: Option<std::path::PathBuf>,
    /// Imagined frames per tick.
    #[arg(long, default_value_t = 16)]
    pub horizon: usize,
    #[arg(long, default_value_t = 100)]
    pub ticks: usize,
    /// The first episode's seed; each further episode takes the next.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Who drives (default: the agent with actor weights, the expert without).
    #[arg(long, value_parser = EnumValueParser::<Driver>::new().map(DriverChoice::from))]
    pub driver: Option<DriverChoice>,
    /// Start a new episode (next seed) after this many ticks of one, e.g. 50 to read θ̂ at
    /// 5 s over many episodes (default: each runs to its end).
    #[arg(long)]
    pub episode_ticks: Option<usize>,
    /// Run this many episodes, each to its end (or `episode_ticks`), instead of `ticks`
    /// ticks: the lane-keeping count then covers whole episodes.
    #[arg(long)]
    pub episodes: Option<usize>,
}

/// `ticks` ticks of `vehicle` on `scenario` (a new episode whenever one ends or reaches
/// `episode_ticks`).
pub fn bench_demo(weights: &Path, run: &DemoRun) -> Result<DemoBench> {
    let DemoRun {
        ref scenario,
        ref vehicle,
        ref spec,
        horizon,
        ticks,
        seed,
        driver,
        episode_ticks,
        episodes: episode_count,
    } = *run;
    let start = Instant::now();
    let clock = move || start.elapsed().as_secs_f64() * 1e3;
    let mut models = Some(load_export(weights)?);
    let has_actor = models.as_ref().is_some_and(|m| m.actor.is_some());
    let chosen = driver.unwrap_or(DriverChoice::default_for(has_actor));
    chosen.check(has_actor)?;
    let mut sum = TickTiming::default();
    let mut episodes = 0;
    let mut done = 0;
    // Summed over the episodes that reach 5 s: errors at 5 s and at their first tick.
    let (mut at_5s_sum, mut start_sum, mut at_5s) =
        (ThetaErrors::default(), ThetaErrors::default(), 0usize);
    let (mut hat_5s, mut true_5s) = ([0.0f64; 7], [0.0f64; 7]);
    let (mut episode_lengths, mut episode_ends) = (Vec::new(), Vec::new());
    let t0 = clock();
    let more = |done: usize, episodes: usize| match episode_count {
        Some(n) => episodes < n,
        None => done < ticks,
    };
    let spec = spec.as_deref().map(read_spec).transpose()?;
    while more(done, episodes) {
        let start = EpisodeStart {
            spec: spec.clone(),
            ..EpisodeStart::new(scenario, vehicle, seed + episodes as u64, horizon)
        };
        let mut session = Session::start(
            models.take().expect("models return after each episode"),
            start,
        )?;
        session.set_clock(clock);
        session.set_driver(chosen)?;
        episodes += 1;
        let mut this_episode = 0;
        let mut first = None;
        let mut end = None;
        while (episode_count.is_some() || done < ticks)
            && episode_ticks.is_none_or(|cut| this_episode < cut)
        {
            let t = session.tick()?;
            done += 1;
            this_episode += 1;
            sum.accumulate(t.timing);
            if let Some(hat) = t.theta_hat {
                let first = first.get_or_insert_with(|| ThetaErrors::of(&hat, &t.theta_true));
                if t.step == 50 {
                    at_5s_sum.add(&ThetaErrors::of(&hat, &t.theta_true));
                    for i in 0..7 {
                        hat_5s[i] += f64::from(hat[i]);
                        true_5s[i] += f64::from(t.theta_true[i]);
                    }
                    start_sum.add(first);
                    at_5s += 1;
                }
            }
            if t.end.is_some() {
                end = t.end;
                break;
            }
        }
        episode_lengths.push(this_episode);
        episode_ends.push(end.map_or("running".to_string(), |e| format!("{e:?}").to_lowercase()));
        models = Some(session.into_models());
    }
    let lane_kept_20s = episode_lengths
        .iter()
        .zip(&episode_ends)
        .filter(|(&n, end)| n >= TICKS_20S || end.as_str() == "arrival")
        .count();
    let seconds = (clock() - t0) / 1e3;
    let n = done as f64;
    Ok(DemoBench {
        driver: chosen,
        ticks: done,
        horizon,
        ticks_per_sec: n / seconds,
        mean: sum.scaled(1.0 / n),
        episodes,
        theta_rel_err_5s: at_5s_sum.theta.map(|e| e / at_5s as f64),
        combination_rel_err_5s: at_5s_sum.combination.map(|e| e / at_5s as f64),
        theta_hat_5s: hat_5s.map(|v| v / at_5s as f64),
        theta_true_5s: true_5s.map(|v| v / at_5s as f64),
        theta_rel_err_start: start_sum.theta.map(|e| e / at_5s as f64),
        combination_rel_err_start: start_sum.combination.map(|e| e / at_5s as f64),
        episodes_at_5s: at_5s,
        episode_ticks: episode_lengths,
        episode_ends,
        lane_kept_20s,
    })
}
