//! `cargo xtask reproduce`: the paper's experiments end to end (SPEC §7), with figures, a
//! report, resume after interruption, and sharding over machines (`cargo xtask merge`).
//!
//! Every trial is a pure function of its experiment's configuration and its seed, and is
//! written to its own file as soon as it finishes; aggregation reads the files in trial order.
//! So a resumed run, a sharded-then-merged run and an uninterrupted run give identical
//! `results.json`.
//!
//! Finished work is never replaced unasked. Everything a run needs (the policies, the ground
//! truths, the stored configurations and every trial file already in `--out`) is checked before
//! the first trial starts: trials of another configuration or another version of the code, and
//! trial files that do not match their place, stop the run with their paths unless `--force`
//! is given. `REPORT.md` covers every complete experiment in the folder.

mod aggregate;
pub(crate) mod config;
mod figures;
mod merge;
mod report;
pub(crate) mod run;
mod store;

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use rayon::prelude::*;

use crate::domains::Loaded;
use crate::progress::{Progress, Task};
use config::{Experiment, GROUPS, Profile};
use run::{ExactBaselines, TrialRecord, Truth};
use store::{ExpectedTrial, Shard, StoredConfig, StoredTrial};

pub(crate) use merge::{MergeArgs, merge};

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
    /// Where results, figures and REPORT.md go. One folder holds one configuration of each
    /// experiment; REPORT.md covers every experiment in it.
    #[arg(long, default_value = "results")]
    out: PathBuf,
    /// Worker threads, at least 1 (default and at most: the machine's CPUs). Results do not
    /// depend on it.
    #[arg(long, value_name = "N", value_parser = parse_threads)]
    threads: Option<usize>,
    /// The seed every trial seed derives from.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Run only the trials t with t mod N = I, then stop; combine shards with
    /// `cargo xtask merge`.
    #[arg(long, value_name = "I/N")]
    shard: Option<Shard>,
    /// Replace what is in the way in --out: delete an experiment's folder whose trials were run
    /// with another configuration or version of the code, and rerun trial files that do not
    /// match their configuration.
    #[arg(long)]
    force: bool,
}

fn parse_threads(text: &str) -> Result<usize, String> {
    match text.parse::<usize>() {
        Ok(0) => Err("must be at least 1 (leave --threads out to use every CPU)".into()),
        Ok(n) => Ok(n),
        Err(_) => Err(format!("expected a number of worker threads, got {text:?}")),
    }
}

/// "1 experiment", "2 experiments".
pub(crate) fn count(n: usize, noun: &str) -> String {
    if n == 1 {
        format!("1 {noun}")
    } else {
        format!("{n} {noun}s")
    }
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
        // The report reads every trial's per-iteration series (six numbers each) at once.
        let series = experiment.trials as f64
            * experiment.methods.len() as f64
            * experiment.iterations as f64
            * 48.0;
        bps_cli::args::check_memory(
            &format!(
                "{}: {} trials of {} methods × {} iterations (--trials, --iterations)",
                experiment.name,
                experiment.trials,
                experiment.methods.len(),
                experiment.iterations
            ),
            series,
        )?;
    }
    Ok(selected)
}

/// An experiment ready to run or report: its configuration, environment and policy, what its
/// trials must carry (per method, the hash), and what the report needs (truth, exact MSEs).
struct Prepared {
    experiment: Experiment,
    setup: Loaded,
    /// The configuration its trials carry (this code's, or a stored one's).
    stored: StoredConfig,
    hashes: Vec<u64>,
    truth: Truth,
    exact: Option<ExactBaselines>,
    initial_state: Option<ope_envs::InitialStateShare>,
}

