//! A progress line on stderr for long work: count, rate and time left, redrawn at most 4x a second.

use std::io::Write;
use std::time::{Duration, Instant};

pub struct Progress {
    what: &'static str,
    total: usize,
    start: Instant,
    last: Instant,
    /// Shown after the counts (e.g. the current loss).
    message: String,
    /// Work already done before this run (a resumed job): not counted in the rate.
    base: usize,
}

impl Progress {
    pub fn new(what: &'static str, total: usize) -> Self {
        let now = Instant::now();
        Self {
            what,
            total,
            start: now,
            last: now - Duration::from_secs(1),
            message: String::new(),
            base: 0,
        }
    }

    /// A progress line for a resumed job that had `done` of `total` finished already.
    pub fn resumed(what: &'static str, total: usize, done: usize) -> Self {
        Self {
            base: done,
            ..Self::new(what, total)
        }
    }

    /// Replaces the text shown after the counts from the next redraw on.
    pub fn set_message(&mut self, m: impl Into<String>) {
        self.message = m.into();
    }

    pub fn update(&mut self, done: usize) {
        if self.last.elapsed() < Duration::from_millis(250) && done < self.total {
            return;
        }
        self.last = Instant::now();
        let secs = self.start.elapsed().as_secs_f64().max(1e-9);
        let rate = done.saturating_sub(self.base) as f64 / secs;
        let eta = if rate > 0.0 {
            (self.total.saturating_sub(done)) as f64 / rate
        } else {
            f64::NAN
        };
        let width = 30;
        let filled = (width * done)
            .checked_div(self.total)
            .unwrap_or(width)
            .min(width);
        eprint!(
            "\r[{}{}] {done}/{} {} | {rate:.1}/s | elapsed {} | eta {}{}   ",
            "#".repeat(filled),
            "-".repeat(width - filled),
            self.total,
            self.what,
            hms(secs),
            if eta.is_finite() {
                hms(eta)
            } else {
                "?".into()
            },
            if self.message.is_empty() {
                String::new()
            } else {
                format!(" | {}", self.message)
            }
        );
        std::io::stderr().flush().ok();
    }

    pub fn finish(&mut self, done: usize) {
        self.last = Instant::now() - Duration::from_secs(1);
        self.update(done);
        eprintln!();
    }
}

fn hms(s: f64) -> String {
    let s = s.round() as u64;
    format!("{}:{:02}:{:02}", s / 3600, s / 60 % 60, s % 60)
}
