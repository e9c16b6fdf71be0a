//! `cargo xtask reproduce`: the paper's experiments end to end (SPEC §7), with figures, a
//! report, resume after interruption, and sharding over machines (`cargo xtask merge`).
//!
//! Every trial is a pure function of its experiment's configuration and its seed, and is
//! written to its own file as soon as it finishes; aggregation reads the files in trial order.
//! So a resumed run, a sharded-then-merged run and an uninterrupted run give identical
//! `results.json`.

mod aggregate;
pub(crate) mod config;
mod figures;
mod report;
pub(crate) mod run;
mod store;

use std::collections::BTreeMap;
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use rayon::prelude::*;

use crate::domains::Loaded;
use config::{Experiment, GROUPS, Profile};
use run::TrialRecord;
use store::Shard;

/// Flags of `cargo xtask reproduce`.
#[derive(clap::Args)]
pub(crate) struct Args {
    /// Run only this experiment (repeatable): gridworld-pi1, gridworld-pi2,
    /// stochastic-gridworld, cartpole-swingup, acrobot, step-size, unbiasedness.
    #[arg(long = "only", value_name = "EXP")]
    only: Vec<String>,
    /// quick (minutes on 2 cores) or full (paper scale).
    #[arg(long, value_enum, default_value = "quick")]
    profile: Profile,
    /// Override the number of trials of every experiment.
    #[arg(long)]
    trials: Option<usize>,
    /// Override the number of iterations of every experiment.
    #[arg(long)]
    iterations: Option<usize>,
    /// Override the trajectories per iteration (for smoke tests; the paper's are 100 and 500).
    #[arg(long, hide = true)]
    batch_size: Option<usize>,
    /// Where results, figures and REPORT.md go.
    #[arg(long, default_value = "results")]
    out: PathBuf,
    /// Worker threads (default: all cores). Results do not depend on it.
    #[arg(long)]
    threads: Option<usize>,
    /// The seed every trial seed derives from.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Run only the trials t with t mod N = I, then stop; combine shards with
    /// `cargo xtask merge`.
    #[arg(long, value_name = "I/N")]
    shard: Option<Shard>,
}

/// Flags of `cargo xtask merge`.
#[derive(clap::Args)]
pub(crate) struct MergeArgs {
    /// Output folders of `cargo xtask reproduce --shard I/N` runs; the first receives the
    /// merged results.
    #[arg(required = true)]
    dirs: Vec<PathBuf>,
}

/// The experiments selected by the flags, with their overrides applied.
fn select(args: &Args) -> Result<Vec<Experiment>> {
    for group in &args.only {
        if !GROUPS.contains(&group.as_str()) {
            bail!(
                "unknown experiment {group:?}; expected one of {}",
                GROUPS.join(", ")
            );
        }
    }
    let mut selected: Vec<Experiment> = config::experiments(args.profile, args.seed)
        .into_iter()
        .filter(|e| args.only.is_empty() || args.only.iter().any(|g| config::in_group(e, g)))
        .collect();
    for experiment in &mut selected {
        if let Some(trials) = args.trials {
            experiment.trials = trials;
        }
        if let Some(iterations) = args.iterations {
            experiment.iterations = iterations;
        }
        if let Some(batch_size) = args.batch_size {
            experiment.batch_size = batch_size;
        }
        if experiment.trials < 2 || experiment.iterations < 1 || experiment.batch_size < 2 {
            bail!(
                "{}: need at least 2 trials, 1 iteration and 2 trajectories per iteration",
                experiment.name
            );
        }
    }
    Ok(selected)
}

/// An experiment ready to run: its configuration, environment and policy, and per method the
/// hash stored trials must carry.
struct Prepared {
    experiment: Experiment,
    setup: Loaded,
    hashes: Vec<u64>,
}

fn prepare(experiment: Experiment) -> Result<Prepared> {
    let (setup, bytes) = run::load(&experiment)?;
    let hashes = experiment
        .methods
        .iter()
        .map(|m| store::config_hash(&experiment, m, &bytes))
        .collect();
    Ok(Prepared {
        experiment,
        setup,
        hashes,
    })
}

/// Reports progress: a bar per experiment on a terminal, plain lines otherwise.
struct Progress {
    bars: Option<(indicatif::MultiProgress, Vec<indicatif::ProgressBar>)>,
    done: Vec<AtomicUsize>,
    totals: Vec<usize>,
    names: Vec<String>,
    started: Instant,
    last_line: Mutex<Instant>,
}

