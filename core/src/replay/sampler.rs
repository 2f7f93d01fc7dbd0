//! The replay's episodes as world-model training and evaluation sequences of T steps (the
//! batches of Eq. `eq:dd-loss`), with ψ_t from a frozen ego-dynamics module.

use candle_core::{Device, Result, Tensor};
use rand_chacha::ChaCha8Rng;

use super::{Dataset, EpisodeInfo};
use crate::egodyn::EgoDynamics;
use crate::wm::model::{WmBatch, WmConfig};

fn sampler_error(message: String) -> candle_core::Error {
    candle_core::Error::Msg(message)
}

/// Logged episodes as world-model training sequences, with ψ from a frozen ego-dynamics module.
///
/// Two kinds of window. Complete windows (`random_starts`, for evaluation) lie inside an
/// episode. Training windows (`training_starts`) make every transition, the last one of an
/// episode included, a target about as often as any other: a window cut off by its episode's
/// end would otherwise be dropped, so that an episode's final transition, the only one whose
/// continuation target is 0, was a target in 2 windows where a middle one is in T, and
/// episodes shorter than T never at all (in the agent's early runs most episodes are 15-40
/// steps and end out of lane, and the continuation head learnt almost nothing).
pub struct SequenceSampler<'a> {
    data: &'a Dataset,
    starts: Vec<usize>,
    /// Training windows: (cumulative weight, episode index) per episode with a transition.
    training_weights: Vec<(usize, usize)>,
    /// Episodes that end in a terminal state and have a transition.
    terminated: Vec<usize>,
    seq_len: usize,
    egodyn: Option<&'a EgoDynamics>,
}

impl<'a> SequenceSampler<'a> {
    pub fn new(
        data: &'a Dataset,
        config: &WmConfig,
        egodyn: Option<&'a EgoDynamics>,
    ) -> Result<Self> {
        let size = config.tokenizer.image;
        if data.frame_size != size {
            return Err(sampler_error(format!(
                "the data holds BEV frames of {} px, the preset needs {size}: collect with `egodyn collect --bev {size}`",
                data.frame_size
            )));
        }
        let t = config.seq_len;
        let starts: Vec<usize> = data
            .episodes
            .iter()
            .filter(|e| e.len >= t)
            .flat_map(|e| e.start..=e.start + e.len - t)
            .collect();
        let mut training_weights = Vec::new();
        let mut total = 0;
        for (index, e) in data.episodes.iter().enumerate().filter(|(_, e)| e.len >= 2) {
            total += (e.len - 1).max(t);
            training_weights.push((total, index));
        }
        if training_weights.is_empty() {
            return Err(sampler_error(
                "no episode has a transition to learn from".into(),
            ));
        }
        let terminated = (data.episodes.iter().enumerate())
            .filter(|(_, e)| e.terminated && e.len >= 2)
            .map(|(index, _)| index)
            .collect();
        if let Some(e) = egodyn {
            if e.config.context != config.context {
                return Err(sampler_error(format!(
                    "the ego-dynamics module has |ψ| = {}, the world model expects {}",
                    e.config.context, config.context
                )));
            }
        }
        Ok(Self {
            data,
            starts,
            training_weights,
            terminated,
            seq_len: t,
            egodyn,
        })
    }

