//! A user's MDP from a file (SPEC §8.7): the dense form evaluated by hand, the sparse form
//! round-tripping the gridworlds, random rewards, the tolerance, and every bad input named by
//! field, state, action and next state.

use ope_envs::{DENSE_TOLERANCE, DenseMdp, Error, Gridworld, RewardTable, TabularMdp};
use serde_json::{Value, json};

/// The three-state MDP of tests/tabular.rs in the dense form: 2 is terminal; from 0, action 0
/// → 1 (reward 1), action 1 → 2 w.p. 0.25 (reward 4) else stays (reward 0); from 1, action 0 →
/// 0 (reward 2), action 1 → 2 (reward −1). Start ½/½ in 0 and 1, γ = 0.5, horizon 2.
fn small() -> Value {
    json!({
        "kind": "tabular-mdp",
        "n_states": 3,
        "n_actions": 2,
        "horizon": 2,
        "discount": 0.5,
        "start_distribution": [0.5, 0.5, 0.0],
        "terminal_states": [2],
        "transitions": [
            [[0.0, 1.0, 0.0], [0.75, 0.0, 0.25]],
            [[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]],
            [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]
        ],
        "reward_mean": [
            [[0.0, 1.0, 0.0], [0.0, 0.0, 4.0]],
            [[2.0, 0.0, 0.0], [0.0, 0.0, -1.0]],
            [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]
        ]
    })
}

fn read(value: &Value) -> Result<TabularMdp, Error> {
    TabularMdp::from_json(&value.to_string())
}

/// The message of a refused file.
fn refused(value: &Value) -> String {
    read(value).expect_err("accepted").to_string()
}

#[test]
fn the_dense_form_of_a_small_mdp_evaluated_by_hand() {
    let mdp = read(&small()).unwrap();
    assert_eq!((mdp.n_states(), mdp.n_actions(), mdp.horizon()), (3, 2, 2));
    assert_eq!(mdp.discount(), 0.5);
    assert!(mdp.is_terminal(2) && !mdp.is_terminal(0));
    // Outcomes are the next states of positive probability, in index order.
    let outcomes = mdp.outcomes(0, 1);
    assert_eq!(outcomes.len(), 2);
    assert_eq!(
        (
            outcomes[0].next_state,
            outcomes[0].probability,
            outcomes[0].reward
        ),
        (0, 0.75, 0.0)
    );
    assert_eq!(
        (
            outcomes[1].next_state,
            outcomes[1].probability,
            outcomes[1].reward
        ),
        (2, 0.25, 4.0)
    );
    // π(·|0) = (0.5, 0.5), π(·|1) = (0.2, 0.8): ρ = 0.39375 by hand (tests/tabular.rs).
    let values = mdp.evaluate_table(&[0.5, 0.5, 0.2, 0.8, 1.0, 0.0]).unwrap();
    assert!(
        (values.value() - 0.39375).abs() < 1e-15,
        "{}",
        values.value()
    );
    // n_states, n_actions, kind, discount (default 1) and terminal_states may be left out.
    let mut minimal = small();
    for field in [
        "kind",
        "n_states",
        "n_actions",
        "discount",
        "terminal_states",
    ] {
        minimal.as_object_mut().unwrap().remove(field);
    }
    // Without terminal states, state 2 needs transitions: make it absorbing with reward 0.
    minimal["transitions"][2] = json!([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]]);
    let mdp = read(&minimal).unwrap();
    assert_eq!(mdp.discount(), 1.0);
    // γ = 1 now: q1(0,·) = (1, 1), v1(0) = 1; q1(1,·) = (2, −1), v1(1) = −0.4, v1(2) = 0;
    // q2(0,0) = 1 + v1(1) = 0.6, q2(0,1) = 0.25·4 + 0.75·1 = 1.75, v2(0) = 1.175;
    // q2(1,0) = 2 + 1 = 3, q2(1,1) = −1, v2(1) = 0.6 − 0.8 = −0.2; ρ = ½(1.175 − 0.2) = 0.4875.
    let values = mdp.evaluate_table(&[0.5, 0.5, 0.2, 0.8, 1.0, 0.0]).unwrap();
    assert!(
        (values.value() - 0.4875).abs() < 1e-15,
        "{}",
        values.value()
    );
}

#[test]
fn per_pair_rewards_are_the_same_for_every_next_state() {
    let mut file = small();
    file["reward_mean"] = json!([[1.0, 3.0], [2.0, -1.0], [0.0, 0.0]]);
    let mdp = read(&file).unwrap();
    for outcome in mdp.outcomes(0, 1) {
        assert_eq!(outcome.reward, 3.0);
    }
    assert_eq!(mdp.outcomes(1, 1)[0].reward, -1.0);
}

