//! The maximum-likelihood model of a small hand-written dataset, worked out by hand for each
//! treatment of unvisited pairs; bad input; and serialisation of every model.

use ope_core::{Step, Trajectory, ValueModel};
use ope_envs::{Outcome, TabularMdp};
use ope_models::{
    Error, ExactModel, LearnedModel, MaximumLikelihoodConfig, MaximumLikelihoodModel,
    TransitionCount, UnvisitedPairs, ZeroModel,
};

fn step(observation: usize, action: usize, reward: f64) -> Step<usize, usize> {
    Step {
        observation,
        action,
        reward,
        behavior_log_prob: 0.5f64.ln(),
    }
}

fn trajectory(
    steps: Vec<Step<usize, usize>>,
    last: usize,
    terminated: bool,
) -> Trajectory<usize, usize> {
    Trajectory {
        steps,
        final_observation: Some(last),
        terminated,
    }
}

/// Four states, two actions, horizon 2, γ = 0.5. State 3 never appears; 2 is where episodes
/// terminate.
///
/// - H1: 0 —a0, r 1→ 1 —a1, r 5→ 2, terminated.
/// - H2: 0 —a0, r 3→ 0 —a0, r 1→ 1, cut by the horizon.
/// - H3: 0 —a1, r 0→ 2, terminated.
fn dataset() -> Vec<Trajectory<usize, usize>> {
    vec![
        trajectory(vec![step(0, 0, 1.0), step(1, 1, 5.0)], 2, true),
        trajectory(vec![step(0, 0, 3.0), step(0, 0, 1.0)], 1, false),
        trajectory(vec![step(0, 1, 0.0)], 2, true),
    ]
}

/// πe(·|0) = (½, ½), πe(·|1) = (¼, ¾), πe(·|2) = (1, 0), πe(·|3) = (½, ½).
const POLICY: [f64; 8] = [0.5, 0.5, 0.25, 0.75, 1.0, 0.0, 0.5, 0.5];

fn fitted(unvisited: UnvisitedPairs) -> MaximumLikelihoodModel {
    let config = MaximumLikelihoodConfig::new(4, 2, 2, 0.5).with_unvisited(unvisited);
    let mut model = MaximumLikelihoodModel::new(config, POLICY.to_vec()).unwrap();
    model.add_batch(&dataset()).unwrap();
    model.refit().unwrap();
    model
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() < 1e-14
}

#[test]
fn counts_probabilities_and_rewards_of_a_hand_written_dataset() {
    let model = fitted(UnvisitedPairs::Zero);
    let count = |next_state, count, reward_sum| TransitionCount {
        next_state,
        count,
        reward_sum,
    };
    // (0, a0): H1 t0 → 1 (r 1), H2 t0 → 0 (r 3), H2 t1 → 1 (r 1): n = 3, listed as first seen.
    assert_eq!(model.counts(0, 0), [count(1, 2, 2.0), count(0, 1, 3.0)]);
    // (0, a1): H3 → 2 (r 0). (1, a1): H1 t1 → 2 (r 5). (1, a0) and state 3: never.
    assert_eq!(model.counts(0, 1), [count(2, 1, 0.0)]);
    assert_eq!(model.counts(1, 1), [count(2, 1, 5.0)]);
    assert!(model.counts(1, 0).is_empty() && model.counts(3, 0).is_empty());
    assert_eq!(model.n_visits(0, 0), 3);
    assert_eq!((model.n_trajectories(), model.n_transitions()), (3, 5));
    // H1 and H3 terminated in 2; H2 was cut in 1, which says nothing about 1.
    assert!(model.is_terminal(2) && !model.is_terminal(1) && !model.is_terminal(3));
    assert_eq!(model.start_counts(), [3, 0, 0, 0]);

    // P̂(1|0,a0) = 2/3 with r̂ = 2/2 = 1; P̂(0|0,a0) = 1/3 with r̂ = 3/1 = 3.
    assert_eq!(model.probability(0, 0, 1), 2.0 / 3.0);
    assert_eq!(model.probability(0, 0, 0), 1.0 / 3.0);
    assert_eq!(model.reward(0, 0, 1), Some(1.0));
    assert_eq!(model.reward(0, 0, 0), Some(3.0));
    assert_eq!(model.probability(0, 0, 2), 0.0);
    assert_eq!(model.reward(0, 0, 2), None);
    assert_eq!(
        (model.probability(0, 1, 2), model.reward(0, 1, 2)),
        (1.0, Some(0.0))
    );
    assert_eq!(
        (model.probability(1, 1, 2), model.reward(1, 1, 2)),
        (1.0, Some(5.0))
    );
    // Unvisited pairs go to the sink (state 4) with reward 0.
    let sink = model.sink_state();
    assert_eq!(sink, 4);
    assert_eq!(
        (model.probability(1, 0, sink), model.reward(1, 0, sink)),
        (1.0, Some(0.0))
    );
    assert_eq!(model.probability(3, 1, sink), 1.0);

    let mdp = model.fitted_mdp();
    assert_eq!(
        (
            mdp.n_states(),
            mdp.n_actions(),
            mdp.horizon(),
            mdp.discount()
        ),
        (5, 2, 2, 0.5)
    );
    assert!(mdp.is_terminal(2) && mdp.is_terminal(sink));
    assert!(mdp.outcomes(2, 0).is_empty());
    assert_eq!(mdp.start_distribution(), [1.0, 0.0, 0.0, 0.0, 0.0]);
}