    /// The batch of sequences starting at `starts` (global step indices); a sequence that
    /// runs past its episode's last observation is padded with it and masked from there on.
    pub fn batch(&self, starts: &[usize], config: &WmConfig, device: &Device) -> Result<WmBatch> {
        let (b, t, s) = (starts.len(), config.seq_len, config.tokenizer.image);
        let d = self.data;
        let frame = s * s * 3;
        let mut pixels = Vec::with_capacity(b * t * frame);
        let (mut actions, mut rewards, mut continues) = (Vec::new(), Vec::new(), Vec::new());
        let (mut frame_mask, mut transition_mask) = (Vec::new(), Vec::new());
        for &start in starts {
            let ep = d.episode(start);
            let last = ep.start + ep.len - 1;
            for i in start..start + t {
                let j = i.min(last);
                pixels.extend(
                    d.frames[j * frame..(j + 1) * frame]
                        .iter()
                        .map(|&p| p as f32 / 255.0),
                );
                actions.extend_from_slice(&d.actions[j]);
                rewards.push(if i < last { d.rewards[i] } else { 0.0 });
                continues.push(if ep.terminated && i + 1 == last {
                    0.0f32
                } else {
                    1.0
                });
                frame_mask.push(f32::from(u8::from(i <= last)));
                transition_mask.push(f32::from(u8::from(i < last)));
            }
        }
        // Only a model with a privileged head reads the targets.
        // With `privileged_clearance` the clearance follows the features in each row.
        let clearance = config.privileged_clearance;
        let privileged = if config.privileged_weight > 0.0
            && d.has_privileged()
            && (!clearance || d.has_clearance())
        {
            let width = config.privileged_outputs();
            let mut rows = Vec::with_capacity(b * t * width);
            for &start in starts {
                let ep = d.episode(start);
                let last = ep.start + ep.len - 1;
                for i in start..start + t {
                    rows.extend_from_slice(&d.privileged[i.min(last)]);
                    if clearance {
                        rows.push(d.clearance[i.min(last)]);
                    }
                }
            }
            Some(Tensor::from_vec(rows, (b, t, width), device)?)
        } else {
            None
        };
        let images = Tensor::from_vec(pixels, (b, t, s, s, 3), device)?
            .permute((0, 1, 4, 2, 3))?
            .contiguous()?;
        let psi = match self.egodyn {
            Some(e) if config.variant.uses_psi() => {
                let k = e.config.window;
                let (mut ws, mut wa) = (Vec::new(), Vec::new());
                for &start in starts {
                    let ep = d.episode(start);
                    let last = ep.start + ep.len - 1;
                    for i in start..start + t {
                        d.window_into(i.min(last), k, &mut ws, &mut wa);
                    }
                }
                let states = Tensor::from_vec(ws, (b * t, k, 6), device)?;
                let acts = Tensor::from_vec(wa, (b * t, k, 2), device)?;
                Some(
                    e.encode(&states, &acts)?
                        .psi
                        .detach()
                        .reshape((b, t, config.context))?,
                )
            }
            _ => None,
        };
        Ok(WmBatch {
            images,
            actions: Tensor::from_vec(actions, (b, t, 2), device)?,
            rewards,
            continues: Tensor::from_vec(continues, (b, t), device)?,
            frame_mask: Tensor::from_vec(frame_mask, (b, t), device)?,
            transition_mask: Tensor::from_vec(transition_mask, (b, t), device)?,
            psi,
            privileged,
        })
    }

    /// `count` complete windows, uniformly among those that lie inside an episode.
    pub fn random_starts(&self, count: usize, rng: &mut ChaCha8Rng) -> Result<Vec<usize>> {
        use rand::Rng;
        if self.starts.is_empty() {
            return Err(sampler_error(format!(
                "no episode is {} steps long",
                self.seq_len
            )));
        }
        Ok((0..count)
            .map(|_| self.starts[rng.random_range(0..self.starts.len())])
            .collect())
    }

    /// `count` training windows. An episode of L observations has L − 1 transitions; a
    /// window starts at one of them drawn uniformly, moved back to L − T if the window would
    /// outrun the episode, so a transition near the end is covered T times like one in the
    /// middle (those between L − T and L − 1 up to 2T, the first T fewer, as in every
    /// causal window sampler). An episode shorter than T is one padded window drawn with
    /// weight T, so each of its transitions is covered T times too.
    pub fn training_starts(&self, count: usize, rng: &mut ChaCha8Rng) -> Vec<usize> {
        use rand::Rng;
        let total = self.training_weight();
        (0..count)
            .map(|_| self.training_start(rng.random_range(0..total)))
            .collect()
    }

