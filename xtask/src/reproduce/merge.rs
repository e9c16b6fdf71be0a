//! `cargo xtask merge DIR...`: combines the output folders of `reproduce --shard I/N` runs into
//! the first one. Everything is checked before anything is copied: the folders hold the same
//! experiments with the same configuration and version of the code, split by the same N; every
//! trial file is a finished trial of its configuration, and each trial is in at least one
//! folder (the same result wherever it is in several).

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};

use super::store::{self, Shard, StoredConfig, StoredTrial};
use super::{
    Prepared, check_report_is_ours, command_line, count, finish, other_code_note, prepare_stored,
};

/// Flags of `cargo xtask merge`.
#[derive(clap::Args)]
pub(crate) struct MergeArgs {
    /// Output folders of `cargo xtask reproduce --shard I/N` runs; the first receives the
    /// merged results. A folder named twice counts once.
    #[arg(required = true)]
    dirs: Vec<PathBuf>,
}

pub(crate) fn merge(args: &MergeArgs) -> Result<()> {
    let dirs = distinct(&args.dirs)?;
    let target = &dirs[0];
    check_report_is_ours(target)?;
    let folders = dirs
        .iter()
        .map(|dir| read_folder(dir))
        .collect::<Result<Vec<_>>>()?;
    check_same_experiments(&dirs, &folders)?;
    check_same_configurations(&dirs, &folders)?;
    let shard_count = check_shard_counts(&dirs, &folders)?;
    let prepared = folders[0]
        .values()
        .map(|config| {
            prepare_stored(config).with_context(|| {
                format!(
                    "cannot merge {}, and nothing was copied",
                    config.experiment.name
                )
            })
        })
        .collect::<Result<Vec<_>>>()?;
    let copies = plan_copies(&dirs, &prepared, shard_count)?;
    for (from, to) in &copies {
        let bytes =
            std::fs::read(from).with_context(|| format!("cannot read {}", from.display()))?;
        store::write_atomically(to, &bytes)?;
    }
    let mut notes = Vec::new();
    for config in folders[0].values() {
        store::save_config(
            target,
            &StoredConfig {
                shards: Vec::new(),
                ..config.clone()
            },
        )?;
        notes.extend(other_code_note(config)?);
    }
    let report = finish(target, prepared, &notes, &command_line())?;
    bps_cli::outln!(
        "merged {} from {} into {}; report: {}",
        count(copies.len(), "trial file"),
        count(dirs.len(), "folder"),
        target.display(),
        report.path.display()
    )?;
    Ok(())
}

/// The folders, each once (by its canonical path), in the order given.
fn distinct(dirs: &[PathBuf]) -> Result<Vec<PathBuf>> {
    let mut seen = BTreeSet::new();
    let mut distinct = Vec::new();
    for dir in dirs {
        let canonical = dir
            .canonicalize()
            .with_context(|| format!("cannot merge: cannot open the folder {}", dir.display()))?;
        if seen.insert(canonical) {
            distinct.push(dir.clone());
        }
    }
    Ok(distinct)
}

/// The experiments of a folder, by name; fails naming the folder or the configuration file.
fn read_folder(dir: &Path) -> Result<BTreeMap<String, StoredConfig>> {
    let found = store::experiments_in(dir)?;
    if found.is_empty() {
        bail!(
            "cannot merge: {} holds no experiment (no <experiment>/config.json): is it an --out \
             folder of cargo xtask reproduce? Nothing was copied.",
            dir.display()
        );
    }
    found
        .into_iter()
        .map(|(name, config)| {
            config
                .map(|c| (name, c))
                .context("cannot merge, and nothing was copied")
        })
        .collect()
}

fn check_same_experiments(
    dirs: &[PathBuf],
    folders: &[BTreeMap<String, StoredConfig>],
) -> Result<()> {
    let first: BTreeSet<&String> = folders[0].keys().collect();
    for (dir, folder) in dirs.iter().zip(folders).skip(1) {
        let here: BTreeSet<&String> = folder.keys().collect();
        let (a, b) = (dirs[0].display(), dir.display());
        let describe = |names: Vec<&&String>| {
            names
                .iter()
                .map(|n| n.as_str())
                .collect::<Vec<_>>()
                .join(", ")
        };
        let only_b = describe(here.difference(&first).collect());
        let only_a = describe(first.difference(&here).collect());
        if !only_a.is_empty() || !only_b.is_empty() {
            bail!(
                "cannot merge {a} and {b}: the shards of one run hold the same experiments, but \
                 {}{}{} (was one of them run with another --only?); nothing was copied",
                if only_a.is_empty() {
                    String::new()
                } else {
                    format!("only {a} holds {only_a}")
                },
                if only_a.is_empty() || only_b.is_empty() {
                    ""
                } else {
                    " and "
                },
                if only_b.is_empty() {
                    String::new()
                } else {
                    format!("only {b} holds {only_b}")
                },
            );
        }
    }
    Ok(())
}

