//! The demo's imagination score: each imagined BEV frame against what really happened.
//!
//! At tick t the world model imagines frames for steps t+1 … t+H from the context up to (o_t,
//! a_t). When tick t+k's real BEV arrives, frame k of tick t's strip is scored against it with
//! the PSNR of `metrics::image` (pixels in [0, 1], as `results/wm/`). Each tick thus gets up to
//! H figures, one per look-ahead k, and the episode a running mean over every frame scored so
//! far. Unlike `results/wm/`'s open-loop figures, which imagine with the logged actions, the
//! demo's strips act with the actor inside imagination (or hold the driver's last action), so
//! they also pay for the imagined actions departing from the real ones.

use std::collections::VecDeque;

use serde::{Deserialize, Serialize};

use crate::metrics::image::psnr_u8;

/// This tick's figures.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ImaginationReadout {
    /// PSNR (dB) of the frame imagined k steps ago for this moment, k = 1 … H (index k − 1);
    /// `None` where no strip from that tick exists yet (the first H ticks).
    pub psnr_by_lookahead: Vec<Option<f64>>,
    /// Mean PSNR (dB) over every frame scored in this episode, and how many that is.
    pub running_psnr: Option<f64>,
    pub frames_scored: usize,
}

/// The strips of the last H ticks and the episode's running sums.
#[derive(Clone, Debug, Default)]
pub struct ImaginationScore {
    horizon: usize,
    /// Newest last: `strips[len − k]` is the strip imagined k ticks ago.
    strips: VecDeque<Vec<Vec<u8>>>,
    sum_db: f64,
    frames_scored: usize,
}

impl ImaginationScore {
    pub fn new(horizon: usize) -> Self {
        Self {
            horizon,
            strips: VecDeque::with_capacity(horizon + 1),
            sum_db: 0.0,
            frames_scored: 0,
        }
    }

    /// Scores the strips of earlier ticks against this tick's real frame, then keeps this
    /// tick's strip for the ticks to come.
    pub fn tick(&mut self, real: &[u8], strip: Vec<Vec<u8>>) -> Result<ImaginationReadout, String> {
        let mut psnr_by_lookahead = vec![None; self.horizon];
        for (k, slot) in (1..=self.horizon).zip(psnr_by_lookahead.iter_mut()) {
            let Some(frame) = self
                .strips
                .len()
                .checked_sub(k)
                .and_then(|i| self.strips[i].get(k - 1))
            else {
                continue;
            };
            let db = psnr_u8(frame, real)?;
            self.sum_db += db;
            self.frames_scored += 1;
            *slot = Some(db);
        }
        if self.horizon > 0 {
            self.strips.push_back(strip);
            if self.strips.len() > self.horizon {
                self.strips.pop_front();
            }
        }
        Ok(ImaginationReadout {
            psnr_by_lookahead,
            running_psnr: self.running_psnr(),
            frames_scored: self.frames_scored,
        })
    }

    pub fn running_psnr(&self) -> Option<f64> {
        (self.frames_scored > 0).then(|| self.sum_db / self.frames_scored as f64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 1-pixel "frame" of value v.
    fn frame(v: u8) -> Vec<u8> {
        vec![v; 3]
    }

    #[test]
    fn each_frame_meets_the_real_frame_k_ticks_later() {
        let mut score = ImaginationScore::new(3);
        // The real frames are 0, 10, 20, …; at tick t the strip imagines t+1 … t+3 exactly,
        // except that frame k = 2 is off by 51 (0.2: 13.98 dB).
        let strip = |t: u8| {
            vec![
                frame(10 * (t + 1)),
                frame(10 * (t + 2) + 51),
                frame(10 * (t + 3)),
            ]
        };
        let first = score.tick(&frame(0), strip(0)).unwrap();
        assert_eq!(first.psnr_by_lookahead, vec![None, None, None]);
        assert_eq!(first.running_psnr, None);
        let second = score.tick(&frame(10), strip(1)).unwrap();
        assert_eq!(second.psnr_by_lookahead, vec![Some(100.0), None, None]);
        let third = score.tick(&frame(20), strip(2)).unwrap();
        let off = third.psnr_by_lookahead[1].unwrap();
        assert!((off - 13.979_400_086_720_377).abs() < 1e-9, "{off}");
        let fourth = score.tick(&frame(30), strip(3)).unwrap();
        assert_eq!(fourth.frames_scored, 1 + 2 + 3);
        // Four exact frames (100 dB, the cap) and two off ones.
        let mean = fourth.running_psnr.unwrap();
        assert!(
            (mean - (4.0 * 100.0 + 2.0 * off) / 6.0).abs() < 1e-9,
            "{mean}"
        );
    }

    #[test]
    fn mismatched_frames_are_an_error() {
        let mut score = ImaginationScore::new(1);
        score.tick(&frame(0), vec![vec![0; 6]]).unwrap();
        assert!(score
            .tick(&frame(0), vec![])
            .unwrap_err()
            .contains("6 and 3"));
    }
}
