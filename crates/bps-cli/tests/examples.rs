//! The example files of `data/examples/`, used by the README:
//!
//! - `logs.jsonl`: 20 episodes of the 4x4 gridworld logged by an exploratory version of the
//!   shipped π1 (its softmax table at temperature 2), with π1's log-probabilities as the target
//!   and v̂, q̂ of π1's exact model. This test is its definition: it regenerates the file and
//!   fails if one byte differs; `BPS_REGENERATE_EXAMPLES=1 cargo test -p bps-cli --test
//!   examples` rewrites it. Its IS and DR estimates are checked against computations that share
//!   no code with the reader or the estimators.
//! - `my-table.json`: a hand-written softmax table for the 4x4 gridworld (north and east e
//!   times as likely as south and west), for `ground-truth --policy`.

mod common;

use common::{bps, json, root};
use ope_core::seeding::rng_for;
use ope_core::{Dataset, rollout};
use ope_data::LoggedData;
use ope_envs::Gridworld;
use ope_policies::SoftmaxTable;

/// The seed of the example's episodes.
const SEED: u64 = 2017;
/// The number of episodes.
const EPISODES: u64 = 20;
/// ρ(π1) on the 4x4 gridworld, exact, from `data/policies/gridworld-pi1.meta.json`.
const PI1_VALUE: f64 = 10.870021188908543;

fn logs_path() -> String {
    root()
        .join("data/examples/logs.jsonl")
        .display()
        .to_string()
}

/// The contents of `data/examples/logs.jsonl`.
fn regenerate_logs() -> Vec<u8> {
    let gridworld = Gridworld::deterministic();
    let pi1 = SoftmaxTable::load_json(common::shipped("gridworld-pi1.json")).unwrap();
    let behavior = SoftmaxTable::new(16, 4, 2.0, pi1.theta().to_vec()).unwrap();
    let dataset: Dataset<usize, usize> = (0..EPISODES)
        .map(|j| rollout(&gridworld, &behavior, &mut rng_for(SEED, &[j]), &mut ()).unwrap())
        .collect();
    let model = gridworld
        .mdp()
        .evaluate_table(pi1.probability_matrix())
        .unwrap();
    let horizon = gridworld.mdp().horizon();
    let logged = LoggedData::from_dataset_with_model(&dataset, &pi1, &model, horizon).unwrap();
    let mut bytes = Vec::new();
    logged.write(&mut bytes).unwrap();
    bytes
}

#[test]
fn the_example_logs_are_their_documented_regeneration() {
    let expected = regenerate_logs();
    let path = logs_path();
    if std::env::var_os("BPS_REGENERATE_EXAMPLES").is_some() {
        std::fs::write(&path, &expected).unwrap();
    }
    let shipped = std::fs::read(&path).unwrap();
    assert!(
        shipped == expected,
        "{path} differs from its regeneration: run `BPS_REGENERATE_EXAMPLES=1 cargo test -p bps-cli --test examples`"
    );
    assert_eq!(
        shipped.iter().filter(|&&b| b == b'\n').count(),
        EPISODES as usize
    );
}

/// The per-trajectory IS and DR values of the file, from its raw JSON: products of
/// exp(log πe − log πb), sums of rewards, and δ_t = R_t − q̂_t + v̂_{t+1} (γ = 1).
fn independent_values() -> Vec<(f64, f64)> {
    let text = std::fs::read_to_string(logs_path()).unwrap();
    text.lines()
        .map(|line| {
            let value: serde_json::Value = serde_json::from_str(line).unwrap();
            let steps = value["steps"].as_array().unwrap();
            let field = |t: usize, name: &str| steps[t][name].as_f64().unwrap();
            let mut weight = 1.0;
            let mut is_return = 0.0;
            let mut dr = field(0, "v_hat");
            for t in 0..steps.len() {
                let target = if steps[t].get("target_prob").is_some() {
                    field(t, "target_prob")
                } else {
                    field(t, "target_log_prob").exp()
                };
                weight *= target / field(t, "behavior_log_prob").exp();
                is_return += field(t, "reward");
                let next_v = if t + 1 < steps.len() {
                    field(t + 1, "v_hat")
                } else {
                    0.0
                };
                dr += weight * (field(t, "reward") - field(t, "q_hat") + next_v);
            }
            (is_return * weight, dr)
        })
        .collect()
}

#[test]
fn the_example_estimates_match_independent_computations() {
    let values = independent_values();
    let n = values.len() as f64;
    let is_mean = values.iter().map(|v| v.0).sum::<f64>() / n;
    let is_var = values.iter().map(|v| (v.0 - is_mean).powi(2)).sum::<f64>() / (n - 1.0);
    let is_se = (is_var / n).sqrt();

    let out = json(&bps(&[
        "estimate",
        "--data",
        &logs_path(),
        "--estimator",
        "is",
        "--json",
    ]));
    let (estimate, se) = (
        out["estimate"].as_f64().unwrap(),
        out["std_error"].as_f64().unwrap(),
    );
    assert!(
        (estimate - is_mean).abs() <= 1e-9 * is_mean.abs(),
        "{estimate} vs {is_mean}"
    );
    assert!((se - is_se).abs() <= 1e-9 * is_se, "{se} vs {is_se}");
    assert_eq!(out["n_trajectories"], EPISODES);
    // With π1's exact model on deterministic dynamics every TD error is 0, so each trajectory's
    // DR value is v̂(S_0) = ρ(π1), whatever its weight.
    let out = json(&bps(&[
        "estimate",
        "--data",
        &logs_path(),
        "--estimator",
        "dr",
        "--json",
    ]));
    let dr = out["estimate"].as_f64().unwrap();
    assert!((dr - PI1_VALUE).abs() < 1e-9, "{dr}");
    for (_, value) in independent_values() {
        assert!((value - PI1_VALUE).abs() < 1e-9, "{value}");
    }
}

#[test]
fn the_example_table_has_the_same_value_exactly_and_by_monte_carlo() {
    let table = root()
        .join("data/examples/my-table.json")
        .display()
        .to_string();
    let exact = json(&bps(&[
        "ground-truth",
        "gridworld",
        "--policy",
        &table,
        "--json",
    ]));
    assert_eq!(exact["method"], "exact");
    let mc = json(&bps(&[
        "ground-truth",
        "gridworld",
        "--policy",
        &table,
        "--rollouts",
        "20000",
        "--seed",
        "5",
        "--json",
    ]));
    let (value, v, se) = (
        exact["value"].as_f64().unwrap(),
        mc["value"].as_f64().unwrap(),
        mc["std_error"].as_f64().unwrap(),
    );
    // Five standard errors: a 1-in-1.7-million miss for an unbiased Monte Carlo estimate.
    assert!(
        (v - value).abs() < 5.0 * se,
        "exact {value}, Monte Carlo {v} ± {se}"
    );
}
