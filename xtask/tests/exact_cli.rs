//! `cargo xtask exact-mse` and `best-behavior` end to end on the shipped gridworld policies.

use std::process::{Command, Output};

fn xtask(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_xtask"))
        .args(args)
        .output()
        .unwrap()
}

fn json(output: Output) -> serde_json::Value {
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    serde_json::from_slice(&output.stdout).unwrap()
}

#[test]
fn on_policy_exact_mse_is_the_variance_of_the_return_for_is_and_pdis() {
    let run = |estimator| {
        json(xtask(&[
            "exact-mse",
            "--domain",
            "gridworld",
            "--eval",
            "pi1",
            "--behavior",
            "pi1",
            "--estimator",
            estimator,
            "--json",
        ]))
    };
    let (is, pdis) = (run("is"), run("pdis"));
    // ρ(π1) is pinned in data/policies/gridworld-pi1.meta.json.
    assert!((is["value"].as_f64().unwrap() - 10.870021188908543).abs() < 1e-9);
    let m = |j: &serde_json::Value| j["mse_per_trajectory"].as_f64().unwrap();
    assert!((m(&is) - m(&pdis)).abs() < 1e-9 * m(&is));
    // The variance of the return, by a different route: the exact distribution of g(H) under π1
    // (integer rewards, γ = 1) from the shipped table.
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap();
    let pi1 = ope_policies::SoftmaxTable::load_json(root.join("data/policies/gridworld-pi1.json"))
        .unwrap();
    let gridworld = ope_envs::Gridworld::deterministic();
    let distribution =
        bps::exact::return_distribution(gridworld.mdp(), pi1.probability_matrix()).unwrap();
    let mean: f64 = distribution.iter().map(|(g, p)| g * p).sum();
    let variance: f64 = distribution
        .iter()
        .map(|(g, p)| (g - mean).powi(2) * p)
        .sum();
    assert!(
        (m(&is) - variance).abs() <= 1e-9 * variance,
        "{} vs {variance}",
        m(&is)
    );
    assert!(is["gradient_norm"].as_f64().unwrap() > 0.0);
}

#[test]
fn best_behavior_beats_the_evaluation_policy_and_writes_a_loadable_table() {
    let dir = std::env::temp_dir().join(format!("bps-best-behavior-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    for eval in ["pi1", "pi2"] {
        let out = dir.join(format!("{eval}.json"));
        let best = json(xtask(&[
            "best-behavior",
            "--domain",
            "gridworld",
            "--eval",
            eval,
            "--out",
            out.to_str().unwrap(),
            "--json",
        ]));
        let ratio = best["ratio"].as_f64().unwrap();
        assert!(ratio < 1.0, "{eval}: best/on-policy = {ratio}");
        // The written policy is a valid behavior policy whose exact MSE is the one reported.
        let check = json(xtask(&[
            "exact-mse",
            "--domain",
            "gridworld",
            "--eval",
            eval,
            "--behavior",
            out.to_str().unwrap(),
            "--json",
        ]));
        let reported = best["best_mse_per_trajectory"].as_f64().unwrap();
        assert!(
            (check["mse_per_trajectory"].as_f64().unwrap() - reported).abs() <= 1e-9 * reported
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn bad_input_is_rejected() {
    let fail = |args: &[&str], message: &str| {
        let output = xtask(args);
        assert!(!output.status.success());
        assert!(output.stdout.is_empty());
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert!(
            stderr.contains(message),
            "{stderr:?} should mention {message:?}"
        );
    };
    fail(
        &[
            "exact-mse",
            "--domain",
            "acrobot",
            "--eval",
            "pie",
            "--behavior",
            "pie",
        ],
        "needs a tabular domain",
    );
    fail(
        &[
            "exact-mse",
            "--domain",
            "gridworld",
            "--eval",
            "pi1",
            "--behavior",
            "pi1",
            "--estimator",
            "wis",
        ],
        "unknown estimator \"wis\"",
    );
    fail(
        &[
            "exact-mse",
            "--domain",
            "gridworld",
            "--eval",
            "pi3",
            "--behavior",
            "pi1",
        ],
        "unknown policy \"pi3\"",
    );
}
