//! `bps design`, and `exact-mse`, `best-behavior` and `design` on a user's MDP file (`--mdp`):
//! values worked out by hand on a one-step MDP, the same numbers from `--mdp` as from
//! `--domain` for the gridworlds' own MDPs, the backward pass of the library against the
//! forward oracle on the written file, and every bad input refused with nothing written.

mod common;

use std::path::Path;

use common::{assert_refused, bps, json};
use serde_json::json;

/// One decision, then the terminal state 1: action 0 pays 1; action 1 pays 3 or −1 with
/// probability ½ each (mean 1, E[R²] = 5). Start in 0, horizon 1, γ = 1.
fn coin() -> serde_json::Value {
    json!({
        "kind": "tabular-mdp",
        "horizon": 1,
        "start_distribution": [1.0, 0.0],
        "terminal_states": [1],
        "transitions": [[[0.0, 1.0], [0.0, 1.0]], [[0.0, 0.0], [0.0, 0.0]]],
        "reward_mean": [[1.0, 1.0], [0.0, 0.0]],
        "reward_second_moment": [[1.0, 5.0], [0.0, 0.0]]
    })
}

fn write(dir: &Path, name: &str, contents: &str) -> String {
    let path = dir.join(name);
    std::fs::write(&path, contents).unwrap();
    path.display().to_string()
}

fn number(value: &serde_json::Value, field: &str) -> f64 {
    value[field]
        .as_f64()
        .unwrap_or_else(|| panic!("{field} in {value}"))
}

#[test]
fn the_design_of_a_one_step_mdp_is_the_hand_computed_optimum() {
    let dir = tempfile::tempdir().unwrap();
    let mdp = write(dir.path(), "coin.json", &coin().to_string());
    let out = dir.path().join("mu.json").display().to_string();
    let epsilon: f64 = 0.01;
    let pdis = json(&bps(&[
        "design",
        "--mdp",
        &mdp,
        "--eval",
        "uniform",
        "--estimator",
        "pdis",
        "--epsilon",
        "0.01",
        "--out",
        &out,
        "--json",
    ]));
    // πe = (½, ½), ρ = 1. MC: E[G²] = ½·1 + ¼·9 + ¼·1 = 3, so Var G = 2.
    assert!((number(&pdis, "value") - 1.0).abs() < 1e-15);
    assert!((number(&pdis, "mc_mse_per_trajectory") - 2.0).abs() < 1e-12);
    // PDIS: U = E[R²|a] = (1, 5); μ* ∝ π√U = (1, √5)/(1 + √5); the behavior written is
    // (1 − ε)μ* + επ, and E[D²] = Σ π² U / μ.
    let root5 = 5f64.sqrt();
    let mu = [
        (1.0 - epsilon) / (1.0 + root5) + epsilon / 2.0,
        (1.0 - epsilon) * root5 / (1.0 + root5) + epsilon / 2.0,
    ];
    let expected = 0.25 * 1.0 / mu[0] + 0.25 * 5.0 / mu[1] - 1.0;
    let got = number(&pdis, "design_mse_per_trajectory");
    assert!((got - expected).abs() < 1e-12, "{got} vs {expected}");
    // Without the floor it is (½ + ½√5)² − 1 = φ, the golden ratio: ε = 0.01 costs little.
    let phi = (1.0 + root5) / 2.0;
    assert!(got > phi && got < phi * 1.001, "{got}");
    assert!((number(&pdis, "design_ratio") - expected / 2.0).abs() < 1e-12);
    // One step: the best stationary softmax can reach μ* (better than the floored one).
    let best = number(&pdis, "best_stationary_mse_per_trajectory");
    assert!(best >= phi * (1.0 - 1e-6) && best <= got, "{best}");
    // The file holds μ itself.
    let table =
        ope_policies::TimeDependentTable::from_json(&std::fs::read_to_string(&out).unwrap())
            .unwrap();
    assert_eq!(
        (table.n_steps(), table.n_states(), table.n_actions()),
        (1, 2, 2)
    );
    for (p, m) in table.probabilities(0, 0).iter().zip(mu) {
        assert!((p - m).abs() < 1e-12, "{p} vs {m}");
    }

    // DR with the exact model: q(0, ·) = (1, 1), so the corrections are 0 for action 0 and
    // R − 1 = ±2 for action 1: U = (0, 4), μ* = (0, 1), and with the floor μ = (ε/2, 1 − ε/2):
    // E[D²] = v² + Σ π² U/μ = 1 + 1/(1 − ε/2). On-policy DR: Σ π U = 2, as MC.
    let dr = json(&bps(&[
        "design",
        "--mdp",
        &mdp,
        "--eval",
        "uniform",
        "--estimator",
        "dr",
        "--epsilon",
        "0.01",
        "--out",
        &out,
        "--force",
        "--json",
    ]));
    assert_eq!(dr["model"], "exact");
    let expected = 1.0 / (1.0 - epsilon / 2.0);
    let got = number(&dr, "design_mse_per_trajectory");
    assert!((got - expected).abs() < 1e-12, "{got} vs {expected}");
    assert!((number(&dr, "on_policy_mse_per_trajectory") - 2.0).abs() < 1e-12);
    assert_eq!(dr["out"], out);
    // exact-mse reads the file back (a time-dependent table) and agrees.
    let check = json(&bps(&[
        "exact-mse",
        "--mdp",
        &mdp,
        "--eval",
        "uniform",
        "--behavior",
        &out,
        "--estimator",
        "dr",
        "--json",
    ]));
    assert!((number(&check, "mse_per_trajectory") - got).abs() < 1e-12);
    assert!(check["gradient_norm"].is_null());
}

