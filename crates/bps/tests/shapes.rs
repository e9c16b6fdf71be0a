//! A policy that does not fit the environment is refused before the run, with an error that
//! names both shapes, instead of an index out of range inside a worker.

use bps::{Bpg, BpgConfig, Error, Executor, OnPolicy, Problem, UpdateConfig};
use ope_core::seeding::rng_for;
use ope_core::space::Space;
use ope_core::{Trajectory, rollout_into};
use ope_envs::{CartPoleSwingUp, Gridworld};
use ope_policies::{GaussianMlp, MlpConfig, SoftmaxTable};

fn shape_error(result: bps::Result<bps::RunReport>) -> ope_core::Error {
    match result {
        Err(Error::Core(error @ ope_core::Error::ShapeMismatch { .. })) => error,
        Err(other) => panic!("expected a shape mismatch, got {other}"),
        Ok(_) => panic!("expected a shape mismatch, the run succeeded"),
    }
}

#[test]
fn a_table_with_too_few_states_is_an_error_naming_both_sizes() {
    let gridworld = Gridworld::deterministic();
    let evaluation = SoftmaxTable::uniform(10, 4).unwrap();
    let problem = Problem {
        environment: &gridworld,
        evaluation_policy: &evaluation,
        batch_size: 4,
        seed: 1,
    };
    let error = shape_error(Executor::new(problem, OnPolicy::monte_carlo(&evaluation), 2).run());
    assert_eq!(
        error,
        ope_core::Error::ShapeMismatch {
            role: "evaluation policy",
            what: "observations",
            policy: Space::Discrete(10),
            environment: Space::Discrete(16),
        }
    );
    assert_eq!(
        error.to_string(),
        "the evaluation policy's observations are 10 discrete values (0 to 9), but the \
         environment's are 16 discrete values (0 to 15)"
    );
}

#[test]
fn a_table_with_more_actions_than_the_environment_is_an_error() {
    let gridworld = Gridworld::deterministic();
    let evaluation = SoftmaxTable::uniform(16, 5).unwrap();
    let problem = Problem {
        environment: &gridworld,
        evaluation_policy: &evaluation,
        batch_size: 4,
        seed: 1,
    };
    let bpg = Bpg::new(
        &evaluation,
        BpgConfig {
            update: UpdateConfig::sgd(1e-4),
            ..BpgConfig::default()
        },
    )
    .unwrap();
    let error = shape_error(Executor::new(problem, bpg, 2).run());
    assert!(
        matches!(
            error,
            ope_core::Error::ShapeMismatch {
                what: "actions",
                policy: Space::Discrete(5),
                environment: Space::Discrete(4),
                ..
            }
        ),
        "{error}"
    );
}

#[test]
fn a_network_of_the_wrong_input_or_output_size_is_an_error() {
    let cartpole = CartPoleSwingUp::default();
    for (observation_dim, action_dim, what) in [(6, 1, "observations"), (4, 2, "actions")] {
        let config = MlpConfig::new(observation_dim, action_dim).with_hidden_sizes(vec![3]);
        let evaluation = GaussianMlp::new(config, &mut rng_for(3, &[0])).unwrap();
        let problem = Problem {
            environment: &cartpole,
            evaluation_policy: &evaluation,
            batch_size: 2,
            seed: 1,
        };
        let error =
            shape_error(Executor::new(problem, OnPolicy::monte_carlo(&evaluation), 1).run());
        let message = error.to_string();
        assert!(message.contains(what), "{message}");
        let (own, environment) = if what == "observations" {
            (6, 4)
        } else {
            (2, 1)
        };
        assert!(
            message.contains(&format!("real vectors of dimension {own}"))
                && message.contains(&format!("real vectors of dimension {environment}")),
            "{message}"
        );
    }
}

#[test]
fn rollouts_check_shapes_too_and_a_larger_table_is_fine() {
    let gridworld = Gridworld::deterministic();
    let mut trajectory = Trajectory::new();
    let small = SoftmaxTable::uniform(15, 4).unwrap();
    let error = rollout_into(
        &gridworld,
        &small,
        &mut rng_for(1, &[0]),
        &mut (),
        &mut trajectory,
    )
    .unwrap_err();
    assert!(
        matches!(error, ope_core::Error::ShapeMismatch { .. }),
        "{error}"
    );
    // A table over more states than the environment has never sees the extra rows.
    let large = SoftmaxTable::uniform(20, 4).unwrap();
    rollout_into(
        &gridworld,
        &large,
        &mut rng_for(1, &[0]),
        &mut (),
        &mut trajectory,
    )
    .unwrap();
    assert!(!trajectory.steps.is_empty());
}
