//! The driving side of the paper's evaluation protocol (Section VI-B), for any driver: the
//! three test conditions (S1 the 17-variant training pool, S2 the Fusorosa, S3 the Microlino,
//! every episode randomised) and [`DrivingTally`], which turns a condition's driven steps into
//! the success, collision, out-of-lane and timeout rates, the mean cumulative reward, and the
//! per-step means of |heading error| (rad), |lateral deviation| (m), jerk (m/s³) and speed
//! (m/s). `dynadreamer eval` and the Python baselines both count through it, so their
//! `eval.json` rows are comparable figure for figure.

use std::fmt;

use crate::sim::clearance::{env_collision_side, CollisionSide};
use crate::sim::env::{DrivingEnv, ResetOptions, Step, VehicleChoice};
use crate::sim::task::EndEvent;

use super::mean;
use super::report::ConditionMetrics;

/// One of the protocol's test conditions.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Condition {
    S1,
    S2,
    S3,
}

impl Condition {
    pub const ALL: [Condition; 3] = [Condition::S1, Condition::S2, Condition::S3];

    /// `S1`, `S2` or `S3`.
    pub fn parse(name: &str) -> Result<Self, String> {
        Self::ALL
            .into_iter()
            .find(|c| c.name() == name)
            .ok_or_else(|| format!("unknown condition `{name}`; choose S1, S2 or S3"))
    }

    pub fn name(self) -> &'static str {
        match self {
            Condition::S1 => "S1",
            Condition::S2 => "S2",
            Condition::S3 => "S3",
        }
    }

    /// The episodes' vehicles, randomised by the nine-factor chassis randomisation.
    pub fn reset_options(self) -> ResetOptions {
        let vehicle = match self {
            Condition::S1 => VehicleChoice::TrainPool,
            Condition::S2 => VehicleChoice::Named("Fusorosa".into()),
            Condition::S3 => VehicleChoice::Named("Microlino".into()),
        };
        ResetOptions {
            vehicle,
            randomise: true,
        }
    }
}

/// How one episode ended.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EpisodeEnd {
    pub event: EndEvent,
    /// Where the other vehicle was, for a collision.
    pub side: Option<CollisionSide>,
    /// The ego's speed at the end (m/s).
    pub speed: f64,
    /// The episode's cumulative reward.
    pub reward: f64,
}

impl fmt::Display for EpisodeEnd {
    /// `collision front at 10.4 m/s (212.3 reward)`.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let event = format!("{:?}", self.event).to_lowercase();
        let side = self
            .side
            .map(|side| format!(" {side:?}").to_lowercase())
            .unwrap_or_default();
        write!(
            f,
            "{event}{side} at {:.1} m/s ({:.1} reward)",
            self.speed, self.reward
        )
    }
}

/// Counts a condition's episodes step by step. Each ended episode adds 1/`episodes` to its end's
/// rate, so the rates are shares of the planned episode count.
#[derive(Clone, Debug)]
pub struct DrivingTally {
    metrics: ConditionMetrics,
    heading: Vec<f64>,
    lateral: Vec<f64>,
    jerk: Vec<f64>,
    speed: Vec<f64>,
    collision_speeds: Vec<f64>,
    episode_reward: f64,
    ended: usize,
}

impl DrivingTally {
    pub fn new(episodes: usize) -> Self {
        Self {
            metrics: ConditionMetrics::unmeasured(episodes),
            heading: Vec::new(),
            lateral: Vec::new(),
            jerk: Vec::new(),
            speed: Vec::new(),
            collision_speeds: Vec::new(),
            episode_reward: 0.0,
            ended: 0,
        }
    }

    /// Records one step; `env` is the world after it (a collision's side is read from it).
    /// Returns how the episode ended, if it did.
    pub fn record(&mut self, env: &DrivingEnv, step: &Step) -> Option<EpisodeEnd> {
        let info = &step.info;
        self.episode_reward += step.reward;
        self.heading.push(info.heading_error.abs());
        self.lateral.push(info.lateral_deviation.abs());
        self.jerk.push(info.jerk);
        self.speed.push(info.speed);
        let event = info.end?;
        let m = &mut self.metrics;
        let share = 1.0 / m.episodes as f64;
        let side = match event {
            EndEvent::Collision => env_collision_side(env),
            _ => None,
        };
        match event {
            EndEvent::Arrival => m.success += share,
            EndEvent::Collision => {
                m.collision += share;
                if let Some(side) = side {
                    let side = format!("{side:?}").to_lowercase();
                    *m.collision_sides.entry(side).or_default() += share;
                }
                self.collision_speeds.push(info.speed);
            }
            EndEvent::OutOfLane => m.out_of_lane += share,
            EndEvent::Timeout => m.timeout += share,
        }
        m.reward += self.episode_reward * share;
        let end = EpisodeEnd {
            event,
            side,
            speed: info.speed,
            reward: self.episode_reward,
        };
        self.episode_reward = 0.0;
        self.ended += 1;
        Some(end)
    }

