//! `bps ask` and `bps tell` round-trip a search through files: the test is the user's system
//! (it samples each batch with the behavior file `bps ask` wrote), and the estimate and the
//! final behavior are those of the in-process `bps::AskTell` told the same trajectories.

use std::path::Path;
use std::process::{Command, Output, Stdio};

use std::sync::Arc;

use bps::ask_tell::{AskTell, ModelFactory, SearchMethod};
use bps::{BpgConfig, BpgEstimator};
use bps_cli::domains::{Domain, DomainPolicy, ShippedPolicies, resolve_policy};
use ope_core::seeding::rng_for;
use ope_core::{Dataset, DifferentiablePolicy, Policy, Trajectory, rollout};
use ope_data::LoggedData;
use ope_envs::{CartPoleSwingUp, Gridworld};
use ope_models::{MaximumLikelihoodConfig, MaximumLikelihoodModel, RidgeActionValueModel};
use ope_policies::{GaussianMlp, MlpConfig, SoftmaxTable};

fn run(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_bps"))
        .args(args)
        .stdin(Stdio::null())
        .output()
        .unwrap()
}

fn ok(args: &[&str]) -> String {
    let output = run(args);
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(output.status.success(), "{args:?}: {stderr}");
    String::from_utf8(output.stdout).unwrap()
}

/// The stderr of a command that fails with status 1.
fn refused(args: &[&str]) -> String {
    let output = run(args);
    let stderr = String::from_utf8_lossy(&output.stderr).into_owned();
    assert_eq!(output.status.code(), Some(1), "{args:?}: {stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");
    stderr
}

fn pi1() -> SoftmaxTable {
    match resolve_policy(Domain::Gridworld, "pi1", ShippedPolicies::Embedded).unwrap() {
        DomainPolicy::Table(table) => table,
        DomainPolicy::Gaussian(_) => unreachable!(),
    }
}

/// The user's system: 20 gridworld episodes of `behavior`, from the test's own generator.
fn run_batch(behavior: &SoftmaxTable, batch: u64) -> Vec<Trajectory<usize, usize>> {
    let gridworld = Gridworld::deterministic();
    (0..20)
        .map(|j| {
            rollout(
                &gridworld,
                behavior,
                &mut rng_for(1234, &[batch, j]),
                &mut (),
            )
            .unwrap()
        })
        .collect()
}

fn write_jsonl(path: &Path, trajectories: &[Trajectory<usize, usize>]) {
    let dataset: Dataset<usize, usize> = trajectories.iter().cloned().collect();
    LoggedData::from_dataset(&dataset, &pi1())
        .unwrap()
        .save(path)
        .unwrap();
}

fn read_behavior(path: &Path) -> SoftmaxTable {
    SoftmaxTable::from_json(&std::fs::read_to_string(path).unwrap()).unwrap()
}

#[test]
fn ask_and_tell_round_trip_a_search_through_files_with_the_in_process_estimate() {
    let method = SearchMethod::Bpg(BpgConfig {
        estimator: BpgEstimator::Is,
        update: bps_cli::search::default_update(Domain::Gridworld),
        ..BpgConfig::default()
    });
    let in_process = AskTell::new(Gridworld::deterministic(), pi1(), method, 20, 4).unwrap();
    round_trip("bpg", in_process);
}

#[test]
fn dr_bpg_round_trips_through_files_refitting_its_model_from_the_state() {
    // The state holds no model: each `bps tell` and `bps ask` refits it from the batches.
    let method = SearchMethod::Bpg(BpgConfig {
        estimator: BpgEstimator::Dr,
        update: bps_cli::search::default_update(Domain::Gridworld),
        ..BpgConfig::default()
    });
    let gridworld = Gridworld::deterministic();
    let config = MaximumLikelihoodConfig::for_mdp(gridworld.mdp());
    let model: ModelFactory<usize, usize, SoftmaxTable> = Arc::new(move |policy| {
        Ok(Box::new(MaximumLikelihoodModel::with_policy(
            config, policy,
        )?))
    });
    let in_process = AskTell::new_with_model(gridworld, pi1(), method, 20, 4, model).unwrap();
    let json = round_trip("dr-bpg", in_process);
    assert_eq!(json["method"], "dr-bpg");
    assert_eq!(json["model"], "maximum-likelihood");
    // The model was used: every batch after the first was estimated with it.
    let iterations = json["iterations"].as_array().unwrap();
    assert!(
        iterations[1..]
            .iter()
            .all(|r| r["model_r_squared"].is_number()),
        "{json}"
    );
}

