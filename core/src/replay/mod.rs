//! The replay: logged driving, per step the ego state x_t, the executed action a_t, the reward,
//! the collision mask, the BEV and the privileged state, per episode θ*, vehicle, scenario and
//! how it ended; as safetensors bytes (the caller writes files). The agent's replay buffer, the
//! ego-dynamics module's data and the world model's sequences ([`sampler`]) are all one
//! [`Dataset`].

pub mod sampler;

use std::collections::HashMap;

use candle_core::{DType, Device, Result, Tensor};

use crate::sim::chassis::{ACTION_DIM, STATE_DIM};
use crate::sim::env::{Info, Step};
use crate::sim::privileged::FEATURES;
use crate::sim::task::EndEvent;
use crate::sim::theta::{theta_f32, THETA_DIM};

/// One episode's slice of the dataset.
#[derive(Clone, Debug, PartialEq)]
pub struct EpisodeInfo {
    pub start: usize,
    pub len: usize,
    pub theta: [f32; THETA_DIM],
    pub vehicle: String,
    pub scenario: String,
    /// The episode ended by a termination (collision, out of lane, arrival), not the step limit.
    pub terminated: bool,
}

/// Logged driving: `states[i]` = x_i, `actions[i]` = the action executed at step i (zeros at an
/// episode's last state), `rewards[i]` = the reward that action earned (0 at the last state),
/// `valid[i]` = 0 for a state at or after a collision; optionally the BEV seen at each step
/// (`frame_size`² RGB u8 per step, for the world model).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Dataset {
    pub states: Vec<[f32; STATE_DIM]>,
    pub actions: Vec<[f32; ACTION_DIM]>,
    pub rewards: Vec<f32>,
    pub valid: Vec<u8>,
    pub frame_size: usize,
    pub frames: Vec<u8>,
    /// The privileged state at each step ([`privileged_features`](crate::sim::privileged)), the
    /// world model's auxiliary targets; empty when the recorder did not log it. Either empty or
    /// one row per step ([`Dataset::has_privileged`]).
    pub privileged: Vec<[f32; FEATURES]>,
    /// The ego's clearance to traffic at each step ([`clearance_feature`](crate::sim::clearance),
    /// in units of its range), the privileged head's optional extra target; either empty or one
    /// per step, as `privileged` ([`Dataset::has_clearance`]).
    pub clearance: Vec<f32>,
    pub episodes: Vec<EpisodeInfo>,
    episode_of: Vec<u32>,
    /// Bumped whenever the set of closed episodes changes (a sampler's cue to re-index).
    revision: u64,
}

/// Where an env step was taken from: x_t, the action executed there, the BEV seen there (ignored
/// by a replay without frames) and, for a replay that logs it, the privileged state there.
#[derive(Clone, Copy, Debug)]
pub struct Recorded<'a> {
    pub state: [f32; STATE_DIM],
    pub action: [f32; ACTION_DIM],
    pub frame: &'a [u8],
    pub privileged: Option<[f32; FEATURES]>,
    /// The clearance to traffic there, for a replay that logs it.
    pub clearance: Option<f32>,
}

fn data_error(message: String) -> candle_core::Error {
    candle_core::Error::Msg(format!("driving data: {message}"))
}

/// safetensors writes its metadata map in a `HashMap`'s order, which changes from one process
/// to the next: the header is rewritten with every key sorted, so that the same data gives the
/// same bytes. The sorted header has the same length, so the padding and offsets stay.
fn with_sorted_header(mut bytes: Vec<u8>) -> Result<Vec<u8>> {
    use std::collections::BTreeMap;
    let corrupt = || data_error("safetensors wrote a header it cannot read back".into());
    let len = bytes
        .get(..8)
        .and_then(|b| <[u8; 8]>::try_from(b).ok())
        .map(|b| u64::from_le_bytes(b) as usize)
        .filter(|&n| bytes.len() >= 8 + n)
        .ok_or_else(corrupt)?;
    let mut header: BTreeMap<String, serde_json::Value> =
        serde_json::from_slice(&bytes[8..8 + len]).map_err(|_| corrupt())?;
    if let Some(meta) = header.get_mut("__metadata__") {
        let sorted: BTreeMap<String, serde_json::Value> =
            serde_json::from_value(meta.take()).map_err(|_| corrupt())?;
        *meta = serde_json::to_value(sorted).map_err(|_| corrupt())?;
    }
    let text = serde_json::to_string(&header).map_err(|_| corrupt())?;
    if text.len() > len {
        return Err(corrupt());
    }
    let region = &mut bytes[8..8 + len];
    region[..text.len()].copy_from_slice(text.as_bytes());
    region[text.len()..].fill(b' ');
    Ok(bytes)
}