#[test]
fn values_with_unvisited_pairs_at_zero() {
    let model = fitted(UnvisitedPairs::Zero);
    // k = 1: q1(0,0) = ⅔·1 + ⅓·3 = 5/3, q1(0,1) = 0, v1(0) = ½·5/3 = 5/6;
    // q1(1,0) = 0 (sink), q1(1,1) = 5, v1(1) = ¾·5 = 3.75; v1(2) = 0 (terminal).
    assert!(close(model.action_value(&0, &0, 1), 5.0 / 3.0));
    assert_eq!(model.action_value(&0, &1, 1), 0.0);
    assert!(close(model.state_value(&0, 1), 5.0 / 6.0));
    assert_eq!(model.action_value(&1, &0, 1), 0.0);
    assert_eq!(model.state_value(&1, 1), 3.75);
    // k = 2, γ = ½: q2(0,0) = ⅔(1 + ½·3.75) + ⅓(3 + ½·5/6) = 69/36 + 41/36 = 55/18;
    // q2(0,1) = 0 + ½·v1(2) = 0; v2(0) = ½·55/18 = 55/36; q2(1,0) = 0, q2(1,1) = 5, v2(1) = 3.75.
    assert!(close(model.action_value(&0, &0, 2), 55.0 / 18.0));
    assert_eq!(model.action_value(&0, &1, 2), 0.0);
    assert!(close(model.state_value(&0, 2), 55.0 / 36.0));
    assert_eq!(model.action_value(&1, &0, 2), 0.0);
    assert_eq!(model.state_value(&1, 2), 3.75);
    // State 3 is never visited: 0 everywhere; so is every value with no steps left.
    for k in 0..=2 {
        assert_eq!(model.state_value(&3, k), 0.0);
        assert_eq!(model.state_value(&2, k), 0.0);
    }
    assert_eq!(model.state_value(&0, 0), 0.0);
    // The value from the empirical start (always 0) is v2(0).
    assert_eq!(model.values().value(), model.state_value(&0, 2));
    // The trait object serves the same numbers.
    let served = LearnedModel::value_model(&model);
    assert_eq!(
        served.action_value(&0, &0, 2),
        model.action_value(&0, &0, 2)
    );
}

#[test]
fn values_with_unvisited_pairs_as_self_loops() {
    let model = fitted(UnvisitedPairs::SelfLoop);
    assert_eq!(
        (model.probability(1, 0, 1), model.reward(1, 0, 1)),
        (1.0, Some(0.0))
    );
    assert_eq!(model.probability(3, 0, 3), 1.0);
    // k = 1: q1(1,0) = 0 + ½·v0(1) = 0, so v1 is as with the zero treatment: v1(1) = 3.75.
    assert_eq!(model.action_value(&1, &0, 1), 0.0);
    assert_eq!(model.state_value(&1, 1), 3.75);
    // k = 2: q2(1,0) = ½·v1(1) = 1.875; v2(1) = ¼·1.875 + ¾·5 = 4.21875.
    assert_eq!(model.action_value(&1, &0, 2), 1.875);
    assert_eq!(model.state_value(&1, 2), 4.21875);
    // q2(0,0) reads only v1, unchanged: 55/18. State 3 loops on itself for nothing: 0.
    assert!(close(model.action_value(&0, &0, 2), 55.0 / 18.0));
    assert_eq!(model.state_value(&3, 2), 0.0);
}

