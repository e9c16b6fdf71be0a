//! Where trials live on disk, and the checks that keep finished work from being overwritten or
//! mixed: one JSON file per finished trial, written atomically, so an interrupted run resumes
//! from the trials it finished and shards can be merged.
//!
//! Layout of an output folder `DIR`:
//!
//! ```text
//! DIR/REPORT.md                                   every complete experiment in DIR
//! DIR/<experiment>/config.json                    a StoredConfig: what the trials were run with
//! DIR/<experiment>/trials/<method>/<trial>.json   one TrialRecord each (trial as 000000)
//! DIR/<experiment>/results.json, mse.csv, *.svg, *.png
//! ```
//!
//! One folder holds one configuration of each experiment. A trial is reused only when its
//! record matches its place and its configuration ([`check_trial`]); the configuration includes
//! the [`code_version`], a hash of the source files that decide a trial's numbers, and not the
//! git commit, which is kept as information only.

use std::collections::BTreeMap;
use std::fmt;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};

use super::config::{Experiment, Method, fnv1a, trial_seed};
use super::run::TrialRecord;

/// The version of the trial-file format; bump it when [`TrialRecord`] changes meaning.
/// 3: files carry a checksum; the diagnostics test E\[OPE²\] ≥ ρ² batch by batch.
/// 4: files carry each iteration's held-out R² of DR's model (`model_r_squared`).
/// 5: files carry every interval method's final interval and lower bound (`intervals`).
/// 6: `intervals` is empty on the continuous domains (no exact ρ, so no coverage to report).
const TRIAL_FORMAT: u32 = 6;

/// xtask's source files (below `xtask/`) whose code decides a trial's numbers: the experiments'
/// definitions, the trial runner and the loading of domains and policies. They are hashed into
/// the [`code_version`] together with every library crate.
const TRIAL_SOURCES: [&str; 3] = [
    "src/domains.rs",
    "src/reproduce/config.rs",
    "src/reproduce/run.rs",
];

/// xtask's other source files: they serve other commands, or check, aggregate and present
/// finished trials, so changing them keeps finished trials valid. A test checks that every file
/// of `xtask/src` is in exactly one of the two lists.
#[cfg_attr(not(test), allow(dead_code))]
const OTHER_SOURCES: [&str; 12] = [
    "src/bench.rs",
    "src/coverage.rs",
    "src/main.rs",
    "src/plot.rs",
    "src/progress.rs",
    "src/train_policies.rs",
    "src/reproduce/aggregate.rs",
    "src/reproduce/figures.rs",
    "src/reproduce/merge.rs",
    "src/reproduce/mod.rs",
    "src/reproduce/report.rs",
    "src/reproduce/store.rs",
];

/// The version of the code that runs trials: 64-bit FNV-1a, in hex, of `Cargo.lock`, every
/// `Cargo.toml`, every `.rs` file under `crates/*/src` and xtask's [`TRIAL_SOURCES`] (with their
/// paths, carriage returns dropped), read from the source tree the binary was built from.
///
/// Finished trials stay valid across commits that change none of these files (documentation,
/// tests, data, the report's code), and become stale with any change to them, committed or not.
pub(crate) fn code_version() -> Result<&'static str> {
    static VERSION: OnceLock<std::result::Result<String, String>> = OnceLock::new();
    VERSION
        .get_or_init(|| {
            hash_sources(&crate::domains::workspace_root()).map_err(|e| format!("{e:#}"))
        })
        .as_deref()
        .map_err(|e| anyhow::anyhow!("cannot compute the version of the code: {e}"))
}