    /// Episodes ended so far.
    pub fn ended(&self) -> usize {
        self.ended
    }

    /// The condition's driving figures; the model figures stay unmeasured (NaN).
    pub fn finish(self) -> ConditionMetrics {
        let mut m = self.metrics;
        m.heading_error = mean(&self.heading);
        m.lateral_deviation = mean(&self.lateral);
        m.jerk = mean(&self.jerk);
        m.speed = mean(&self.speed);
        if !self.collision_speeds.is_empty() {
            m.collision_speed = mean(&self.collision_speeds);
        }
        m
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::env::{EnvConfig, Scenario};
    use crate::sim::expert::Expert;

    #[test]
    fn conditions_parse_by_name_and_name_the_choices_when_unknown() {
        for c in Condition::ALL {
            assert_eq!(Condition::parse(c.name()), Ok(c));
            assert!(c.reset_options().randomise);
        }
        assert_eq!(
            Condition::S3.reset_options().vehicle,
            VehicleChoice::Named("Microlino".into())
        );
        let err = Condition::parse("S4").unwrap_err();
        assert!(
            err.contains("`S4`") && err.contains("S1, S2 or S3"),
            "{err}"
        );
    }

    /// The tally's figures equal the same figures counted by hand over the same steps.
    #[test]
    fn the_tally_counts_each_end_once_and_averages_every_step() {
        let mut config = EnvConfig::new(Scenario::Urban);
        config.render = false;
        config.max_steps = 120;
        let mut env = DrivingEnv::new(config).unwrap();
        let options = Condition::S1.reset_options();
        let episodes = 3;
        let mut tally = DrivingTally::new(episodes);
        let (mut rewards, mut speeds, mut lateral, mut ends) = (vec![], vec![], vec![], vec![]);
        for episode in 0..episodes {
            env.reset(40 + episode as u64, &options).unwrap();
            let mut expert = Expert::new();
            let mut total = 0.0;
            loop {
                let action = expert.act(&mut env);
                let step = env.step_action(action).unwrap();
                total += step.reward;
                speeds.push(step.info.speed);
                lateral.push(step.info.lateral_deviation.abs());
                let end = tally.record(&env, &step);
                assert_eq!(end.is_some(), step.info.end.is_some());
                if let Some(end) = end {
                    assert_eq!(end.reward, total);
                    rewards.push(total);
                    ends.push(end.event);
                    break;
                }
            }
        }
        assert_eq!(tally.ended(), episodes);
        let m = tally.finish();
        let share = |event| ends.iter().filter(|&&e| e == event).count() as f64 / episodes as f64;
        assert!((m.success - share(EndEvent::Arrival)).abs() < 1e-12);
        assert!((m.timeout - share(EndEvent::Timeout)).abs() < 1e-12);
        assert!((m.success + m.collision + m.out_of_lane + m.timeout - 1.0).abs() < 1e-12);
        // 120 steps are too few to arrive: every expert episode times out.
        assert_eq!(m.timeout, 1.0);
        assert!((m.reward - mean(&rewards)).abs() < 1e-9);
        assert!((m.speed - mean(&speeds)).abs() < 1e-12);
        assert!((m.lateral_deviation - mean(&lateral)).abs() < 1e-12);
        assert!(m.psnr.is_nan() && m.collision_speed.is_nan());
    }

    #[test]
    fn an_episode_end_reads_as_the_eval_log_line() {
        let end = EpisodeEnd {
            event: EndEvent::Collision,
            side: Some(CollisionSide::Front),
            speed: 10.44,
            reward: 212.31,
        };
        assert_eq!(
            end.to_string(),
            "collision front at 10.4 m/s (212.3 reward)"
        );
    }
}