/// Runs `method_flag` on the 4x4 gridworld with π1, k = 20 and seed 4 through `bps ask` and
/// `bps tell` for three batches, and `in_process` (the same search) on the same batches:
/// checks that both give the same estimate, interval and final behavior to the bit, and
/// returns the last `bps tell --json`.
fn round_trip(
    method_flag: &str,
    mut in_process: AskTell<Gridworld, SoftmaxTable>,
) -> serde_json::Value {
    let dir = tempfile::tempdir().unwrap();
    let at = |name: &str| dir.path().join(name).to_str().unwrap().to_string();
    let state = at("search.json");
    ok(&[
        "ask",
        "--init",
        "--state",
        &state,
        "--domain",
        "gridworld",
        "--policy",
        "pi1",
        "--method",
        method_flag,
        "--batch",
        "20",
        "--seed",
        "4",
        "--out",
        &at("behavior-0.json"),
    ]);
    let mut told = String::new();
    for i in 0..3u64 {
        let behavior = read_behavior(Path::new(&at(&format!("behavior-{i}.json"))));
        assert_eq!(
            behavior.parameters(),
            in_process.behavior().parameters(),
            "batch {i}"
        );
        let batch = run_batch(&behavior, i);
        let data = at(&format!("batch-{i}.jsonl"));
        write_jsonl(Path::new(&data), &batch);
        told = ok(&["tell", "--state", &state, "--data", &data, "--json"]);
        in_process.tell(batch).unwrap();
        ok(&[
            "ask",
            "--state",
            &state,
            "--out",
            &at(&format!("behavior-{}.json", i + 1)),
        ]);
    }
    let json: serde_json::Value = serde_json::from_str(&told).unwrap();
    let estimate = in_process.estimate().unwrap();
    assert_eq!(
        json["estimate"].as_f64().unwrap().to_bits(),
        estimate.estimate.to_bits()
    );
    assert_eq!(
        json["ci95"][0].as_f64().unwrap().to_bits(),
        estimate.ci95[0].to_bits()
    );
    assert_eq!(
        json["ci95"][1].as_f64().unwrap().to_bits(),
        estimate.ci95[1].to_bits()
    );
    assert_eq!(json["n_trajectories"], 60);
    assert_eq!(json["termination"], "open");
    assert_eq!(json["iterations"].as_array().unwrap().len(), 3);
    // The behavior it ended with, bit for bit, and it moved away from πe.
    let last = read_behavior(Path::new(&at("behavior-3.json")));
    let bits = |p: &SoftmaxTable| {
        p.parameters()
            .iter()
            .map(|x| x.to_bits())
            .collect::<Vec<_>>()
    };
    assert_eq!(bits(&last), bits(in_process.behavior()));
    assert_ne!(last.parameters(), pi1().parameters());
    // Without --data, tell only prints the estimate.
    let summary = ok(&["tell", "--state", &state]);
    assert!(
        summary.contains("after 3 batches, 60 trajectories"),
        "{summary}"
    );
    json
}