/// Loads `experiment`'s policy and ground truth (and, with `with_exact`, the exact MSEs of the
/// tabular comparisons), for trials of `code_version`.
fn prepare(
    experiment: Experiment,
    code_version: &str,
    commit: &str,
    with_exact: bool,
) -> Result<Prepared> {
    let name = experiment.name.clone();
    let (setup, bytes) = run::load(&experiment).with_context(|| format!("{name}: the policy"))?;
    // One batch per worker thread is held at once; at least one.
    bps_cli::args::check_memory(
        &format!(
            "{name}: a batch of {} trajectories (--batch-size) of up to {} steps",
            experiment.batch_size,
            setup.horizon()
        ),
        experiment.batch_size as f64 * setup.horizon() as f64 * 64.0,
    )?;
    let policy_hash = config::fnv1a(&bytes);
    let hashes = experiment
        .methods
        .iter()
        .map(|m| store::config_hash(&experiment, m, policy_hash, code_version))
        .collect();
    let truth = run::truth(&setup, &experiment)
        .with_context(|| format!("{name}: the ground truth the report needs"))?;
    let exact = if with_exact && experiment.purpose == config::Purpose::Comparison {
        run::exact_baselines(&setup).with_context(|| format!("{name}: the exact MSEs"))?
    } else {
        None
    };
    let initial_state = if with_exact {
        run::initial_state_share(&setup, &experiment)
            .with_context(|| format!("{name}: the initial state's share of the variance"))?
    } else {
        None
    };
    Ok(Prepared {
        stored: StoredConfig {
            experiment: experiment.clone(),
            code_version: code_version.to_owned(),
            commit: commit.to_owned(),
            policy_hash: format!("{policy_hash:016x}"),
            shards: Vec::new(),
        },
        experiment,
        setup,
        hashes,
        truth,
        exact,
        initial_state,
    })
}

impl Prepared {
    /// The path of trial `trial` of method `m` in `out`, and what it holds.
    fn check(&self, out: &Path, m: usize, trial: usize) -> (PathBuf, StoredTrial) {
        let method = &self.experiment.methods[m];
        let path = store::trial_path(out, &self.experiment.name, &method.key, trial);
        let expected = ExpectedTrial {
            experiment: &self.experiment,
            method,
            trial,
            config_hash: self.hashes[m],
        };
        let state = store::check_trial(&path, &expected);
        (path, state)
    }

    /// Every trial of every method, in order.
    fn units(&self) -> impl Iterator<Item = (usize, usize)> + '_ {
        (0..self.experiment.methods.len())
            .flat_map(move |m| (0..self.experiment.trials).map(move |t| (m, t)))
    }
}

/// The first line of every `REPORT.md` this command writes; a file that starts otherwise is
/// the user's and is not replaced.
const REPORT_TITLE: &str = "# Behavior policy search: reproduction report";

fn check_report_is_ours(out: &Path) -> Result<()> {
    let path = out.join("REPORT.md");
    match std::fs::read_to_string(&path) {
        Ok(text) if !text.starts_with(REPORT_TITLE) => bail!(
            "{} was not written by cargo xtask reproduce; it is left as it is and nothing was \
             run: choose another --out",
            path.display()
        ),
        _ => Ok(()),
    }
}

/// What the output folder holds besides this run's trials: the experiments whose trials
/// `--force` replaces, and (for a report) the other complete experiments and notes on the rest.
#[derive(Default)]
struct Survey {
    replace: Vec<String>,
    others: Vec<Prepared>,
    notes: Vec<String>,
}

/// Compares the folder's stored configurations with the selected ones, before anything runs.
fn survey(out: &Path, selected: &[Prepared], force: bool, with_report: bool) -> Result<Survey> {
    if with_report {
        check_report_is_ours(out)?;
    }
    let present = store::experiments_in(out)?;
    let mut survey = Survey::default();
    let conflicts = conflicts(out, selected, &present, force, &mut survey.replace)?;
    if !conflicts.is_empty() {
        bail!(
            "finished results are never replaced unasked, and nothing was run.\n{}\nRun this \
             configuration with another --out, or pass --force to delete those experiments' \
             folders and run them anew.",
            conflicts.join("\n")
        );
    }
    if with_report {
        let others = present
            .into_iter()
            .filter(|(name, _)| !selected.iter().any(|p| p.experiment.name == *name));
        for (name, stored) in others {
            match reportable(out, stored) {
                Ok((prepared, note)) => {
                    survey.others.push(prepared);
                    survey.notes.extend(note);
                }
                Err(reason) => {
                    let reason = format!("{reason:#}");
                    let reason = reason.strip_prefix(&format!("{name}: ")).unwrap_or(&reason);
                    survey
                        .notes
                        .push(format!("{name} is not in this report: {reason}"));
                }
            }
        }
    }
    Ok(survey)
}

