//! `cargo xtask reproduce` and `merge` end to end on tiny budgets: every experiment runs and
//! writes parseable outputs; two shards merged equal one run; a run killed part-way and resumed
//! equals an uninterrupted run; the report's table is pinned as a snapshot.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("bps-reproduce-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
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

fn reproduce(out: &Path, extra: &[&str]) -> Output {
    let out = out.to_str().unwrap();
    let mut args = vec!["reproduce", "--out", out];
    args.extend_from_slice(extra);
    succeed(xtask(&args).output().unwrap())
}

const TINY: [&str; 6] = ["--trials", "3", "--iterations", "2", "--batch-size", "4"];

#[test]
fn every_experiment_runs_and_writes_parseable_outputs() {
    let out = scratch("smoke");
    reproduce(
        &out,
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
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn two_merged_shards_equal_one_run() {
    let (single, first, second) = (scratch("single"), scratch("shard0"), scratch("shard1"));
    let only = ["--only", "gridworld-pi1", "--only", "stochastic-gridworld"];
    let args = |extra: &[&'static str]| [&only[..], &TINY[..], extra].concat();
    reproduce(&single, &args(&[]));
    reproduce(&first, &args(&["--shard", "0/2"]));
    reproduce(&second, &args(&["--shard", "1/2"]));
    succeed(
        xtask(&["merge", first.to_str().unwrap(), second.to_str().unwrap()])
            .output()
            .unwrap(),
    );
    for name in ["gridworld-pi1", "stochastic-gridworld"] {
        let read = |dir: &Path| std::fs::read(dir.join(name).join("results.json")).unwrap();
        assert!(
            read(&single) == read(&first),
            "{name}: merged shards differ from one run"
        );
    }
    for dir in [single, first, second] {
        let _ = std::fs::remove_dir_all(dir);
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
    let (killed, uninterrupted) = (scratch("killed"), scratch("uninterrupted"));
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
    for dir in [killed, uninterrupted] {
        let _ = std::fs::remove_dir_all(dir);
    }
}

#[test]
fn report_table_of_a_tiny_run() {
    let out = scratch("snapshot");
    reproduce(
        &out,
        &[&["--only", "gridworld-pi1"][..], &TINY[..]].concat(),
    );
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
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn unknown_experiments_and_bad_shards_are_rejected() {
    let out = scratch("bad");
    let run = |args: &[&str]| {
        xtask(&[&["reproduce", "--out", out.to_str().unwrap()][..], args].concat())
            .output()
            .unwrap()
    };
    let output = run(&["--only", "gridworld-pi3"]);
    assert!(!output.status.success());
    assert!(
        String::from_utf8_lossy(&output.stderr).contains("unknown experiment \"gridworld-pi3\"")
    );
    let output = run(&["--shard", "2/2"]);
    assert!(!output.status.success());
    assert!(String::from_utf8_lossy(&output.stderr).contains("0 <= I < N"));
}