#[test]
fn bad_batches_and_overwrites_are_refused_and_the_state_is_unchanged() {
    let dir = tempfile::tempdir().unwrap();
    let at = |name: &str| dir.path().join(name).to_str().unwrap().to_string();
    let state = at("search.json");
    let behavior = at("behavior.json");
    ok(&[
        "ask",
        "--init",
        "--state",
        &state,
        "--domain",
        "gridworld",
        "--policy",
        "pi1",
        "--batch",
        "20",
        "--out",
        &behavior,
    ]);
    let message = refused(&[
        "ask",
        "--init",
        "--state",
        &state,
        "--domain",
        "gridworld",
        "--policy",
        "pi1",
        "--out",
        &at("other.json"),
    ]);
    assert!(message.contains("never overwrites"), "{message}");
    let message = refused(&["ask", "--state", &state, "--out", &behavior]);
    assert!(message.contains("give --force"), "{message}");
    let message = refused(&[
        "ask",
        "--init",
        "--state",
        &at("cem.json"),
        "--domain",
        "gridworld",
        "--policy",
        "pi1",
        "--method",
        "oracle-cem",
        "--out",
        &at("x.json"),
    ]);
    assert!(message.contains("not available in ask/tell"), "{message}");
    // The first batch, told; then told again.
    let first = run_batch(&read_behavior(Path::new(&behavior)), 0);
    let data = at("batch.jsonl");
    write_jsonl(Path::new(&data), &first);
    ok(&["tell", "--state", &state, "--data", &data]);
    let before = std::fs::read(&state).unwrap();
    let message = refused(&["tell", "--state", &state, "--data", &data]);
    assert!(
        message.contains("batch 0 again") && message.contains("is unchanged"),
        "{message}"
    );
    assert_eq!(std::fs::read(&state).unwrap(), before);
    // A batch run with πe after the behavior moved: another policy's data, named by line.
    let stale = run_batch(&pi1(), 1);
    let data = at("stale.jsonl");
    write_jsonl(Path::new(&data), &stale);
    let message = refused(&["tell", "--state", &state, "--data", &data]);
    assert!(
        message.contains("trajectory 0, step 0") && message.contains("is line 1"),
        "{message}"
    );
    assert_eq!(std::fs::read(&state).unwrap(), before);
    // A damaged state file is refused, not used.
    let mut damaged = before.clone();
    let n = damaged.len();
    damaged.truncate(n - 10);
    std::fs::write(&state, &damaged).unwrap();
    let message = refused(&["tell", "--state", &state]);
    assert!(message.contains("truncated or corrupt"), "{message}");
}

#[test]
fn on_a_continuous_domain_ask_writes_a_gaussian_mlp_policy_file() {
    let dir = tempfile::tempdir().unwrap();
    let at = |name: &str| dir.path().join(name).to_str().unwrap().to_string();
    let out = at("behavior.json");
    let said = ok(&[
        "ask",
        "--init",
        "--state",
        &at("s.json"),
        "--domain",
        "cartpole-swingup",
        "--policy",
        "pie",
        "--method",
        "pdis-bpg",
        "--batch",
        "4",
        "--out",
        &out,
    ]);
    assert!(said.starts_with("batch 0: run 4 trajectories"), "{said}");
    // The behavior of batch 0 is πe itself, readable as a policy file.
    let behavior = bps_cli::domains::read_policy_file(Path::new(&out)).unwrap();
    let pie = resolve_policy(Domain::CartPoleSwingUp, "pie", ShippedPolicies::Embedded).unwrap();
    match (behavior, pie) {
        (DomainPolicy::Gaussian(a), DomainPolicy::Gaussian(b)) => {
            assert_eq!(a.parameters(), b.parameters())
        }
        _ => panic!("not a Gaussian MLP"),
    }
}