/// The selected experiments whose folder holds trials of another configuration: each as a
/// message naming the folder and the differences, or (with `force`) in `replace`.
fn conflicts(
    out: &Path,
    selected: &[Prepared],
    present: &BTreeMap<String, Result<StoredConfig>>,
    force: bool,
    replace: &mut Vec<String>,
) -> Result<Vec<String>> {
    let mut conflicts = Vec::new();
    for p in selected {
        let name = &p.experiment.name;
        let dir = store::experiment_dir(out, name);
        let differences = match present.get(name) {
            Some(Ok(stored)) => {
                store::differences(stored, &p.stored, "in the folder", "in this run")
            }
            // A damaged config.json says nothing about the trials: each records the
            // configuration it was run with, so they are checked one by one (`plan`) instead.
            Some(Err(error)) if !force => bail!(
                "{}/config.json is damaged ({error:#}); it and the {} beside it are left as \
                 they are, and nothing was run. To keep those trials, delete config.json and run \
                 again: each trial file records the configuration it was run with and is reused \
                 only if it matches this run (config.json is then written anew).",
                dir.display(),
                count(store::count_trial_files(out, name), "trial file")
            ),
            Some(Err(_)) => Vec::new(),
            None if dir.join("trials").is_dir() => {
                let files = store::count_trial_files(out, name);
                if files > 0 {
                    eprintln!(
                        "note: {} has no config.json; its {} are checked one by one against \
                         this run's configuration and reused where they match",
                        dir.display(),
                        count(files, "trial file")
                    );
                }
                Vec::new()
            }
            None if std::fs::read_dir(&dir).is_ok_and(|mut d| d.next().is_some()) => bail!(
                "{} exists but is not an experiment folder of cargo xtask reproduce (it has \
                 neither a config.json nor a trials folder); it is left as it is and nothing \
                 was run: choose another --out",
                dir.display()
            ),
            None => Vec::new(),
        };
        let files = store::count_trial_files(out, name);
        if differences.is_empty() || files == 0 {
            continue;
        }
        if force {
            replace.push(name.clone());
        } else {
            conflicts.push(store::list(
                &format!(
                    "{} holds {} of another configuration:",
                    dir.display(),
                    count(files, "trial file")
                ),
                &differences,
                usize::MAX,
            ));
        }
    }
    Ok(conflicts)
}

/// An experiment of the folder that this run does not select, ready to report if all its
/// trials are there, with a note when they were run by another version of the code.
fn reportable(out: &Path, stored: Result<StoredConfig>) -> Result<(Prepared, Option<String>)> {
    let stored = stored?;
    let mut prepared = prepare_stored(&stored)?;
    let mut missing = 0;
    for (m, t) in prepared.units() {
        match prepared.check(out, m, t) {
            (_, StoredTrial::Finished(_)) => {}
            (_, StoredTrial::Missing) => missing += 1,
            (path, StoredTrial::Unusable(reason)) => bail!("{} {reason}", path.display()),
        }
    }
    if missing > 0 {
        bail!(
            "{missing} of its {} {} missing; finish them by running again the command \
             that started it (it resumes), or by merging its shards",
            count(prepared.units().count(), "run"),
            if missing == 1 { "is" } else { "are" }
        );
    }
    let note = other_code_note(&stored)?;
    prepared.stored = stored;
    Ok((prepared, note))
}

/// Prepares a stored experiment for its report, refusing one whose evaluation policy's file
/// has changed since its trials ran (the truth would not be theirs).
fn prepare_stored(stored: &StoredConfig) -> Result<Prepared> {
    let prepared = prepare(
        stored.experiment.clone(),
        &stored.code_version,
        &stored.commit,
        true,
    )?;
    if prepared.stored.policy_hash != stored.policy_hash {
        bail!("its evaluation policy's file has changed since its trials ran");
    }
    Ok(prepared)
}

/// A note for the report when a stored experiment's trials were run by another version of
/// the code.
fn other_code_note(stored: &StoredConfig) -> Result<Option<String>> {
    Ok((stored.code_version != store::code_version()?).then(|| {
        format!(
            "{}: its trials were run by another version of the code (code version {} at \
             commit {})",
            stored.experiment.name, stored.code_version, stored.commit
        )
    }))
}

/// What a run will do: the (experiment, method, trial) runs it needs, and per experiment a
/// progress task counting the runs of this shard and those already finished.
struct Plan {
    pending: Vec<(usize, usize, usize)>,
    tasks: Vec<Task>,
}

