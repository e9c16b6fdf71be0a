//! `cargo xtask bpg` end to end: every method runs on the shipped gridworld π1 and prints the
//! documented JSON; the output does not depend on the number of threads; bad flags are one
//! clear message and no output.

use std::process::{Command, Output};

fn bpg(args: &[&str], threads: &str) -> Output {
    Command::new(env!("CARGO_BIN_EXE_xtask"))
        .arg("bpg")
        .args(args)
        .env("RAYON_NUM_THREADS", threads)
        .output()
        .unwrap()
}

const SMALL: [&str; 8] = [
    "--domain",
    "gridworld",
    "--policy",
    "pi1",
    "--iterations",
    "4",
    "--batch",
    "20",
];

#[test]
fn every_method_prints_the_documented_json() {
    let mut firsts = Vec::new();
    for method in ["mc", "bpg", "pdis-bpg", "dr-bpg", "oracle-cem"] {
        let output = bpg(&[&SMALL[..], &["--method", method, "--json"]].concat(), "2");
        assert!(
            output.status.success(),
            "{method}: {}",
            String::from_utf8_lossy(&output.stderr)
        );
        let json: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
        assert_eq!(json["method"], method);
        assert_eq!(json["domain"], "gridworld");
        assert_eq!(json["policy"], "pi1");
        assert_eq!(json["n_trajectories"], 80);
        assert_eq!(json["termination"], "max_iterations");
        assert!(json["estimate"].as_f64().unwrap().is_finite());
        let iterations = json["iterations"].as_array().unwrap();
        assert_eq!(iterations.len(), 4);
        assert_eq!(iterations[3]["n_trajectories"], 80);
        assert_eq!(iterations[3]["estimate"], json["estimate"]);
        firsts.push(iterations[0]["estimate"].as_f64().unwrap());
    }
    // Every method starts on-policy with the same seed: the first batch, and so its estimate,
    // is the same (DR-BPG's first model has seen no data, so it is PDIS, which on-policy is the
    // return).
    assert!(
        firsts.windows(2).all(|w| (w[0] - w[1]).abs() < 1e-9),
        "{firsts:?}"
    );
}

#[test]
fn one_thread_and_two_threads_give_identical_json() {
    for method in ["bpg", "dr-bpg"] {
        let args = [&SMALL[..], &["--method", method, "--json"]].concat();
        let (one, two) = (bpg(&args, "1"), bpg(&args, "2"));
        assert!(one.status.success() && two.status.success());
        assert_eq!(one.stdout, two.stdout, "{method}");
    }
    let continuous = [
        "--domain",
        "cartpole-swingup",
        "--policy",
        "pie",
        "--iterations",
        "2",
        "--batch",
        "16",
        "--json",
    ];
    assert_eq!(bpg(&continuous, "1").stdout, bpg(&continuous, "2").stdout);
}

fn assert_rejected(args: &[&str], message: &str) {
    let output = bpg(args, "1");
    assert!(!output.status.success(), "{args:?} must be rejected");
    assert!(output.stdout.is_empty());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        stderr.contains(message),
        "{args:?}: {stderr:?} should mention {message:?}"
    );
}

#[test]
fn bad_flags_are_rejected() {
    assert_rejected(
        &[&SMALL[..], &["--method", "magic"]].concat(),
        "unknown method \"magic\"",
    );
    for alpha in ["0", "-1e-3", "NaN", "inf"] {
        assert_rejected(
            &[&SMALL[..], &["--step-size", alpha]].concat(),
            "--step-size must be finite and positive",
        );
    }
    assert_rejected(
        &["--domain", "gridworld", "--policy", "pi1", "--batch", "1"],
        "--batch must be at least 2",
    );
    assert_rejected(
        &[
            "--domain", "acrobot", "--policy", "pie", "--method", "dr-bpg",
        ],
        "only the gridworlds",
    );
    assert_rejected(
        &["--domain", "mars", "--policy", "pi1"],
        "unknown domain \"mars\"",
    );
}