#[test]
fn dr_bpg_on_cart_pole_round_trips_with_the_ridge_model_refitted_from_the_state() {
    let dir = tempfile::tempdir().unwrap();
    let at = |name: &str| dir.path().join(name).to_str().unwrap().to_string();
    let state = at("s.json");
    let pie = match resolve_policy(Domain::CartPoleSwingUp, "pie", ShippedPolicies::Embedded) {
        Ok(DomainPolicy::Gaussian(mlp)) => mlp,
        _ => panic!("cart-pole's πe is a Gaussian MLP"),
    };
    let cartpole = CartPoleSwingUp::default();
    let config = bps_cli::search::continuous_model_config(&cartpole, &pie);
    let model: ModelFactory<[f64; 4], [f64; 1], GaussianMlp> = Arc::new(move |policy| {
        Ok(Box::new(RidgeActionValueModel::new(
            config.clone(),
            policy.clone(),
        )?))
    });
    let method = SearchMethod::Bpg(BpgConfig {
        estimator: BpgEstimator::Dr,
        update: bps_cli::search::default_update(Domain::CartPoleSwingUp),
        ..BpgConfig::default()
    });
    let mut in_process =
        AskTell::new_with_model(cartpole.clone(), pie.clone(), method, 8, 2, model).unwrap();
    let init = [
        "ask",
        "--init",
        "--state",
        &state,
        "--domain",
        "cartpole-swingup",
        "--policy",
        "pie",
        "--method",
        "dr-bpg",
        "--batch",
        "8",
        "--seed",
        "2",
        "--out",
    ];
    ok(&[&init[..], &[&at("behavior-0.json")]].concat());
    let mut told = String::new();
    for i in 0..3u64 {
        let behavior =
            match bps_cli::domains::read_policy_file(Path::new(&at(&format!("behavior-{i}.json"))))
            {
                Ok(DomainPolicy::Gaussian(mlp)) => mlp,
                _ => panic!("not a Gaussian MLP"),
            };
        assert_eq!(behavior.parameters(), in_process.behavior().parameters());
        let mut workspace = Policy::<[f64; 4], [f64; 1]>::workspace(&behavior);
        let batch: Vec<Trajectory<[f64; 4], [f64; 1]>> = (0..8)
            .map(|j| {
                rollout(
                    &cartpole,
                    &behavior,
                    &mut rng_for(77, &[i, j]),
                    &mut workspace,
                )
                .unwrap()
            })
            .collect();
        let data = at(&format!("batch-{i}.jsonl"));
        let dataset: Dataset<[f64; 4], [f64; 1]> = batch.iter().cloned().collect();
        LoggedData::from_dataset(&dataset, &pie)
            .unwrap()
            .save(Path::new(&data))
            .unwrap();
        told = ok(&["tell", "--state", &state, "--data", &data, "--json"]);
        in_process.tell(batch).unwrap();
        let next = at(&format!("behavior-{}.json", i + 1));
        ok(&["ask", "--state", &state, "--out", &next]);
    }
    let json: serde_json::Value = serde_json::from_str(&told).unwrap();
    let estimate = in_process.estimate().unwrap();
    assert_eq!(
        json["estimate"].as_f64().unwrap().to_bits(),
        estimate.estimate.to_bits()
    );
    assert_eq!(json["model"], "action");
    let iterations = json["iterations"].as_array().unwrap();
    assert!(
        iterations[1..]
            .iter()
            .all(|r| r["model_r_squared"].is_number()),
        "{json}"
    );
}

/// The user's own system, which bps knows nothing of: a 5-cell corridor, actions left and
/// right, −1 a step, cell 4 ends the episode; at most 12 steps.
fn corridor_batch(behavior: &SoftmaxTable, batch: u64, n: u64) -> Vec<Trajectory<usize, usize>> {
    use rand::RngExt;
    (0..n)
        .map(|j| {
            let mut rng = rng_for(4321, &[batch, j]);
            let (mut cell, mut steps) = (0usize, Vec::new());
            while cell < 4 && steps.len() < 12 {
                let (action, behavior_log_prob) =
                    Policy::sample(behavior, &cell, &mut rng, &mut ());
                steps.push(ope_core::Step {
                    observation: cell,
                    action,
                    reward: -1.0,
                    behavior_log_prob,
                });
                // A move slips the other way with probability 0.2.
                let right = (action == 1) != (rng.random::<f64>() < 0.2);
                cell = if right {
                    cell + 1
                } else {
                    cell.saturating_sub(1)
                };
            }
            Trajectory {
                steps,
                final_observation: Some(cell),
                terminated: cell == 4,
            }
        })
        .collect()
}

