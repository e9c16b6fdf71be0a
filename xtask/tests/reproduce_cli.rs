//! `cargo xtask reproduce` and `merge` end to end on tiny budgets: every experiment runs and
//! writes parseable outputs; two shards merged equal one run; a run killed part-way and resumed
//! equals an uninterrupted run; the report's table is pinned as a snapshot. Then what keeps
//! finished work safe: another configuration in the same folder, trial files that do not match
//! their configuration and refused merges leave every file as it was and name the folder or
//! file; an unreadable or different commit keeps finished trials; the report covers every
//! experiment in the folder.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

use serde_json::Value;
use tempfile::TempDir;

fn scratch() -> TempDir {
    tempfile::Builder::new()
        .prefix("bps-reproduce-")
        .tempdir()
        .unwrap()
}

fn xtask(args: &[&str]) -> Command {
    let mut command = Command::new(env!("CARGO_BIN_EXE_xtask"));
    command.args(args);
    command
}

fn succeed(output: Output) -> Output {
    assert!(
        output.status.success(),
        "stderr: {}",
        String::from_utf8_lossy(&output.stderr)
    );
    output
}

/// The stderr of a command that must fail.
fn fail(output: Output) -> String {
    let stderr = String::from_utf8_lossy(&output.stderr).into_owned();
    assert!(!output.status.success(), "it succeeded; stderr: {stderr}");
    stderr
}

fn reproduce_command(out: &Path, extra: &[&str]) -> Command {
    let mut command = xtask(&["reproduce", "--out", out.to_str().unwrap()]);
    command.args(extra);
    command
}

fn reproduce(out: &Path, extra: &[&str]) -> Output {
    succeed(reproduce_command(out, extra).output().unwrap())
}

fn merge(dirs: &[&Path]) -> Output {
    let mut command = xtask(&["merge"]);
    command.args(dirs);
    command.output().unwrap()
}

/// Every file below `dir` with its bytes.
fn snapshot(dir: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    let mut files = BTreeMap::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(folder) = stack.pop() {
        for entry in std::fs::read_dir(&folder).unwrap() {
            let path = entry.unwrap().path();
            if path.is_dir() {
                stack.push(path);
            } else {
                files.insert(path.clone(), std::fs::read(&path).unwrap());
            }
        }
    }
    files
}

fn copy_dir(from: &Path, to: &Path) {
    for (path, bytes) in snapshot(from) {
        let target = to.join(path.strip_prefix(from).unwrap());
        std::fs::create_dir_all(target.parent().unwrap()).unwrap();
        std::fs::write(target, bytes).unwrap();
    }
}

fn read_json(path: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

fn edit_json(path: &Path, edit: impl FnOnce(&mut Value)) {
    let mut value = read_json(path);
    edit(&mut value);
    std::fs::write(path, serde_json::to_string(&value).unwrap()).unwrap();
}

/// 64-bit FNV-1a (offset basis 0xcbf29ce484222325, prime 0x100000001b3).
fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325, |hash, &byte| {
        (hash ^ u64::from(byte)).wrapping_mul(0x0100_0000_01b3)
    })
}

/// Edits a trial file and signs it again as reproduce does (SPEC §8.6: the checksum is FNV-1a
/// of the compact JSON without it), so that only the edit itself is judged.
fn edit_trial(path: &Path, edit: impl FnOnce(&mut Value)) {
    edit_json(path, |trial| {
        edit(trial);
        let fields = trial.as_object_mut().unwrap();
        fields.remove("checksum");
        let checksum = format!(
            "{:016x}",
            fnv1a(Value::Object(fields.clone()).to_string().as_bytes())
        );
        fields.insert("checksum".into(), checksum.into());
    });
}

const TINY: [&str; 6] = ["--trials", "3", "--iterations", "2", "--batch-size", "4"];

