//! `bps ground-truth` end to end, run from a folder outside the checkout: the JSON of the
//! uniform policy on the 4x4 gridworld against the value pinned in ope-envs' tests, the shipped
//! policies by name against their metadata, Monte Carlo against the exact value, and one test
//! per kind of bad input (non-zero exit, one message naming the problem, nothing on standard
//! output), the bad policy files under `tests/fixtures/policies/`.

mod common;

use std::path::PathBuf;
use std::process::Output;

use common::{assert_refused, fixture, json, shipped};
use ope_policies::{GaussianMlpFile, MlpConfig, checkpoint};

fn ground_truth(args: &[&str]) -> Output {
    let mut all = vec!["ground-truth"];
    all.extend_from_slice(args);
    common::bps(&all)
}

/// A scratch file in a folder that lives as long as the returned guard.
fn scratch(name: &str) -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join(name);
    (dir, path)
}

#[test]
fn uniform_gridworld_json_is_the_pinned_exact_value() {
    let value = json(&ground_truth(&[
        "gridworld",
        "--policy",
        "uniform",
        "--json",
    ]));
    // Pinned in crates/ope-envs/tests/gridworld.rs from a separate script.
    let v = value["value"].as_f64().unwrap();
    assert!((v - -72.41272259825301).abs() < 1e-9, "{v}");
    assert_eq!(value["domain"], "gridworld");
    assert_eq!(value["policy"], "uniform");
    assert_eq!(value["std_error"], 0.0);
    assert_eq!(value["method"], "exact");
    assert!(value["n_rollouts"].is_null());
    let keys: Vec<_> = value.as_object().unwrap().keys().cloned().collect();
    assert_eq!(keys.len(), 6, "{keys:?}");
}

#[test]
fn shipped_policies_by_name_give_their_recorded_values() {
    for (domain, name) in [
        ("gridworld", "pi1"),
        ("gridworld", "pi2"),
        ("stochastic-gridworld", "pi1"),
        ("stochastic-gridworld", "pi2"),
    ] {
        let value = json(&ground_truth(&[domain, "--policy", name, "--json"]));
        let meta: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(shipped(&format!("{domain}-{name}.meta.json"))).unwrap(),
        )
        .unwrap();
        assert_eq!(value["value"], meta["value"], "{domain} {name}");
    }
    // A continuous policy by name, with few roll-outs (the 1,000,000 of the metadata take
    // seconds in a release build, minutes in the test profile).
    let value = json(&ground_truth(&[
        "cartpole-swingup",
        "--policy",
        "pie",
        "--rollouts",
        "2000",
        "--json",
    ]));
    assert_eq!(value["method"], "monte-carlo");
    assert_eq!(value["n_rollouts"], 2000);
    let meta: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(shipped("cartpole-swingup-pie.meta.json")).unwrap(),
    )
    .unwrap();
    // 2,000 roll-outs against 1,000,000 with independent seeds would be 5 standard errors
    // apart once in 1.7 million; the same seed makes the first 2,000 roll-outs common, so the
    // difference is smaller still.
    let (v, se) = (
        value["value"].as_f64().unwrap(),
        value["std_error"].as_f64().unwrap(),
    );
    assert!(
        (v - meta["value"].as_f64().unwrap()).abs() < 5.0 * se,
        "{v} ± {se}"
    );
}

#[test]
fn monte_carlo_on_a_gridworld_agrees_with_the_exact_value() {
    let value = json(&ground_truth(&[
        "stochastic-gridworld",
        "--policy",
        "uniform",
        "--rollouts",
        "20000",
        "--seed",
        "7",
        "--json",
    ]));
    assert_eq!(value["method"], "monte-carlo");
    let (v, se) = (
        value["value"].as_f64().unwrap(),
        value["std_error"].as_f64().unwrap(),
    );
    // Five standard errors around the exact −126.0408212141468: a 1-in-1.7-million miss.
    assert!((v - -126.0408212141468).abs() < 5.0 * se, "{v} ± {se}");
}

/// A failed run: non-zero exit, nothing on stdout, one `error:` line containing `needle`.
fn assert_fails(args: &[&str], needle: &str) {
    assert_refused(&ground_truth(args), &[needle]);
}

/// A value clap refuses: non-zero exit, nothing on stdout, a message containing `needle`.
fn assert_flag_refused(args: &[&str], needle: &str) {
    let output = ground_truth(args);
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        !output.status.success() && output.stdout.is_empty(),
        "{args:?}: {stderr}"
    );
    assert!(stderr.contains(needle), "{args:?}: {stderr}");
    assert_eq!(stderr.matches("error:").count(), 1, "one message: {stderr}");
}