#[test]
fn a_second_moment_is_a_random_reward_of_that_variance() {
    let mut file = small();
    // Per pair: E[R²] = 6 on (0, 1), whose outcomes pay 0 and 4 on average.
    file["reward_second_moment"] = json!([[1.0, 16.0], [4.0, 1.0], [0.0, 0.0]]);
    let mdp = read(&file).unwrap();
    let outcomes = mdp.outcomes(0, 1);
    assert_eq!(outcomes[0].reward_variance, 16.0); // 16 − 0²
    assert_eq!(outcomes[1].reward_variance, 0.0); // 16 − 4²
    assert_eq!(mdp.outcomes(0, 0)[0].reward_variance, 0.0);
    // Random rewards leave the expected value as it was.
    let values = mdp.evaluate_table(&[0.5, 0.5, 0.2, 0.8, 1.0, 0.0]).unwrap();
    assert!((values.value() - 0.39375).abs() < 1e-15);
    // A second moment below the squared mean by rounding only is a fixed reward.
    file["reward_second_moment"] = json!([
        [1.0, 16.0 * (1.0 - 0.5 * DENSE_TOLERANCE)],
        [4.0, 1.0],
        [0.0, 0.0]
    ]);
    let mdp = read(&file).unwrap();
    assert_eq!(mdp.outcomes(0, 1)[1].reward_variance, 0.0);
    // Entries of transitions of probability 0 are not checked against the mean.
    file["reward_second_moment"] = json!([
        [[0.0, 1.0, -5.0], [0.0, 7.0, 16.0]],
        [[4.0, 0.0, 0.0], [0.0, 0.0, 1.0]],
        [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]
    ]);
    assert_eq!(read(&file).unwrap().outcomes(0, 1)[0].reward_variance, 0.0);
}

#[test]
fn the_sparse_form_round_trips_the_gridworlds() {
    for gridworld in [Gridworld::deterministic(), Gridworld::stochastic()] {
        let text = serde_json::to_string(gridworld.mdp()).unwrap();
        assert_eq!(&TabularMdp::from_json(&text).unwrap(), gridworld.mdp());
        let mut value: Value = serde_json::from_str(&text).unwrap();
        value["kind"] = json!("tabular-mdp");
        assert_eq!(&read(&value).unwrap(), gridworld.mdp());
    }
}

/// The dense arrays of `mdp`, duplicate outcomes merged.
fn dense_of(mdp: &TabularMdp) -> DenseMdp {
    let (n_states, n_actions) = (mdp.n_states(), mdp.n_actions());
    let mut transitions = vec![0.0; n_states * n_actions * n_states];
    let mut weighted = vec![0.0; transitions.len()];
    for s in (0..n_states).filter(|&s| !mdp.is_terminal(s)) {
        for a in 0..n_actions {
            for outcome in mdp.outcomes(s, a) {
                let i = (s * n_actions + a) * n_states + outcome.next_state;
                transitions[i] += outcome.probability;
                weighted[i] += outcome.probability * outcome.reward;
            }
        }
    }
    let reward_mean = weighted
        .iter()
        .zip(&transitions)
        .map(|(w, p)| if *p > 0.0 { w / p } else { 0.0 })
        .collect();
    DenseMdp {
        n_states,
        n_actions,
        horizon: mdp.horizon(),
        discount: mdp.discount(),
        start_distribution: mdp.start_distribution().to_vec(),
        terminal_states: (0..n_states).filter(|&s| mdp.is_terminal(s)).collect(),
        transitions,
        reward_mean: RewardTable::PerOutcome(reward_mean),
        reward_second_moment: None,
    }
}

#[test]
fn the_dense_form_of_the_stochastic_gridworld_has_its_values() {
    // Its slips can lead to the same cell twice (a wall): merged in the dense form.
    let gridworld = Gridworld::stochastic();
    let dense = dense_of(gridworld.mdp()).build().unwrap();
    let mut table = vec![0.0; 100 * 4];
    for (i, p) in table.iter_mut().enumerate() {
        // A fixed non-uniform policy: 0.1, 0.2, 0.3, 0.4 rotated by the state.
        *p = 0.1 * (((i % 4) + i / 4) % 4 + 1) as f64;
    }
    let expected = gridworld.mdp().evaluate_table(&table).unwrap().value();
    let got = dense.evaluate_table(&table).unwrap().value();
    assert!(
        (got - expected).abs() <= 1e-12 * expected.abs(),
        "{got} vs {expected}"
    );
}

