//! `bps estimate` end to end: the JSON output on a hand-computed example, the files the format
//! accepts, and one row per kind of bad file in `tests/fixtures/estimate/`, each asserting a
//! non-zero exit, one message naming the line (1-based), step and field, and no estimate on
//! standard output.

mod common;

use common::{assert_refused, bps, fixture, json};

fn estimate(data: &str, extra: &[&str]) -> std::process::Output {
    let mut args = vec!["estimate", "--data", data];
    args.extend_from_slice(extra);
    bps(&args)
}

const GOOD: &str = concat!(
    r#"{"steps": [{"state": 0, "action": 1, "reward": 1.0, "behavior_prob": 0.5, "target_prob": 1.0, "v_hat": 1.0, "q_hat": 2.0}, "#,
    r#"{"state": 1, "action": 0, "reward": 2.0, "behavior_prob": 0.5, "target_prob": 0.25, "v_hat": 0.5, "q_hat": 1.0}]}"#,
    "\n",
    r#"{"steps": [{"state": 2, "action": 1, "reward": 3.0, "behavior_log_prob": -1.0, "target_log_prob": -1.0, "v_hat": 2.0, "q_hat": 2.0}]}"#,
    "\n"
);

fn good_file() -> (tempfile::TempDir, String) {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("good.jsonl");
    std::fs::write(&path, GOOD).unwrap();
    let path = path.display().to_string();
    (dir, path)
}