#[test]
fn values_with_a_uniform_prior() {
    let model = fitted(UnvisitedPairs::UniformPrior {
        pseudo_count: 2.0,
        reward: -1.0,
    });
    // α = 2 over S = 4 states: ½ pseudo-transition per next state, paying −1.
    // (0, a0), n = 3: P̂(0) = (1 + ½)/5 = 0.3, P̂(1) = (2 + ½)/5 = 0.5, P̂(2) = P̂(3) = ½/5 = 0.1;
    // r̂(0) = (3 − ½)/1.5 = 5/3, r̂(1) = (2 − ½)/2.5 = 0.6, r̂(2) = r̂(3) = −½/½ = −1.
    let expected = [(0.3, 5.0 / 3.0), (0.5, 0.6), (0.1, -1.0), (0.1, -1.0)];
    for (next, (p, r)) in expected.into_iter().enumerate() {
        assert!(close(model.probability(0, 0, next), p), "{next}");
        assert!(close(model.reward(0, 0, next).unwrap(), r), "{next}");
    }
    assert_eq!(model.probability(0, 0, model.sink_state()), 0.0);
    // (1, a0), unvisited: uniform, ¼ each, reward −1; so q1(1,0) = −1.
    for next in 0..4 {
        assert_eq!(model.probability(1, 0, next), 0.25);
        assert_eq!(model.reward(1, 0, next), Some(-1.0));
    }
    assert!(close(model.action_value(&1, &0, 1), -1.0));
    // q1 is the smoothed mean reward (Σ r + α r₀)/(n + α): (0,a0): (3 + 2 − 2)/5 = 0.6;
    // (0,a1): (0 − 2)/3 = −⅔, with P̂(2|0,a1) = (1 + ½)/3 = ½.
    assert!(close(model.action_value(&0, &0, 1), 0.6));
    assert!(close(model.action_value(&0, &1, 1), -2.0 / 3.0));
    assert!(close(model.probability(0, 1, 2), 0.5));
    // The terminal state keeps no outcomes and value 0.
    assert!(model.fitted_mdp().outcomes(2, 0).is_empty());
    assert_eq!(model.state_value(&2, 2), 0.0);
}

#[test]
fn values_are_those_of_the_last_refit() {
    let config = MaximumLikelihoodConfig::new(4, 2, 2, 0.5);
    let mut model = MaximumLikelihoodModel::new(config, POLICY.to_vec()).unwrap();
    let empty = model.clone();
    // Empty and fitted: the start is state 0 and every value is 0.
    assert!(!model.needs_refit());
    assert_eq!(model.values().value(), 0.0);
    model.add_batch(&dataset()).unwrap();
    assert!(model.needs_refit());
    assert_eq!(model.values(), empty.values());
    assert_eq!(model.fitted_mdp(), empty.fitted_mdp());
    model.refit().unwrap();
    assert!(!model.needs_refit());
    assert!(close(model.state_value(&0, 2), 55.0 / 36.0));
    // An empty batch changes nothing.
    let before = model.clone();
    model.add_batch(&[]).unwrap();
    assert!(!model.needs_refit());
    assert_eq!(model, before);
}

#[test]
fn a_policy_given_as_a_policy_is_its_table() {
    struct Fixed;
    impl ope_core::Policy<usize, usize> for Fixed {
        type Workspace = ();
        fn workspace(&self) {}
        fn log_prob(&self, state: &usize, action: &usize, _ws: &mut ()) -> f64 {
            POLICY[state * 2 + action].ln()
        }
        fn sample<R: rand::Rng + ?Sized>(
            &self,
            _s: &usize,
            _rng: &mut R,
            _ws: &mut (),
        ) -> (usize, f64) {
            unreachable!("the model only reads probabilities")
        }
    }
    let config = MaximumLikelihoodConfig::new(4, 2, 2, 0.5);
    let mut model = MaximumLikelihoodModel::with_policy(config, &Fixed).unwrap();
    model.add_batch(&dataset()).unwrap();
    model.refit().unwrap();
    // exp(ln p) = p for these dyadic probabilities, so the values agree exactly.
    assert_eq!(model.evaluation_policy(), POLICY);
    assert_eq!(model.values(), fitted(UnvisitedPairs::Zero).values());
}