fn hash_sources(root: &Path) -> Result<String> {
    let mut files = vec![
        PathBuf::from("Cargo.lock"),
        PathBuf::from("Cargo.toml"),
        PathBuf::from("xtask/Cargo.toml"),
    ];
    // A listed file that has moved is skipped: below crates/ it is hashed there, and the test
    // `every_xtask_source_is_classified` fails until the lists are updated.
    files.extend(
        TRIAL_SOURCES
            .iter()
            .map(|f| Path::new("xtask").join(f))
            .filter(|f| root.join(f).is_file()),
    );
    let crates = root.join("crates");
    for entry in read_dir_sorted(&crates)? {
        if entry.join("Cargo.toml").is_file() {
            let relative = entry.strip_prefix(root).expect("below the root");
            files.push(relative.join("Cargo.toml"));
            rust_files(root, &entry.join("src"), &mut files)?;
        }
    }
    let mut bytes = Vec::new();
    for file in &files {
        let path = root.join(file);
        let contents =
            std::fs::read(&path).with_context(|| format!("cannot read {}", path.display()))?;
        bytes.extend(file.to_string_lossy().replace('\\', "/").bytes());
        bytes.push(0);
        bytes.extend(contents.iter().filter(|&&b| b != b'\r'));
        bytes.push(0);
    }
    Ok(format!("{:016x}", fnv1a(&bytes)))
}

fn read_dir_sorted(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut entries = std::fs::read_dir(dir)
        .with_context(|| format!("cannot read {}", dir.display()))?
        .map(|e| e.map(|e| e.path()))
        .collect::<std::io::Result<Vec<_>>>()
        .with_context(|| format!("cannot read {}", dir.display()))?;
    entries.sort();
    Ok(entries)
}

/// Appends the `.rs` files below `dir`, relative to `root`, in sorted order.
fn rust_files(root: &Path, dir: &Path, files: &mut Vec<PathBuf>) -> Result<()> {
    for path in read_dir_sorted(dir)? {
        if path.is_dir() {
            rust_files(root, &path, files)?;
        } else if path.extension().is_some_and(|e| e == "rs") {
            files.push(
                path.strip_prefix(root)
                    .expect("below the root")
                    .to_path_buf(),
            );
        }
    }
    Ok(())
}

/// The hash a stored trial must carry to be reused: it covers everything a trial's numbers
/// depend on — the experiment's settings except the number of trials, the method, the
/// evaluation policy file's hash, the methods' in-code defaults, and the version of the code.
pub(crate) fn config_hash(
    experiment: &Experiment,
    method: &Method,
    policy_hash: u64,
    code_version: &str,
) -> u64 {
    let key = serde_json::json!({
        "name": experiment.name,
        "domain": experiment.domain,
        "policy": experiment.policy,
        "iterations": experiment.iterations,
        "batch_size": experiment.batch_size,
        "seed": experiment.seed,
        "method": method,
        "policy_hash": policy_hash,
        "format": TRIAL_FORMAT,
        "bpg_defaults": bps::BpgConfig::default(),
        "oracle_cem_defaults": bps::OracleCemConfig::default(),
        "design_defaults": bps::AdaptiveDesignConfig::default(),
        "chunks": bps::collect::DEFAULT_N_CHUNKS,
        "code_version": code_version,
    });
    fnv1a(key.to_string().as_bytes())
}

/// The folder of one experiment.
pub(crate) fn experiment_dir(out: &Path, experiment: &str) -> PathBuf {
    out.join(experiment)
}

/// The folder of an experiment's trial files.
pub(crate) fn trials_dir(out: &Path, experiment: &str) -> PathBuf {
    experiment_dir(out, experiment).join("trials")
}