/// The sparse form of a gridworld's own MDP.
fn gridworld_file(dir: &Path, gridworld: &ope_envs::Gridworld) -> String {
    write(
        dir,
        "grid.json",
        &serde_json::to_string(gridworld.mdp()).unwrap(),
    )
}

#[test]
fn an_mdp_file_of_a_gridworld_gives_the_domain_s_numbers() {
    let dir = tempfile::tempdir().unwrap();
    let gridworld = ope_envs::Gridworld::stochastic();
    let mdp = gridworld_file(dir.path(), &gridworld);
    let pi1 = common::shipped("stochastic-gridworld-pi1.json")
        .display()
        .to_string();
    let out = dir.path().join("out.json").display().to_string();
    for (estimator, model) in [("pdis", None), ("dr", Some("exact")), ("dr", Some("zero"))] {
        let mut base = vec!["--eval", pi1.as_str(), "--estimator", estimator, "--json"];
        if let Some(model) = model {
            base.extend(["--model", model]);
        }
        let run = |command: &str, source: &[&str], extra: &[&str]| {
            let mut args = vec![command];
            args.extend_from_slice(source);
            args.extend_from_slice(&base);
            args.extend_from_slice(extra);
            json(&bps(&args))
        };
        let (from_file, from_domain) = (
            run("design", &["--mdp", &mdp], &["--out", &out, "--force"]),
            run(
                "design",
                &["--domain", "stochastic-gridworld"],
                &["--out", &out, "--force"],
            ),
        );
        for field in [
            "value",
            "mc_mse_per_trajectory",
            "on_policy_mse_per_trajectory",
            "best_stationary_mse_per_trajectory",
            "design_mse_per_trajectory",
        ] {
            assert_eq!(from_file[field], from_domain[field], "{estimator} {field}");
        }
        let (file_mse, domain_mse) = (
            run("exact-mse", &["--mdp", &mdp], &["--behavior", "uniform"]),
            run(
                "exact-mse",
                &["--domain", "stochastic-gridworld"],
                &["--behavior", "uniform"],
            ),
        );
        assert_eq!(file_mse, domain_mse);
        // The time-dependent optimum is no worse than the best stationary softmax.
        let (design, best) = (
            number(&from_file, "design_mse_per_trajectory"),
            number(&from_file, "best_stationary_mse_per_trajectory"),
        );
        assert!(
            design <= best * (1.0 + 1e-9),
            "{estimator}: {design} > {best}"
        );
    }
}