#[test]
fn every_experiment_runs_and_writes_parseable_outputs() {
    let scratch = scratch();
    let out = scratch.path();
    reproduce(
        out,
        &["--trials", "2", "--iterations", "2", "--batch-size", "4"],
    );
    let report = std::fs::read_to_string(out.join("REPORT.md")).unwrap();
    let experiments = [
        "gridworld-pi1",
        "gridworld-pi2",
        "stochastic-gridworld",
        "cartpole-swingup",
        "acrobot",
        "step-size-gridworld",
        "step-size-stochastic-gridworld",
        "step-size-cartpole-swingup",
        "step-size-acrobot",
        "unbiasedness-gridworld",
        "unbiasedness-stochastic-gridworld",
        "unbiasedness-cartpole-swingup",
        "unbiasedness-acrobot",
    ];
    assert!(report.contains("The initial state's share of the variance."));
    for name in experiments {
        assert!(
            report.contains(&format!("## {name}\n")),
            "the report has a section for {name}"
        );
        let dir = out.join(name);
        let results: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("results.json")).unwrap())
                .unwrap();
        assert_eq!(results["experiment"], name);
        assert!(results["truth"]["value"].as_f64().unwrap().is_finite());
        if matches!(name, "cartpole-swingup" | "acrobot") {
            // The DR methods and the initial state's share (SPEC §3.12).
            for key in ["dr", "dr-bpg", "dr-bpg-plain"] {
                assert!(results["methods"][key].is_object(), "{name}/{key}");
            }
            let share = results["initial_state"]["share"].as_f64().unwrap();
            assert!(share.is_finite(), "{name}: share {share}");
        }
        if matches!(
            name,
            "unbiasedness-cartpole-swingup" | "unbiasedness-acrobot"
        ) {
            assert!(results["other_unbiasedness"]["dr-bpg"]["passed"].is_boolean());
        }
        for (key, method) in results["methods"].as_object().unwrap() {
            for field in [
                "n_trajectories",
                "mean_estimate",
                "mse",
                "mse_ci95",
                "relative_mse",
            ] {
                assert_eq!(
                    method[field].as_array().unwrap().len(),
                    2,
                    "{name}/{key}/{field}"
                );
            }
        }
        assert!(
            std::fs::read_to_string(dir.join("mse.csv"))
                .unwrap()
                .lines()
                .count()
                > 1
        );
        let figures: &[&str] = if name.starts_with("step-size") {
            &["step_size"]
        } else if name.starts_with("unbiasedness") {
            &[]
        } else {
            &["mse", "relative_mse"]
        };
        for figure in figures {
            for extension in ["svg", "png"] {
                let path = dir.join(format!("{figure}.{extension}"));
                assert!(
                    std::fs::metadata(&path).unwrap().len() > 1000,
                    "{}",
                    path.display()
                );
            }
        }
    }
}

#[test]
fn two_merged_shards_equal_one_run() {
    let scratch = scratch();
    let [single, first, second] = ["single", "shard0", "shard1"].map(|d| scratch.path().join(d));
    let only = ["--only", "gridworld-pi1", "--only", "stochastic-gridworld"];
    let args = |extra: &[&'static str]| [&only[..], &TINY[..], extra].concat();
    reproduce(&single, &args(&[]));
    reproduce(&first, &args(&["--shard", "0/2"]));
    reproduce(&second, &args(&["--shard", "1/2"]));
    // As docs/CLUSTER.md does it: the first folder is named again among the others.
    let stdout = succeed(merge(&[&first, &first, &second])).stdout;
    assert!(
        String::from_utf8_lossy(&stdout).starts_with("merged 10 trial files from 2 folders"),
        "{}",
        String::from_utf8_lossy(&stdout)
    );
    for name in ["gridworld-pi1", "stochastic-gridworld"] {
        let read = |dir: &Path| std::fs::read(dir.join(name).join("results.json")).unwrap();
        assert!(
            read(&single) == read(&first),
            "{name}: merged shards differ from one run"
        );
    }
}

fn count_trial_files(dir: &Path) -> usize {
    let Ok(methods) = std::fs::read_dir(dir) else {
        return 0;
    };
    methods
        .flatten()
        .map(|m| {
            std::fs::read_dir(m.path())
                .map(|files| {
                    files
                        .flatten()
                        .filter(|f| f.path().extension().is_some_and(|e| e == "json"))
                        .count()
                })
                .unwrap_or(0)
        })
        .sum()
}

#[test]
fn a_killed_run_resumed_equals_an_uninterrupted_run() {
    let scratch = scratch();
    let [killed, uninterrupted] = ["killed", "uninterrupted"].map(|d| scratch.path().join(d));
    let args = [
        "--only",
        "stochastic-gridworld",
        "--trials",
        "12",
        "--iterations",
        "10",
        "--threads",
        "1",
    ];
    let mut child = xtask(
        &[
            &["reproduce", "--out", killed.to_str().unwrap()][..],
            &args[..],
        ]
        .concat(),
    )
    .stderr(std::process::Stdio::null())
    .spawn()
    .unwrap();
    let trials = killed.join("stochastic-gridworld").join("trials");
    let started = Instant::now();
    while count_trial_files(&trials) < 3 && started.elapsed() < Duration::from_secs(120) {
        std::thread::sleep(Duration::from_millis(5));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    let finished_before = count_trial_files(&trials);
    assert!(finished_before >= 3, "some trials finished before the kill");
    reproduce(&killed, &args);
    reproduce(&uninterrupted, &args);
    let read =
        |dir: &Path| std::fs::read(dir.join("stochastic-gridworld").join("results.json")).unwrap();
    assert!(
        read(&killed) == read(&uninterrupted),
        "resumed results differ"
    );
}

#[test]
fn report_table_of_a_tiny_run() {
    let scratch = scratch();
    let out = scratch.path();
    reproduce(out, &[&["--only", "gridworld-pi1"][..], &TINY[..]].concat());
    let report = std::fs::read_to_string(out.join("REPORT.md")).unwrap();
    let table: String = report
        .lines()
        .filter(|line| line.starts_with('|'))
        .map(|line| format!("{line}\n"))
        .collect();
    insta::assert_snapshot!(table);
    // The MC row, recomputed from the trial files: the mean over trials of the squared error of
    // the last running estimate against the exact ρ(π1) of data/policies/gridworld-pi1.meta.json.
    let truth = 10.870021188908543;
    let dir = out.join("gridworld-pi1/trials/mc");
    let mut errors = Vec::new();
    for entry in std::fs::read_dir(&dir).unwrap() {
        let trial: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(entry.unwrap().path()).unwrap()).unwrap();
        let last = trial["estimates"]
            .as_array()
            .unwrap()
            .last()
            .unwrap()
            .as_f64()
            .unwrap();
        errors.push((last - truth).powi(2));
    }
    assert_eq!(errors.len(), 3);
    let results: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(out.join("gridworld-pi1/results.json")).unwrap(),
    )
    .unwrap();
    let mse = results["methods"]["mc"]["mse"]
        .as_array()
        .unwrap()
        .last()
        .unwrap()
        .as_f64()
        .unwrap();
    assert!((mse - errors.iter().sum::<f64>() / 3.0).abs() < 1e-12);
}