#[test]
fn your_own_system_round_trips_with_the_spaces_of_the_policy_file() {
    // No --domain: the policy file gives 5 states and 2 actions, --horizon 12 the rest. MC,
    // BPG and DR-BPG (its maximum-likelihood model of a 5-state MDP) each give the in-process
    // search's estimate to the bit.
    let dir = tempfile::tempdir().unwrap();
    let at = |name: &str| dir.path().join(name).to_str().unwrap().to_string();
    let evaluation =
        SoftmaxTable::new(5, 2, 1.0, (0..10).map(|i| 0.1 * i as f64).collect()).unwrap();
    let policy_file = at("pie.json");
    std::fs::write(&policy_file, evaluation.to_json()).unwrap();
    let model: ModelFactory<usize, usize, SoftmaxTable> = Arc::new(|policy| {
        let config = MaximumLikelihoodConfig::new(policy.n_states(), policy.n_actions(), 12, 1.0);
        Ok(Box::new(MaximumLikelihoodModel::with_policy(
            config, policy,
        )?))
    });
    let update = bps_cli::search::default_update(Domain::Gridworld);
    for (flag, method) in [
        ("mc", SearchMethod::Mc),
        (
            "bpg",
            SearchMethod::Bpg(BpgConfig {
                update,
                ..BpgConfig::default()
            }),
        ),
        (
            "dr-bpg",
            SearchMethod::Bpg(BpgConfig {
                estimator: BpgEstimator::Dr,
                update,
                ..BpgConfig::default()
            }),
        ),
    ] {
        let state = at(&format!("{flag}.json"));
        let system = bps::LoggedSystem::<usize, usize>::new(12, 1.0, None, None).unwrap();
        let mut in_process =
            AskTell::new_with_model(system, evaluation.clone(), method, 10, 3, model.clone())
                .unwrap();
        let out = |i: usize| at(&format!("{flag}-behavior-{i}.json"));
        ok(&[
            "ask",
            "--init",
            "--state",
            &state,
            "--policy",
            &policy_file,
            "--horizon",
            "12",
            "--method",
            flag,
            "--batch",
            "10",
            "--seed",
            "3",
            "--out",
            &out(0),
        ]);
        let mut told = String::new();
        for i in 0..3 {
            let behavior = read_behavior(Path::new(&out(i)));
            assert_eq!(
                behavior.parameters(),
                in_process.behavior().parameters(),
                "{flag}"
            );
            let batch = corridor_batch(&behavior, i as u64, 10);
            let data = at(&format!("{flag}-batch-{i}.jsonl"));
            let dataset: Dataset<usize, usize> = batch.iter().cloned().collect();
            LoggedData::from_dataset(&dataset, &evaluation)
                .unwrap()
                .save(Path::new(&data))
                .unwrap();
            told = ok(&["tell", "--state", &state, "--data", &data, "--json"]);
            in_process.tell(batch).unwrap();
            ok(&["ask", "--state", &state, "--out", &out(i + 1)]);
        }
        let json: serde_json::Value = serde_json::from_str(&told).unwrap();
        assert_eq!(
            json["estimate"].as_f64().unwrap().to_bits(),
            in_process.estimate().unwrap().estimate.to_bits(),
            "{flag}"
        );
        assert_eq!(json["domain"], "own-system");
        if flag == "dr-bpg" {
            assert_eq!(json["model"], "maximum-likelihood");
        }
    }
    // A trajectory longer than --horizon is refused, naming its line.
    let state = at("mc.json");
    let mut long = corridor_batch(&evaluation, 9, 2);
    long[1].steps = vec![long[1].steps[0].clone(); 13];
    let data = at("long.jsonl");
    let dataset: Dataset<usize, usize> = long.into_iter().collect();
    LoggedData::from_dataset(&dataset, &evaluation)
        .unwrap()
        .save(Path::new(&data))
        .unwrap();
    let message = refused(&["tell", "--state", &state, "--data", &data]);
    assert!(
        message.contains("line 2") && message.contains("horizon of 12"),
        "{message}"
    );
    // A refused batch is not a state that failed to load.
    assert!(!message.contains("cannot load"), "{message}");
    // Bad --init combinations are refused before anything is written: each (state name, flags
    // beside --init, --state and --out, what the message must say).
    let p = policy_file.as_str();
    let bad: [(&str, &[&str], &str); 4] = [
        ("x", &["--policy", p], "--horizon"),
        (
            "y",
            &["--domain", "gridworld", "--policy", "pi1", "--horizon", "5"],
            "your own system",
        ),
        // DR's model of a horizon too long to hold is an error, not an allocation that aborts.
        (
            "z",
            &["--policy", p, "--horizon", "1e12", "--method", "dr"],
            "shorter horizon",
        ),
        (
            "w",
            &[
                "--policy",
                p,
                "--horizon",
                "12",
                "--method",
                "dr",
                "--model",
                "state",
            ],
            "maximum-likelihood model of your system",
        ),
    ];
    for (name, flags, expected) in bad {
        let (state, out) = (at(&format!("{name}.json")), at(&format!("{name}0.json")));
        let args = [
            &["ask", "--init", "--state", &state, "--out", &out][..],
            flags,
        ]
        .concat();
        let message = refused(&args);
        assert!(message.contains(expected), "{name}: {message}");
    }
    for name in ["x", "y", "z", "w"] {
        assert!(!Path::new(&at(&format!("{name}.json"))).exists(), "{name}");
    }
}

