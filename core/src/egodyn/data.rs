//! Logged ego driving for the ego-dynamics module: collected with the expert plus exploratory
//! steering and throttle noise (Ornstein-Uhlenbeck, so excitation persists over seconds),
//! alternating urban and highway episodes, into a [`Dataset`] (the replay's format); and the
//! module's training batches of it (the windows and horizons of Eq. `eq:aux-loss`).

use candle_core::{Device, Result, Tensor};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::loss::Batch;
use super::{ACTION_DIM, STATE_DIM, THETA_DIM};
use crate::replay::{Dataset, Recorded};
use crate::sim::env::{DrivingEnv, EnvConfig, EnvError, ResetOptions, Scenario, VehicleChoice};
use crate::sim::expert::Expert;
use crate::util::standard_normal as normal;

/// Exploration noise of the collecting driver.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Exploration {
    /// Stationary standard deviation of the added steering and throttle noise.
    pub steer_std: f64,
    pub throttle_std: f64,
    /// Correlation time of the noise (s).
    pub correlation_time: f64,
}

impl Exploration {
    /// The same noise with both standard deviations × `factor` (0: the expert alone).
    pub fn scaled(self, factor: f64) -> Self {
        Self {
            steer_std: self.steer_std * factor,
            throttle_std: self.throttle_std * factor,
            ..self
        }
    }
}

impl Default for Exploration {
    fn default() -> Self {
        Self {
            steer_std: 0.12,
            throttle_std: 0.3,
            correlation_time: 0.25,
        }
    }
}

/// Drives `episodes` episodes (seeds `seed`, `seed + 1`, …; even ones urban, odd ones highway)
/// with the expert plus exploration noise, recording the BEV at `bev` pixels if given, on
/// `threads` worker threads; `on_episode` sees each finished episode index (in any order).
/// Each episode draws its noise from its own seed, so the dataset (kept in episode order) does
/// not depend on the number of threads.
pub fn collect(
    vehicle: &VehicleChoice,
    episodes: usize,
    seed: u64,
    exploration: Exploration,
    bev: Option<usize>,
    threads: usize,
    on_episode: impl Fn(usize) + Sync,
) -> std::result::Result<Dataset, EnvError> {
    let threads = threads.clamp(1, episodes.max(1));
    let worker = |first: usize| -> std::result::Result<Vec<(usize, Dataset)>, EnvError> {
        let mut envs = Vec::new();
        for scenario in [Scenario::Urban, Scenario::Highway] {
            let mut config = EnvConfig::new(scenario);
            config.render = bev.is_some();
            config.bev_size = bev.unwrap_or(64);
            envs.push(DrivingEnv::new(config)?);
        }
        let mut done = Vec::new();
        for episode in (first..episodes).step_by(threads) {
            let env = &mut envs[episode % 2];
            let data = collect_episode(env, vehicle, seed + episode as u64, exploration, bev)?;
            on_episode(episode);
            done.push((episode, data));
        }
        Ok(done)
    };
    in_episode_order(threads, bev.unwrap_or(0), worker)
}

/// Runs `worker(w)` for w = 0 … threads − 1 on as many threads (inline for one); each returns
/// its episodes numbered, and the dataset holds them in episode order (`frame_size` as theirs),
/// so it does not depend on the number of threads. The first error wins.
pub fn in_episode_order<E: Send>(
    threads: usize,
    frame_size: usize,
    worker: impl Fn(usize) -> std::result::Result<Vec<(usize, Dataset)>, E> + Sync,
) -> std::result::Result<Dataset, E> {
    let mut parts = if threads <= 1 {
        worker(0)?
    } else {
        let worker = &worker;
        let results: Vec<_> = std::thread::scope(|scope| {
            let handles: Vec<_> = (0..threads)
                .map(|w| scope.spawn(move || worker(w)))
                .collect();
            handles
                .into_iter()
                .map(|h| h.join().expect("collect worker panicked"))
                .collect()
        });
        let mut all = Vec::new();
        for r in results {
            all.extend(r?);
        }
        all
    };
    parts.sort_by_key(|(episode, _)| *episode);
    let mut data = Dataset::with_frames(frame_size);
    for (_, part) in parts {
        data.append(part);
    }
    Ok(data)
}

