//! Progress reports for long computations: an indicatif bar when stderr is a terminal, plain
//! lines otherwise (logs and CI).
//!
//! [`Progress`] is advanced by the workers themselves, each calling
//! [`Progress::finish_one`] when it finishes a unit of work; [`with_progress`] (the command
//! line's) does the same for one counted computation, such as the Monte Carlo ground truth.

use std::io::IsTerminal;
use std::sync::Mutex;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use indicatif::{MultiProgress, ProgressBar, ProgressStyle};

/// One task shown by a [`Progress`].
pub(crate) struct Task {
    /// Its name, at the start of its bar or line.
    pub(crate) name: String,
    /// The units of work it has.
    pub(crate) total: u64,
    /// The units already done before this run (a resumed run).
    pub(crate) done: u64,
    /// What a unit is made of, shown after the count in plain lines (`3 methods × 40 trials`).
    pub(crate) detail: String,
}

/// The progress of several tasks, advanced from the worker threads: a bar per task on a
/// terminal, otherwise a plain line per task at most every 5 s and when it completes.
pub(crate) struct Progress {
    bars: Option<(MultiProgress, Vec<ProgressBar>)>,
    tasks: Vec<Task>,
    done: Vec<AtomicU64>,
    unit: &'static str,
    started: Instant,
    last_line: Mutex<Instant>,
}

impl Progress {
    /// Shows `tasks`, counting in `unit`s (a plural noun: `runs`, `roll-outs`).
    pub(crate) fn new(unit: &'static str, tasks: Vec<Task>) -> Self {
        let bars = std::io::stderr().is_terminal().then(|| {
            let multi = MultiProgress::new();
            let template =
                format!("{{prefix:>32}} [{{bar:30}}] {{pos}}/{{len}} {unit}, {{eta}} left");
            let style = ProgressStyle::with_template(&template)
                .expect("a valid template")
                .progress_chars("=> ");
            let bars = tasks
                .iter()
                .map(|task| {
                    let bar = multi.add(ProgressBar::new(task.total).with_position(task.done));
                    bar.set_style(style.clone());
                    bar.set_prefix(task.name.clone());
                    bar
                })
                .collect();
            (multi, bars)
        });
        Self {
            bars,
            done: tasks.iter().map(|t| AtomicU64::new(t.done)).collect(),
            tasks,
            unit,
            started: Instant::now(),
            last_line: Mutex::new(Instant::now()),
        }
    }

    /// Counts one more unit of task `task` as done; called by the worker that did it.
    pub(crate) fn finish_one(&self, task: usize) {
        let done = self.done[task].fetch_add(1, Ordering::Relaxed) + 1;
        if let Some((_, bars)) = &self.bars {
            bars[task].inc(1);
            return;
        }
        let info = &self.tasks[task];
        // A poisoned lock only means another worker panicked while printing: keep reporting.
        let mut last = self.last_line.lock().unwrap_or_else(|e| e.into_inner());
        if done == info.total || last.elapsed() > Duration::from_secs(5) {
            *last = Instant::now();
            eprintln!(
                "[{:>6.1}s] {}: {done}/{} {} ({})",
                self.started.elapsed().as_secs_f64(),
                info.name,
                info.total,
                self.unit,
                info.detail
            );
        }
    }
}

/// One counter's progress, for single runs (`bpg`, `ground-truth`): the CLI's own.
pub(crate) use bps_cli::progress::with_progress;