/// The trial runs this shard needs, with those already finished counted per experiment;
/// refuses, naming them, trial files that do not match their configuration (unless `--force`).
fn plan(
    out: &Path,
    selected: &[Prepared],
    survey: &Survey,
    shard: Option<Shard>,
    force: bool,
) -> Result<Plan> {
    let mut pending = Vec::new();
    let mut problems = Vec::new();
    let mut tasks = Vec::new();
    for (e, p) in selected.iter().enumerate() {
        let replaced = survey.replace.contains(&p.experiment.name);
        let mut task = Task {
            name: p.experiment.name.clone(),
            total: 0,
            done: 0,
            detail: String::new(),
        };
        let mut shard_trials = 0;
        for (m, trial) in p
            .units()
            .filter(|&(_, t)| shard.is_none_or(|s| s.contains(t)))
        {
            shard_trials += usize::from(m == 0);
            task.total += 1;
            let (path, state) = if replaced {
                (PathBuf::new(), StoredTrial::Missing)
            } else {
                p.check(out, m, trial)
            };
            match state {
                StoredTrial::Finished(_) => task.done += 1,
                StoredTrial::Missing => pending.push((e, m, trial)),
                StoredTrial::Unusable(_) if force => pending.push((e, m, trial)),
                StoredTrial::Unusable(reason) => {
                    problems.push(format!("{} {reason}", path.display()));
                }
            }
        }
        task.detail = format!(
            "{} × {}",
            count(p.experiment.methods.len(), "method"),
            count(shard_trials, "trial")
        );
        tasks.push(task);
    }
    if !problems.is_empty() {
        bail!(
            "{}\nThey are left as they are, and nothing was run. Move them away, or pass --force \
             to run those trials again and replace the files.",
            store::list(
                &if problems.len() == 1 {
                    "1 trial file is not a finished trial of this configuration:".to_owned()
                } else {
                    format!(
                        "{} trial files are not finished trials of this configuration:",
                        problems.len()
                    )
                },
                &problems,
                10
            )
        );
    }
    Ok(Plan { pending, tasks })
}

/// Refuses a shard that holds no trial of any selected experiment; names the experiments it
/// holds none of.
fn check_shard(shard: Shard, selected: &[Prepared]) -> Result<()> {
    let most = selected
        .iter()
        .map(|p| p.experiment.trials)
        .max()
        .unwrap_or(0);
    if shard.index >= most {
        bail!(
            "--shard {shard} selects no trial: trial t belongs to shard t mod {}, and the \
             selected experiments have at most {}, so shards {most}/{} and above are empty; \
             split them into at most {most} shards",
            shard.count,
            count(most, "trial"),
            shard.count
        );
    }
    for p in selected
        .iter()
        .filter(|p| p.experiment.trials <= shard.index)
    {
        eprintln!(
            "note: shard {shard} holds no trial of {} ({})",
            p.experiment.name,
            count(p.experiment.trials, "trial")
        );
    }
    Ok(())
}

/// Deletes the folders `--force` replaces, and records each selected experiment's
/// configuration (with the shards run into it).
fn write_configs(
    out: &Path,
    selected: &[Prepared],
    survey: &Survey,
    shard: Option<Shard>,
) -> Result<()> {
    for name in &survey.replace {
        let dir = store::experiment_dir(out, name);
        std::fs::remove_dir_all(&dir)
            .with_context(|| format!("cannot delete {}", dir.display()))?;
        eprintln!(
            "--force: deleted {} (trials of another configuration)",
            dir.display()
        );
    }
    for p in selected {
        let mut config = p.stored.clone();
        if let Some(shard) = shard {
            let earlier = store::load_config(&store::experiment_dir(out, &p.experiment.name))
                .ok()
                .flatten()
                .filter(|stored| store::differences(stored, &config, "", "").is_empty());
            let mut shards: BTreeSet<Shard> = earlier
                .map(|s| s.shards)
                .unwrap_or_default()
                .into_iter()
                .collect();
            shards.insert(shard);
            config.shards = shards.into_iter().collect();
        }
        store::save_config(out, &config)?;
    }
    Ok(())
}