    /// Up to `count` windows that end at a terminated episode's final transition, the episode
    /// drawn uniformly among the terminated ones (an episode shorter than T is its one padded
    /// window); none while the replay holds no terminated episode, and no random draw then.
    pub fn terminal_starts(&self, count: usize, rng: &mut ChaCha8Rng) -> Vec<usize> {
        use rand::Rng;
        if self.terminated.is_empty() {
            return Vec::new();
        }
        (0..count)
            .map(|_| {
                let e = &self.data.episodes
                    [self.terminated[rng.random_range(0..self.terminated.len())]];
                self.window_start(e, e.len)
            })
            .collect()
    }

    /// Σ of the episodes' training-window weights.
    fn training_weight(&self) -> usize {
        self.training_weights.last().map_or(0, |w| w.0)
    }

    /// The training window of draw `r` in [0, training_weight).
    fn training_start(&self, r: usize) -> usize {
        let k = self.training_weights.partition_point(|w| w.0 <= r);
        let before = if k == 0 {
            0
        } else {
            self.training_weights[k - 1].0
        };
        let e = &self.data.episodes[self.training_weights[k].1];
        self.window_start(e, r - before)
    }

    /// The window of episode `e` that starts `offset` steps in, moved back to L − T where it
    /// would outrun the episode; an episode shorter than T is its one padded window.
    fn window_start(&self, e: &EpisodeInfo, offset: usize) -> usize {
        if e.len >= self.seq_len {
            e.start + offset.min(e.len - self.seq_len)
        } else {
            e.start
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::fleet::Theta;
    use crate::sim::task::EndEvent;
    use rand::SeedableRng;

    /// Episodes of `lengths` observations (the last one closing each), frames filled with the
    /// step's index so that padding can be told apart, rewards = index.
    fn dataset(size: usize, episodes: &[(usize, EndEvent)]) -> Dataset {
        let mut d = Dataset::with_frames(size);
        let theta = Theta {
            m: 1500.0,
            iz: 2500.0,
            lf: 1.2,
            lr: 1.4,
            cf: 8e4,
            cr: 9e4,
            delta_max: 0.6,
        };
        let mut step = 0u8;
        for &(len, end) in episodes {
            for _ in 0..len - 1 {
                let frame = vec![step; size * size * 3];
                d.record_step([0.0; 6], [0.1, 0.2], f32::from(step), &frame);
                step = step.wrapping_add(1);
            }
            d.end_episode(
                [0.0; 6],
                &vec![step; size * size * 3],
                end,
                &theta,
                "test",
                "urban",
            );
            step = step.wrapping_add(1);
        }
        d
    }

    #[test]
    fn training_windows_cover_every_transition_the_last_one_as_often_as_a_middle_one() {
        let config = WmConfig::smoke();
        let t = config.seq_len;
        let episodes = [
            (5, EndEvent::OutOfLane),
            (30, EndEvent::Collision),
            (12, EndEvent::Timeout),
            (t, EndEvent::OutOfLane),
        ];
        let d = dataset(config.tokenizer.image, &episodes);
        let sampler = SequenceSampler::new(&d, &config, None).unwrap();
        // Every draw once: how often each step is a loss target.
        let mut covered = vec![0usize; d.len()];
        let mut end_targets = 0;
        let mut targets = 0;
        for r in 0..sampler.training_weight() {
            let start = sampler.training_start(r);
            let e = d.episode(start);
            let last = e.start + e.len - 1;
            assert!(
                start >= e.start && start < last,
                "window {start} outside its episode"
            );
            let end = (start + t).min(last);
            for (i, c) in covered.iter_mut().enumerate().take(end).skip(start) {
                *c += 1;
                targets += 1;
                end_targets += usize::from(e.terminated && i + 1 == last);
            }
        }
        for e in &d.episodes {
            let last = e.start + e.len - 1;
            assert_eq!(
                covered[last], 0,
                "an episode's last observation is no transition"
            );
            assert_eq!(covered[last - 1], t, "the final transition of {e:?}");
            if e.len <= t {
                assert!(
                    covered[e.start..last].iter().all(|&c| c == t),
                    "{e:?}: {covered:?}"
                );
            } else {
                assert!(covered[e.start..last]
                    .iter()
                    .all(|&c| (1..=2 * t).contains(&c)));
                if e.len > 2 * t + 1 {
                    assert_eq!(covered[e.start + t], t, "a middle transition");
                }
            }
        }
        // 3 of the 4 episodes end in a terminal state: 3·T of the targets.
        assert_eq!(end_targets, 3 * t);
        assert!(targets > 0);
    }

    #[test]
    fn a_window_that_outruns_its_episode_is_padded_with_the_last_observation_and_masked() {
        let config = WmConfig::smoke();
        let t = config.seq_len;
        let d = dataset(
            config.tokenizer.image,
            &[(5, EndEvent::OutOfLane), (30, EndEvent::Arrival)],
        );
        let sampler = SequenceSampler::new(&d, &config, None).unwrap();
        let batch = sampler
            .batch(&[0, 5 + 30 - t], &config, &Device::Cpu)
            .unwrap();
        let frames = batch.frame_mask.to_vec2::<f32>().unwrap();
        let transitions = batch.transition_mask.to_vec2::<f32>().unwrap();
        let continues = batch.continues.to_vec2::<f32>().unwrap();
        let ones = |n: usize| -> Vec<f32> { (0..t).map(|i| f32::from(u8::from(i < n))).collect() };
        assert_eq!(frames[0], ones(5));
        assert_eq!(transitions[0], ones(4));
        assert_eq!(
            continues[0][3], 0.0,
            "the transition into the out-of-lane state"
        );
        assert_eq!(frames[1], ones(t));
        assert_eq!(transitions[1], ones(t - 1));
        assert_eq!(continues[1][t - 2], 0.0, "arrival ends the episode too");
        assert_eq!(batch.rewards[..5], [0.0, 1.0, 2.0, 3.0, 0.0]);
        assert!(batch.rewards[5..t].iter().all(|&r| r == 0.0));
        // Padding repeats the last observation (step 4): pixel value 4/255.
        let pixel = |b: usize, i: usize| -> f32 {
            batch
                .images
                .get(b)
                .unwrap()
                .get(i)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()[0]
        };
        assert_eq!(pixel(0, 4), 4.0 / 255.0);
        assert_eq!(pixel(0, t - 1), 4.0 / 255.0);
    }

    #[test]
    fn terminal_windows_end_at_a_terminated_episodes_final_transition() {
        let config = WmConfig::smoke();
        let t = config.seq_len;
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let only_timeouts = dataset(config.tokenizer.image, &[(30, EndEvent::Timeout)]);
        let sampler = SequenceSampler::new(&only_timeouts, &config, None).unwrap();
        assert!(sampler.terminal_starts(4, &mut rng).is_empty());
        let episodes = [
            (40, EndEvent::Timeout),
            (5, EndEvent::OutOfLane),
            (50, EndEvent::Timeout),
            (t + 10, EndEvent::Collision),
        ];
        let d = dataset(config.tokenizer.image, &episodes);
        let sampler = SequenceSampler::new(&d, &config, None).unwrap();
        let starts = sampler.terminal_starts(200, &mut rng);
        assert_eq!(starts.len(), 200);
        // The short out-of-lane episode is one padded window; the collision's window ends on it.
        let collision_start = 40 + 5 + 50 + 10;
        assert!(
            starts.iter().all(|&s| s == 40 || s == collision_start),
            "{starts:?}"
        );
        let short = starts.iter().filter(|&&s| s == 40).count();
        assert!(
            (70..=130).contains(&short),
            "uniform over the 2 terminated episodes: {short}"
        );
        let batch = sampler
            .batch(&[40, collision_start], &config, &Device::Cpu)
            .unwrap();
        let continues = batch.continues.to_vec2::<f32>().unwrap();
        assert_eq!(continues[0][3], 0.0);
        assert_eq!(
            continues[1][t - 2],
            0.0,
            "the collision is the window's last transition"
        );
        assert!(continues[1][..t - 2].iter().all(|&c| c == 1.0));
    }
}