/// `--only gridworld-pi1` on the tiny budget, then `extra`.
fn pi1(extra: &[&'static str]) -> Vec<&'static str> {
    [&["--only", "gridworld-pi1"][..], &TINY[..], extra].concat()
}

/// A folder with a finished tiny run of gridworld-pi1: 4 methods × 3 trials of 2 iterations.
fn finished_pi1(scratch: &TempDir) -> PathBuf {
    let out = scratch.path().join("finished");
    reproduce(&out, &pi1(&[]));
    out
}

/// An edit of a stored `config.json`.
type EditConfig = fn(&mut Value);

/// Environment variables of a run.
type Environment = &'static [(&'static str, &'static str)];

/// A change to the files of a finished run.
type Damage = fn(&Path);

/// Sets the commit recorded in every configuration and trial file below `dir`.
fn set_commit(dir: &Path, commit: &str) {
    for path in snapshot(dir).into_keys() {
        let name = path.file_name().unwrap().to_string_lossy().into_owned();
        if name == "config.json" {
            edit_json(&path, |v| v["commit"] = commit.into());
        } else if path.parent().unwrap().parent().unwrap().ends_with("trials") {
            edit_trial(&path, |v| v["commit"] = commit.into());
        }
    }
}

#[test]
fn another_configuration_in_the_same_folder_is_refused_and_left_as_it_is() {
    let scratch = scratch();
    let finished = finished_pi1(&scratch);
    let with = |iterations: &'static str, batch: &'static str, seed: &'static str| {
        let flags = [
            "--trials",
            "3",
            "--iterations",
            iterations,
            "--batch-size",
            batch,
        ];
        [&["--only", "gridworld-pi1", "--seed", seed][..], &flags[..]].concat()
    };
    // (what differs, the second run's flags, an edit of the stored configuration, the line
    // the refusal must show)
    let cases: [(&str, Vec<&str>, EditConfig, &str); 5] = [
        (
            "iterations",
            with("3", "4", "0"),
            |_| {},
            "iterations: 2 in the folder, 3 in this run",
        ),
        (
            "batch",
            with("2", "5", "0"),
            |_| {},
            "batch_size: 4 in the folder, 5 in this run",
        ),
        (
            "seed",
            with("2", "4", "1"),
            |_| {},
            "seed: 0 in the folder, 1 in this run",
        ),
        (
            "step-size",
            with("2", "4", "0"),
            |c| {
                c["experiment"]["methods"][1]["kind"]["update"] = serde_json::json!({
                    "rule": "sgd", "step_size": 0.5, "max_step_kl": 0.1,
                    "max_halvings": 20, "monitored_states": 256
                })
            },
            "methods: different settings in the folder and in this run",
        ),
        (
            "code",
            with("2", "4", "0"),
            |c| c["code_version"] = "0123456789abcdef".into(),
            "code version: 0123456789abcdef in the folder",
        ),
    ];
    for (what, flags, edit, expected) in cases {
        let out = scratch.path().join(what);
        copy_dir(&finished, &out);
        edit_json(&out.join("gridworld-pi1/config.json"), edit);
        let before = snapshot(&out);
        let stderr = fail(reproduce_command(&out, &flags).output().unwrap());
        let folder = out.join("gridworld-pi1");
        for line in [
            &format!(
                "{} holds 12 trial files of another configuration:",
                folder.display()
            ),
            expected,
            "finished results are never replaced unasked, and nothing was run",
            "pass --force to delete",
        ] {
            assert!(stderr.contains(line), "{what}: {line:?} in {stderr}");
        }
        assert!(snapshot(&out) == before, "{what}: a file changed");
    }
    // --force replaces the experiment's folder by a run of the new configuration.
    let out = scratch.path().join("iterations");
    let flags = [&with("3", "4", "0")[..], &["--force"][..]].concat();
    let stderr = String::from_utf8_lossy(&reproduce(&out, &flags).stderr).into_owned();
    assert!(stderr.contains("--force: deleted"), "{stderr}");
    let config = read_json(&out.join("gridworld-pi1/config.json"));
    assert_eq!(config["experiment"]["iterations"], 3);
    for method in ["mc", "bpg", "oracle-cem"] {
        for trial in 0..3 {
            let path = out.join(format!("gridworld-pi1/trials/{method}/{trial:06}.json"));
            assert_eq!(read_json(&path)["estimates"].as_array().unwrap().len(), 3);
        }
    }
}

#[test]
fn an_unreadable_or_another_commit_keeps_the_finished_trials() {
    let scratch = scratch();
    let finished = finished_pi1(&scratch);
    let other_commit = scratch.path().join("other-commit");
    copy_dir(&finished, &other_commit);
    set_commit(&other_commit, "0000000000ab");
    let cases: [(&str, Environment, &Path, &str); 3] = [
        (
            "git cannot read the repository",
            &[("GIT_DIR", "/nonexistent")],
            &finished,
            "at commit `unknown`",
        ),
        (
            "no git at all",
            &[("PATH", "")],
            &finished,
            "at commit `unknown`",
        ),
        (
            "a commit that changes no code",
            &[],
            &other_commit,
            "from trials run at commit `0000000000ab`",
        ),
    ];
    for (what, env, dir, in_report) in cases {
        let trials = || snapshot(&dir.join("gridworld-pi1/trials"));
        let before = trials();
        let mut command = reproduce_command(dir, &pi1(&[]));
        command.envs(env.iter().copied());
        let stderr =
            String::from_utf8_lossy(&succeed(command.output().unwrap()).stderr).into_owned();
        assert!(
            stderr.contains("all 12 runs (method × trial) already finished"),
            "{what}: {stderr}"
        );
        assert!(trials() == before, "{what}: finished trials were rewritten");
        let report = std::fs::read_to_string(dir.join("REPORT.md")).unwrap();
        assert!(report.contains(in_report), "{what}: {report}");
    }
}

/// Replaces the trial file `file` of `out` with a fixture.
fn fixture(out: &Path, file: &str, name: &str) {
    let fixtures = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures");
    std::fs::copy(fixtures.join(name), out.join(file)).unwrap();
}

const MC1: &str = "gridworld-pi1/trials/mc/000001.json";

fn edit_mc1(out: &Path, edit: impl FnOnce(&mut Value)) {
    edit_json(&out.join(MC1), edit);
}

fn truncate_iterations(trial: &mut Value, length: usize) {
    for key in ["n_trajectories", "estimates", "uncentered_variance"] {
        trial[key].as_array_mut().unwrap().truncate(length);
    }
}

#[test]
fn trial_files_that_do_not_match_their_configuration_are_named_and_kept() {
    let scratch = scratch();
    let finished = finished_pi1(&scratch);
    // (what is wrong, how the file of trial 1 of MC is damaged, what the refusal says of it)
    let cases: [(&str, Damage, &str); 12] = [
        (
            "a digit changed",
            |out| edit_mc1(out, |t| t["estimates"][1] = 2102.0.into()),
            "was changed after it was written: its checksum",
        ),
        (
            "no checksum",
            |out| {
                edit_mc1(out, |t| {
                    t.as_object_mut().unwrap().remove("checksum");
                })
            },
            "has no \"checksum\": it was written by an older version of xtask",
        ),
        (
            "cut short",
            |out| edit_mc1(out, |t| truncate_iterations(t, 1)),
            "is cut short: 1 of 2 iterations, yet it says it reached the iteration limit",
        ),
        (
            "too long",
            |out| {
                edit_mc1(out, |t| {
                    for key in ["n_trajectories", "estimates", "uncentered_variance"] {
                        let last = t[key][1].clone();
                        t[key].as_array_mut().unwrap().push(last);
                    }
                })
            },
            "has 3 iterations; the configuration runs 1 to 2",
        ),
        (
            "another index",
            |out| edit_mc1(out, |t| t["trial"] = 2.into()),
            "holds trial 2 of gridworld-pi1 / mc",
        ),
        (
            "another method",
            |out| {
                let bpg = out.join("gridworld-pi1/trials/bpg/000001.json");
                std::fs::copy(bpg, out.join(MC1)).unwrap();
            },
            "holds trial 1 of gridworld-pi1 / bpg",
        ),
        (
            "another seed",
            |out| edit_mc1(out, |t| t["seed"] = 7.into()),
            "holds trial 1 of gridworld-pi1 / mc (seed 7), not trial 1 of gridworld-pi1 / mc",
        ),
        (
            "another configuration",
            |out| edit_mc1(out, |t| t["config_hash"] = 1.into()),
            "was run with another configuration or version of the code",
        ),
        (
            "miscounted",
            |out| edit_mc1(out, |t| t["n_trajectories"][0] = 5.into()),
            "counts 5 trajectories after iteration 1, not 4",
        ),
        (
            "cut mid-write",
            |out| fixture(out, MC1, "truncated-trial.json"),
            "is not a trial record of this format (EOF while parsing",
        ),
        (
            "foreign JSON",
            |out| fixture(out, MC1, "foreign.json"),
            "is not a trial record of this format (missing field `experiment`",
        ),
        (
            "not JSON",
            |out| fixture(out, MC1, "not-json.json"),
            "is not a trial record of this format (expected value",
        ),
    ];
    for (what, damage, reason) in cases {
        let out = scratch.path().join(what.replace(' ', "-"));
        copy_dir(&finished, &out);
        damage(&out);
        let before = snapshot(&out);
        let stderr = fail(reproduce_command(&out, &pi1(&[])).output().unwrap());
        let named = format!("{} {reason}", out.join(MC1).display());
        for line in [
            "1 trial file is not a finished trial of this configuration:",
            &named,
            "They are left as they are, and nothing was run",
        ] {
            assert!(stderr.contains(line), "{what}: {line:?} in {stderr}");
        }
        assert!(snapshot(&out) == before, "{what}: a file changed");
    }
    // --force reruns the trial, which writes the file the first run wrote.
    let out = scratch.path().join("cut-short");
    reproduce(&out, &pi1(&["--force"]));
    assert!(std::fs::read(out.join(MC1)).unwrap() == std::fs::read(finished.join(MC1)).unwrap());
    // A trial that stopped early has fewer iterations, and is finished.
    let out = scratch.path().join("stopped-early");
    copy_dir(&finished, &out);
    edit_trial(&out.join(MC1), |t| {
        truncate_iterations(t, 1);
        t["termination"] = "support_lost".into();
    });
    let before = snapshot(&out.join("gridworld-pi1/trials"));
    let stderr = String::from_utf8_lossy(&reproduce(&out, &pi1(&[])).stderr).into_owned();
    assert!(
        stderr.contains("all 12 runs (method × trial) already finished"),
        "{stderr}"
    );
    assert!(snapshot(&out.join("gridworld-pi1/trials")) == before);
}

#[test]
fn a_refused_merge_copies_nothing_and_names_the_folder_or_file() {
    let scratch = scratch();
    let dir = |name: &str| scratch.path().join(name);
    let shard = |name: &str, flags: &[&str]| {
        reproduce(&dir(name), flags);
        dir(name)
    };
    let first = shard("first", &pi1(&["--shard", "0/2"]));
    let second = shard("second", &pi1(&["--shard", "1/2"]));
    let thirds = shard("thirds", &pi1(&["--shard", "1/3"]));
    let pi2 = [
        &["--only", "gridworld-pi2"][..],
        &TINY[..],
        &["--shard", "1/2"],
    ]
    .concat();
    let pi2 = shard("pi2", &pi2);
    let longer = [
        "--only",
        "gridworld-pi1",
        "--trials",
        "3",
        "--iterations",
        "3",
        "--batch-size",
        "4",
        "--shard",
        "1/2",
    ];
    let longer = shard("longer", &longer);
    let copy_of_second = |name: &str| {
        copy_dir(&second, &dir(name));
        dir(name)
    };
    let code = copy_of_second("code");
    edit_json(&code.join("gridworld-pi1/config.json"), |c| {
        c["code_version"] = "0123456789abcdef".into();
        c["commit"] = "feedbeef".into();
    });
    let corrupt = copy_of_second("corrupt");
    let corrupt_file = corrupt.join("gridworld-pi1/trials/bpg/000001.json");
    std::fs::write(&corrupt_file, "{}").unwrap();
    let differing = copy_of_second("differing");
    let mc0 = "gridworld-pi1/trials/mc/000000.json";
    std::fs::copy(first.join(mc0), differing.join(mc0)).unwrap();
    edit_trial(&differing.join(mc0), |t| t["estimates"][1] = 1.5.into());
    let empty = dir("empty");
    std::fs::create_dir(&empty).unwrap();
    let show = |p: &Path| p.display().to_string();
    let cases: [(&str, &Path, Vec<String>); 7] = [
        (
            "shard counts",
            &thirds,
            vec![format!(
                "{} was run with --shard 0/2 and {} with --shard 1/3",
                show(&first),
                show(&thirds)
            )],
        ),
        (
            "--only",
            &pi2,
            vec![format!(
                "only {} holds gridworld-pi1 and only {} holds gridworld-pi2",
                show(&first),
                show(&pi2)
            )],
        ),
        (
            "iterations",
            &longer,
            vec![
                format!("A = {} and B = {}", show(&first), show(&longer)),
                "iterations: 2 in A, 3 in B".into(),
            ],
        ),
        (
            "code version",
            &code,
            vec!["0123456789abcdef in B (commit feedbeef)".into()],
        ),
        (
            "corrupt trial file",
            &corrupt,
            vec![format!("{} is not a trial record", show(&corrupt_file))],
        ),
        (
            "differing trial",
            &differing,
            vec![format!(
                "{} and {} hold different results of trial 0 of gridworld-pi1 / mc",
                show(&first.join(mc0)),
                show(&differing.join(mc0))
            )],
        ),
        (
            "not a results folder",
            &empty,
            vec![format!("{} holds no experiment", show(&empty))],
        ),
    ];
    let before = snapshot(&first);
    for (what, other, expected) in cases {
        let stderr = fail(merge(&[&first, other]));
        for line in expected {
            assert!(stderr.contains(&line), "{what}: {line:?} in {stderr}");
        }
        assert!(
            stderr.to_lowercase().contains("nothing was copied"),
            "{what}: {stderr}"
        );
        assert!(
            snapshot(&first) == before,
            "{what}: the first folder changed"
        );
    }
    let stderr = fail(merge(&[&first]));
    assert!(
        stderr.contains("gridworld-pi1 / mc: trial 1 (shard 1/2)"),
        "{stderr}"
    );
    assert!(
        snapshot(&first) == before,
        "a missing shard: the first folder changed"
    );
    // Shards that differ only in their commit merge: the commit is information only.
    let other_commit = copy_of_second("other-commit");
    set_commit(&other_commit, "0000000000ab");
    succeed(merge(&[&first, &other_commit]));
    let single = finished_pi1(&scratch);
    let results = |d: &Path| std::fs::read(d.join("gridworld-pi1/results.json")).unwrap();
    assert!(results(&first) == results(&single));
}

#[test]
fn the_report_covers_every_experiment_in_the_folder() {
    let scratch = scratch();
    let out = finished_pi1(&scratch);
    let pi1_results = std::fs::read(out.join("gridworld-pi1/results.json")).unwrap();
    // Experiments the report cannot cover: one unfinished (a shard), one unreadable, one whose
    // policy does not exist.
    let stochastic = [
        &["--only", "stochastic-gridworld"][..],
        &TINY[..],
        &["--shard", "0/2"],
    ];
    reproduce(&out, &stochastic.concat());
    std::fs::create_dir(out.join("acrobot")).unwrap();
    std::fs::write(out.join("acrobot/config.json"), "not json").unwrap();
    let sweep = out.join("step-size-gridworld");
    copy_dir(&out.join("gridworld-pi1"), &sweep);
    edit_json(&sweep.join("config.json"), |c| {
        c["experiment"]["name"] = "step-size-gridworld".into();
        c["experiment"]["policy"] = "pi9".into();
    });

    let pi2 = [&["--only", "gridworld-pi2"][..], &TINY[..]].concat();
    let stdout = String::from_utf8_lossy(&reproduce(&out, &pi2).stdout).into_owned();
    assert!(
        stdout.starts_with("1 experiment in ")
            && stdout.contains("(all 2 experiments in the folder)"),
        "{stdout}"
    );
    let report = std::fs::read_to_string(out.join("REPORT.md")).unwrap();
    let (one, two) = (
        report.find("## gridworld-pi1\n"),
        report.find("## gridworld-pi2\n"),
    );
    assert!(one.is_some() && two.is_some() && one < two, "{report}");
    assert!(!report.contains("## stochastic-gridworld\n"));
    for note in [
        "stochastic-gridworld is not in this report: 6 of its 18 runs are missing",
        "acrobot is not in this report: ",
        "acrobot/config.json is not an experiment configuration",
        "step-size-gridworld is not in this report: the policy: unknown policy \"pi9\"",
    ] {
        assert!(report.contains(note), "{note:?} in {report}");
    }
    assert!(std::fs::read(out.join("gridworld-pi1/results.json")).unwrap() == pi1_results);
}

#[test]
fn more_trials_extend_a_finished_run_and_fewer_report_the_first_ones() {
    let scratch = scratch();
    let with = |trials: &'static str| {
        let flags = ["--trials", trials, "--iterations", "2", "--batch-size", "4"];
        [&["--only", "gridworld-pi1"][..], &flags[..]].concat()
    };
    let out = scratch.path().join("grown");
    reproduce(&out, &with("2"));
    let two = std::fs::read(out.join("gridworld-pi1/results.json")).unwrap();
    let stderr = String::from_utf8_lossy(&reproduce(&out, &with("3")).stderr).into_owned();
    assert!(
        stderr.contains("resuming: 8 of 12 runs (method × trial)"),
        "{stderr}"
    );
    let results = |d: &Path| std::fs::read(d.join("gridworld-pi1/results.json")).unwrap();
    assert!(results(&out) == results(&finished_pi1(&scratch)));
    let stderr = String::from_utf8_lossy(&reproduce(&out, &with("2")).stderr).into_owned();
    assert!(
        stderr.contains("all 8 runs (method × trial) already finished"),
        "{stderr}"
    );
    assert!(results(&out) == two);
}

