//! `TabularMdp` on its own: a hand-evaluated MDP with a discount and a start distribution, the
//! environment it defines, and every construction and policy check.

use ope_core::{Environment, Policy, ValueModel, seeding::rng_for};
use ope_envs::{Error, Outcome, TabularMdp, TabularMdpBuilder};
use rand::Rng;

/// Three states; 2 is terminal. From 0: action 0 → 1 (reward 1); action 1 → 2 w.p. 0.25
/// (reward 4), else stays (reward 0). From 1: action 0 → 0 (reward 2); action 1 → 2 (reward −1).
/// Start in 0 or 1 with probability ½ each; γ = 0.5; horizon 2.
fn small_mdp() -> TabularMdpBuilder {
    let mut builder = TabularMdp::builder(3, 2);
    builder
        .horizon(2)
        .discount(0.5)
        .start_distribution(vec![0.5, 0.5, 0.0])
        .terminal(2)
        .outcome(0, 0, Outcome::new(1, 1.0, 1.0))
        .outcomes(
            0,
            1,
            [Outcome::new(2, 0.25, 4.0), Outcome::new(0, 0.75, 0.0)],
        )
        .outcome(1, 0, Outcome::new(0, 1.0, 2.0))
        .outcome(1, 1, Outcome::new(2, 1.0, -1.0));
    builder
}

#[test]
fn a_small_mdp_evaluated_by_hand() {
    let mdp = small_mdp().build().unwrap();
    // π(·|0) = (0.5, 0.5), π(·|1) = (0.2, 0.8), π(·|2) anything valid.
    let values = mdp.evaluate_table(&[0.5, 0.5, 0.2, 0.8, 1.0, 0.0]).unwrap();
    // One step left: q1(0,0) = 1, q1(0,1) = 0.25·4 + 0.75·0 = 1, v1(0) = 1;
    // q1(1,0) = 2, q1(1,1) = −1, v1(1) = 0.2·2 + 0.8·(−1) = −0.4; v1(2) = 0.
    assert_eq!(values.action_values(1), [1.0, 1.0, 2.0, -1.0, 0.0, 0.0]);
    assert!((values.state_value(&1, 1) - -0.4).abs() < 1e-15);
    // Two steps left, γ = 0.5: q2(0,0) = 1 + 0.5·v1(1) = 0.8;
    // q2(0,1) = 0.25·(4 + 0.5·0) + 0.75·(0 + 0.5·1) = 1.375; v2(0) = 1.0875;
    // q2(1,0) = 2 + 0.5·v1(0) = 2.5; q2(1,1) = −1; v2(1) = 0.2·2.5 − 0.8 = −0.3.
    let expected_q2 = [0.8, 1.375, 2.5, -1.0, 0.0, 0.0];
    for (q, expected) in values.action_values(2).iter().zip(expected_q2) {
        assert!((q - expected).abs() < 1e-15, "{q} vs {expected}");
    }
    assert!((values.state_value(&0, 2) - 1.0875).abs() < 1e-15);
    assert!((values.state_value(&1, 2) - -0.3).abs() < 1e-15);
    // ρ = ½·1.0875 + ½·(−0.3) = 0.39375.
    assert!((values.value() - 0.39375).abs() < 1e-15);
    assert_eq!(values.action_value(&0, &1, 2), values.action_values(2)[1]);
}

#[test]
fn a_policy_and_its_table_give_the_same_values() {
    struct Fixed;
    impl Policy<usize, usize> for Fixed {
        type Workspace = ();
        fn workspace(&self) {}
        fn log_prob(&self, state: &usize, action: &usize, _ws: &mut ()) -> f64 {
            [0.5f64, 0.5, 0.2, 0.8, 1.0, 0.0][state * 2 + action].ln()
        }
        fn sample<R: Rng + ?Sized>(&self, _s: &usize, _rng: &mut R, _ws: &mut ()) -> (usize, f64) {
            unreachable!("dynamic programming never samples")
        }
    }
    let mdp = small_mdp().build().unwrap();
    let from_policy = mdp.evaluate_policy(&Fixed).unwrap();
    let table = mdp.policy_table(&Fixed).unwrap();
    assert_eq!(from_policy, mdp.evaluate_table(&table).unwrap());
}

#[test]
fn the_mdp_as_an_environment() {
    let mdp = small_mdp().build().unwrap();
    assert_eq!((mdp.horizon(), mdp.discount()), (2, 0.5));
    // Starts in 0 or 1 about equally often (binomial, 5 standard deviations, fixed seed).
    let mut rng = rng_for(4, &[]);
    let n = 20_000;
    let zeros = (0..n).filter(|_| mdp.reset(&mut rng) == 0).count();
    assert!((zeros as f64 - n as f64 / 2.0).abs() < 5.0 * (n as f64 / 4.0).sqrt());
    // Action 1 from state 1 enters the terminal state 2.
    let mut state = 1;
    let transition = mdp.step(&mut state, &1, &mut rng).unwrap();
    assert_eq!(
        (state, transition.reward, transition.terminated),
        (2, -1.0, true)
    );
    // Stepping from a terminal state leaves it there with reward 0.
    let transition = mdp.step(&mut state, &0, &mut rng).unwrap();
    assert_eq!(
        (state, transition.reward, transition.terminated),
        (2, 0.0, true)
    );
    // Out-of-range actions and states are errors and leave the state alone.
    let mut state = 0;
    assert!(matches!(
        mdp.step(&mut state, &2, &mut rng),
        Err(ope_core::Error::InvalidAction { .. })
    ));
    let mut state = 7;
    assert!(mdp.step(&mut state, &0, &mut rng).is_err());
    assert_eq!(state, 7);
}

