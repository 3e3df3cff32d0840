//! A progress bar for long offline runs: on stderr, and only once a run has taken longer
//! than a second, so short runs and `--json` output stay clean.

use std::cell::Cell;
use std::time::{Duration, Instant};

/// Progress of a run of `total` units (steps, events).
pub struct Progress {
    bar: Option<indicatif::ProgressBar>,
    started: Instant,
    visible: Cell<bool>,
}

impl Progress {
    /// A bar for `total` units named `unit`; `quiet` hides it for good.
    pub fn new(total: u64, quiet: bool, unit: &str) -> Self {
        let bar = (!quiet).then(|| {
            let bar = indicatif::ProgressBar::with_draw_target(
                Some(total),
                indicatif::ProgressDrawTarget::hidden(),
            );
            let template = format!("{{bar:40}} {{pos}}/{{len}} {unit} ({{per_sec}}, eta {{eta}})");
            if let Ok(style) = indicatif::ProgressStyle::with_template(&template) {
                bar.set_style(style);
            }
            bar
        });
        Self { bar, started: Instant::now(), visible: Cell::new(false) }
    }

    /// Reports `position` units done (cheap: redraws every 256 units at most).
    pub fn tick(&self, position: u64) {
        let Some(bar) = &self.bar else { return };
        if !position.is_multiple_of(256) {
            return;
        }
        if !self.visible.get() && self.started.elapsed() > Duration::from_secs(1) {
            bar.set_draw_target(indicatif::ProgressDrawTarget::stderr());
            self.visible.set(true);
        }
        bar.set_position(position);
    }

    /// Removes the bar.
    pub fn finish(&self) {
        if let Some(bar) = &self.bar {
            bar.finish_and_clear();
        }
    }
}
