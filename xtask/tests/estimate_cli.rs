//! `cargo xtask estimate` end to end: the JSON output on a hand-computed example, and one test
//! per kind of bad input, each asserting a non-zero exit, a message naming the line and the
//! field, and no estimate on standard output.

use std::path::PathBuf;
use std::process::{Command, Output};

fn write_data(name: &str, contents: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("bps-estimate-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join(name);
    std::fs::write(&path, contents).unwrap();
    path
}

fn estimate(name: &str, contents: &str, extra: &[&str]) -> Output {
    let path = write_data(name, contents);
    Command::new(env!("CARGO_BIN_EXE_xtask"))
        .arg("estimate")
        .arg("--data")
        .arg(&path)
        .args(extra)
        .output()
        .unwrap()
}

const GOOD: &str = concat!(
    r#"{"steps": [{"state": 0, "action": 1, "reward": 1.0, "behavior_prob": 0.5, "target_prob": 1.0, "v_hat": 1.0, "q_hat": 2.0}, "#,
    r#"{"state": 1, "action": 0, "reward": 2.0, "behavior_prob": 0.5, "target_prob": 0.25, "v_hat": 0.5, "q_hat": 1.0}]}"#,
    "\n",
    r#"{"steps": [{"state": [0.5, -1], "action": [0.1], "reward": 3.0, "behavior_log_prob": -1.0, "target_log_prob": -1.0, "v_hat": 2.0, "q_hat": 2.0}]}"#,
    "\n"
);

#[test]
fn json_output_matches_the_hand_computation() {
    // Trajectory 1: ratios 2 and 0.5, return 3, IS = 3·1 = 3. Trajectory 2: ratio 1, IS = 3.
    // Both values are 3: mean 3, standard error 0.
    let out = estimate("good.jsonl", GOOD, &["--estimator", "is", "--json"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let json: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(json["estimator"], "is");
    assert_eq!(json["estimate"], 3.0);
    assert_eq!(json["std_error"], 0.0);
    assert_eq!(json["n_trajectories"], 2);

    // DR with γ = 1: trajectory 1: δ0 = 1 − 2 + 0.5 = −0.5, δ1 = 2 − 1 = 1;
    // DR = 1 + 2·(−0.5) + 1·1 = 1. Trajectory 2: 2 + 1·(3 − 2) = 3. Mean 2, SE 1.
    let out = estimate("good.jsonl", GOOD, &["--estimator", "dr", "--json"]);
    let json: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(json["estimate"], 2.0);
    assert_eq!(json["std_error"], 1.0);

    // WIS is biased: no standard error or interval.
    let out = estimate("good.jsonl", GOOD, &["--estimator", "wis", "--json"]);
    let json: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(json["std_error"].is_null() && json["ci95"].is_null());
    let text = String::from_utf8(out.stdout).unwrap();
    let keys: Vec<_> = [
        "estimator",
        "estimate",
        "std_error",
        "ci95",
        "n_trajectories",
    ]
    .iter()
    .map(|k| text.find(&format!("\"{k}\"")).unwrap())
    .collect();
    assert!(
        keys.windows(2).all(|w| w[0] < w[1]),
        "fields in the documented order: {text}"
    );
}

#[test]
fn human_readable_summary_names_the_estimator() {
    let out = estimate("good.jsonl", GOOD, &["--estimator", "pdis"]);
    assert!(out.status.success());
    let text = String::from_utf8(out.stdout).unwrap();
    assert!(text.contains("PDIS estimate over 2 trajectories"), "{text}");
    assert!(text.contains("95% interval"), "{text}");
}

/// Runs a bad file and checks the exit status, that nothing reached stdout, and the message.
fn assert_rejected(name: &str, contents: &str, estimator: &str, expected: &[&str]) {
    let out = estimate(name, contents, &["--estimator", estimator, "--json"]);
    assert!(!out.status.success(), "{name} must be rejected");
    assert!(out.stdout.is_empty(), "{name}: no estimate is printed");
    let message = String::from_utf8(out.stderr).unwrap();
    assert_eq!(message.lines().count(), 1, "{name}: one message: {message}");
    for part in expected {
        assert!(
            message.contains(part),
            "{name}: {message:?} should mention {part:?}"
        );
    }
}

const STEP: &str =
    r#"{"state": 0, "action": 1, "reward": 1.0, "behavior_prob": 0.5, "target_prob": 0.5}"#;

fn line(step: &str) -> String {
    format!("{{\"steps\": [{STEP}]}}\n{{\"steps\": [{step}]}}\n")
}

#[test]
fn invalid_json_names_the_line() {
    let contents = format!("{{\"steps\": [{STEP}]}}\n{{\"steps\": [\n");
    assert_rejected(
        "invalid.jsonl",
        &contents,
        "is",
        &["line 2", "not valid JSON"],
    );
}

#[test]
fn a_missing_field_is_named() {
    let step = r#"{"state": 0, "action": 1, "behavior_prob": 0.5, "target_prob": 0.5}"#;
    assert_rejected(
        "missing.jsonl",
        &line(step),
        "is",
        &["line 2", "step 0", "\"reward\""],
    );
    let step = r#"{"action": 1, "reward": 1.0, "behavior_prob": 0.5, "target_prob": 0.5}"#;
    assert_rejected(
        "missing-state.jsonl",
        &line(step),
        "is",
        &["line 2", "\"state\""],
    );
    assert_rejected(
        "missing-steps.jsonl",
        "{}\n",
        "is",
        &["line 1", "\"steps\""],
    );
}

#[test]
fn a_probability_of_zero_or_below_is_rejected() {
    let step =
        r#"{"state": 0, "action": 1, "reward": 1.0, "behavior_prob": 0.0, "target_prob": 0.5}"#;
    assert_rejected(
        "zero.jsonl",
        &line(step),
        "is",
        &["line 2", "\"behavior_prob\"", "(0, 1]"],
    );
    let step =
        r#"{"state": 0, "action": 1, "reward": 1.0, "behavior_prob": 0.5, "target_prob": -0.1}"#;
    assert_rejected(
        "negative.jsonl",
        &line(step),
        "is",
        &["line 2", "\"target_prob\""],
    );
}

#[test]
fn a_probability_above_one_is_rejected() {
    let step =
        r#"{"state": 0, "action": 1, "reward": 1.0, "behavior_prob": 1.5, "target_prob": 0.5}"#;
    assert_rejected(
        "above.jsonl",
        &line(step),
        "is",
        &["line 2", "\"behavior_prob\"", "1.5"],
    );
}

#[test]
fn a_non_finite_number_is_rejected() {
    let step =
        r#"{"state": 0, "action": 1, "reward": 1e999, "behavior_prob": 0.5, "target_prob": 0.5}"#;
    assert_rejected(
        "overflow.jsonl",
        &line(step),
        "is",
        &["line 2", "\"reward\"", "finite"],
    );
    let step =
        r#"{"state": 0, "action": 1, "reward": "NaN", "behavior_prob": 0.5, "target_prob": 0.5}"#;
    assert_rejected(
        "nan.jsonl",
        &line(step),
        "is",
        &["line 2", "\"reward\"", "number"],
    );
    let step = r#"{"state": 0, "action": 1, "reward": 1.0, "behavior_log_prob": -1e999, "target_prob": 0.5}"#;
    assert_rejected(
        "log-overflow.jsonl",
        &line(step),
        "is",
        &["line 2", "\"behavior_log_prob\""],
    );
}

#[test]
fn an_empty_file_is_rejected() {
    assert_rejected("empty.jsonl", "", "is", &["no trajectories"]);
    assert_rejected("blank.jsonl", "\n\n", "mc", &["no trajectories"]);
}

#[test]
fn doubly_robust_needs_v_hat_and_q_hat() {
    let contents = line(STEP);
    assert_rejected("no-model.jsonl", &contents, "dr", &["line 1", "\"v_hat\""]);
    let step = r#"{"state": 0, "action": 1, "reward": 1.0, "behavior_prob": 0.5, "target_prob": 0.5, "v_hat": 1.0}"#;
    let contents = format!("{{\"steps\": [{step}]}}\n");
    assert_rejected("no-q.jsonl", &contents, "wdr", &["line 1", "\"q_hat\""]);
}

#[test]
fn an_unknown_estimator_is_rejected() {
    let out = estimate("good.jsonl", GOOD, &["--estimator", "magic"]);
    assert!(!out.status.success());
    let message = String::from_utf8(out.stderr).unwrap();
    assert!(message.contains("unknown estimator \"magic\""), "{message}");
}