#[test]
fn unknown_domain() {
    assert_flag_refused(
        &["mountain-car", "--policy", "uniform"],
        "invalid value 'mountain-car' for '<DOMAIN>'",
    );
    assert_flag_refused(
        &["mountain-car", "--policy", "uniform"],
        "[possible values: gridworld, stochastic-gridworld, cartpole-swingup, acrobot]",
    );
}

#[test]
fn unknown_policy_name() {
    assert_fails(
        &["gridworld", "--policy", "greedy"],
        "unknown policy \"greedy\"",
    );
    assert_fails(
        &["acrobot", "--policy", "pi1"],
        "policy \"pi1\" does not exist for acrobot",
    );
    assert_fails(
        &["gridworld", "--policy", "pie"],
        "policy \"pie\" does not exist for gridworld",
    );
}

#[test]
fn policy_file_of_the_wrong_shape() {
    // The 4x4 gridworld's π1 on the 10x10 gridworld.
    let path = shipped("gridworld-pi1.json");
    assert_fails(
        &["stochastic-gridworld", "--policy", path.to_str().unwrap()],
        "expected 100 states × 4 actions, the table has 16 × 4",
    );
    // Cart-pole's policy (4 observations) on the acrobot (6).
    let path = shipped("cartpole-swingup-pie.bin");
    assert_fails(
        &["acrobot", "--policy", path.to_str().unwrap()],
        "expected observations of length 6",
    );
}