/// The file of one trial.
pub(crate) fn trial_path(out: &Path, experiment: &str, method: &str, trial: usize) -> PathBuf {
    trials_dir(out, experiment)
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

/// The key of a trial file's checksum: 64-bit FNV-1a, in hex, of the file's JSON without it.
const CHECKSUM: &str = "checksum";

/// The checksum of a trial file's JSON object (without its checksum): FNV-1a of its compact
/// text. serde_json writes floats that read back to the same bits, so the text of an object
/// read from a file is the text it was written from.
fn json_checksum(json: &serde_json::Value) -> String {
    format!("{:016x}", fnv1a(json.to_string().as_bytes()))
}

/// Saves a finished trial, with its checksum as the last field, so that a file edited by hand
/// (one digit changed, the JSON still valid) is refused on resume instead of changing results.
pub(crate) fn save_trial(out: &Path, record: &TrialRecord) -> Result<()> {
    let path = trial_path(out, &record.experiment, &record.method, record.trial);
    let mut json = serde_json::to_value(record)?;
    let checksum = json_checksum(&json);
    if let serde_json::Value::Object(fields) = &mut json {
        fields.insert(CHECKSUM.into(), checksum.into());
    }
    write_atomically(&path, json.to_string().as_bytes())
}

/// The record of a trial file's text, and whether its checksum matches it (checked after the
/// record's own consistency, whose messages say more).
fn read_trial(
    text: &str,
) -> std::result::Result<(TrialRecord, std::result::Result<(), String>), String> {
    let mut json: serde_json::Value = serde_json::from_str(text)
        .map_err(|error| format!("is not a trial record of this format ({error})"))?;
    let stored = match &mut json {
        serde_json::Value::Object(fields) => fields.remove(CHECKSUM),
        _ => None,
    };
    let computed = json_checksum(&json);
    let record: TrialRecord = serde_json::from_value(json)
        .map_err(|error| format!("is not a trial record of this format ({error})"))?;
    let checked = match stored {
        Some(serde_json::Value::String(stored)) if stored == computed => Ok(()),
        Some(serde_json::Value::String(stored)) => Err(format!(
            "was changed after it was written: its checksum {stored} does not match its \
             contents ({computed}); restore it, or delete it to run that trial again"
        )),
        _ => Err(format!(
            "has no {CHECKSUM:?}: it was written by an older version of xtask, whose trials \
             this version does not reuse"
        )),
    };
    Ok((record, checked))
}

/// What a trial's place in the folder holds.
#[derive(Debug)]
pub(crate) enum StoredTrial {
    /// No file: the trial has not finished.
    Missing,
    /// A finished trial of this configuration.
    Finished(Box<TrialRecord>),
    /// A file that is not a finished trial of this configuration, and why.
    Unusable(String),
}

/// The trial a file must hold: its place (experiment, method, index) and its configuration.
pub(crate) struct ExpectedTrial<'a> {
    pub(crate) experiment: &'a Experiment,
    pub(crate) method: &'a Method,
    pub(crate) trial: usize,
    pub(crate) config_hash: u64,
}

/// Reads and checks the file of a trial: it must be a trial record of this experiment, method,
/// index and seed, of this configuration, with one entry per iteration it ran (all of them
/// unless it stopped early).
pub(crate) fn check_trial(path: &Path, expected: &ExpectedTrial<'_>) -> StoredTrial {
    let text = match std::fs::read_to_string(path) {
        Ok(text) => text,
        Err(error) if error.kind() == std::io::ErrorKind::NotFound => return StoredTrial::Missing,
        Err(error) => return StoredTrial::Unusable(format!("cannot be read ({error})")),
    };
    let (record, checked) = match read_trial(&text) {
        Ok(read) => read,
        Err(problem) => return StoredTrial::Unusable(problem),
    };
    match trial_problem(&record, expected).map_or(checked, Err) {
        Err(problem) => StoredTrial::Unusable(problem),
        Ok(()) => StoredTrial::Finished(Box::new(record)),
    }
}