#[test]
fn zero_probability_outcomes_are_never_sampled() {
    let mut builder = TabularMdp::builder(3, 1);
    builder
        .horizon(1)
        .start_state(0)
        .outcomes(
            0,
            0,
            [
                Outcome::new(1, 0.0, 0.0),
                Outcome::new(2, 1.0, 0.0),
                Outcome::new(1, 0.0, 0.0),
            ],
        )
        .outcome(1, 0, Outcome::new(1, 1.0, 0.0))
        .outcome(2, 0, Outcome::new(2, 1.0, 0.0));
    let mdp = builder.build().unwrap();
    let mut rng = rng_for(0, &[]);
    for _ in 0..1000 {
        let mut state = 0;
        mdp.step(&mut state, &0, &mut rng).unwrap();
        assert_eq!(state, 2);
    }
}

fn build_error(edit: impl FnOnce(&mut TabularMdpBuilder)) -> String {
    let mut builder = small_mdp();
    edit(&mut builder);
    match builder.build() {
        Err(error @ Error::InvalidMdp { .. }) => error.to_string(),
        other => panic!("expected an invalid MDP, got {other:?}"),
    }
}

/// A one-state, one-action MDP of horizon 1 whose single outcome is `outcome`, started in 0.
fn one_state(outcome: Outcome) -> TabularMdpBuilder {
    let mut builder = TabularMdp::builder(1, 1);
    builder.horizon(1).start_state(0).outcome(0, 0, outcome);
    builder
}

/// A change to a builder.
type Edit = fn(&mut TabularMdpBuilder);

fn has(message: String, needle: &str) {
    assert!(
        message.contains(needle),
        "{message:?} should mention {needle:?}"
    );
}

#[test]
fn invalid_edits_of_an_mdp_are_errors_that_say_what_is_wrong() {
    // Edits of the valid small MDP, each with what its error must say.
    let edits: [(Edit, &str); 9] = [
        (
            |b| {
                b.outcome(1, 0, Outcome::new(0, 0.1, 0.0));
            },
            "sum to 1.1",
        ),
        (
            |b| {
                b.outcome(0, 0, Outcome::new(2, -0.5, 0.0));
            },
            "outside [0, 1]",
        ),
        (
            |b| {
                b.outcome(2, 0, Outcome::new(0, 1.0, 0.0));
            },
            "state 2 is terminal",
        ),
        (
            |b| {
                b.outcome(5, 0, Outcome::new(0, 1.0, 0.0));
            },
            "state 5 is out of range",
        ),
        (
            |b| {
                b.outcome(0, 2, Outcome::new(0, 1.0, 0.0));
            },
            "action 2 of state 0 is out of range",
        ),
        (
            |b| {
                b.horizon(0);
            },
            "horizon",
        ),
        (
            |b| {
                b.discount(1.5);
            },
            "discount",
        ),
        (
            |b| {
                b.start_distribution(vec![0.5, 0.6, 0.0]);
            },
            "start distribution",
        ),
        (
            |b| {
                b.start_distribution(vec![1.0]);
            },
            "1 entries",
        ),
    ];
    for (edit, needle) in edits {
        has(build_error(edit), needle);
    }
    assert!(small_mdp().build().unwrap().with_horizon(0).is_err());
}

#[test]
fn incomplete_mdps_are_errors_that_say_what_is_wrong() {
    let mut missing = TabularMdp::builder(2, 1);
    missing
        .horizon(1)
        .start_state(0)
        .outcome(0, 0, Outcome::new(1, 1.0, 0.0));
    let mut no_start = TabularMdp::builder(1, 1);
    no_start.horizon(1).outcome(0, 0, Outcome::new(0, 1.0, 0.0));
    let builders = [
        (missing, "state 1, action 0 has no outcomes"),
        (one_state(Outcome::new(3, 1.0, 0.0)), "leads to state 3"),
        (
            one_state(Outcome::new(0, 1.0, f64::NAN)),
            "non-finite reward",
        ),
        (no_start, "start"),
        (TabularMdp::builder(0, 1), "at least one state"),
    ];
    for (builder, needle) in builders {
        has(builder.build().unwrap_err().to_string(), needle);
    }
}

