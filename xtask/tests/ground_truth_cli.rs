//! `cargo xtask ground-truth` end to end: the JSON of the uniform policy on the 4x4 gridworld
//! against the value pinned in ope-envs' tests, the shipped policies by name against their
//! metadata, Monte Carlo against the exact value, and one test per kind of bad input (non-zero
//! exit, one message naming the problem, nothing on standard output).

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use ope_policies::{GaussianMlpFile, MlpConfig, checkpoint};

fn ground_truth(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_xtask"))
        .arg("ground-truth")
        .args(args)
        .output()
        .unwrap()
}

fn json(output: &Output) -> serde_json::Value {
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    let stdout = String::from_utf8(output.stdout.clone()).unwrap();
    assert_eq!(stdout.lines().count(), 1, "exactly one line: {stdout}");
    serde_json::from_str(&stdout).unwrap()
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("bps-ground-truth-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

fn shipped(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../data/policies")
        .join(name)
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

/// A failed run: non-zero exit, nothing on stdout, one `error:` message containing `needle`.
fn assert_fails(args: &[&str], needle: &str) {
    let output = ground_truth(args);
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(!output.status.success(), "{args:?} succeeded");
    assert!(output.stdout.is_empty(), "stdout: {:?}", output.stdout);
    assert!(stderr.contains(needle), "{args:?}: {stderr}");
    assert_eq!(stderr.matches("error:").count(), 1, "one message: {stderr}");
}

#[test]
fn unknown_domain() {
    assert_fails(
        &["mountain-car", "--policy", "uniform"],
        "unknown domain \"mountain-car\"",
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
    let other = scratch("not-a-policy.json");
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
    let table = scratch("infinite.json");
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
    let path = scratch("nan.bin");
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
