//! `bps bpg` end to end, run from a folder outside the checkout: every method runs on the
//! shipped gridworld π1 and prints the documented JSON; the output does not depend on the
//! number of threads; the update flags choose the rule; a collapsed run says so (the collapse
//! that looks healthy: tests/mean_weight.rs); bad flags are one clear message and no output.

use std::process::{Command, Output};

fn bpg(args: &[&str], threads: &str) -> Output {
    let dir = tempfile::tempdir().unwrap();
    Command::new(env!("CARGO_BIN_EXE_bps"))
        .arg("bpg")
        .args(args)
        .env("RAYON_NUM_THREADS", threads)
        .current_dir(dir.path())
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
        // What was run, and whether to trust it.
        assert_eq!(json["seed"], 0);
        assert_eq!(json["batch_size"], 20);
        // The default interval is the bootstrap's, around the estimate.
        let estimate = json["estimate"].as_f64().unwrap();
        let ci = json["ci95"].as_array().unwrap();
        assert!(ci[0].as_f64().unwrap() < estimate && estimate < ci[1].as_f64().unwrap());
        assert_eq!(json["ci_method"], "bootstrap");
        assert!(json["lower_bound"].is_null());
        assert!(json["diagnostics"]["reliable"].is_boolean(), "{method}");
        let mean_weight = json["diagnostics"]["mean_weight"].as_f64().unwrap();
        if method == "mc" {
            // On-policy every weight is exactly 1, and there is no tail to fit.
            assert_eq!(mean_weight, 1.0);
            assert_eq!(json["diagnostics"]["mean_weight_std_error"], 0.0);
            assert!(json["diagnostics"]["pareto_k"].is_null());
        }
        assert!(json["diagnostics"]["warnings"].is_array());
        let has_rule = matches!(method, "bpg" | "pdis-bpg" | "dr-bpg");
        assert_eq!(json["update"].is_object(), has_rule, "{method}");
        for record in iterations {
            assert!(record["batch_mean"].as_f64().unwrap().is_finite());
            assert!(record["effective_sample_size"].as_f64().unwrap() >= 1.0);
            assert!(record["mean_weight"].as_f64().unwrap() > 0.0);
            assert_eq!(record["kl_step"].is_number(), has_rule, "{method}");
        }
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
    // DR-BPG with each value model: the models' evaluation in the chunks and their fit from
    // the chunks' rows do not depend on the threads either.
    for model in ["action", "state"] {
        let args = [&continuous[..], &["--method", "dr-bpg", "--model", model]].concat();
        let (one, two) = (bpg(&args, "1"), bpg(&args, "2"));
        assert!(one.status.success() && two.status.success(), "{model}");
        assert_eq!(one.stdout, two.stdout, "dr-bpg with the {model} model");
    }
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

fn json_of(args: &[&str]) -> serde_json::Value {
    let output = bpg(args, "2");
    assert!(
        output.status.success(),
        "{args:?}: {}",
        String::from_utf8_lossy(&output.stderr)
    );
    serde_json::from_slice(&output.stdout).unwrap()
}

#[test]
fn the_update_flags_choose_the_rule_and_the_json_records_it() {
    let run = |extra: &[&str]| json_of(&[&SMALL[..], &["--json"], extra].concat());
    // The default is the natural rule with κ = 0.005, its Fisher matrix on every step of the
    // batch on a gridworld (null: no cap on the states).
    let default = run(&[]);
    assert_eq!(default["update"]["rule"], "natural");
    assert_eq!(default["update"]["radius"]["kappa"], 0.005);
    assert_eq!(
        default["update"]["max_fisher_states"],
        serde_json::Value::Null
    );
    // --update sgd alone is plain descent at the step size tuned for π1 (SPEC §3.4).
    let tuned = run(&["--update", "sgd"]);
    assert_eq!(tuned["update"]["rule"], "sgd");
    assert_eq!(tuned["update"]["step_size"], 1e-4);
    // --step-size alone is sgd.
    let sgd = run(&["--step-size", "2e-5"]);
    assert_eq!(sgd["update"]["rule"], "sgd");
    assert_eq!(sgd["update"]["step_size"], 2e-5);
    // --kappa or --kl-radius alone, or --update natural, are the natural rule.
    let kappa = run(&["--kappa", "0.02"]);
    assert_eq!(kappa["update"]["rule"], "natural");
    assert_eq!(kappa["update"]["radius"]["kind"], "automatic");
    assert_eq!(kappa["update"]["radius"]["kappa"], 0.02);
    let fixed = run(&["--update", "natural", "--kl-radius", "1e-4"]);
    assert_eq!(fixed["update"]["radius"]["kind"], "fixed");
    assert_eq!(fixed["update"]["radius"]["kl"], 1e-4);
    // A fixed radius is what each step's sample KL is held to (at most 1.5 δ).
    for record in fixed["iterations"].as_array().unwrap() {
        let kl = record["kl_step"].as_f64().unwrap();
        assert!(kl > 0.0 && kl <= 1.5e-4, "{kl}");
        assert_eq!(record["trust_radius"], 1e-4);
    }
    let natural = run(&["--update", "natural"]);
    assert_eq!(natural["update"]["radius"]["kappa"], 0.005);
    assert_eq!(
        kappa["update"]["max_fisher_states"],
        serde_json::Value::Null
    );
    // The continuous domains default to the natural rule with κ = 0.005 on 2,500 evenly spaced
    // Fisher states, and --kappa changes only the radius.
    let cartpole = [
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
    let continuous = json_of(&cartpole);
    assert_eq!(continuous["update"]["rule"], "natural");
    assert_eq!(continuous["update"]["radius"]["kappa"], 0.005);
    assert_eq!(continuous["update"]["max_fisher_states"], 2500);
    assert_eq!(continuous["diagnostics"]["reliable"], true);
    let continuous_kappa = json_of(&[&cartpole[..], &["--kappa", "0.01"]].concat());
    assert_eq!(continuous_kappa["update"]["radius"]["kappa"], 0.01);
    assert_eq!(continuous_kappa["update"]["max_fisher_states"], 2500);
}

#[test]
fn a_collapsed_run_says_so_and_a_healthy_one_does_not() {
    // Plain descent at α = 0.1 on π1 collapses the behavior policy (its effective sample size
    // falls to a few trajectories); the defaults do not. Deterministic given the seed.
    let policy = ["--domain", "gridworld", "--policy", "pi1"];
    let collapsed = json_of(&[&policy[..], &["--step-size", "0.1", "--json"]].concat());
    assert_eq!(collapsed["diagnostics"]["reliable"], false, "{collapsed}");
    assert!(collapsed["diagnostics"]["min_batch_ess"].as_f64().unwrap() < 5.0);
    let warnings = collapsed["diagnostics"]["warnings"].as_array().unwrap();
    assert!(
        warnings
            .iter()
            .any(|w| w["kind"] == "low_effective_sample_size"),
        "{warnings:?}"
    );
    let text = bpg(&[&policy[..], &["--step-size", "0.1"]].concat(), "2");
    let stdout = String::from_utf8_lossy(&text.stdout);
    assert!(
        stdout.contains("WARNING: this run is not reliable"),
        "{stdout}"
    );
    let healthy = json_of(&[&policy[..], &["--json"]].concat());
    assert_eq!(healthy["diagnostics"]["reliable"], true, "{healthy}");
    assert!(
        healthy["diagnostics"]["warnings"]
            .as_array()
            .unwrap()
            .is_empty()
    );
    let text = bpg(&policy, "2");
    assert!(!String::from_utf8_lossy(&text.stdout).contains("WARNING"));
}

#[test]
fn the_interval_flags_choose_the_method_and_add_a_lower_bound() {
    let mc = |extra: &[&str]| json_of(&[&SMALL[..], &["--method", "mc", "--json"], extra].concat());
    let normal = mc(&["--ci", "normal", "--lower-bound", "0.9"]);
    let (estimate, se) = (
        normal["estimate"].as_f64().unwrap(),
        normal["std_error"].as_f64().unwrap(),
    );
    let ends = |json: &serde_json::Value| -> [f64; 2] {
        let ci = json["ci95"].as_array().unwrap();
        [ci[0].as_f64().unwrap(), ci[1].as_f64().unwrap()]
    };
    // z(0.975) = 1.959964 and z(0.9) = 1.281552; t(0.975; 79) = 1.990450 for 80 values
    // (standard tables).
    let [lo, hi] = ends(&normal);
    assert!((lo - (estimate - 1.959_964 * se)).abs() < 1e-5 * se.max(1.0));
    assert!((hi - (estimate + 1.959_964 * se)).abs() < 1e-5 * se.max(1.0));
    assert_eq!(normal["ci_method"], "normal");
    assert_eq!(normal["lower_bound"]["level"], 0.9);
    let lower = normal["lower_bound"]["value"].as_f64().unwrap();
    assert!((lower - (estimate - 1.281_552 * se)).abs() < 1e-5 * se.max(1.0));
    let t = mc(&["--ci", "t"]);
    let [lo, hi] = ends(&t);
    assert!((hi - lo - 2.0 * 1.990_450 * se).abs() < 1e-5 * se.max(1.0));
    // Monte Carlo's values are returns, within the grid's return range [−550, 101]: the bounded
    // methods apply, are wider than the normal interval here, and stay inside the range.
    for method in ["bernstein", "betting", "betting-cs"] {
        let json = mc(&["--ci", method, "--lower-bound", "0.95"]);
        let [lo, hi] = ends(&json);
        assert!(
            -550.0 <= lo && lo < estimate && estimate < hi && hi <= 101.0,
            "{method}"
        );
        assert!(hi - lo > 2.0 * 1.959_964 * se, "{method}");
        assert!(
            json["lower_bound"]["value"].as_f64().unwrap() > lo,
            "{method}"
        );
    }
    // The importance-weighted values of BPG have no bounds.
    assert_rejected(
        &[&SMALL[..], &["--ci", "bernstein"]].concat(),
        "--ci bernstein needs bounds on every per-trajectory value",
    );
    assert_rejected(
        &[&SMALL[..], &["--lower-bound", "1"]].concat(),
        "--lower-bound must lie strictly between 0 and 1, got 1",
    );
    assert_rejected(
        &[&SMALL[..], &["--ci", "wald"]].concat(),
        "invalid value 'wald'",
    );
}

#[test]
fn bad_flags_are_rejected() {
    assert_rejected(
        &[&SMALL[..], &["--method", "magic"]].concat(),
        "invalid value 'magic' for '--method <METHOD>'",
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
            &SMALL[..],
            &["--method", "bpg", "--initial-state-draws", "8"],
        ]
        .concat(),
        "--initial-state-draws has no effect on --method bpg",
    );
    assert_rejected(
        &["--domain", "mars", "--policy", "pi1"],
        "invalid value 'mars' for '--domain <DOMAIN>'",
    );
    for (flags, message) in [
        (
            &["--kappa", "0.01", "--kl-radius", "1e-4"][..],
            "exclude each other",
        ),
        (&["--update", "natural", "--step-size", "1e-4"], "sgd's"),
        (&["--update", "sgd", "--kappa", "0.01"], "natural's"),
        (&["--update", "sgd", "--kl-radius", "1e-4"], "natural's"),
        (&["--update", "adam"], "invalid value 'adam'"),
        (&["--kappa", "0"], "--kappa must be finite and positive"),
        (
            &["--kl-radius", "-1"],
            "--kl-radius must be finite and positive",
        ),
        (
            &["--method", "mc", "--step-size", "1e-4"],
            "no effect on --method mc",
        ),
        (
            &["--method", "oracle-cem", "--update", "sgd"],
            "no effect on --method oracle-cem",
        ),
        (&["--threads", "0"], "--threads must be at least 1"),
    ] {
        assert_rejected(&[&SMALL[..], flags].concat(), message);
    }
}

/// The JSON of a small continuous run: 2 iterations of 30 trajectories.
fn cartpole(method: &str, extra: &[&str]) -> serde_json::Value {
    let small = [
        "--domain",
        "cartpole-swingup",
        "--policy",
        "pie",
        "--iterations",
        "2",
        "--batch",
        "30",
        "--json",
        "--method",
        method,
    ];
    let output = bpg(&[&small[..], extra].concat(), "2");
    assert!(
        output.status.success(),
        "{method}: {}",
        String::from_utf8_lossy(&output.stderr)
    );
    serde_json::from_slice(&output.stdout).unwrap()
}

fn batch_mean(json: &serde_json::Value, iteration: usize) -> f64 {
    json["iterations"][iteration]["batch_mean"]
        .as_f64()
        .unwrap()
}

#[test]
fn dr_bpg_runs_on_cartpole_with_a_model_of_earlier_batches_only() {
    let dr_bpg = cartpole("dr-bpg", &[]);
    assert_eq!(dr_bpg["method"], "dr-bpg");
    assert_eq!(dr_bpg["initial_state_draws"], 32);
    assert_eq!(dr_bpg["n_trajectories"], 60);
    assert!(dr_bpg["estimate"].as_f64().unwrap().is_finite());
    let mc = cartpole("mc", &[]);
    assert_eq!(mc["initial_state_draws"], serde_json::Value::Null);
    // The first batch is on-policy with v̂ = 0 (no earlier batch to fit on), so its DR values
    // are the returns and, with v̂ = 0, the control variate adds 0: the same batch mean as MC
    // on the same seed, to rounding.
    assert!((batch_mean(&dr_bpg, 0) - batch_mean(&mc, 0)).abs() < 1e-9);
    // From the second batch on, the model fitted on the first is used: the estimates move.
    assert!((batch_mean(&dr_bpg, 1) - batch_mean(&mc, 1)).abs() > 1e-6);
    let plain = cartpole("dr-bpg", &["--initial-state-draws", "0"]);
    assert_eq!(plain["initial_state_draws"], 0);
    assert!((batch_mean(&plain, 0) - batch_mean(&mc, 0)).abs() < 1e-9);
    assert!((batch_mean(&plain, 1) - batch_mean(&dr_bpg, 1)).abs() > 1e-6);
}

#[test]
fn the_model_flag_chooses_dr_s_value_model_and_the_json_records_its_fit() {
    // The continuous default is the action-value model.
    let default = cartpole("dr", &[]);
    assert_eq!(default["model"], "action");
    let action = cartpole("dr", &["--model", "action"]);
    assert_eq!(action["iterations"], default["iterations"]);
    let state = cartpole("dr", &["--model", "state"]);
    assert_eq!(state["model"], "state");
    // Batch 0 has no model (v̂ = q̂ = 0, no R²); batch 1 uses the fit on batch 0, and its R²
    // on batch 1's returns-to-go is recorded.
    for json in [&action, &state] {
        assert_eq!(
            json["iterations"][0]["model_r_squared"],
            serde_json::Value::Null
        );
        let r2 = json["iterations"][1]["model_r_squared"].as_f64().unwrap();
        assert!(r2 < 1.0 && r2.is_finite(), "{r2}");
    }
    assert!((batch_mean(&action, 0) - batch_mean(&state, 0)).abs() < 1e-9);
    // The two models estimate batch 1 differently.
    assert!((batch_mean(&action, 1) - batch_mean(&state, 1)).abs() > 1e-6);
    let bpg = cartpole("bpg", &[]);
    assert_eq!(bpg["model"], serde_json::Value::Null);
    assert_eq!(
        bpg["iterations"][1]["model_r_squared"],
        serde_json::Value::Null
    );
    // On the gridworlds DR's model is the maximum-likelihood MDP.
    let grid = json_of(&[&SMALL[..], &["--method", "dr", "--json"]].concat());
    assert_eq!(grid["model"], "maximum-likelihood");
}

#[test]
fn the_model_flag_is_refused_where_it_means_nothing() {
    assert_rejected(
        &[&SMALL[..], &["--method", "dr", "--model", "action"]].concat(),
        "--model is for the continuous domains (got action): on gridworld dr and dr-bpg use the \
         maximum-likelihood model",
    );
    let cartpole = [
        "--domain",
        "cartpole-swingup",
        "--policy",
        "pie",
        "--iterations",
        "1",
    ];
    for method in ["mc", "bpg", "pdis-bpg", "oracle-cem"] {
        assert_rejected(
            &[&cartpole[..], &["--method", method, "--model", "state"]].concat(),
            &format!(
                "--model has no effect on --method {method}: it chooses the value model of dr \
                 and dr-bpg"
            ),
        );
    }
    assert_rejected(
        &[&cartpole[..], &["--method", "dr", "--model", "q"]].concat(),
        "invalid value 'q' for '--model <MODEL>'",
    );
}
