//! The one-line progress bar with rate and ETA that the long-running commands draw on stderr.

use std::io::Write;
use std::time::Instant;

/// A one-line progress bar with rate and ETA on stderr.
pub struct Progress {
    label: String,
    total: usize,
    start: Instant,
    last: Instant,
}

impl Progress {
    pub fn new(label: &str, total: usize) -> Self {
        let now = Instant::now();
        Self {
            label: label.into(),
            total,
            start: now,
            last: now,
        }
    }

    pub fn tick(&mut self, done: usize, extra: &str) {
        let now = Instant::now();
        if done < self.total && now.duration_since(self.last).as_secs_f64() < 0.5 {
            return;
        }
        self.last = now;
        let elapsed = now.duration_since(self.start).as_secs_f64();
        let rate = done as f64 / elapsed.max(1e-9);
        let eta = (self.total - done.min(self.total)) as f64 / rate.max(1e-9);
        let width = 30;
        let filled = (width * done / self.total.max(1)).min(width);
        eprint!(
            "\r{} [{}{}] {done}/{} {:.1}/s ETA {:.0}s {extra}   ",
            self.label,
            "#".repeat(filled),
            "-".repeat(width - filled),
            self.total,
            rate,
            eta
        );
        if done >= self.total {
            eprintln!();
        }
        let _ = std::io::stderr().flush();
    }

    pub fn elapsed(&self) -> f64 {
        self.start.elapsed().as_secs_f64()
    }
}
