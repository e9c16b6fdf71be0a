//! The reliability review's cases (issue 25, item 6) on the command line: wrong answers that
//! used to be marked reliable are flagged, panics and aborts are clear errors, standard output
//! that cannot be written is reported (or, a closed pipe, ends the command quietly), absurd
//! sizes are refused before anything is allocated, and unclear messages name the problem.

use std::process::{Command, Output, Stdio};

fn bps(args: &[&str]) -> Command {
    let mut command = Command::new(env!("CARGO_BIN_EXE_bps"));
    command.args(args).stdin(Stdio::null());
    command
}

fn run(args: &[&str]) -> Output {
    bps(args).output().unwrap()
}

/// The stderr of a command that must fail with status 1 (an error, not a panic's 101 or an
/// abort's signal) and print nothing on stdout.
fn refused(args: &[&str]) -> String {
    let output = run(args);
    let stderr = String::from_utf8_lossy(&output.stderr).into_owned();
    assert_eq!(output.status.code(), Some(1), "{args:?}: {stderr}");
    assert!(output.stdout.is_empty(), "{args:?}");
    assert!(!stderr.contains("panicked"), "{args:?}: {stderr}");
    stderr
}

fn json(args: &[&str]) -> serde_json::Value {
    let output = run(args);
    assert!(
        output.status.success(),
        "{args:?}: {}",
        String::from_utf8_lossy(&output.stderr)
    );
    serde_json::from_slice(&output.stdout).unwrap()
}

/// ρ(π2) on the 4x4 gridworld, exact by dynamic programming (`bps ground-truth`).
fn pi2_truth() -> f64 {
    json(&["ground-truth", "gridworld", "--policy", "pi2", "--json"])["value"]
        .as_f64()
        .unwrap()
}

#[test]
fn step_size_1e_2_on_pi2_collapses_onto_the_main_path_and_is_flagged() {
    // These runs (seeds found in a sweep of 100) were marked reliable, with z = −14.0 (bpg)
    // and −31.0 (pdis-bpg) against the exact value: the behavior policy put every trajectory
    // on πe's main path, so all weights were equal (ESS 100 of 100) and no weight check could
    // see it. Their batches' mean of OPE² is far below ρ² ≥ (m₀ − 5 se₀)².
    let truth = pi2_truth();
    for (method, seed) in [("bpg", "10"), ("pdis-bpg", "12")] {
        let run = json(&[
            "bpg",
            "--domain",
            "gridworld",
            "--policy",
            "pi2",
            "--method",
            method,
            "--step-size",
            "1e-2",
            "--seed",
            seed,
            "--json",
        ]);
        let [lo, hi] = [
            run["ci95"][0].as_f64().unwrap(),
            run["ci95"][1].as_f64().unwrap(),
        ];
        assert!(
            hi < truth,
            "{method}: [{lo}, {hi}] misses {truth} from below"
        );
        let diagnostics = &run["diagnostics"];
        assert_eq!(diagnostics["reliable"], false, "{method}: {diagnostics}");
        let warning = diagnostics["warnings"]
            .as_array()
            .unwrap()
            .iter()
            .find(|w| w["kind"] == "variance_collapse")
            .unwrap_or_else(|| panic!("{method}: {diagnostics}"));
        let message = warning["message"].as_str().unwrap();
        assert!(
            message.contains("E[OPE²] ≥ ρ²") && message.contains("--step-size"),
            "{message}"
        );
    }
}

#[test]
fn healthy_runs_on_pi2_are_not_flagged_by_the_variance_test() {
    // MC and the default rules on π2, seeds 0–3 (deterministic given the seeds): over seeds
    // 0–199 the test flagged no run of MC, BPG's default rule, sgd at its tuned α or
    // PDIS-BPG. Two default runs (seeds 20 and 27) fell 0.3% under the bound, because their
    // first batch saw none of π2's rare bad outcomes; the 2% margin is for them.
    for method in ["mc", "bpg", "pdis-bpg"] {
        for seed in ["0", "1", "20", "27"] {
            let run = json(&[
                "bpg",
                "--domain",
                "gridworld",
                "--policy",
                "pi2",
                "--method",
                method,
                "--seed",
                seed,
                "--json",
            ]);
            let warnings = run["diagnostics"]["warnings"].as_array().unwrap();
            assert!(
                warnings.iter().all(|w| w["kind"] != "variance_collapse"),
                "{method} seed {seed}: {warnings:?}"
            );
        }
    }
}

const TINY: [&str; 8] = [
    "--domain",
    "gridworld",
    "--policy",
    "pi1",
    "--iterations",
    "2",
    "--batch",
    "10",
];

