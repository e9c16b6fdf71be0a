//! Progress reports for long computations, advanced by the workers themselves: an indicatif bar
//! when stderr is a terminal, plain lines at every tenth otherwise (logs and CI), nothing for
//! short runs. No reporter thread: each worker adds its finished units as it finishes them.

use std::io::IsTerminal;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use indicatif::{ProgressBar, ProgressStyle};

/// The progress of one counted computation (roll-outs, iterations), shared by its workers.
pub struct Progress {
    label: String,
    total: u64,
    /// `None`: not shown (a short run).
    display: Option<Display>,
    finished: AtomicU64,
    started: Instant,
}

enum Display {
    Bar(ProgressBar),
    /// Plain lines: the last tenth printed.
    Lines(AtomicU64),
}

impl Progress {
    /// Progress towards `total` units, shown only when `total >= min_total`.
    pub fn new(label: &str, total: u64, min_total: u64) -> Self {
        let display = (total >= min_total).then(|| {
            if std::io::stderr().is_terminal() {
                let bar = ProgressBar::new(total);
                bar.set_style(
                    ProgressStyle::with_template(
                        "{msg} [{bar:40}] {pos}/{len} ({percent}%, {elapsed} elapsed, {eta} left)",
                    )
                    .expect("a valid template")
                    .progress_chars("=> "),
                );
                bar.set_message(label.to_owned());
                Display::Bar(bar)
            } else {
                Display::Lines(AtomicU64::new(0))
            }
        });
        Self {
            label: label.to_owned(),
            total,
            display,
            finished: AtomicU64::new(0),
            started: Instant::now(),
        }
    }

    /// Counts `n` more units as finished; called by the worker that finished them.
    pub fn advance(&self, n: u64) {
        let finished = (self.finished.fetch_add(n, Ordering::Relaxed) + n).min(self.total);
        match &self.display {
            None => {}
            Some(Display::Bar(bar)) => bar.inc(n),
            Some(Display::Lines(last_tenth)) => {
                // Only for a run that lasts: one line per tenth once 2 s have passed. The swap
                // makes exactly one worker print each tenth.
                let tenth = finished * 10 / self.total.max(1);
                if self.started.elapsed() > Duration::from_secs(2)
                    && last_tenth.fetch_max(tenth, Ordering::Relaxed) < tenth
                {
                    // The label says what is counted (roll-outs, iterations).
                    eprintln!(
                        "{}: {finished}/{} ({}%)",
                        self.label,
                        self.total,
                        finished * 100 / self.total.max(1)
                    );
                }
            }
        }
    }

    /// The units finished so far.
    pub fn finished(&self) -> u64 {
        self.finished.load(Ordering::Relaxed)
    }
}

impl Drop for Progress {
    fn drop(&mut self) {
        if let Some(Display::Bar(bar)) = &self.display {
            bar.finish_and_clear();
        }
    }
}

/// Runs `work` with a [`Progress`] towards `total` (shown when `total >= min_total`), cleared
/// when `work` returns.
pub fn with_progress<T>(
    label: &str,
    total: u64,
    min_total: u64,
    work: impl FnOnce(&Progress) -> T,
) -> T {
    let progress = Progress::new(label, total, min_total);
    work(&progress)
}