impl Dataset {
    /// An empty dataset recording `frame_size`² BEV frames (0: none), e.g. a replay buffer.
    pub fn with_frames(frame_size: usize) -> Self {
        Self {
            frame_size,
            ..Self::default()
        }
    }

    /// Appends step i of the episode in progress: x_i, the action a_i executed from it, the
    /// reward it earned and the BEV seen at x_i (ignored when the dataset holds no frames).
    pub fn record_step(
        &mut self,
        state: [f32; STATE_DIM],
        action: [f32; ACTION_DIM],
        reward: f32,
        frame: &[u8],
    ) {
        self.states.push(state);
        self.actions.push(action);
        self.rewards.push(reward);
        self.valid.push(1);
        if self.frame_size > 0 {
            self.frames.extend_from_slice(frame);
        }
    }

    /// Appends the privileged state of the step just recorded: call it after each
    /// [`Dataset::record_step`], and right after [`Dataset::end_episode`] for the last state.
    /// Kept only while every earlier step has its row, so that a replay begun without them (an
    /// older checkpoint) stays without rather than misaligned.
    pub fn record_privileged(&mut self, features: [f32; FEATURES]) {
        if self.privileged.len() + 1 == self.states.len() {
            self.privileged.push(features);
        }
    }

    /// Appends the clearance of the step just recorded, on the same terms as
    /// [`Dataset::record_privileged`].
    pub fn record_clearance(&mut self, clearance: f32) {
        if self.clearance.len() + 1 == self.states.len() {
            self.clearance.push(clearance);
        }
    }

    /// Every step has its clearance.
    pub fn has_clearance(&self) -> bool {
        !self.states.is_empty() && self.clearance.len() == self.states.len()
    }

    /// Every step has its privileged state.
    pub fn has_privileged(&self) -> bool {
        !self.states.is_empty() && self.privileged.len() == self.states.len()
    }

    /// Closes the episode in progress with its last state and BEV and how it ended; only
    /// closed episodes are sampled.
    pub fn end_episode(
        &mut self,
        state: [f32; STATE_DIM],
        frame: &[u8],
        end: EndEvent,
        theta: &crate::sim::fleet::Theta,
        vehicle: &str,
        scenario: &str,
    ) {
        let start = self.episodes.last().map_or(0, |e| e.start + e.len);
        self.record_step(state, [0.0; ACTION_DIM], 0.0, frame);
        let last = self.valid.len() - 1;
        self.valid[last] = u8::from(end != EndEvent::Collision);
        self.episodes.push(EpisodeInfo {
            start,
            len: self.states.len() - start,
            theta: theta_f32(theta),
            terminated: end.terminated(),
            vehicle: vehicle.to_string(),
            scenario: scenario.to_string(),
        });
        let e = (self.episodes.len() - 1) as u32;
        self.episode_of.resize(self.states.len(), e);
        self.revision += 1;
    }

    /// Records one env step taken from `from` (see [`Recorded`]) with the step's reward and,
    /// when the step ended the episode, closes it with the step's state and BEV and the
    /// episode's θ* and vehicle. Returns x_{t+1}, the state the step reached. Every driver that
    /// logs an episode (training, evaluation, collection) records through here.
    pub fn record_transition(
        &mut self,
        from: Recorded<'_>,
        step: &Step,
        episode: &Info,
        scenario: &str,
    ) -> [f32; STATE_DIM] {
        self.record_step(from.state, from.action, step.reward as f32, from.frame);
        if let Some(row) = from.privileged {
            self.record_privileged(row);
        }
        if let Some(clearance) = from.clearance {
            self.record_clearance(clearance);
        }
        let next = step.info.ego.to_array().map(|x| x as f32);
        if let Some(end) = step.info.end {
            let (theta, vehicle) = (&episode.theta, &episode.vehicle);
            self.end_episode(next, &step.obs.bev, end, theta, vehicle, scenario);
        }
        next
    }