#[test]
fn a_step_size_with_a_natural_radius_is_an_error_not_a_panic() {
    for flag in ["--kappa", "--kl-radius"] {
        let stderr =
            refused(&[&["bpg"][..], &TINY, &["--step-size", "1e-2", flag, "0.1"]].concat());
        assert!(
            stderr.contains(&format!("--step-size is sgd's and {flag} is natural's")),
            "{stderr}"
        );
    }
}

#[test]
fn absurd_sizes_are_refused_naming_the_size_before_allocating() {
    let cases = [
        (
            ["--batch", "1e9"],
            "a batch of 1000000000 trajectories (--batch) of up to",
        ),
        (
            ["--iterations", "1e12"],
            "a run of 1000000000000 iterations (--iterations)",
        ),
    ];
    for (flag, expected) in cases {
        let args = [
            &["bpg", "--domain", "gridworld", "--policy", "pi1"][..],
            &flag,
        ]
        .concat();
        let stderr = refused(&args);
        assert!(
            stderr.contains(expected)
                && stderr.contains("needs at least")
                && stderr.contains(" TB "),
            "{stderr}"
        );
    }
}

#[test]
fn too_many_threads_are_clamped_and_change_nothing() {
    let one = json(&[&["bpg"][..], &TINY, &["--threads", "1", "--json"]].concat());
    let output = run(&[&["bpg"][..], &TINY, &["--threads", "1e9", "--json"]].concat());
    assert!(output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        stderr.contains("--threads 1000000000 is more than the"),
        "{stderr}"
    );
    let many: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
    assert_eq!(one, many);
}

#[test]
fn a_huge_step_prints_its_kl_in_a_few_digits() {
    let output = run(&[&["bpg"][..], &TINY, &["--step-size", "1e300"]].concat());
    assert!(output.status.success());
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(
        stdout.contains("was refused that would have moved"),
        "{stdout}"
    );
    let longest_number = stdout
        .split(|c: char| !c.is_ascii_digit())
        .map(str::len)
        .max()
        .unwrap();
    assert!(longest_number < 12, "{stdout}");
}

#[test]
fn a_full_disk_is_reported_and_a_closed_pipe_ends_quietly() {
    let estimate = [
        "estimate",
        "--data",
        "../../data/examples/logs.jsonl",
        "--estimator",
        "is",
    ];
    if std::path::Path::new("/dev/full").exists() {
        let output = bps(&estimate)
            .current_dir(env!("CARGO_MANIFEST_DIR"))
            .stdout(std::fs::File::create("/dev/full").unwrap())
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert_eq!(output.status.code(), Some(1), "{stderr}");
        assert!(
            stderr.contains("cannot write to standard output: No space left on device"),
            "{stderr}"
        );
    }
    // A pipe whose reader is gone before anything is written: every write fails with EPIPE.
    let (reader, writer) = std::io::pipe().unwrap();
    drop(reader);
    let output = bps(&estimate)
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .stdout(writer)
        .stderr(Stdio::piped())
        .output()
        .unwrap();
    assert_eq!(output.status.code(), Some(141));
    assert!(
        output.stderr.is_empty(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
}

#[test]
fn logged_data_in_utf16_or_with_nan_says_so() {
    let dir = tempfile::tempdir().unwrap();
    let line = r#"{"steps":[{"reward":1.0,"behavior_prob":0.5,"target_prob":0.5}]}"#;
    let utf16: Vec<u8> = [0xff, 0xfe]
        .into_iter()
        .chain(line.encode_utf16().flat_map(u16::to_le_bytes))
        .collect();
    let path = dir.path().join("utf16.jsonl");
    std::fs::write(&path, utf16).unwrap();
    let stderr = refused(&[
        "estimate",
        "--data",
        path.to_str().unwrap(),
        "--estimator",
        "is",
    ]);
    assert!(
        stderr.contains("looks like UTF-16") && stderr.contains("save it as UTF-8"),
        "{stderr}"
    );
    // 1e307 twice: IS = 1e307, printed in six significant digits, not 308.
    let path = dir.path().join("huge.jsonl");
    let huge = line.replace("\"reward\":1.0", "\"reward\":1e307");
    std::fs::write(&path, format!("{huge}\n{huge}\n")).unwrap();
    let output = run(&[
        "estimate",
        "--data",
        path.to_str().unwrap(),
        "--estimator",
        "is",
    ]);
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(
        stdout.starts_with("IS estimate over 2 trajectories: 1.000000e307\n"),
        "{stdout}"
    );
    let path = dir.path().join("nan.jsonl");
    std::fs::write(&path, line.replace("\"reward\":1.0", "\"reward\":NaN")).unwrap();
    let stderr = refused(&[
        "estimate",
        "--data",
        path.to_str().unwrap(),
        "--estimator",
        "is",
    ]);
    assert!(
        stderr.contains("line 1: field \"reward\" is NaN") && stderr.contains("finite"),
        "{stderr}"
    );
}
