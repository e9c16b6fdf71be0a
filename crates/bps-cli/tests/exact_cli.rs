//! `bps exact-mse` and `bps best-behavior` end to end on the shipped gridworld policies, run
//! from a folder outside the checkout; `best-behavior --out` never replaces a file unasked.

mod common;

use common::{assert_refused, bps_line, json};

/// `exact-mse` of `eval` under `behavior` on the 4x4 gridworld, with `extra` flags.
fn exact_mse(eval: &str, behavior: &str, extra: &str) -> serde_json::Value {
    let command = format!("exact-mse --domain gridworld --eval {eval} --json {extra}");
    json(&bps_line(&command, &["--behavior", behavior]))
}

#[test]
fn on_policy_exact_mse_is_the_variance_of_the_return_for_is_and_pdis() {
    let (is, pdis) = (
        exact_mse("pi1", "pi1", "--estimator is"),
        exact_mse("pi1", "pi1", "--estimator pdis"),
    );
    // ρ(π1) is pinned in data/policies/gridworld-pi1.meta.json.
    assert!((is["value"].as_f64().unwrap() - 10.870021188908543).abs() < 1e-9);
    let m = |j: &serde_json::Value| j["mse_per_trajectory"].as_f64().unwrap();
    assert!((m(&is) - m(&pdis)).abs() < 1e-9 * m(&is));
    // The variance of the return, by a different route: the exact distribution of g(H) under π1
    // (integer rewards, γ = 1) from the shipped table.
    let pi1 = ope_policies::SoftmaxTable::load_json(common::shipped("gridworld-pi1.json")).unwrap();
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
    let scratch = tempfile::tempdir().unwrap();
    for eval in ["pi1", "pi2"] {
        let out = scratch.path().join(format!("{eval}.json"));
        let out = out.to_str().unwrap();
        let command = format!("best-behavior --domain gridworld --eval {eval} --json");
        let best = json(&bps_line(&command, &["--out", out]));
        let ratio = best["ratio"].as_f64().unwrap();
        assert!(ratio < 1.0, "{eval}: best/on-policy = {ratio}");
        // The written policy is a valid behavior policy whose exact MSE is the one reported.
        let check = exact_mse(eval, out, "");
        let reported = best["best_mse_per_trajectory"].as_f64().unwrap();
        assert!(
            (check["mse_per_trajectory"].as_f64().unwrap() - reported).abs() <= 1e-9 * reported
        );
    }
}

#[test]
fn bad_input_is_rejected() {
    let fail = |command: &str, message: &str| {
        let output = bps_line(command, &[]);
        assert!(!output.status.success());
        assert!(output.stdout.is_empty());
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert!(
            stderr.contains(message),
            "{stderr:?} should mention {message:?}"
        );
        assert_eq!(stderr.matches("error:").count(), 1, "{stderr}");
    };
    fail(
        "exact-mse --domain acrobot --eval pie --behavior pie",
        "needs a tabular domain",
    );
    fail(
        "exact-mse --domain gridworld --eval pi1 --behavior pi1 --estimator wis",
        "invalid value 'wis' for '--estimator <ESTIMATOR>'",
    );
    fail(
        "exact-mse --domain gridworld --eval pi3 --behavior pi1",
        "unknown policy \"pi3\"",
    );
}

#[test]
fn a_model_is_refused_where_the_estimator_uses_none() {
    for estimator in ["is", "pdis"] {
        let command = format!(
            "exact-mse --domain gridworld --eval pi1 --behavior uniform --estimator {estimator} \
             --model zero"
        );
        assert_refused(
            &bps_line(&command, &[]),
            &[&format!(
                "--model zero applies to --estimator dr only: {estimator} uses no model"
            )],
        );
    }
    // DR with the zero model is PDIS, trajectory by trajectory: the same exact MSE.
    let mse = |extra| {
        exact_mse("pi1", "uniform", extra)["mse_per_trajectory"]
            .as_f64()
            .unwrap()
    };
    let (dr_zero, pdis) = (mse("--estimator dr --model zero"), mse("--estimator pdis"));
    assert!(
        (dr_zero - pdis).abs() <= 1e-12 * pdis,
        "{dr_zero} vs {pdis}"
    );
}

#[test]
fn best_behavior_never_replaces_a_file_unasked() {
    let scratch = tempfile::tempdir().unwrap();
    let out = scratch.path().join("best.json");
    let shown = out.display().to_string();
    std::fs::write(&out, "precious").unwrap();
    let command = "best-behavior --domain gridworld --eval pi1 --max-iterations 3";
    assert_refused(
        &bps_line(command, &["--out", &shown]),
        &[&format!(
            "{shown} already exists: pass --force to replace it"
        )],
    );
    assert_eq!(std::fs::read_to_string(&out).unwrap(), "precious");
    // --force replaces it with a loadable table, leaving no temporary file behind.
    let output = bps_line(command, &["--out", &shown, "--force"]);
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    ope_policies::SoftmaxTable::load_json(&out).unwrap();
    let files: Vec<_> = std::fs::read_dir(scratch.path()).unwrap().collect();
    assert_eq!(files.len(), 1, "{files:?}");
    // A directory or a missing folder is refused before the search, each said once.
    let folder = scratch.path().display().to_string();
    let message = assert_refused(
        &bps_line(command, &["--out", &folder]),
        &["is a directory: give the path of a file to write"],
    );
    assert_eq!(message.matches("directory").count(), 1, "{message}");
    assert_refused(
        &bps_line(command, &["--out", "no/such/folder/best.json"]),
        &["cannot write no/such/folder/best.json: the folder no/such/folder does not exist"],
    );
}

#[test]
fn best_behavior_never_writes_into_the_shipped_policies_unasked() {
    let policies = common::shipped("");
    let command = "best-behavior --domain gridworld --eval pi1 --max-iterations 3";
    let shipped = policies.join("gridworld-pi1.json").display().to_string();
    assert_refused(
        &bps_line(command, &["--out", &shipped]),
        &[&format!(
            "{shipped} already exists: pass --force to replace it"
        )],
    );
    // A new file in the checkout's data/policies/, or in any folder holding its files.
    let new = policies.join("best.json").display().to_string();
    assert_refused(
        &bps_line(command, &["--out", &new]),
        &["holds the shipped policies (data/policies/): pass --force to write"],
    );
    assert!(!policies.join("best.json").exists());
    let copy = tempfile::tempdir().unwrap();
    std::fs::write(copy.path().join("acrobot-pie.meta.json"), "{}").unwrap();
    let out = copy.path().join("best.json").display().to_string();
    assert_refused(
        &bps_line(command, &["--out", &out]),
        &["holds the shipped policies"],
    );
}

#[test]
fn max_iterations_are_counts() {
    let scratch = tempfile::tempdir().unwrap();
    let out = scratch.path().join("best.json").display().to_string();
    let command = "best-behavior --domain gridworld --eval pi1 --max-iterations 2e0 --json";
    let best = json(&bps_line(command, &["--out", &out]));
    assert!(best["iterations"].as_u64().unwrap() <= 2, "{best}");
}