fn trial_problem(record: &TrialRecord, expected: &ExpectedTrial<'_>) -> Option<String> {
    let experiment = expected.experiment;
    let seed = trial_seed(experiment, expected.trial);
    if record.experiment != experiment.name
        || record.method != expected.method.key
        || record.trial != expected.trial
        || record.seed != seed
    {
        return Some(format!(
            "holds trial {} of {} / {} (seed {}), not trial {} of {} / {} (seed {seed})",
            record.trial,
            record.experiment,
            record.method,
            record.seed,
            expected.trial,
            experiment.name,
            expected.method.key
        ));
    }
    if record.config_hash != expected.config_hash {
        return Some(format!(
            "was run with another configuration or version of the code (at commit {})",
            record.commit
        ));
    }
    let ran = record.estimates.len();
    if record.n_trajectories.len() != ran || record.uncentered_variance.len() != ran {
        return Some(format!(
            "is inconsistent: {ran} estimates, {} trajectory counts and {} variances",
            record.n_trajectories.len(),
            record.uncentered_variance.len()
        ));
    }
    let iterations = experiment.iterations;
    if ran == 0 || ran > iterations {
        return Some(format!(
            "has {ran} iterations; the configuration runs 1 to {iterations}"
        ));
    }
    if ran < iterations && record.termination == bps::Termination::MaxIterations.name() {
        return Some(format!(
            "is cut short: {ran} of {iterations} iterations, yet it says it reached the \
             iteration limit"
        ));
    }
    let k = experiment.batch_size;
    if let Some(i) = (0..ran).find(|&i| record.n_trajectories[i] != (i + 1) * k) {
        return Some(format!(
            "counts {} trajectories after iteration {}, not {}",
            record.n_trajectories[i],
            i + 1,
            (i + 1) * k
        ));
    }
    if record.estimates.iter().any(|e| !e.is_finite()) {
        return Some("has a non-finite estimate".into());
    }
    None
}

/// What an experiment's `config.json` records: the configuration its trials were run with.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub(crate) struct StoredConfig {
    /// The experiment; `trials` is the number the last run asked for.
    pub(crate) experiment: Experiment,
    /// The [`code_version`] that ran the trials.
    pub(crate) code_version: String,
    /// The commit the trials were run at (information only; `unknown` when git cannot tell).
    pub(crate) commit: String,
    /// 64-bit FNV-1a of the evaluation policy's file, in hex.
    pub(crate) policy_hash: String,
    /// The `--shard` of each run that wrote trials here; empty once a run or a merge covered
    /// every trial.
    pub(crate) shards: Vec<Shard>,
}

/// The path of an experiment's `config.json`.
pub(crate) fn config_path(out: &Path, experiment: &str) -> PathBuf {
    experiment_dir(out, experiment).join("config.json")
}

/// Records the configuration beside its trials.
pub(crate) fn save_config(out: &Path, config: &StoredConfig) -> Result<()> {
    let path = config_path(out, &config.experiment.name);
    let mut json = serde_json::to_string_pretty(config)?;
    json.push('\n');
    write_atomically(&path, json.as_bytes())
}

/// Reads an experiment folder's `config.json`; `Ok(None)` when there is none.
pub(crate) fn load_config(dir: &Path) -> Result<Option<StoredConfig>> {
    let path = dir.join("config.json");
    let text = match std::fs::read_to_string(&path) {
        Ok(text) => text,
        Err(error) if error.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(error) => return Err(error).with_context(|| format!("cannot read {}", path.display())),
    };
    let config: StoredConfig = serde_json::from_str(&text).with_context(|| {
        format!(
            "{} is not an experiment configuration of this version of xtask",
            path.display()
        )
    })?;
    let folder = dir.file_name().map(|n| n.to_string_lossy().into_owned());
    if folder.as_deref() != Some(config.experiment.name.as_str()) {
        bail!(
            "{} describes experiment {:?}, not the folder's",
            path.display(),
            config.experiment.name
        );
    }
    Ok(Some(config))
}