#[test]
fn bad_flags_and_folders_that_are_not_ours_are_refused_before_anything_is_written() {
    let scratch = scratch();
    let fresh = scratch.path().join("fresh");
    let users_report = scratch.path().join("users-report");
    std::fs::create_dir(&users_report).unwrap();
    std::fs::write(users_report.join("REPORT.md"), "# My notes\n").unwrap();
    let users_folder = scratch.path().join("users-folder");
    std::fs::create_dir_all(users_folder.join("gridworld-pi1")).unwrap();
    std::fs::write(users_folder.join("gridworld-pi1/notes.txt"), "mine").unwrap();
    let two_trials = [
        "--only",
        "gridworld-pi1",
        "--trials",
        "2",
        "--iterations",
        "1",
    ];
    let cases: [(&str, &Path, Vec<&str>, String); 7] = [
        (
            "unknown experiment",
            &fresh,
            vec!["--only", "gridworld-pi3"],
            "unknown experiment \"gridworld-pi3\"".into(),
        ),
        (
            "shard index",
            &fresh,
            vec!["--shard", "2/2"],
            "expected I/N with 0 <= I < N".into(),
        ),
        (
            "empty shard",
            &fresh,
            [&two_trials[..], &["--shard", "5/10"]].concat(),
            "--shard 5/10 selects no trial: trial t belongs to shard t mod 10, and the selected \
             experiments have at most 2 trials, so shards 2/10 and above are empty"
                .into(),
        ),
        (
            "no threads",
            &fresh,
            vec!["--threads", "0"],
            "invalid value '0' for '--threads <N>': must be at least 1".into(),
        ),
        (
            "threads in words",
            &fresh,
            vec!["--threads", "many"],
            "expected a number of worker threads".into(),
        ),
        (
            "the user's report",
            &users_report,
            pi1(&[]),
            format!(
                "{} was not written by cargo xtask reproduce",
                users_report.join("REPORT.md").display()
            ),
        ),
        (
            "the user's folder",
            &users_folder,
            pi1(&[]),
            format!(
                "{} exists but is not an experiment folder",
                users_folder.join("gridworld-pi1").display()
            ),
        ),
    ];
    for (what, out, flags, expected) in cases {
        let before = out.exists().then(|| snapshot(out));
        let stderr = fail(reproduce_command(out, &flags).output().unwrap());
        assert!(
            stderr.contains(&expected),
            "{what}: {expected:?} in {stderr}"
        );
        assert!(
            out.exists().then(|| snapshot(out)) == before,
            "{what}: the folder changed"
        );
    }
}