pub(crate) fn run(args: &Args) -> Result<()> {
    let started = Instant::now();
    let experiments = select(args)?;
    let pool = bps_cli::args::thread_pool(args.threads)?;
    let code_version = store::code_version()?;
    let commit = git_commit();
    let with_report = args.shard.is_none();
    let selected: Vec<Prepared> = experiments
        .into_iter()
        .map(|e| prepare(e, code_version, &commit, with_report))
        .collect::<Result<_>>()?;
    if let Some(shard) = args.shard {
        check_shard(shard, &selected)?;
    }
    let survey = survey(&args.out, &selected, args.force, with_report)?;
    let Plan { pending, tasks } = plan(&args.out, &selected, &survey, args.shard, args.force)?;
    write_configs(&args.out, &selected, &survey, args.shard)?;
    let finished: u64 = tasks.iter().map(|t| t.done).sum();
    let runs = count(tasks.iter().map(|t| t.total as usize).sum(), "run");
    if pending.is_empty() {
        eprintln!(
            "all {runs} (method × trial) already finished in {}",
            args.out.display()
        );
    } else if finished > 0 {
        eprintln!(
            "resuming: {finished} of {runs} (method × trial) already finished in {}",
            args.out.display()
        );
    }
    let progress = Progress::new("runs", tasks);
    pool.install(|| {
        pending.par_iter().try_for_each(|&(e, m, trial)| {
            let p = &selected[e];
            let method = &p.experiment.methods[m];
            let record = run::run_trial(&p.setup, &p.experiment, method, trial, p.hashes[m])
                .with_context(|| {
                    format!("{} / {} / trial {trial}", p.experiment.name, method.key)
                })?;
            store::save_trial(&args.out, &record)?;
            progress.finish_one(e);
            Ok::<(), anyhow::Error>(())
        })
    })?;
    if let Some(shard) = args.shard {
        eprintln!(
            "shard {shard} done in {:.1}s ({} this time); combine the shard folders with \
             `cargo xtask merge DIR...`",
            started.elapsed().as_secs_f64(),
            count(pending.len(), "run"),
        );
        return Ok(());
    }
    let ran = selected.len();
    let reported: Vec<Prepared> = selected.into_iter().chain(survey.others).collect();
    let report = finish(&args.out, reported, &survey.notes, &command_line())?;
    bps_cli::outln!(
        "{} in {:.1}s; report{}: {}",
        count(ran, "experiment"),
        started.elapsed().as_secs_f64(),
        if report.experiments > ran {
            format!(
                " (all {} in the folder)",
                count(report.experiments, "experiment")
            )
        } else {
            String::new()
        },
        report.path.display()
    )?;
    Ok(())
}

/// Where `finish` wrote the report, and how many experiments it covers.
struct Written {
    path: PathBuf,
    experiments: usize,
}

/// The position of an experiment in the report: the order of the full list, then by name.
fn report_order(name: &str) -> (usize, String) {
    let order = config::experiments(Profile::Quick, 0);
    let position = order.iter().position(|e| e.name == name);
    (position.unwrap_or(usize::MAX), name.to_owned())
}

/// Aggregates every experiment from its trial files, writes results, tables and figures, and
/// the report, which lists `notes` (experiments left out, trials of other code) first.
fn finish(
    out: &Path,
    mut reported: Vec<Prepared>,
    notes: &[String],
    command: &str,
) -> Result<Written> {
    reported.sort_by_key(|p| report_order(&p.experiment.name));
    for note in notes {
        eprintln!("note: {note}");
    }
    let mut sections = Vec::new();
    let mut commits = BTreeSet::new();
    for p in &reported {
        let experiment = &p.experiment;
        let mut trials: BTreeMap<String, Vec<TrialRecord>> = BTreeMap::new();
        for (m, trial) in p.units() {
            let record = match p.check(out, m, trial) {
                (_, StoredTrial::Finished(record)) => *record,
                (path, StoredTrial::Missing) => bail!("{} is missing", path.display()),
                (path, StoredTrial::Unusable(reason)) => bail!("{} {reason}", path.display()),
            };
            commits.insert(record.commit.clone());
            let key = &experiment.methods[m].key;
            trials.entry(key.clone()).or_default().push(record);
        }
        let results = aggregate::aggregate(experiment, p.truth, p.exact, p.initial_state, &trials)?;
        let dir = store::experiment_dir(out, &experiment.name);
        report::write_tables(&dir, &results)?;
        figures::draw(&dir, &results)?;
        sections.push(report::section(&results));
    }
    let path = out.join("REPORT.md");
    let commits: Vec<String> = commits.into_iter().collect();
    let mut header = format!(
        "{REPORT_TITLE}\n\n\
         Produced by `{command}` at commit `{}` (code version `{}`), from trials run at \
         commit{} `{}`. It covers {} of `{}`.\n\n",
        git_commit(),
        store::code_version()?,
        if commits.len() == 1 { "" } else { "s" },
        commits.join("`, `"),
        count(reported.len(), "experiment"),
        out.display()
    );
    if !notes.is_empty() {
        header.push_str("Notes on the folder:\n\n");
        for note in notes {
            header.push_str(&format!("- {note}\n"));
        }
        header.push('\n');
    }
    header.push_str(report::MEASURES);
    store::write_atomically(&path, (header + &sections.concat()).as_bytes())?;
    Ok(Written {
        path,
        experiments: reported.len(),
    })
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