    /// Drops the oldest closed episodes until at most `capacity` steps remain (a replay
    /// buffer's capacity); an episode in progress is kept.
    pub fn trim(&mut self, capacity: usize) {
        let mut drop_episodes = 0;
        let mut drop_steps = 0;
        while drop_episodes < self.episodes.len() && self.states.len() - drop_steps > capacity {
            drop_steps += self.episodes[drop_episodes].len;
            drop_episodes += 1;
        }
        if drop_episodes == 0 {
            return;
        }
        self.states.drain(..drop_steps);
        self.actions.drain(..drop_steps);
        self.rewards.drain(..drop_steps);
        self.valid.drain(..drop_steps);
        self.privileged
            .drain(..drop_steps.min(self.privileged.len()));
        self.clearance.drain(..drop_steps.min(self.clearance.len()));
        if self.frame_size > 0 {
            let frame = self.frame_size * self.frame_size * 3;
            self.frames.drain(..drop_steps * frame);
        }
        self.episodes.drain(..drop_episodes);
        for e in &mut self.episodes {
            e.start -= drop_steps;
        }
        self.index();
        self.revision += 1;
    }

    /// Appends the closed episodes of `other` (recorded at the same frame size) after this
    /// dataset's steps.
    pub fn append(&mut self, other: Dataset) {
        debug_assert_eq!(self.frame_size, other.frame_size);
        let offset = self.states.len();
        let first = self.episodes.len() as u32;
        self.states.extend(other.states);
        self.actions.extend(other.actions);
        self.rewards.extend(other.rewards);
        self.valid.extend(other.valid);
        // Rows only where both sides have one per step: never rows out of step.
        if self.privileged.len() == offset {
            self.privileged.extend(other.privileged);
        }
        if self.clearance.len() == offset {
            self.clearance.extend(other.clearance);
        }
        self.frames.extend(other.frames);
        self.episode_of
            .extend(other.episode_of.iter().map(|e| e + first));
        self.episodes
            .extend(other.episodes.into_iter().map(|mut e| {
                e.start += offset;
                e
            }));
        self.revision += 1;
    }

    /// Changes whenever closed episodes are added or dropped.
    pub fn revision(&self) -> u64 {
        self.revision
    }

    fn index(&mut self) {
        self.episode_of = vec![0; self.states.len()];
        for (e, ep) in self.episodes.iter().enumerate() {
            for i in ep.start..ep.start + ep.len {
                self.episode_of[i] = e as u32;
            }
        }
    }

    pub fn len(&self) -> usize {
        self.states.len()
    }

    pub fn is_empty(&self) -> bool {
        self.states.is_empty()
    }

    /// The episode a step belongs to.
    pub fn episode(&self, i: usize) -> &EpisodeInfo {
        &self.episodes[self.episode_of[i] as usize]
    }