#[test]
fn json_output_matches_the_hand_computation() {
    let (_dir, path) = good_file();
    // Line 1: ratios 2 and 0.5, return 3, IS = 3·1 = 3. Line 2: ratio 1, IS = 3.
    // Both values are 3: mean 3, standard error 0.
    let out = json(&estimate(&path, &["--estimator", "is", "--json"]));
    assert_eq!(out["estimator"], "is");
    assert_eq!(out["estimate"], 3.0);
    assert_eq!(out["std_error"], 0.0);
    assert_eq!(out["n_trajectories"], 2);

    // DR with γ = 1: line 1: δ0 = 1 − 2 + 0.5 = −0.5, δ1 = 2 − 1 = 1;
    // DR = 1 + 2·(−0.5) + 1·1 = 1. Line 2: 2 + 1·(3 − 2) = 3. Mean 2, SE 1.
    let out = json(&estimate(
        &path,
        &["--estimator", "dr", "--ci", "normal", "--json"],
    ));
    assert_eq!(out["estimate"], 2.0);
    assert_eq!(out["std_error"], 1.0);
    assert_eq!(out["ci_method"], "normal");
    let [lo, hi] = [0, 1].map(|i| out["ci95"][i].as_f64().unwrap());
    assert!(
        (lo - (2.0 - 1.959963984540054)).abs() < 1e-12
            && (hi - (2.0 + 1.959963984540054)).abs() < 1e-12
    );
    // Two values have too few distinct ones for the default bootstrap (half its resamples
    // repeat one value, so its ends are infinite): the t interval takes its place and says
    // so, 2 ± t(0.975; 1) · 1 with t(0.975; 1) = 12.706205 (standard tables). Asked for by
    // name, the bootstrap is refused.
    let out = json(&estimate(&path, &["--estimator", "dr", "--json"]));
    assert_eq!(out["ci_method"], "t");
    let [lo, hi] = [0, 1].map(|i| out["ci95"][i].as_f64().unwrap());
    assert!((lo - (2.0 - 12.706_205)).abs() < 1e-5 && (hi - (2.0 + 12.706_205)).abs() < 1e-5);
    assert_refused(
        &estimate(&path, &["--estimator", "dr", "--ci", "bootstrap"]),
        &["--ci bootstrap cannot bound the interval", "use --ci t"],
    );

    // WIS is biased: no standard error or interval (null means "does not apply").
    let out = estimate(&path, &["--estimator", "wis", "--json"]);
    let value = json(&out);
    assert!(value["std_error"].is_null() && value["ci95"].is_null());
    let text = String::from_utf8(out.stdout).unwrap();
    let keys: Vec<_> = [
        "estimator",
        "estimate",
        "std_error",
        "ci95",
        "ci_method",
        "lower_bound",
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
    let (_dir, path) = good_file();
    let out = estimate(&path, &["--estimator", "pdis"]);
    assert!(out.status.success());
    let text = String::from_utf8(out.stdout).unwrap();
    // Line 1: 2·1 + (2·0.5)·2 = 4; line 2: 3. Mean 3.5, standard error 0.5.
    assert!(
        text.contains("PDIS estimate over 2 trajectories: 3.500000"),
        "{text}"
    );
    assert!(text.contains("standard error 0.500000"), "{text}");
    assert!(text.contains("95% interval"), "{text}");
}

/// Files the format accepts, with their estimates worked out by hand.
#[test]
fn documented_edge_cases_are_accepted() {
    // Rewards only: MC = ((1 + 2) + (−1)) / 2 = 1; IS needs the probabilities.
    let out = json(&estimate(
        &fixture("estimate/rewards-only.jsonl"),
        &["--estimator", "mc", "--json"],
    ));
    assert_eq!(
        (out["estimate"].as_f64(), out["std_error"].as_f64()),
        (Some(1.0), Some(2.0))
    );
    assert_refused(
        &estimate(
            &fixture("estimate/rewards-only.jsonl"),
            &["--estimator", "is"],
        ),
        &[
            "line 1, steps[0]: field \"target_prob\" is missing",
            "IS needs it",
        ],
    );
    // A byte-order mark and CRLF line ends: two trajectories of IS value 1.
    let out = json(&estimate(
        &fixture("estimate/bom.jsonl"),
        &["--estimator", "is", "--json"],
    ));
    assert_eq!(
        (out["estimate"].as_f64(), out["n_trajectories"].as_u64()),
        (Some(1.0), Some(2))
    );
    // "steps": [] is an episode with return 0 and weight 1, as in the library: (0 + 1) / 2.
    let out = json(&estimate(
        &fixture("estimate/empty-steps.jsonl"),
        &["--estimator", "is", "--json"],
    ));
    assert_eq!(out["estimate"], 0.5);
    // Huge log-weights do not stop MC, which never reads them.
    let out = json(&estimate(
        &fixture("estimate/weight-overflow.jsonl"),
        &["--estimator", "mc", "--json"],
    ));
    assert_eq!(out["estimate"], 1.5);
    // A single trajectory has no standard error: null, "does not apply".
    let text = estimate(&fixture("estimate/no-model.jsonl"), &["--estimator", "is"]).stdout;
    assert_eq!(
        String::from_utf8(text).unwrap(),
        "IS estimate over 1 trajectory: 1.000000\n(one trajectory: no standard error)\n"
    );
    let out = json(&estimate(
        &fixture("estimate/no-model.jsonl"),
        &["--estimator", "is", "--json"],
    ));
    assert!(out["std_error"].is_null());
}

#[test]
fn bad_files_name_the_line_step_and_field() {
    let cases: &[(&str, &str, &[&str])] = &[
        ("invalid-json", "is", &["line 2: not valid JSON"]),
        ("not-an-object", "mc", &["line 1: expected a JSON object"]),
        (
            "missing-steps",
            "mc",
            &["line 1: field \"steps\" is missing"],
        ),
        (
            "missing-reward",
            "is",
            &["line 2, steps[1]: field \"reward\" is missing"],
        ),
        (
            "reward-string",
            "is",
            &["line 2, steps[1]: field \"reward\" must be a number, got a string (\"NaN\")"],
        ),
        (
            "reward-overflow",
            "is",
            &["line 2: field \"reward\" is not a finite number"],
        ),
        (
            "log-prob-overflow",
            "is",
            &["line 2: field \"behavior_log_prob\" is not a finite number"],
        ),
        (
            "float-action",
            "mc",
            &["line 2, steps[1]: field \"action\" is 1.0, not an integer"],
        ),
        (
            "negative-state",
            "mc",
            &["line 2, steps[1]: field \"state\" is -3, a negative number"],
        ),
        (
            "empty-action",
            "mc",
            &["line 2, steps[1]: field \"action\" is empty"],
        ),
        (
            "mixed-in-a-trajectory",
            "mc",
            &[
                "line 2, steps[1]: field \"state\" is continuous of dimension 2, but line 1, steps[0] gives one that is discrete",
            ],
        ),
        (
            "mixed-in-a-file",
            "mc",
            &[
                "line 2, steps[0]: field \"action\" is discrete (an integer), but line 1, steps[0] gives one that is continuous of dimension 1",
            ],
        ),
        (
            "dimension-changes",
            "is",
            &[
                "line 2, steps[0]: field \"state\" is continuous of dimension 3, but line 1, steps[0] gives one that is continuous of dimension 2",
            ],
        ),
        (
            "state-on-some-steps",
            "mc",
            &["line 2, steps[1]: field \"state\" is missing, but line 1, steps[0] gives one"],
        ),
        (
            "duplicate-key",
            "mc",
            &["line 2: duplicate key \"reward\" (column"],
        ),
        (
            "unknown-field",
            "mc",
            &["line 2, steps[1]: unknown field \"behaviour_prob\""],
        ),
        (
            "behavior-prob-zero",
            "mc",
            &["line 2, steps[1]: field \"behavior_prob\" must lie in (0, 1], got 0"],
        ),
        (
            "prob-above-one",
            "is",
            &["line 2, steps[1]: field \"behavior_prob\" must lie in (0, 1], got 1.5"],
        ),
        ("empty", "is", &["no trajectories"]),
        ("blank-lines", "mc", &["no trajectories"]),
        (
            "no-model",
            "dr",
            &["line 1, steps[0]: field \"v_hat\" is missing, and DR needs it"],
        ),
        (
            "no-model",
            "wdr",
            &["line 1, steps[0]: field \"v_hat\" is missing, and WDR needs it"],
        ),
        (
            "weight-overflow",
            "is",
            &[
                "line 2, steps[1]: the cumulative log importance weight reaches 800.000, above the limit 700",
            ],
        ),
        (
            "invalid-utf8",
            "is",
            &["line 2: not valid UTF-8 (invalid byte at offset 11 of the line)"],
        ),
        (
            "late-bom",
            "is",
            &["line 2: starts with a byte-order mark (U+FEFF)"],
        ),
        (
            "std-error-overflow",
            "mc",
            &[
                "the standard error of the MC estimate is not finite (inf)",
                "rescale the rewards",
            ],
        ),
    ];
    for (file, estimator, expected) in cases {
        let path = fixture(&format!("estimate/{file}.jsonl"));
        let out = estimate(&path, &["--estimator", estimator, "--json"]);
        let message = assert_refused(&out, expected);
        assert!(
            !message.contains("trajectory 0"),
            "{file}: lines, not trajectories: {message}"
        );
    }
}

#[test]
fn endless_data_is_refused_at_the_line_limit() {
    if std::path::Path::new("/dev/zero").exists() {
        assert_refused(
            &estimate("/dev/zero", &["--estimator", "is"]),
            &["line 1 is longer than 16777216 bytes (the limit of one trajectory)"],
        );
    }
}

#[test]
fn a_missing_file_or_a_directory_is_named_once() {
    let dir = tempfile::tempdir().unwrap();
    let shown = dir.path().display().to_string();
    let message = assert_refused(
        &estimate(&shown, &["--estimator", "is"]),
        &[&format!(
            "cannot read {shown}: Is a directory (os error 21)"
        )],
    );
    assert_eq!(message.matches("os error").count(), 1, "{message}");
    assert_refused(
        &estimate("no/such/logs.jsonl", &["--estimator", "is"]),
        &["cannot read no/such/logs.jsonl: No such file or directory (os error 2)"],
    );
}

#[test]
fn flags_are_checked() {
    let (_dir, path) = good_file();
    // A negative value is a value (not "unexpected argument '-0.5'"), and it is refused.
    assert_refused(
        &estimate(&path, &["--estimator", "is", "--gamma", "-0.5"]),
        &["--gamma must lie in [0, 1], got -0.5"],
    );
    // An unknown estimator: clap lists the possible ones.
    let out = estimate(&path, &["--estimator", "magic"]);
    assert!(!out.status.success() && out.stdout.is_empty());
    let message = String::from_utf8_lossy(&out.stderr);
    assert!(
        message.contains("invalid value 'magic' for '--estimator <ESTIMATOR>'")
            && message.contains("[possible values: mc, is, pdis, dr, wis, wpdis, wdr]"),
        "{message}"
    );
}