#[test]
fn rows_within_the_tolerance_are_normalised() {
    let mut file = small();
    file["transitions"][0][1] = json!([0.75, 0.0, 0.25 + 0.5 * DENSE_TOLERANCE]);
    file["start_distribution"] = json!([0.5, 0.5 + 0.5 * DENSE_TOLERANCE, 0.0]);
    let mdp = read(&file).unwrap();
    let total: f64 = mdp.outcomes(0, 1).iter().map(|o| o.probability).sum();
    assert!((total - 1.0).abs() <= 1e-15, "{total}");
    let total: f64 = mdp.start_distribution().iter().sum();
    assert!((total - 1.0).abs() <= 1e-15, "{total}");
    // Twice the tolerance is refused.
    file["transitions"][0][1] = json!([0.75, 0.0, 0.25 + 2.0 * DENSE_TOLERANCE]);
    let message = refused(&file);
    assert!(
        message.contains("transitions[0][1] (state 0, action 1): the probabilities sum to"),
        "{message}"
    );
}

#[test]
fn every_bad_input_is_named() {
    // (what to change, the parts the message must contain)
    type Edit = fn(&mut Value);
    let cases: Vec<(Edit, &[&str])> = vec![
        (
            |f| f["transitions"][1][0] = json!([0.5, 0.25, 0.0]),
            &[
                "invalid tabular MDP: transitions[1][0] (state 1, action 0): the probabilities \
                  sum to 0.75, not 1 (tolerance 1e-9)",
            ],
        ),
        (
            |f| f["transitions"][0][1][2] = json!(1.25),
            &["transitions[0][1][2] (state 0, action 1, next state 2) is 1.25, not a probability"],
        ),
        (
            |f| f["transitions"][0][1][0] = json!(-0.25),
            &["transitions[0][1][0] (state 0, action 1, next state 0) is -0.25, not a probability"],
        ),
        (
            |f| f["transitions"][2][1] = json!([0.0, 0.5, 0.0]),
            &[
                "transitions[2][1] (state 2, action 1): state 2 is terminal, so its transitions \
                  are not used, but they sum to 0.5",
            ],
        ),
        (
            |f| f["transitions"][1] = json!([[1.0, 0.0, 0.0]]),
            &["transitions[1] has 1 entries, expected 2 (one per action)"],
        ),
        (
            |f| f["transitions"][1][1] = json!([0.0, 1.0]),
            &["transitions[1][1] has 2 entries, expected 3 (one per next state)"],
        ),
        (
            |f| f["transitions"][0][0][1] = json!("1"),
            &["transitions[0][0][1] is \"1\", not a number"],
        ),
        (
            |f| f["n_states"] = json!(4),
            &["start_distribution has 3 entries, expected 4 (one per state)"],
        ),
        (
            |f| f["n_actions"] = json!(3),
            &["transitions[0] has 2 entries, expected 3 (one per action)"],
        ),
        (
            |f| {
                f["n_states"] = json!(2);
                f["start_distribution"] = json!([0.5, 0.5]);
            },
            &["transitions has 3 entries, expected 2 (one per state)"],
        ),
        (
            |f| f["reward_mean"][1][0] = json!([2.0, 0.0]),
            &["reward_mean[1][0] has 2 entries, expected 3 (one per next state)"],
        ),
        (
            |f| f["reward_mean"] = json!([[1.0, 3.0], [2.0, [1.0]], [0.0, 0.0]]),
            &["reward_mean[1][1] is an array of 1, not a number"],
        ),
        (
            |f| f["reward_second_moment"] = json!([[1.0, 15.0], [4.0, 1.0], [0.0, 0.0]]),
            &[
                "reward_second_moment[0][1] (state 0, action 1, next state 2) is 15, below \
                  reward_mean[0][1][2]² = 16",
            ],
        ),
        (
            |f| f["reward_second_moment"] = json!([[1.0, 16.0], [4.0, 1.0]]),
            &["reward_second_moment has 2 entries, expected 3 (one per state)"],
        ),
        (
            |f| f["start_distribution"] = json!([0.5, 0.25, 0.0]),
            &["start_distribution sums to 0.75, not 1"],
        ),
        (
            |f| f["start_distribution"] = json!([1.5, -0.5, 0.0]),
            &["start_distribution[0] (state 0) is 1.5, not a probability"],
        ),
        (
            |f| f["start_distribution"] = json!([1.0, 0.0]),
            &["start_distribution has 2 entries, expected 3 (one per state)"],
        ),
        (
            |f| f["terminal_states"] = json!([2, 3]),
            &["terminal_states[1] is state 3, out of range (the MDP has 3 states)"],
        ),
        (
            |f| f["terminal_states"] = json!([2, 2]),
            &["terminal_states[1] lists state 2 a second time"],
        ),
        (
            |f| f["terminal_states"] = json!([1.5]),
            &["terminal_states[0] is 1.5, not a whole number"],
        ),
        (
            |f| f["horizon"] = json!(0),
            &["horizon is 0: an episode needs at least one action"],
        ),
        (
            |f| f["horizon"] = json!(-3),
            &["horizon is -3, not a whole number"],
        ),
        (
            |f| f["discount"] = json!(1.5),
            &["discount is 1.5: it must lie in [0, 1]"],
        ),
        (
            |f| {
                f.as_object_mut().unwrap().remove("horizon");
            },
            &["horizon is missing (a required field of the dense form)"],
        ),
        (
            |f| f["rewards"] = json!(0),
            &["rewards is not a field of the dense form; expected kind, n_states"],
        ),
        (
            |f| f["kind"] = json!("softmax-table"),
            &["kind is \"softmax-table\", not \"tabular-mdp\": this is not an MDP file"],
        ),
        (
            |f| f["outcomes"] = json!([]),
            &["give transitions (the dense form) or outcomes (the sparse form), not both"],
        ),
        (
            |f| {
                f.as_object_mut().unwrap().remove("transitions");
            },
            &["no transitions (the dense form) or outcomes (the sparse form) field"],
        ),
    ];
    for (edit, parts) in cases {
        let mut file = small();
        edit(&mut file);
        let message = refused(&file);
        for part in parts {
            assert!(
                message.contains(part),
                "{message:?} should contain {part:?}"
            );
        }
    }
    // Non-finite numbers cannot be written in JSON; a number too large for f64 is named.
    let text = small().to_string().replace("0.75", "1e400");
    let message = TabularMdp::from_json(&text).unwrap_err().to_string();
    assert!(
        message.contains("is not finite (too large for a 64-bit float)"),
        "{message}"
    );
    // Arrays (the Python module's path) can hold NaN.
    let mut dense = dense_of(Gridworld::deterministic().mdp());
    if let RewardTable::PerOutcome(values) = &mut dense.reward_mean {
        values[(5 * 4 + 2) * 16 + 3] = f64::NAN;
    }
    let message = dense.build().unwrap_err().to_string();
    assert!(
        message
            .contains("reward_mean[5][2][3] (state 5, action 2, next state 3) is NaN, not finite"),
        "{message}"
    );
    // The sparse form's errors are the builder's.
    let mut sparse: Value = serde_json::to_value(Gridworld::deterministic().mdp()).unwrap();
    sparse["outcomes"][5][0]["probability"] = json!(0.5);
    let message = refused(&sparse);
    assert!(
        message.contains(
            "sparse form: the outcomes of state 1, action 1: the probabilities sum to 0.5"
        ),
        "{message}"
    );
    assert!(refused(&json!([1, 2])).contains("an MDP file is a JSON object"));
    assert!(
        TabularMdp::from_json("{")
            .unwrap_err()
            .to_string()
            .contains("not valid JSON")
    );
}