    /// As safetensors bytes: tensors `state` (N, 6), `action` (N, 2), `reward` (N), `valid` (N),
    /// `episode` (E, 2) = (start, len), `theta` (E, 7), `terminated` (E), and `bev` (N, S, S, 3)
    /// u8 when frames were recorded, `privileged` (N, 8) and `clearance` (N) when every step has
    /// them; vehicles and
    /// scenarios as metadata.
    /// Only closed episodes are written: an episode still being recorded is left out.
    pub fn to_safetensors(&self) -> Result<Vec<u8>> {
        let cpu = Device::Cpu;
        let n = self.episodes.last().map_or(0, |ep| ep.start + ep.len);
        let e = self.episodes.len();
        let state = Tensor::from_vec(self.states[..n].concat(), (n, STATE_DIM), &cpu)?;
        let action = Tensor::from_vec(self.actions[..n].concat(), (n, ACTION_DIM), &cpu)?;
        let valid = Tensor::from_vec(self.valid[..n].to_vec(), n, &cpu)?;
        let reward = Tensor::from_vec(self.rewards[..n].to_vec(), n, &cpu)?;
        let spans: Vec<i64> = self
            .episodes
            .iter()
            .flat_map(|ep| [ep.start as i64, ep.len as i64])
            .collect();
        let episode = Tensor::from_vec(spans, (e, 2), &cpu)?;
        let theta: Vec<f32> = self.episodes.iter().flat_map(|ep| ep.theta).collect();
        let terminated: Vec<u8> = self
            .episodes
            .iter()
            .map(|ep| u8::from(ep.terminated))
            .collect();
        let terminated = Tensor::from_vec(terminated, e, &cpu)?;
        let theta = Tensor::from_vec(theta, (e, THETA_DIM), &cpu)?;
        let join = |f: &dyn Fn(&EpisodeInfo) -> &str| {
            self.episodes.iter().map(f).collect::<Vec<_>>().join(",")
        };
        let metadata = HashMap::from([
            ("vehicles".to_string(), join(&|ep| ep.vehicle.as_str())),
            ("scenarios".to_string(), join(&|ep| ep.scenario.as_str())),
        ]);
        let mut tensors = vec![
            ("state", state),
            ("action", action),
            ("reward", reward),
            ("valid", valid),
            ("episode", episode),
            ("theta", theta),
            ("terminated", terminated),
        ];
        if self.frame_size > 0 {
            let s = self.frame_size;
            tensors.push((
                "bev",
                Tensor::from_vec(self.frames[..n * s * s * 3].to_vec(), (n, s, s, 3), &cpu)?,
            ));
        }
        if self.privileged.len() >= n && n > 0 {
            let rows = self.privileged[..n].concat();
            tensors.push(("privileged", Tensor::from_vec(rows, (n, FEATURES), &cpu)?));
        }
        if self.clearance.len() >= n && n > 0 {
            let column = self.clearance[..n].to_vec();
            tensors.push(("clearance", Tensor::from_vec(column, n, &cpu)?));
        }
        let bytes = safetensors::serialize(tensors.iter().map(|(k, t)| (*k, t)), Some(metadata))
            .map_err(|e| data_error(e.to_string()))?;
        with_sorted_header(bytes)
    }

