//! Progress reports for long computations: an indicatif bar when stderr is a terminal, plain
//! lines otherwise (logs and CI).
//!
//! [`Progress`] is advanced by the workers themselves, each calling
//! [`Progress::finish_one`] when it finishes a unit of work. [`with_progress`] serves library
//! calls that report only through an `AtomicU64` counter (ope-envs' Monte Carlo ground truth):
//! for those a reporter thread reads the counter.

use std::io::IsTerminal;
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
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

/// Runs `work` while a reporter thread shows how far the counter it is given has got towards
/// `total`. Nothing is shown when `total < min_total`.
pub(crate) fn with_progress<T: Send>(
    label: &str,
    total: u64,
    min_total: u64,
    work: impl FnOnce(&AtomicU64) -> T + Send,
) -> T {
    let counter = AtomicU64::new(0);
    if total < min_total {
        return work(&counter);
    }
    let done = AtomicBool::new(false);
    std::thread::scope(|scope| {
        let reporter = scope.spawn(|| report(label, total, &counter, &done));
        let result = work(&counter);
        done.store(true, Ordering::Release);
        reporter
            .join()
            .expect("the progress reporter does not panic");
        result
    })
}

fn report(label: &str, total: u64, counter: &AtomicU64, done: &AtomicBool) {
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
        while !done.load(Ordering::Acquire) {
            bar.set_position(counter.load(Ordering::Relaxed).min(total));
            std::thread::sleep(Duration::from_millis(100));
        }
        bar.finish_and_clear();
    } else {
        // Plain lines, and only for a run that lasts: one per tenth once 2 s have passed.
        let start = std::time::Instant::now();
        let mut last_tenth = 0;
        while !done.load(Ordering::Acquire) {
            let finished = counter.load(Ordering::Relaxed).min(total);
            let tenth = finished * 10 / total.max(1);
            if tenth > last_tenth && start.elapsed() > Duration::from_secs(2) {
                // The label says what is counted (roll-outs, iterations).
                eprintln!(
                    "{label}: {finished}/{total} ({}%)",
                    finished * 100 / total.max(1)
                );
                last_tenth = tenth;
            }
            std::thread::sleep(Duration::from_millis(200));
        }
    }
}