#[test]
fn files_are_read_with_their_path_in_every_message() {
    let folder = tempfile_dir();
    let path = folder.join("small.json");
    // A byte-order mark (editors write one) is not JSON, but is accepted.
    std::fs::write(&path, format!("\u{feff}{}", small())).unwrap();
    let mdp = TabularMdp::load_json(&path).unwrap();
    assert_eq!(mdp.n_states(), 3);
    let mut bad = small();
    bad["horizon"] = json!(0);
    std::fs::write(&path, bad.to_string()).unwrap();
    let message = TabularMdp::load_json(&path).unwrap_err().to_string();
    assert_eq!(
        message,
        format!(
            "MDP file {}: invalid tabular MDP: horizon is 0: an episode needs at least one action",
            path.display()
        )
    );
    std::fs::write(&path, [0xff, 0xfe, 0x00]).unwrap();
    let message = TabularMdp::load_json(&path).unwrap_err().to_string();
    assert!(
        message.ends_with("small.json: it is not UTF-8 text"),
        "{message}"
    );
    let message = TabularMdp::load_json(&folder).unwrap_err().to_string();
    assert!(message.ends_with(": it is a directory"), "{message}");
    let missing = folder.join("missing.json");
    let message = TabularMdp::load_json(&missing).unwrap_err().to_string();
    assert!(
        message.starts_with(&format!("cannot read MDP file {}: ", missing.display())),
        "{message}"
    );
    std::fs::remove_dir_all(&folder).unwrap();
}

/// A fresh folder of its own under the system's temporary folder.
fn tempfile_dir() -> std::path::PathBuf {
    let folder = std::env::temp_dir().join(format!("ope-envs-mdp-file-{}", std::process::id()));
    std::fs::create_dir_all(&folder).unwrap();
    folder
}