    /// Reads [`Dataset::to_safetensors`] bytes; any inconsistency is an error naming it.
    pub fn from_safetensors(bytes: &[u8]) -> Result<Self> {
        let (_, meta) = safetensors::SafeTensors::read_metadata(bytes)
            .map_err(|e| data_error(format!("unreadable file ({e})")))?;
        let meta = meta.metadata().clone().unwrap_or_default();
        let tensors = candle_core::safetensors::load_buffer(bytes, &Device::Cpu)?;
        let get = |name: &str| {
            tensors
                .get(name)
                .ok_or_else(|| data_error(format!("missing tensor `{name}`")))
        };
        let state = get("state")?.to_dtype(DType::F32)?.to_vec2::<f32>()?;
        let action = get("action")?.to_dtype(DType::F32)?.to_vec2::<f32>()?;
        let valid = get("valid")?.to_vec1::<u8>()?;
        let rewards = get("reward")?.to_dtype(DType::F32)?.to_vec1::<f32>()?;
        let (frame_size, frames) = match tensors.get("bev") {
            Some(bev) => {
                let (rows, h, w, c) = bev.dims4()?;
                if rows != state.len() || h != w || c != 3 {
                    return Err(data_error(format!(
                        "`bev` has shape {:?}, expected ({}, S, S, 3)",
                        bev.dims(),
                        state.len()
                    )));
                }
                (h, bev.flatten_all()?.to_vec1::<u8>()?)
            }
            None => (0, Vec::new()),
        };
        let privileged = match tensors.get("privileged") {
            Some(p) => {
                if p.dims() != [state.len(), FEATURES] {
                    return Err(data_error(format!(
                        "`privileged` has shape {:?}, expected ({}, {FEATURES})",
                        p.dims(),
                        state.len()
                    )));
                }
                p.to_dtype(DType::F32)?
                    .to_vec2::<f32>()?
                    .iter()
                    .map(|r| std::array::from_fn(|k| r[k]))
                    .collect()
            }
            None => Vec::new(),
        };
        let clearance = match tensors.get("clearance") {
            Some(c) => {
                if c.dims() != [state.len()] {
                    return Err(data_error(format!(
                        "`clearance` has shape {:?}, expected ({})",
                        c.dims(),
                        state.len()
                    )));
                }
                c.to_dtype(DType::F32)?.to_vec1::<f32>()?
            }
            None => Vec::new(),
        };
        let spans = get("episode")?.to_vec2::<i64>()?;
        let theta = get("theta")?.to_dtype(DType::F32)?.to_vec2::<f32>()?;
        let terminated = get("terminated")?.to_vec1::<u8>()?;
        let n = state.len();
        if action.len() != n || valid.len() != n || rewards.len() != n {
            return Err(data_error(format!(
                "`state` has {n} rows but `action` {}, `reward` {} and `valid` {}",
                action.len(),
                rewards.len(),
                valid.len()
            )));
        }
        // An empty list is written as "", which `split` would read as one empty name.
        let names = |key: &str| -> Vec<String> {
            meta.get(key)
                .filter(|s| !s.is_empty())
                .map(|s| s.split(',').map(str::to_string).collect())
                .unwrap_or_default()
        };
        let (vehicles, scenarios) = (names("vehicles"), names("scenarios"));
        if theta.len() != spans.len()
            || vehicles.len() != spans.len()
            || terminated.len() != spans.len()
        {
            return Err(data_error(format!(
                "{} episodes but {} θ rows, {} termination flags and {} vehicle names",
                spans.len(),
                theta.len(),
                terminated.len(),
                vehicles.len()
            )));
        }
        let mut next = 0usize;
        let mut episodes = Vec::new();
        for (e, span) in spans.iter().enumerate() {
            let (start, len) = (span[0] as usize, span[1] as usize);
            if start != next || len == 0 || start + len > n {
                return Err(data_error(format!(
                    "episode {e} spans {start}..{} (expected to start at {next}, within {n} steps)",
                    start + len
                )));
            }
            next = start + len;
            episodes.push(EpisodeInfo {
                start,
                len,
                theta: std::array::from_fn(|k| theta[e][k]),
                terminated: terminated[e] == 1,
                vehicle: vehicles[e].clone(),
                scenario: scenarios.get(e).cloned().unwrap_or_default(),
            });
        }
        if next != n {
            return Err(data_error(format!("episodes cover {next} of {n} steps")));
        }
        let episodes_len = episodes.len();
        let mut data = Self {
            states: state
                .iter()
                .map(|r| std::array::from_fn(|k| r[k]))
                .collect(),
            actions: action
                .iter()
                .map(|r| std::array::from_fn(|k| r[k]))
                .collect(),
            rewards,
            valid,
            frame_size,
            frames,
            privileged,
            clearance,
            episodes,
            episode_of: Vec::new(),
            revision: episodes_len as u64,
        };
        data.index();
        Ok(data)
    }

    /// Steps usable as rollout origins: valid, with at least one logged state after them.
    pub fn origins(&self) -> Vec<usize> {
        // Closed episodes only: an episode still being recorded has no index yet.
        self.episodes
            .iter()
            .flat_map(|ep| ep.start..ep.start + ep.len - 1)
            .filter(|&i| self.valid[i] == 1)
            .collect()
    }

    /// Appends the window W_i (K pairs (x_τ, a_{τ−1}), τ = i−K+1 … i, repeating the episode's
    /// first pair before its start; a_{−1} = 0) to `states` and `actions`.
    pub fn window_into(&self, i: usize, k: usize, states: &mut Vec<f32>, actions: &mut Vec<f32>) {
        let start = self.episode(i).start;
        for j in 0..k {
            let tau = (i + 1 + j).saturating_sub(k).max(start);
            states.extend_from_slice(&self.states[tau]);
            if tau == start {
                actions.extend_from_slice(&[0.0; ACTION_DIM]);
            } else {
                actions.extend_from_slice(&self.actions[tau - 1]);
            }
        }
    }

    /// Per-component standard deviation of the states (floored), for the normaliser.
    pub fn state_scale(&self) -> [f32; STATE_DIM] {
        let n = self.len().max(1) as f64;
        std::array::from_fn(|k| {
            let mean = self.states.iter().map(|s| s[k] as f64).sum::<f64>() / n;
            let var = self
                .states
                .iter()
                .map(|s| (s[k] as f64 - mean).powi(2))
                .sum::<f64>()
                / n;
            var.sqrt().max(1e-2) as f32
        })
    }
}