#[test]
fn invalid_policy_tables_are_errors() {
    let mdp = small_mdp().build().unwrap();
    let error = mdp
        .evaluate_table(&[0.5, 0.5, 0.3, 0.8, 1.0, 0.0])
        .unwrap_err();
    assert!(
        matches!(error, Error::InvalidPolicy { state: 1, .. }),
        "{error}"
    );
    let error = mdp
        .evaluate_table(&[1.5, -0.5, 0.2, 0.8, 1.0, 0.0])
        .unwrap_err();
    assert!(
        matches!(error, Error::InvalidPolicy { state: 0, .. }),
        "{error}"
    );
    let error = mdp
        .evaluate_table(&[0.5, 0.5, 0.2, 0.8, f64::NAN, 0.0])
        .unwrap_err();
    assert!(
        matches!(error, Error::InvalidPolicy { state: 2, .. }),
        "{error}"
    );
    let error = mdp.evaluate_table(&[0.5, 0.5]).unwrap_err();
    assert!(
        matches!(
            error,
            Error::Core(ope_core::Error::LengthMismatch {
                expected: 6,
                found: 2,
                ..
            })
        ),
        "{error}"
    );
}

#[test]
fn serde_round_trips_and_rejects_invalid_mdps() {
    let mdp = small_mdp().build().unwrap();
    let json = serde_json::to_string(&mdp).unwrap();
    let back: TabularMdp = serde_json::from_str(&json).unwrap();
    assert_eq!(back, mdp);
    // The gridworld too: every outcome and the sampling thresholds rebuilt from them.
    let grid = ope_envs::Gridworld::stochastic().mdp().clone();
    let back: TabularMdp = serde_json::from_str(&serde_json::to_string(&grid).unwrap()).unwrap();
    assert_eq!(back, grid);

    // Deserialisation goes through the builder's checks.
    let mut value: serde_json::Value = serde_json::from_str(&json).unwrap();
    value["outcomes"][1][0]["probability"] = serde_json::json!(0.5);
    let error = serde_json::from_value::<TabularMdp>(value).unwrap_err();
    assert!(
        error.to_string().contains("state 0, action 1") && error.to_string().contains("sum"),
        "{error}"
    );
    let mut value: serde_json::Value = serde_json::from_str(&json).unwrap();
    value["outcomes"].as_array_mut().unwrap().pop();
    let error = serde_json::from_value::<TabularMdp>(value).unwrap_err();
    assert!(error.to_string().contains("5 outcome lists"), "{error}");
    let mut value: serde_json::Value = serde_json::from_str(&json).unwrap();
    value["n_states"] = serde_json::json!(1_000_000_000_000usize);
    let error = serde_json::from_value::<TabularMdp>(value).unwrap_err();
    assert!(error.to_string().contains("outcome lists"), "{error}");
    let mut value: serde_json::Value = serde_json::from_str(&json).unwrap();
    value["terminal_states"] = serde_json::json!([0, 2]);
    let error = serde_json::from_value::<TabularMdp>(value).unwrap_err();
    assert!(error.to_string().contains("state 0 is terminal"), "{error}");
}

#[test]
fn a_random_reward_is_drawn_with_its_mean_and_variance() {
    // One state, one action: reward mean 2, variance 9, so the two values are −1 and 5.
    let mdp = one_state(Outcome::new(0, 1.0, 2.0).with_reward_variance(9.0))
        .build()
        .unwrap();
    let mut rng = rng_for(4, &[]);
    let (mut sum, mut sum_sq, n) = (0.0, 0.0, 20_000);
    for _ in 0..n {
        let mut state = mdp.reset(&mut rng);
        let reward = mdp.step(&mut state, &0, &mut rng).unwrap().reward;
        assert!(reward == -1.0 || reward == 5.0, "{reward}");
        sum += reward;
        sum_sq += reward * reward;
    }
    let mean = sum / n as f64;
    // The mean of 20,000 draws has standard deviation 3/√20000 = 0.021: ±0.13 is 6 sd.
    assert!((mean - 2.0).abs() < 0.13, "{mean}");
    let variance = sum_sq / n as f64 - mean * mean;
    // Each draw is −1 or 5, so the sample variance is 9·(1 − (mean−2)²/9): within 0.02 of 9.
    assert!((variance - 9.0).abs() < 0.02, "{variance}");
    // Dynamic programming reads the mean only.
    assert_eq!(mdp.evaluate_table(&[1.0]).unwrap().value(), 2.0);
    // Serde keeps the variance; a fixed reward writes none.
    let json = serde_json::to_string(&mdp).unwrap();
    assert!(json.contains("\"reward_variance\":9.0"), "{json}");
    let back: TabularMdp = serde_json::from_str(&json).unwrap();
    assert_eq!(back, mdp);
    let fixed = serde_json::to_string(&small_mdp().build().unwrap()).unwrap();
    assert!(!fixed.contains("reward_variance"), "{fixed}");
}

#[test]
fn a_reward_variance_that_is_negative_or_not_finite_is_refused() {
    for variance in [-1.0, f64::NAN, f64::INFINITY] {
        let message =
            match one_state(Outcome::new(0, 1.0, 0.0).with_reward_variance(variance)).build() {
                Err(error) => error.to_string(),
                Ok(_) => panic!("variance {variance} accepted"),
            };
        has(
            message,
            "outcome 0 of state 0, action 0 has a reward variance",
        );
    }
}
