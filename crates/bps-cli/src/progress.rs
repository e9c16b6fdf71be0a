//! Progress reports for long computations that count their work in an `AtomicU64` (ope-envs'
//! Monte Carlo ground truth): a reporter thread shows an indicatif bar when stderr is a
//! terminal, plain lines at every tenth otherwise (logs and CI), nothing for short runs.

use std::io::IsTerminal;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Duration;

use indicatif::{ProgressBar, ProgressStyle};

/// Runs `work` while a reporter thread shows how far the counter it is given has got towards
/// `total`. Nothing is shown when `total < min_total`.
pub fn with_progress<T: Send>(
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
        // The reporter waits with `park_timeout`: wake it now rather than after its interval,
        // which would add up to 200 ms to every run.
        reporter.thread().unpark();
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
            std::thread::park_timeout(Duration::from_millis(100));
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
            std::thread::park_timeout(Duration::from_millis(200));
        }
    }
}