#[test]
fn the_written_behavior_has_the_library_s_backward_pass_mse() {
    let dir = tempfile::tempdir().unwrap();
    let gridworld = ope_envs::Gridworld::deterministic();
    let mdp = gridworld_file(dir.path(), &gridworld);
    let out = dir.path().join("mu.json").display().to_string();
    let pi2 = common::shipped("gridworld-pi2.json");
    let design = json(&bps(&[
        "design",
        "--mdp",
        &mdp,
        "--eval",
        pi2.to_str().unwrap(),
        "--out",
        &out,
        "--json",
    ]));
    // The backward pass (bps::design) against the forward recursion the command reports, on
    // the probabilities as written (logits ln μ): the same to 1e-9.
    let table = ope_policies::SoftmaxTable::load_json(&pi2).unwrap();
    let optimum = bps::design::optimal_behavior(
        gridworld.mdp(),
        table.probability_matrix(),
        ope_core::Estimator::Pdis,
        None,
        bps::design::DesignConfig::default(),
    )
    .unwrap();
    let reported = number(&design, "design_mse_per_trajectory");
    let backward = optimum.mse.mse_per_trajectory;
    assert!(
        (reported - backward).abs() <= 1e-9 * optimum.mse.second_moment,
        "{reported} vs {backward}"
    );
    // Far below the best stationary softmax on π2 (0.024 of MC, README), as the issue says.
    let ratio = number(&design, "design_ratio");
    assert!(
        ratio < 0.5 * number(&design, "best_stationary_ratio"),
        "{design}"
    );
    let written =
        ope_policies::TimeDependentTable::from_json(&std::fs::read_to_string(&out).unwrap())
            .unwrap();
    assert_eq!(written.n_steps(), 100);
    assert_eq!(written.probability_layers().len(), optimum.behavior.len());
    for (p, q) in written.probability_layers().iter().zip(&optimum.behavior) {
        assert!((p - q).abs() < 1e-12);
    }
}

#[test]
fn the_summary_names_each_row() {
    let dir = tempfile::tempdir().unwrap();
    let mdp = write(dir.path(), "coin.json", &coin().to_string());
    let out = dir.path().join("mu.json").display().to_string();
    let output = bps(&[
        "design",
        "--mdp",
        &mdp,
        "--eval",
        "uniform",
        "--estimator",
        "dr",
        "--out",
        &out,
    ]);
    assert!(output.status.success());
    let text = String::from_utf8(output.stdout).unwrap();
    for part in [
        "DR (exact model) on ",
        "on-policy Monte Carlo",
        "on-policy DR",
        "best stationary softmax",
        "time-dependent optimum (ε = 0.001)",
        "(1 step table) written to",
    ] {
        assert!(text.contains(part), "{text:?} should contain {part:?}");
    }
}

#[test]
fn bad_input_is_refused_and_nothing_is_written() {
    let dir = tempfile::tempdir().unwrap();
    let mdp = write(dir.path(), "coin.json", &coin().to_string());
    let out = dir.path().join("mu.json");
    let shown = out.display().to_string();
    let design = |extra: &[&str]| {
        let mut args = vec!["design", "--out", shown.as_str()];
        args.extend_from_slice(extra);
        bps(&args)
    };
    let with_mdp = |mdp: &str, extra: &[&str]| {
        let mut args = vec!["--mdp", mdp];
        args.extend_from_slice(extra);
        design(&args)
    };
    for epsilon in ["0", "1.5", "-0.1", "NaN"] {
        assert_refused(
            &with_mdp(&mdp, &["--eval", "uniform", "--epsilon", epsilon]),
            &[&format!("--epsilon must lie in (0, 1], got {epsilon}")],
        );
    }
    // Probabilities that do not sum to 1, named by field, state and action, and by file.
    let mut bad = coin();
    bad["transitions"][0][1] = json!([0.0, 0.5]);
    let bad = write(dir.path(), "bad.json", &bad.to_string());
    assert_refused(
        &with_mdp(&bad, &["--eval", "uniform"]),
        &[&format!(
            "MDP file {bad}: invalid tabular MDP: transitions[0][1] (state 0, action 1): the \
             probabilities sum to 0.5, not 1"
        )],
    );
    // A policy that does not fit the MDP, and policies that only the gridworlds have.
    let pi1 = common::shipped("gridworld-pi1.json").display().to_string();
    assert_refused(
        &with_mdp(&mdp, &["--eval", &pi1]),
        &[&format!(
            "the evaluation policy {pi1} does not fit {mdp}: invalid softmax-table policy: \
             expected 2 states × 2 actions, the table has 16 × 4"
        )],
    );
    assert_refused(
        &with_mdp(&mdp, &["--eval", "pi1"]),
        &["pi1 is a shipped policy of the built-in domains; with --mdp"],
    );
    assert_refused(
        &with_mdp(&mdp, &["--eval", "uniform", "--model", "zero"]),
        &["--model zero applies to --estimator dr only: pdis uses no model"],
    );
    assert_refused(
        &design(&["--domain", "acrobot", "--eval", "pie"]),
        &["the exact oracle needs a tabular domain"],
    );
    assert_refused(
        &with_mdp(
            &dir.path().join("missing.json").display().to_string(),
            &["--eval", "uniform"],
        ),
        &["cannot read MDP file"],
    );
    assert!(!out.exists(), "an error wrote {shown}");
    // An existing file is kept.
    std::fs::write(&out, "precious").unwrap();
    assert_refused(
        &with_mdp(&mdp, &["--eval", "uniform"]),
        &[&format!(
            "{shown} already exists: pass --force to replace it"
        )],
    );
    assert_eq!(std::fs::read_to_string(&out).unwrap(), "precious");
}