impl Progress {
    fn new(names: Vec<String>, totals: Vec<usize>) -> Self {
        let bars = std::io::stderr().is_terminal().then(|| {
            let multi = indicatif::MultiProgress::new();
            let style = indicatif::ProgressStyle::with_template(
                "{prefix:>28} [{bar:30}] {pos}/{len} trials, {eta} left",
            )
            .expect("a valid template")
            .progress_chars("=> ");
            let bars = names
                .iter()
                .zip(&totals)
                .map(|(name, &total)| {
                    let bar = multi.add(indicatif::ProgressBar::new(total as u64));
                    bar.set_style(style.clone());
                    bar.set_prefix(name.clone());
                    bar
                })
                .collect();
            (multi, bars)
        });
        Self {
            bars,
            done: totals.iter().map(|_| AtomicUsize::new(0)).collect(),
            totals,
            names,
            started: Instant::now(),
            last_line: Mutex::new(Instant::now()),
        }
    }

    fn finish_one(&self, experiment: usize) {
        let done = self.done[experiment].fetch_add(1, Ordering::Relaxed) + 1;
        match &self.bars {
            Some((_, bars)) => bars[experiment].inc(1),
            None => {
                let mut last = self.last_line.lock().expect("no panics while printing");
                if done == self.totals[experiment] || last.elapsed().as_secs_f64() > 5.0 {
                    *last = Instant::now();
                    eprintln!(
                        "[{:>6.1}s] {}: {done}/{} trials",
                        self.started.elapsed().as_secs_f64(),
                        self.names[experiment],
                        self.totals[experiment]
                    );
                }
            }
        }
    }
}

pub(crate) fn run(args: &Args) -> Result<()> {
    let started = Instant::now();
    let experiments = select(args)?;
    let mut pool = rayon::ThreadPoolBuilder::new();
    if let Some(threads) = args.threads {
        pool = pool.num_threads(threads);
    }
    let pool = pool.build().context("cannot start the worker threads")?;
    let loaded: Vec<Prepared> = experiments
        .into_iter()
        .map(prepare)
        .collect::<Result<_>>()?;
    for l in &loaded {
        store::save_config(&args.out, &l.experiment)?;
    }

    // Every (experiment, method, trial) of this shard that is not already stored.
    let mut pending = Vec::new();
    let mut totals = vec![0; loaded.len()];
    let mut reused = 0;
    for (e, l) in loaded.iter().enumerate() {
        for (m, method) in l.experiment.methods.iter().enumerate() {
            for trial in
                (0..l.experiment.trials).filter(|&t| args.shard.is_none_or(|s| s.contains(t)))
            {
                let path = store::trial_path(&args.out, &l.experiment.name, &method.key, trial);
                if store::load_trial(&path, l.hashes[m])?.is_some() {
                    reused += 1;
                } else {
                    pending.push((e, m, trial));
                    totals[e] += 1;
                }
            }
        }
    }
    if reused > 0 {
        eprintln!(
            "resuming: {reused} finished trials found in {}",
            args.out.display()
        );
    }
    let progress = Progress::new(
        loaded.iter().map(|l| l.experiment.name.clone()).collect(),
        totals,
    );
    pool.install(|| {
        pending.par_iter().try_for_each(|&(e, m, trial)| {
            let l = &loaded[e];
            let method = &l.experiment.methods[m];
            let record = run::run_trial(&l.setup, &l.experiment, method, trial, l.hashes[m])
                .with_context(|| {
                    format!("{} / {} / trial {trial}", l.experiment.name, method.key)
                })?;
            store::save_trial(&args.out, &record)?;
            progress.finish_one(e);
            Ok::<(), anyhow::Error>(())
        })
    })?;
    if let Some(shard) = args.shard {
        eprintln!(
            "shard {}/{} done in {:.1}s; combine the shard folders with `cargo xtask merge DIR...`",
            shard.index,
            shard.count,
            started.elapsed().as_secs_f64()
        );
        return Ok(());
    }
    let report = finish(&args.out, &loaded, &command_line())?;
    println!(
        "{} experiments in {:.1}s; report: {}",
        loaded.len(),
        started.elapsed().as_secs_f64(),
        report.display()
    );
    Ok(())
}