/// One episode of [`collect`] on `env`, from reset seed `seed`.
fn collect_episode(
    env: &mut DrivingEnv,
    vehicle: &VehicleChoice,
    seed: u64,
    exploration: Exploration,
    bev: Option<usize>,
) -> std::result::Result<Dataset, EnvError> {
    let options = ResetOptions {
        vehicle: vehicle.clone(),
        randomise: true,
    };
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xe90d_11a5);
    let keep = libm::exp(-crate::sim::chassis::STEP_DT / exploration.correlation_time);
    let drive = libm::sqrt(1.0 - keep * keep);
    let mut data = Dataset::with_frames(bev.unwrap_or(0));
    let (obs, info) = env.reset(seed, &options)?;
    let mut frame = obs.bev;
    let mut expert = Expert::new();
    let mut state = info.ego.to_array().map(|x| x as f32);
    let mut noise = [0.0f64; 2];
    loop {
        let a = expert.act(env);
        noise[0] = keep * noise[0] + drive * exploration.throttle_std * normal(&mut rng);
        noise[1] = keep * noise[1] + drive * exploration.steer_std * normal(&mut rng);
        let action = [
            (a.acc() + noise[0]).clamp(-1.0, 1.0),
            (a.steer() + noise[1]).clamp(-1.0, 1.0),
        ];
        let step = env.step(action)?;
        let from = Recorded {
            state,
            action: action.map(|x| x as f32),
            frame: &frame,
            privileged: None,
            clearance: None,
        };
        state = data.record_transition(from, &step, &info, env.config.scenario.name());
        if step.info.end.is_some() {
            return Ok(data);
        }
        frame = step.obs.bev;
    }
}

/// The ego-dynamics batches of logged driving (the replay itself is [`crate::replay`]).
impl Dataset {
    /// The batch of origins `idx` with windows of `k` and horizon `k_pred`.
    pub fn batch(&self, idx: &[usize], k: usize, k_pred: usize, device: &Device) -> Result<Batch> {
        let b = idx.len();
        let (mut ws, mut wa) = (Vec::new(), Vec::new());
        let (mut origin, mut actions, mut targets, mut mask, mut theta) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for &i in idx {
            let ep = self.episode(i);
            let end = ep.start + ep.len;
            self.window_into(i, k, &mut ws, &mut wa);
            origin.extend_from_slice(&self.states[i]);
            let mut alive = true;
            for step in 0..k_pred {
                let t = i + step;
                let inside = t + 1 < end;
                actions.extend_from_slice(&self.actions[t.min(end - 1)]);
                targets.extend_from_slice(&self.states[(t + 1).min(end - 1)]);
                alive = alive && inside && self.valid[(t + 1).min(end - 1)] == 1;
                mask.push(if alive { 1.0f32 } else { 0.0 });
            }
            theta.extend_from_slice(&ep.theta);
        }
        Ok(Batch {
            window_states: Tensor::from_vec(ws, (b, k, STATE_DIM), device)?,
            window_actions: Tensor::from_vec(wa, (b, k, ACTION_DIM), device)?,
            origin: Tensor::from_vec(origin, (b, STATE_DIM), device)?,
            actions: Tensor::from_vec(actions, (b, k_pred, ACTION_DIM), device)?,
            targets: Tensor::from_vec(targets, (b, k_pred, STATE_DIM), device)?,
            mask: Tensor::from_vec(mask, (b, k_pred), device)?,
            theta: Tensor::from_vec(theta, (b, THETA_DIM), device)?,
        })
    }
}