/// The experiment folders of an output folder (those with a `config.json`), by name, each
/// with its configuration or the reason it cannot be read.
pub(crate) fn experiments_in(out: &Path) -> Result<BTreeMap<String, Result<StoredConfig>>> {
    let mut found = BTreeMap::new();
    let entries = match std::fs::read_dir(out) {
        Ok(entries) => entries,
        Err(error) if error.kind() == std::io::ErrorKind::NotFound => return Ok(found),
        Err(error) => return Err(error).with_context(|| format!("cannot read {}", out.display())),
    };
    for entry in entries {
        let dir = entry
            .with_context(|| format!("cannot read {}", out.display()))?
            .path();
        if dir.join("config.json").is_file() {
            let name = dir.file_name().unwrap().to_string_lossy().into_owned();
            let config = load_config(&dir).and_then(|c| c.context("config.json vanished"));
            found.insert(name, config);
        }
    }
    Ok(found)
}

/// The number of trial files in an experiment folder (finished work a new configuration would
/// replace).
pub(crate) fn count_trial_files(out: &Path, experiment: &str) -> usize {
    let Ok(methods) = std::fs::read_dir(trials_dir(out, experiment)) else {
        return 0;
    };
    methods
        .flatten()
        .filter_map(|m| std::fs::read_dir(m.path()).ok())
        .flat_map(|files| files.flatten())
        .filter(|f| {
            let name = f.file_name();
            let name = name.to_string_lossy();
            name.ends_with(".json") && !name.starts_with('.')
        })
        .count()
}

/// How two configurations of one experiment differ, one line per difference, with `a` and `b`
/// saying where each is (`in A`, `in this run`); the number of trials is ignored (a run may add
/// trials to a folder, or report fewer). Empty when their trials can be shared.
pub(crate) fn differences(
    first: &StoredConfig,
    second: &StoredConfig,
    a: &str,
    b: &str,
) -> Vec<String> {
    let fields = |config: &StoredConfig| match serde_json::to_value(&config.experiment) {
        Ok(serde_json::Value::Object(map)) => map,
        _ => serde_json::Map::new(),
    };
    let (one, two) = (fields(first), fields(second));
    let mut lines = Vec::new();
    for key in one
        .keys()
        .chain(two.keys().filter(|k| !one.contains_key(*k)))
    {
        let null = serde_json::Value::Null;
        let (x, y) = (one.get(key).unwrap_or(&null), two.get(key).unwrap_or(&null));
        if key != "trials" && x != y {
            let (x, y) = (x.to_string(), y.to_string());
            if x.len() + y.len() > 100 {
                lines.push(format!("{key}: different settings {a} and {b}"));
            } else {
                lines.push(format!("{key}: {x} {a}, {y} {b}"));
            }
        }
    }
    if first.policy_hash != second.policy_hash {
        lines.push(format!(
            "the evaluation policy's file: hash {} {a}, {} {b}",
            first.policy_hash, second.policy_hash
        ));
    }
    if first.code_version != second.code_version {
        lines.push(format!(
            "code version: {} {a} (commit {}), {} {b} (commit {})",
            first.code_version, first.commit, second.code_version, second.commit
        ));
    }
    lines
}

/// `--shard I/N`: trial t belongs to shard I when t mod N = I.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(into = "String", try_from = "String")]
pub(crate) struct Shard {
    pub(crate) index: usize,
    pub(crate) count: usize,
}

impl Shard {
    pub(crate) fn contains(self, trial: usize) -> bool {
        trial % self.count == self.index
    }
}

impl fmt::Display for Shard {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

impl From<Shard> for String {
    fn from(shard: Shard) -> String {
        shard.to_string()
    }
}

impl TryFrom<String> for Shard {
    type Error = String;