#[test]
fn your_own_continuous_system_round_trips_with_a_gaussian_mlp_policy_file() {
    // x_{t+1} = x_t + a_t + noise, reward −x², 5 steps: continuous states and actions of
    // dimension 1, from the policy file.
    use rand::RngExt;
    let dir = tempfile::tempdir().unwrap();
    let at = |name: &str| dir.path().join(name).to_str().unwrap().to_string();
    let config = MlpConfig::new(1, 1).with_hidden_sizes(vec![4]);
    let evaluation = GaussianMlp::new(config, &mut rng_for(8, &[])).unwrap();
    let policy_file = at("pie.json");
    std::fs::write(&policy_file, serde_json::to_vec(&evaluation).unwrap()).unwrap();
    let state = at("s.json");
    ok(&[
        "ask",
        "--init",
        "--state",
        &state,
        "--policy",
        &policy_file,
        "--horizon",
        "5",
        "--method",
        "pdis-bpg",
        "--batch",
        "6",
        "--out",
        &at("b0.json"),
    ]);
    let method = SearchMethod::Bpg(BpgConfig {
        estimator: BpgEstimator::Pdis,
        update: bps_cli::search::default_update(Domain::CartPoleSwingUp),
        ..BpgConfig::default()
    });
    let system = bps::LoggedSystem::<Vec<f64>, Vec<f64>>::new(5, 1.0, None, None).unwrap();
    let mut in_process = AskTell::new(system, evaluation.clone(), method, 6, 0).unwrap();
    let mut told = String::new();
    for i in 0..2u64 {
        let behavior =
            match bps_cli::domains::read_policy_file(Path::new(&at(&format!("b{i}.json")))) {
                Ok(DomainPolicy::Gaussian(mlp)) => mlp,
                _ => panic!("not a Gaussian MLP"),
            };
        let mut workspace = Policy::<Vec<f64>, Vec<f64>>::workspace(&behavior);
        let batch: Vec<Trajectory<Vec<f64>, Vec<f64>>> = (0..6)
            .map(|j| {
                let mut rng = rng_for(55, &[i, j]);
                let mut x = rng.random::<f64>() - 0.5;
                let steps = (0..5)
                    .map(|_| {
                        let observation = vec![x];
                        let (action, behavior_log_prob): (Vec<f64>, f64) =
                            Policy::sample(&behavior, &observation, &mut rng, &mut workspace);
                        x += action[0] + 0.1 * (rng.random::<f64>() - 0.5);
                        ope_core::Step {
                            observation,
                            action,
                            reward: -x * x,
                            behavior_log_prob,
                        }
                    })
                    .collect();
                Trajectory {
                    steps,
                    final_observation: Some(vec![x]),
                    terminated: false,
                }
            })
            .collect();
        let data = at(&format!("batch-{i}.jsonl"));
        let dataset: Dataset<Vec<f64>, Vec<f64>> = batch.iter().cloned().collect();
        LoggedData::from_dataset(&dataset, &evaluation)
            .unwrap()
            .save(Path::new(&data))
            .unwrap();
        told = ok(&["tell", "--state", &state, "--data", &data, "--json"]);
        in_process.tell(batch).unwrap();
        ok(&[
            "ask",
            "--state",
            &state,
            "--out",
            &at(&format!("b{}.json", i + 1)),
        ]);
    }
    let json: serde_json::Value = serde_json::from_str(&told).unwrap();
    assert_eq!(
        json["estimate"].as_f64().unwrap().to_bits(),
        in_process.estimate().unwrap().estimate.to_bits()
    );
    assert_ne!(in_process.behavior().parameters(), evaluation.parameters());
}