pub(crate) fn merge(args: &MergeArgs) -> Result<()> {
    let target = &args.dirs[0];
    let mut copied = 0;
    for source in &args.dirs[1..] {
        copied += store::merge_into(target, source)?;
    }
    // The experiments present in the target, in the order of the full list.
    let mut present = Vec::new();
    for entry in
        std::fs::read_dir(target).with_context(|| format!("cannot read {}", target.display()))?
    {
        let dir = entry?.path();
        if dir.join("config.json").is_file() {
            present.push(store::load_config(&dir)?);
        }
    }
    let order: Vec<String> = config::experiments(Profile::Quick, 0)
        .into_iter()
        .map(|e| e.name)
        .collect();
    present.sort_by_key(|e| {
        order
            .iter()
            .position(|n| *n == e.name)
            .unwrap_or(usize::MAX)
    });
    let loaded: Vec<Prepared> = present.into_iter().map(prepare).collect::<Result<_>>()?;
    let report = finish(target, &loaded, &command_line())?;
    println!("merged {copied} trial files; report: {}", report.display());
    Ok(())
}

/// Aggregates every experiment from its trial files, writes results, tables and figures, and
/// the report.
fn finish(out: &Path, loaded: &[Prepared], command: &str) -> Result<PathBuf> {
    let mut sections = Vec::new();
    for l in loaded {
        let experiment = &l.experiment;
        let mut trials: BTreeMap<String, Vec<TrialRecord>> = BTreeMap::new();
        for (m, method) in experiment.methods.iter().enumerate() {
            let mut records = Vec::with_capacity(experiment.trials);
            for trial in 0..experiment.trials {
                let path = store::trial_path(out, &experiment.name, &method.key, trial);
                let record = store::load_trial(&path, l.hashes[m])?.with_context(|| {
                    format!(
                        "{}: trial {trial} of {} is missing, or was run by another version of \
                         the code or configuration; run the remaining shards, or rerun \
                         `cargo xtask reproduce` with the same flags, at commit {}",
                        experiment.name,
                        method.key,
                        git_commit()
                    )
                })?;
                records.push(record);
            }
            trials.insert(method.key.clone(), records);
        }
        let truth = run::truth(&l.setup, experiment)?;
        let exact = if experiment.purpose == config::Purpose::Comparison {
            run::exact_baselines(&l.setup)?
        } else {
            None
        };
        let results = aggregate::aggregate(experiment, truth, exact, &trials)?;
        let dir = out.join(&experiment.name);
        report::write_tables(&dir, &results)?;
        figures::draw(&dir, &results)?;
        sections.push(report::section(&results));
    }
    let path = out.join("REPORT.md");
    let header = format!(
        "# Behavior policy search: reproduction report\n\n\
         Produced by `{command}` at commit `{}`.\n\n\
         MSE is the mean over trials of (estimate − ρ(πe))², with a 95% normal interval; \
         \"MSE / MC\" compares each method with on-policy Monte Carlo on paired trials (the same \
         seeds, so every method starts from the same first batch), with a 95% interval from the \
         delta method on the log-ratio. A method beat MC significantly when that interval lies \
         below 1. A trial that stopped early (see \"ended\") keeps its last estimate at the \
         later iterations.\n\n",
        git_commit()
    );
    store::write_atomically(&path, (header + &sections.concat()).as_bytes())?;
    Ok(path)
}

/// The command that is running, as a user would type it.
fn command_line() -> String {
    let args: Vec<String> = std::env::args().skip(1).collect();
    format!("cargo xtask {}", args.join(" "))
}

/// The current commit, with `-dirty` when the tree has uncommitted changes (computed once).
pub(crate) fn git_commit() -> String {
    static COMMIT: std::sync::OnceLock<String> = std::sync::OnceLock::new();
    COMMIT.get_or_init(read_git_commit).clone()
}

fn read_git_commit() -> String {
    let git = |args: &[&str]| {
        std::process::Command::new("git")
            .args(args)
            .current_dir(crate::domains::workspace_root())
            .output()
            .ok()
            .filter(|o| o.status.success())
            .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
    };
    match git(&["rev-parse", "--short=12", "HEAD"]) {
        Some(commit) => {
            let dirty = git(&["status", "--porcelain", "--untracked-files=no"])
                .is_some_and(|s| !s.is_empty());
            if dirty {
                format!("{commit}-dirty")
            } else {
                commit
            }
        }
        None => "unknown".into(),
    }
}