/// Checks that `batch` is rejected, naming `trajectory`, `step` and `text`, and that the model
/// is left as `before`.
fn expect_rejected(
    model: &mut MaximumLikelihoodModel,
    before: &MaximumLikelihoodModel,
    batch: &[Trajectory<usize, usize>],
    trajectory: usize,
    step: Option<usize>,
    text: &str,
) {
    let error = model.add_batch(batch).unwrap_err();
    match &error {
        Error::InvalidTrajectory {
            trajectory: t,
            step: s,
            reason,
        } => {
            assert_eq!((*t, *s), (trajectory, step), "{error}");
            assert!(reason.contains(text), "{error}");
        }
        other => panic!("unexpected {other}"),
    }
    assert_eq!(model, before, "nothing of a failed batch is kept");
}

#[test]
fn bad_trajectories_are_errors_and_add_nothing() {
    let mut model = fitted(UnvisitedPairs::Zero);
    let before = model.clone();
    let mut check = |batch: Vec<Trajectory<usize, usize>>,
                     trajectory: usize,
                     step: Option<usize>,
                     text: &str| {
        expect_rejected(&mut model, &before, &batch, trajectory, step, text)
    };
    let good = trajectory(vec![step(0, 0, 1.0)], 3, true);
    let mut no_final = good.clone();
    no_final.final_observation = None;
    check(
        vec![good.clone(), no_final],
        1,
        None,
        "no final observation",
    );
    check(
        vec![trajectory(vec![step(0, 0, 1.0)], 9, false)],
        0,
        None,
        "final state 9",
    );
    check(
        vec![trajectory(vec![step(0, 0, 1.0), step(7, 0, 1.0)], 1, false)],
        0,
        Some(1),
        "state 7",
    );
    check(
        vec![trajectory(vec![step(0, 2, 1.0)], 1, false)],
        0,
        Some(0),
        "action 2",
    );
    check(
        vec![trajectory(vec![step(0, 0, f64::NAN)], 1, false)],
        0,
        Some(0),
        "not finite",
    );
    // 2 is terminal (H1, H3): acting in it is a contradiction.
    check(
        vec![trajectory(vec![step(2, 0, 1.0)], 1, false)],
        0,
        Some(0),
        "terminal",
    );
    // Terminal in this batch (3, from `good`), acted in by another trajectory of it: the
    // tentative terminal mark is undone (`before` has 3 non-terminal).
    check(
        vec![good.clone(), trajectory(vec![step(3, 0, 1.0)], 0, false)],
        1,
        Some(0),
        "terminal",
    );
    // Terminating in 0, where earlier data took actions.
    check(
        vec![trajectory(vec![step(1, 1, 1.0)], 0, true)],
        0,
        None,
        "earlier data took actions",
    );
    assert!(!model.is_terminal(3));
    // A valid batch still goes in afterwards.
    model.add_batch(&[good]).unwrap();
    assert!(model.is_terminal(3));
}

#[test]
fn bad_configurations_and_policies_are_errors() {
    let policy = POLICY.to_vec();
    let base = MaximumLikelihoodConfig::new(4, 2, 2, 0.5);
    let error = |config: MaximumLikelihoodConfig| {
        MaximumLikelihoodModel::new(config, vec![0.5; config.n_states * config.n_actions])
            .unwrap_err()
    };
    let expect_parameter = |e: Error, name: &str| {
        assert!(
            matches!(&e, Error::InvalidParameter { name: n, .. } if *n == name),
            "{e}"
        );
    };
    expect_parameter(
        error(MaximumLikelihoodConfig {
            n_states: 0,
            ..base
        }),
        "n_states",
    );
    expect_parameter(
        error(MaximumLikelihoodConfig {
            n_actions: 0,
            ..base
        }),
        "n_actions",
    );
    expect_parameter(
        error(MaximumLikelihoodConfig { horizon: 0, ..base }),
        "horizon",
    );
    expect_parameter(
        error(MaximumLikelihoodConfig {
            discount: 1.5,
            ..base
        }),
        "discount",
    );
    for (pseudo_count, reward) in [(0.0, 0.0), (f64::NAN, 0.0), (1.0, f64::INFINITY)] {
        let unvisited = UnvisitedPairs::UniformPrior {
            pseudo_count,
            reward,
        };
        expect_parameter(error(base.with_unvisited(unvisited)), "unvisited");
    }
    let e = MaximumLikelihoodModel::new(base, policy[..6].to_vec()).unwrap_err();
    assert!(
        matches!(
            e,
            Error::Core(ope_core::Error::LengthMismatch {
                expected: 8,
                found: 6,
                ..
            })
        ),
        "{e}"
    );
    let mut bad_row = policy.clone();
    bad_row[3] = 0.5;
    let e = MaximumLikelihoodModel::new(base, bad_row).unwrap_err();
    assert!(
        matches!(
            e,
            Error::Envs(ope_envs::Error::InvalidPolicy { state: 1, .. })
        ),
        "{e}"
    );
    let mdp = TabularMdp::builder(1, 1)
        .horizon(1)
        .start_state(0)
        .outcome(0, 0, Outcome::new(0, 1.0, 1.0))
        .build()
        .unwrap();
    assert!(ExactModel::new(mdp, vec![0.5]).is_err());
}