#[test]
fn policy_file_of_the_wrong_kind() {
    let table = shipped("gridworld-pi1.json");
    assert_fails(
        &["cartpole-swingup", "--policy", table.to_str().unwrap()],
        "holds a softmax-table policy, but cartpole-swingup needs a gaussian-mlp policy",
    );
    let mlp = shipped("acrobot-pie.bin");
    assert_fails(
        &["gridworld", "--policy", mlp.to_str().unwrap()],
        "holds a gaussian-mlp policy, but gridworld needs a softmax-table policy",
    );
    let (_dir, other) = scratch("not-a-policy.json");
    std::fs::write(&other, r#"{"kind": "decision-tree"}"#).unwrap();
    assert_fails(
        &["gridworld", "--policy", other.to_str().unwrap()],
        "unknown policy kind \"decision-tree\"",
    );
    assert_fails(
        &["gridworld", "--policy", "no/such/file.json"],
        "cannot read policy file no/such/file.json",
    );
}

#[test]
fn non_finite_parameter() {
    // JSON cannot spell NaN; a number too large for f64 is how a non-finite value arrives.
    let theta: Vec<String> = (0..16)
        .map(|s| {
            if s == 5 {
                "[1e999, 0, 0, 0]".to_owned()
            } else {
                "[0, 0, 0, 0]".to_owned()
            }
        })
        .collect();
    let (_table_dir, table) = scratch("infinite.json");
    std::fs::write(
        &table,
        format!(
            r#"{{"kind": "softmax-table", "n_states": 16, "n_actions": 4, "temperature": 1.0, "theta": [{}]}}"#,
            theta.join(", ")
        ),
    )
    .unwrap();
    assert_fails(
        &["gridworld", "--policy", table.to_str().unwrap()],
        "is not finite",
    );

    // A checkpoint whose parameter 3 is NaN.
    let config = MlpConfig::new(4, 1);
    let mut parameters = vec![0.0; config.n_parameters()];
    parameters[3] = f64::NAN;
    let file = GaussianMlpFile {
        kind: "gaussian-mlp".to_owned(),
        config,
        parameters,
    };
    let (_dir, path) = scratch("nan.bin");
    std::fs::write(&path, checkpoint::to_bytes(&file).unwrap()).unwrap();
    assert_fails(
        &[
            "cartpole-swingup",
            "--policy",
            path.to_str().unwrap(),
            "--rollouts",
            "10",
        ],
        "parameter 3 is not finite",
    );
}

#[test]
fn too_few_rollouts() {
    assert_fails(
        &["gridworld", "--policy", "uniform", "--rollouts", "1"],
        "--rollouts must be at least 2",
    );
}

#[test]
fn the_seed_of_an_exact_value_is_refused() {
    assert_fails(
        &["gridworld", "--policy", "pi1", "--seed", "3"],
        "--seed applies to Monte Carlo roll-outs, and the value of a policy on gridworld is exact \
         without --rollouts",
    );
    // With --rollouts it is used.
    let value = json(&ground_truth(&[
        "gridworld",
        "--policy",
        "uniform",
        "--rollouts",
        "100",
        "--seed",
        "3",
        "--json",
    ]));
    assert_eq!(value["method"], "monte-carlo");
}

#[test]
fn counts_and_seeds_are_parsed_as_a_user_writes_them() {
    let value = json(&ground_truth(&[
        "gridworld",
        "--policy",
        "uniform",
        "--rollouts",
        "2e2",
        "--json",
    ]));
    assert_eq!(value["n_rollouts"], 200);
    assert_flag_refused(
        &["gridworld", "--policy", "uniform", "--rollouts", "1.5e2x"],
        "expected a whole number such as 1000000 or 1e6, got \"1.5e2x\"",
    );
    // A negative value reaches the parser (clap would otherwise say "unexpected argument").
    assert_flag_refused(
        &["gridworld", "--policy", "uniform", "--rollouts", "-5"],
        "expected a whole number such as 1000000 or 1e6, got \"-5\"",
    );
    assert_flag_refused(
        &[
            "gridworld",
            "--policy",
            "uniform",
            "--rollouts",
            "10",
            "--seed",
            "-1",
        ],
        "expected a whole number from 0 to 18446744073709551615, got \"-1\"",
    );
}

#[test]
fn bad_policy_files_say_what_is_wrong() {
    let cases = [
        (
            "policies/empty.bin",
            "cartpole-swingup",
            "is empty: a policy file is a softmax-table or gaussian-mlp JSON file, or a checkpoint",
        ),
        ("policies/empty.json", "gridworld", "is empty"),
        (
            "policies/five-bytes.bin",
            "cartpole-swingup",
            "truncated checkpoint: expected 24 bytes, found 5",
        ),
        (
            "policies/garbage.bin",
            "acrobot",
            "not a bps policy checkpoint: the file does not start with the magic bytes \"BPSPOLCY\"",
        ),
        (
            "policies/not-utf8.json",
            "gridworld",
            "is neither a policy checkpoint (it does not start with the magic bytes BPSPOLCY) nor a JSON policy file (it is not UTF-8 text)",
        ),
    ];
    for (file, domain, expected) in cases {
        let path = fixture(file);
        assert_fails(&[domain, "--policy", &path, "--rollouts", "10"], expected);
        assert_fails(&[domain, "--policy", &path, "--rollouts", "10"], &path);
    }
    let dir = tempfile::tempdir().unwrap();
    let shown = format!("{}/", dir.path().display());
    assert_fails(&["gridworld", "--policy", &shown], "it is a directory");
    if std::path::Path::new("/dev/zero").exists() {
        assert_fails(
            &["acrobot", "--policy", "/dev/zero", "--rollouts", "10"],
            "cannot read policy file /dev/zero: larger than the limit of 67108864 bytes for a policy file",
        );
    }
}

#[test]
fn corrupt_checkpoints_say_what_is_wrong() {
    let original = std::fs::read(shipped("cartpole-swingup-pie.bin")).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let write = |name: &str, bytes: &[u8]| {
        let path = dir.path().join(name);
        std::fs::write(&path, bytes).unwrap();
        path.display().to_string()
    };
    // Eight garbage bytes in the weights.
    let mut garbage = original.clone();
    let middle = garbage.len() / 2;
    garbage[middle..middle + 8].copy_from_slice(&[0xde, 0xad, 0xbe, 0xef, 0, 1, 2, 3]);
    let path = write("garbage-weights.bin", &garbage);
    assert_fails(
        &["cartpole-swingup", "--policy", &path, "--rollouts", "10"],
        "corrupt checkpoint payload: checksum mismatch",
    );
    // The number of hidden layers set to 0 (the byte after the kind string and two dims).
    let mut hidden = original.clone();
    let kind = hidden
        .windows(12)
        .position(|w| w == b"gaussian-mlp")
        .unwrap();
    assert_eq!(hidden[kind + 14], 2, "two hidden layers");
    hidden[kind + 14] = 0;
    let path = write("no-hidden-layers.bin", &hidden);
    assert_fails(
        &["cartpole-swingup", "--policy", &path, "--rollouts", "10"],
        "checksum mismatch",
    );
    // Cut short.
    let path = write("truncated.bin", &original[..original.len() - 100]);
    assert_fails(
        &["cartpole-swingup", "--policy", &path, "--rollouts", "10"],
        &format!(
            "truncated checkpoint: expected {} bytes, found {}",
            original.len(),
            original.len() - 100
        ),
    );
}