#[test]
fn behavior_files_of_the_wrong_kind_or_shape_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let mdp = write(dir.path(), "coin.json", &coin().to_string());
    let exact = |eval: &str, behavior: &str| {
        bps(&[
            "exact-mse",
            "--mdp",
            &mdp,
            "--eval",
            eval,
            "--behavior",
            behavior,
            "--estimator",
            "pdis",
        ])
    };
    // A time-dependent table of another shape.
    let table = ope_policies::TimeDependentTable::from_probabilities(1, 3, 2, &[0.5; 6]).unwrap();
    let wrong = write(dir.path(), "wrong.json", &table.to_json());
    assert_refused(
        &exact("uniform", &wrong),
        &[
            "the behavior policy",
            "it has 3 states × 2 actions, the MDP 2 × 2",
        ],
    );
    // As the evaluation policy, it is refused for its kind.
    let fits = ope_policies::TimeDependentTable::from_probabilities(1, 2, 2, &[0.5; 4]).unwrap();
    let fits = write(dir.path(), "fits.json", &fits.to_json());
    assert_refused(
        &exact(&fits, "uniform"),
        &["holds a time-dependent-table policy, but the evaluation policy must be a stationary"],
    );
    // A Gaussian MLP.
    let mlp = write(
        dir.path(),
        "mlp.json",
        r#"{"kind": "gaussian-mlp", "config": {"observation_dim": 1, "action_dim": 1,
            "hidden_sizes": [], "activation": "tanh", "initial_log_std": 0.0},
            "parameters": [0.0, 0.0, 0.0]}"#,
    );
    assert_refused(
        &exact("uniform", &mlp),
        &["holds a gaussian-mlp policy, but a tabular MDP needs a softmax-table policy"],
    );
    // A time-dependent table on a gridworld (--domain) reads too, and one that fits works.
    let uniform =
        ope_policies::TimeDependentTable::from_probabilities(2, 16, 4, &[0.25; 128]).unwrap();
    let uniform = write(dir.path(), "uniform.json", &uniform.to_json());
    let from_file = json(&bps(&[
        "exact-mse",
        "--domain",
        "gridworld",
        "--eval",
        "pi1",
        "--behavior",
        &uniform,
        "--estimator",
        "pdis",
        "--json",
    ]));
    let stationary = json(&bps(&[
        "exact-mse",
        "--domain",
        "gridworld",
        "--eval",
        "pi1",
        "--behavior",
        "uniform",
        "--estimator",
        "pdis",
        "--json",
    ]));
    let (a, b) = (
        number(&from_file, "mse_per_trajectory"),
        number(&stationary, "mse_per_trajectory"),
    );
    assert!((a - b).abs() <= 1e-12 * b, "{a} vs {b}");
    assert!(stationary["gradient_norm"].as_f64().is_some());
}

#[test]
fn best_behavior_takes_an_mdp_file() {
    let dir = tempfile::tempdir().unwrap();
    let mdp = write(dir.path(), "coin.json", &coin().to_string());
    let out = dir.path().join("best.json").display().to_string();
    let best = json(&bps(&[
        "best-behavior",
        "--mdp",
        &mdp,
        "--eval",
        "uniform",
        "--estimator",
        "pdis",
        "--out",
        &out,
        "--json",
    ]));
    // One step: the best softmax reaches the unconstrained optimum φ (hand computation above).
    let phi = (1.0 + 5f64.sqrt()) / 2.0;
    let found = number(&best, "best_mse_per_trajectory");
    assert!((found - phi).abs() < 1e-6 * phi, "{found} vs {phi}");
    ope_policies::SoftmaxTable::load_json(&out)
        .unwrap()
        .check_shape(2, 2)
        .unwrap();
}