#[test]
fn models_serialise_and_read_back_checked() {
    for unvisited in [
        UnvisitedPairs::Zero,
        UnvisitedPairs::SelfLoop,
        UnvisitedPairs::UniformPrior {
            pseudo_count: 2.0,
            reward: -1.0,
        },
    ] {
        let model = fitted(unvisited);
        let json = serde_json::to_string(&model).unwrap();
        let back: MaximumLikelihoodModel = serde_json::from_str(&json).unwrap();
        assert_eq!(back, model);
    }
    // A model with data recorded after its last fit keeps serving the old fit when read back.
    let mut stale = fitted(UnvisitedPairs::Zero);
    stale
        .add_batch(&[trajectory(vec![step(3, 1, 7.0)], 2, true)])
        .unwrap();
    let json = serde_json::to_string(&stale).unwrap();
    let mut back: MaximumLikelihoodModel = serde_json::from_str(&json).unwrap();
    assert_eq!(back, stale);
    assert!(back.needs_refit());
    back.refit().unwrap();
    stale.refit().unwrap();
    assert_eq!(back, stale);
    assert_eq!(back.action_value(&3, &1, 1), 7.0);

    // Inconsistent files are rejected with a message naming the problem.
    let json = serde_json::to_string(&fitted(UnvisitedPairs::Zero)).unwrap();
    let rejected = |edit: &dyn Fn(&mut serde_json::Value)| {
        let mut value: serde_json::Value = serde_json::from_str(&json).unwrap();
        edit(&mut value);
        serde_json::from_value::<MaximumLikelihoodModel>(value)
            .unwrap_err()
            .to_string()
    };
    let message = rejected(&|v| v["counts"][0][0]["next_state"] = 9.into());
    assert!(
        message.contains("count 0 of state 0, action 0"),
        "{message}"
    );
    let message = rejected(&|v| v["counts"][0][1]["next_state"] = 1.into());
    assert!(message.contains("twice"), "{message}");
    let message = rejected(&|v| {
        v["counts"][4] = serde_json::json!([{"next_state": 0, "count": 1, "reward_sum": 0.0}])
    });
    assert!(message.contains("state 2 is terminal"), "{message}");
    let message = rejected(&|v| v["counts"].as_array_mut().unwrap().truncate(3));
    assert!(message.contains("`counts` has 3 lists"), "{message}");
    let message = rejected(&|v| v["start_counts"] = serde_json::json!([1]));
    assert!(message.contains("`start_counts`"), "{message}");
    let message = rejected(&|v| v["evaluation_policy"][0] = 0.9.into());
    assert!(message.contains("state 0"), "{message}");
    let message = rejected(&|v| v["fitted_mdp"]["horizon"] = 3.into());
    assert!(message.contains("`fitted_mdp`"), "{message}");
    let message = rejected(&|v| v["fitted_mdp"]["outcomes"][0][0]["probability"] = 0.9.into());
    assert!(message.contains("sum"), "{message}");
    let message = rejected(&|v| v["config"]["discount"] = 2.0.into());
    assert!(message.contains("discount"), "{message}");

    // The exact model: its values recomputed from the MDP and the policy read back.
    let exact = ExactModel::new(
        fitted(UnvisitedPairs::Zero).fitted_mdp().clone(),
        [POLICY.to_vec(), vec![1.0, 0.0]].concat(),
    )
    .unwrap();
    let json = serde_json::to_string(&exact).unwrap();
    assert!(!json.contains("values"));
    let back: ExactModel = serde_json::from_str(&json).unwrap();
    assert_eq!(back, exact);
    assert!(close(back.state_value(&0, 2), 55.0 / 36.0));
    let mut value: serde_json::Value = serde_json::from_str(&json).unwrap();
    value["evaluation_policy"][0] = 0.9.into();
    assert!(serde_json::from_value::<ExactModel>(value).is_err());

    let zero: ZeroModel =
        serde_json::from_str(&serde_json::to_string(&ZeroModel).unwrap()).unwrap();
    assert_eq!(zero, ZeroModel);
}
