//! Where trials live on disk: one JSON file per finished trial, written atomically, so an
//! interrupted run resumes from the trials it finished and shards can be merged.
//!
//! Layout: `DIR/<experiment>/config.json` (the experiment's configuration) and
//! `DIR/<experiment>/trials/<method>/<trial>.json` (one [`TrialRecord`] each).

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};

use super::config::{Experiment, Method, fnv1a};
use super::run::TrialRecord;

/// The version of the trial-file format; bump it when [`TrialRecord`] changes meaning.
const TRIAL_FORMAT: u32 = 2;

/// The hash a stored trial must carry to be reused: it covers everything a trial's numbers
/// depend on — the experiment's settings except the number of trials, the method, the
/// evaluation policy file's bytes, the methods' in-code defaults, and the commit of the code.
/// So a resume or a merge never mixes trials of different code versions; uncommitted changes
/// are only flagged (`-dirty`), not hashed.
pub(crate) fn config_hash(experiment: &Experiment, method: &Method, policy_bytes: &[u8]) -> u64 {
    let key = serde_json::json!({
        "name": experiment.name,
        "domain": experiment.domain,
        "policy": experiment.policy,
        "iterations": experiment.iterations,
        "batch_size": experiment.batch_size,
        "seed": experiment.seed,
        "method": method,
        "policy_hash": fnv1a(policy_bytes),
        "format": TRIAL_FORMAT,
        "bpg_defaults": bps::BpgConfig::default(),
        "oracle_cem_defaults": bps::OracleCemConfig::default(),
        "chunks": bps::collect::DEFAULT_N_CHUNKS,
        "commit": super::git_commit(),
    });
    fnv1a(key.to_string().as_bytes())
}

/// The file of one trial.
pub(crate) fn trial_path(out: &Path, experiment: &str, method: &str, trial: usize) -> PathBuf {
    out.join(experiment)
        .join("trials")
        .join(method)
        .join(format!("{trial:06}.json"))
}

/// Writes `contents` to `path` atomically: a temporary file in the same folder, then a rename,
/// so a killed run never leaves a half-written file under the final name.
pub(crate) fn write_atomically(path: &Path, contents: &[u8]) -> Result<()> {
    let dir = path.parent().expect("a file has a parent folder");
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let temporary = dir.join(format!(
        ".{}.tmp-{}",
        path.file_name().unwrap().to_string_lossy(),
        std::process::id()
    ));
    std::fs::write(&temporary, contents)
        .with_context(|| format!("cannot write {}", temporary.display()))?;
    std::fs::rename(&temporary, path)
        .with_context(|| format!("cannot move {} into place", path.display()))?;
    Ok(())
}

/// Saves a finished trial.
pub(crate) fn save_trial(out: &Path, record: &TrialRecord) -> Result<()> {
    let path = trial_path(out, &record.experiment, &record.method, record.trial);
    write_atomically(&path, serde_json::to_string(record)?.as_bytes())
}

/// A stored trial, if there is one with the expected hash.
pub(crate) fn load_trial(path: &Path, config_hash: u64) -> Result<Option<TrialRecord>> {
    let text = match std::fs::read_to_string(path) {
        Ok(text) => text,
        Err(error) if error.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(error) => return Err(error).with_context(|| format!("cannot read {}", path.display())),
    };
    // A file of another format version (or a foreign file) is stale: the trial is rerun and
    // the file replaced.
    let Ok(record) = serde_json::from_str::<TrialRecord>(&text) else {
        return Ok(None);
    };
    Ok((record.config_hash == config_hash).then_some(record))
}

/// Records the experiment's configuration beside its trials; refuses to mix trials of
/// different configurations under one folder (a merge of incompatible shards).
pub(crate) fn save_config(out: &Path, experiment: &Experiment) -> Result<()> {
    let path = out.join(&experiment.name).join("config.json");
    let json = serde_json::to_string_pretty(experiment)?;
    if let Ok(existing) = std::fs::read_to_string(&path) {
        if existing == json {
            return Ok(());
        }
    }
    write_atomically(&path, json.as_bytes())
}

/// The configuration stored in a results folder.
pub(crate) fn load_config(dir: &Path) -> Result<Experiment> {
    let path = dir.join("config.json");
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("cannot read {}", path.display()))?;
    serde_json::from_str(&text)
        .with_context(|| format!("{} is not an experiment configuration", path.display()))
}

/// `--shard I/N`: trial t belongs to shard I when t mod N = I.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Shard {
    pub(crate) index: usize,
    pub(crate) count: usize,
}

impl Shard {
    pub(crate) fn contains(self, trial: usize) -> bool {
        trial % self.count == self.index
    }
}

impl std::str::FromStr for Shard {
    type Err = String;

    fn from_str(text: &str) -> Result<Self, String> {
        let parse = || -> Option<Shard> {
            let (index, count) = text.split_once('/')?;
            let (index, count) = (index.trim().parse().ok()?, count.trim().parse().ok()?);
            (count > 0 && index < count).then_some(Shard { index, count })
        };
        parse().ok_or_else(|| format!("expected I/N with 0 <= I < N, got {text:?}"))
    }
}

/// Copies every trial file of the experiment folders under `source` into `target`, refusing
/// folders whose configuration differs from the one already in `target`.
pub(crate) fn merge_into(target: &Path, source: &Path) -> Result<usize> {
    let mut copied = 0;
    for entry in
        std::fs::read_dir(source).with_context(|| format!("cannot read {}", source.display()))?
    {
        let dir = entry?.path();
        if !dir.join("config.json").is_file() {
            continue;
        }
        let config = load_config(&dir)?;
        let target_dir = target.join(&config.name);
        if target_dir.join("config.json").is_file() {
            let existing = load_config(&target_dir)?;
            if existing != config {
                bail!(
                    "{} and {} hold different configurations of {}; they cannot be merged",
                    dir.display(),
                    target_dir.display(),
                    config.name
                );
            }
        } else if target_dir != dir {
            save_config(target, &config)?;
        }
        let trials = dir.join("trials");
        let Ok(methods) = std::fs::read_dir(&trials) else {
            continue;
        };
        for method in methods {
            let method = method?.path();
            for file in std::fs::read_dir(&method)? {
                let file = file?.path();
                if file.extension().is_some_and(|e| e == "json")
                    && !file.file_name().unwrap().to_string_lossy().starts_with('.')
                {
                    let destination = target_dir
                        .join("trials")
                        .join(method.file_name().unwrap())
                        .join(file.file_name().unwrap());
                    if destination != file {
                        write_atomically(&destination, &std::fs::read(&file)?)?;
                        copied += 1;
                    }
                }
            }
        }
    }
    Ok(copied)
}