#[test]
fn progress_counts_runs_and_too_many_threads_are_capped() {
    let scratch = scratch();
    let out = scratch.path().join("out");
    let output = reproduce(&out, &pi1(&["--threads", "1000"]));
    let (stdout, stderr) = (
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr),
    );
    assert!(stdout.starts_with("1 experiment in "), "{stdout}");
    assert!(
        stderr.contains("gridworld-pi1: 12/12 runs (4 methods × 3 trials)"),
        "{stderr}"
    );
    let cpus = std::thread::available_parallelism().unwrap().get();
    assert!(
        stderr.contains(&format!("note: --threads 1000 is more than the {cpus} CPU"))
            && stderr.contains(&format!("using {cpus} (the results are the same")),
        "{stderr}"
    );
    let shard = scratch.path().join("shard");
    let stderr =
        String::from_utf8_lossy(&reproduce(&shard, &pi1(&["--shard", "0/2"])).stderr).into_owned();
    assert!(
        stderr.contains("gridworld-pi1: 8/8 runs (4 methods × 2 trials)")
            && stderr.contains("shard 0/2 done in"),
        "{stderr}"
    );
}

#[test]
fn a_damaged_or_deleted_config_keeps_the_trials_and_says_how() {
    let scratch = scratch();
    let finished = finished_pi1(&scratch);
    let config = "gridworld-pi1/config.json";
    // Truncated mid-write: named as damaged, nothing changes, and the advice keeps the trials
    // (no --force, which would once have deleted the 12 valid ones).
    let damaged = scratch.path().join("damaged");
    copy_dir(&finished, &damaged);
    let text = std::fs::read_to_string(damaged.join(config)).unwrap();
    std::fs::write(damaged.join(config), &text[..text.len() / 2]).unwrap();
    let before = snapshot(&damaged);
    let stderr = fail(reproduce_command(&damaged, &pi1(&[])).output().unwrap());
    for expected in [
        format!("{} is damaged", damaged.join(config).display()),
        "the 12 trial files beside it are left as they are".into(),
        "To keep those trials, delete config.json and run again".into(),
    ] {
        assert!(stderr.contains(&expected), "{expected:?} in {stderr}");
    }
    assert!(!stderr.contains("--force"), "{stderr}");
    assert!(snapshot(&damaged) == before, "a file changed");
    // Deleted, as the advice says: the trials are checked one by one and adopted.
    let trials = |dir: &Path| -> Vec<Vec<u8>> {
        snapshot(&dir.join("gridworld-pi1/trials"))
            .into_values()
            .collect()
    };
    for dir in [&damaged, &finished] {
        std::fs::remove_file(dir.join(config)).unwrap();
        let stderr = String::from_utf8_lossy(&reproduce(dir, &pi1(&[])).stderr).into_owned();
        for expected in [
            "has no config.json; its 12 trial files are checked one by one",
            "all 12 runs (method × trial) already finished",
        ] {
            assert!(stderr.contains(expected), "{expected:?} in {stderr}");
        }
        assert!(dir.join(config).is_file(), "config.json is written anew");
    }
    assert!(trials(&damaged) == trials(&finished));
    // --force with a damaged config keeps the trials too: it is not another configuration.
    std::fs::write(damaged.join(config), "{").unwrap();
    let before = trials(&damaged);
    let stderr =
        String::from_utf8_lossy(&reproduce(&damaged, &pi1(&["--force"])).stderr).into_owned();
    assert!(
        stderr.contains("all 12 runs (method × trial) already finished"),
        "{stderr}"
    );
    assert!(trials(&damaged) == before);
}

#[test]
fn sizes_out_of_reach_are_refused_before_anything_is_written() {
    let scratch = scratch();
    let out = scratch.path().join("out");
    let cases: [(&[&str], &str); 3] = [
        (
            &["--trials", "2", "--iterations", "1000000000000"],
            "gridworld-pi1: 2 trials of 4 methods × 1000000000000 iterations (--trials, \
             --iterations) needs at least 384.0 TB of memory",
        ),
        (
            &["--trials", "1000000000000", "--iterations", "1"],
            "1000000000000 trials of 4 methods × 1 iterations (--trials, --iterations) needs \
             at least 192.0 TB",
        ),
        (
            &["--trials", "2", "--batch-size", "1000000000000"],
            "gridworld-pi1: a batch of 1000000000000 trajectories (--batch-size) of up to 100 \
             steps needs at least 6.4 PB",
        ),
    ];
    for (flags, expected) in cases {
        let args = [&["--only", "gridworld-pi1"][..], flags].concat();
        let stderr = fail(reproduce_command(&out, &args).output().unwrap());
        assert!(stderr.contains(expected), "{expected:?} in {stderr}");
        assert!(!out.exists(), "{flags:?}: something was written");
    }
}