    fn try_from(text: String) -> Result<Self, String> {
        text.parse()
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

/// Lists `items` one per line under `heading`, at most `limit` of them, then how many more.
pub(crate) fn list(heading: &str, items: &[String], limit: usize) -> String {
    let mut text = heading.to_owned();
    for item in items.iter().take(limit) {
        text.push_str("\n  ");
        text.push_str(item);
    }
    if items.len() > limit {
        text.push_str(&format!("\n  ... and {} more", items.len() - limit));
    }
    text
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every source file of xtask is either hashed into the code version or listed as one
    /// that cannot change a trial: a new file needs that decision.
    #[test]
    fn every_xtask_source_is_classified() {
        let root = crate::domains::workspace_root();
        let mut found = Vec::new();
        rust_files(&root.join("xtask"), &root.join("xtask/src"), &mut found).unwrap();
        let found: Vec<String> = found
            .iter()
            .map(|p| p.to_string_lossy().replace('\\', "/"))
            .collect();
        for file in &found {
            let hashed = TRIAL_SOURCES.contains(&file.as_str());
            let other = OTHER_SOURCES.contains(&file.as_str());
            assert!(
                hashed != other,
                "xtask/{file}: list it in TRIAL_SOURCES (it decides a trial's numbers) or in \
                 OTHER_SOURCES (it does not), once"
            );
        }
        for listed in TRIAL_SOURCES.iter().chain(&OTHER_SOURCES) {
            assert!(
                found.iter().any(|f| f == listed),
                "xtask/{listed} is listed but does not exist"
            );
        }
    }

    #[test]
    fn the_code_version_follows_the_trial_sources_only() {
        let tree = tempfile::tempdir().unwrap();
        let root = tree.path();
        let write = |file: &str, text: &str| {
            let path = root.join(file);
            std::fs::create_dir_all(path.parent().unwrap()).unwrap();
            std::fs::write(path, text).unwrap();
        };
        for file in ["Cargo.lock", "Cargo.toml", "xtask/Cargo.toml"] {
            write(file, "[package]\n");
        }
        for file in TRIAL_SOURCES {
            write(&format!("xtask/{file}"), "fn f() {}\n");
        }
        write("crates/a/Cargo.toml", "[package]\n");
        write("crates/a/src/lib.rs", "pub fn g() -> f64 { 1.0 }\n");
        let first = hash_sources(root).unwrap();
        // Documentation, tests, other xtask files and a CRLF checkout keep the version.
        write("README.md", "changed");
        write("crates/a/tests/t.rs", "#[test] fn t() {}");
        write("xtask/src/reproduce/report.rs", "fn report() {}");
        write("crates/a/src/lib.rs", "pub fn g() -> f64 {\r\n 1.0 }\r\n");
        let crlf = hash_sources(root).unwrap();
        write("crates/a/src/lib.rs", "pub fn g() -> f64 {\n 1.0 }\n");
        assert_eq!(crlf, hash_sources(root).unwrap());
        write("crates/a/src/lib.rs", "pub fn g() -> f64 { 1.0 }\n");
        assert_eq!(first, hash_sources(root).unwrap());
        // A library source, a new module, xtask's trial code or the lock file change it.
        let mut seen = vec![first];
        let changes: [(&str, &str); 4] = [
            ("crates/a/src/lib.rs", "pub fn g() -> f64 { 2.0 }\n"),
            ("crates/a/src/extra/mod.rs", "pub fn h() {}\n"),
            ("xtask/src/reproduce/run.rs", "fn f() { 1; }\n"),
            ("Cargo.lock", "[[package]]\n"),
        ];
        for (file, text) in changes {
            write(file, text);
            let version = hash_sources(root).unwrap();
            assert!(!seen.contains(&version), "{file} changes the code version");
            seen.push(version);
        }
    }

    #[test]
    fn shards_parse_print_and_select() {
        let shard: Shard = "1/3".parse().unwrap();
        assert_eq!(shard, Shard { index: 1, count: 3 });
        assert_eq!(shard.to_string(), "1/3");
        assert_eq!(
            (0..7).filter(|&t| shard.contains(t)).collect::<Vec<_>>(),
            [1, 4]
        );
        assert_eq!(serde_json::to_string(&shard).unwrap(), "\"1/3\"");
        for bad in ["3/3", "1/0", "1", "a/2", "-1/2"] {
            assert!(bad.parse::<Shard>().is_err(), "{bad}");
        }
    }
}