fn check_same_configurations(
    dirs: &[PathBuf],
    folders: &[BTreeMap<String, StoredConfig>],
) -> Result<()> {
    for (name, first) in &folders[0] {
        for (dir, folder) in dirs.iter().zip(folders).skip(1) {
            let other = &folder[name];
            let mut differences = store::differences(first, other, "in A", "in B");
            if first.experiment.trials != other.experiment.trials {
                differences.push(format!(
                    "trials: {} in A, {} in B",
                    first.experiment.trials, other.experiment.trials
                ));
            }
            if !differences.is_empty() {
                bail!(
                    "{}\nThe shards of one run share every flag but --shard and --threads; \
                     nothing was copied.",
                    store::list(
                        &format!(
                            "cannot merge {name}: A = {} and B = {} hold different \
                             configurations:",
                            dirs[0].display(),
                            dir.display()
                        ),
                        &differences,
                        usize::MAX
                    )
                );
            }
        }
    }
    Ok(())
}

/// The N of the folders' `--shard I/N` runs, refusing folders split by different N.
fn check_shard_counts(
    dirs: &[PathBuf],
    folders: &[BTreeMap<String, StoredConfig>],
) -> Result<Option<usize>> {
    let mut seen: Option<(&Path, Shard)> = None;
    for (dir, folder) in dirs.iter().zip(folders) {
        for shard in folder.values().flat_map(|c| &c.shards) {
            match seen {
                Some((first, earlier)) if earlier.count != shard.count => bail!(
                    "cannot merge: {} was run with --shard {earlier} and {} with --shard \
                     {shard}; the shards of one run split the trials by the same N \
                     (--shard I/N); nothing was copied",
                    first.display(),
                    dir.display()
                ),
                Some(_) => {}
                None => seen = Some((dir, *shard)),
            }
        }
    }
    Ok(seen.map(|(_, s)| s.count))
}

/// The trial files to copy into the first folder; refuses, naming them, files that are not
/// finished trials of their configuration, trials that differ between folders, and trials in
/// no folder.
fn plan_copies(
    dirs: &[PathBuf],
    prepared: &[Prepared],
    shard_count: Option<usize>,
) -> Result<Vec<(PathBuf, PathBuf)>> {
    let mut copies = Vec::new();
    let mut problems = Vec::new();
    let mut missing: BTreeMap<String, Vec<usize>> = BTreeMap::new();
    for p in prepared {
        for (m, trial) in p.units() {
            let mut found = Vec::new();
            for dir in dirs {
                match p.check(dir, m, trial) {
                    (_, StoredTrial::Missing) => {}
                    (path, StoredTrial::Finished(mut record)) => {
                        // The commit is information only: shards may differ in it.
                        record.commit.clear();
                        found.push((path, *record));
                    }
                    (path, StoredTrial::Unusable(reason)) => {
                        problems.push(format!("{} {reason}", path.display()));
                    }
                }
            }
            let key = format!("{} / {}", p.experiment.name, p.experiment.methods[m].key);
            let Some((source, record)) = found.first() else {
                missing.entry(key).or_default().push(trial);
                continue;
            };
            if let Some((other, _)) = found.iter().find(|(_, r)| r != record) {
                problems.push(format!(
                    "{} and {} hold different results of trial {trial} of {key}",
                    source.display(),
                    other.display()
                ));
            }
            let method = &p.experiment.methods[m].key;
            let target = store::trial_path(&dirs[0], &p.experiment.name, method, trial);
            if !found.iter().any(|(path, _)| *path == target) {
                copies.push((source.clone(), target));
            }
        }
    }
    if !problems.is_empty() {
        bail!(
            "{}\nMove them away (or rerun the shard that wrote them with --force), then merge \
             again.",
            store::list(
                "cannot merge, and nothing was copied: these trial files are not finished \
                 trials of their configuration:",
                &problems,
                10
            )
        );
    }
    if !missing.is_empty() {
        bail!(missing_message(&missing, shard_count));
    }
    Ok(copies)
}

/// The refusal for trials in no folder: per experiment and method, the trials and their
/// shards.
fn missing_message(missing: &BTreeMap<String, Vec<usize>>, shard_count: Option<usize>) -> String {
    let lines: Vec<String> = missing
        .iter()
        .map(|(key, trials)| {
            let shards: BTreeSet<String> = shard_count
                .map(|n| trials.iter().map(|t| format!("{}/{n}", t % n)).collect())
                .unwrap_or_default();
            let shown: Vec<String> = trials.iter().take(8).map(|t| t.to_string()).collect();
            format!(
                "{key}: trial{} {}{}{}",
                if trials.len() == 1 { "" } else { "s" },
                shown.join(", "),
                if trials.len() > 8 {
                    format!(" and {} more", trials.len() - 8)
                } else {
                    String::new()
                },
                if shards.is_empty() {
                    String::new()
                } else {
                    format!(
                        " (shard {})",
                        shards.into_iter().collect::<Vec<_>>().join(", ")
                    )
                }
            )
        })
        .collect();
    format!(
        "{}\nEvery shard must have finished: rerun an interrupted shard with its command (it \
         resumes), then merge again.",
        store::list(
            "cannot merge, and nothing was copied: these trials are in none of the folders:",
            &lines,
            10
        )
    )
}
