//! Fixed-seed trajectories of each domain as insta snapshots, rounded to 1e-9, so that any
//! change in the dynamics, the initial-state distributions or the seeding shows up in review.
//! Each step is one line: the observation, the action and the reward.

use ope_core::testing::{GaussianPolicy, UniformPolicy};
use ope_core::{Environment, Policy, Trajectory, rollout, seeding::rng_for};
use ope_envs::{Acrobot, CartPoleSwingUp, Gridworld};

fn numbers(values: &[f64]) -> String {
    let rounded: Vec<String> = values
        .iter()
        .map(|&v| format!("{}", round9(v) + 0.0))
        .collect();
    format!("[{}]", rounded.join(", "))
}

/// The trajectory as one line per step plus its end.
fn lines<O, A>(
    trajectory: &Trajectory<O, A>,
    observation: impl Fn(&O) -> String,
    action: impl Fn(&A) -> String,
) -> Vec<String> {
    let mut lines: Vec<String> = trajectory
        .steps
        .iter()
        .enumerate()
        .map(|(t, step)| {
            format!(
                "{t}: obs {} action {} reward {}",
                observation(&step.observation),
                action(&step.action),
                round9(step.reward) + 0.0
            )
        })
        .collect();
    lines.push(format!(
        "end: obs {} terminated {}",
        trajectory
            .final_observation
            .as_ref()
            .map_or("none".into(), observation),
        trajectory.terminated
    ));
    lines
}

fn roll<E, P>(environment: &E, policy: &P, seed: u64) -> Trajectory<E::Observation, E::Action>
where
    E: Environment,
    P: Policy<E::Observation, E::Action, Workspace = ()>,
{
    rollout(environment, policy, &mut rng_for(seed, &[0]), &mut ()).unwrap()
}

#[test]
fn gridworld_trajectory() {
    let trajectory = roll(
        &Gridworld::deterministic(),
        &UniformPolicy { n_actions: 4 },
        1,
    );
    insta::assert_json_snapshot!(lines(&trajectory, |s| s.to_string(), |a| a.to_string()));
}

#[test]
fn stochastic_gridworld_trajectory() {
    let trajectory = roll(&Gridworld::stochastic(), &UniformPolicy { n_actions: 4 }, 1);
    insta::assert_json_snapshot!(lines(&trajectory, |s| s.to_string(), |a| a.to_string()));
}

#[test]
fn cartpole_swingup_trajectory() {
    let policy = GaussianPolicy {
        mean: 0.0,
        std: 1.0,
    };
    let trajectory = roll(&CartPoleSwingUp::default(), &policy, 1);
    insta::assert_json_snapshot!(lines(&trajectory, |o| numbers(o), |a| numbers(a)));
}

#[test]
fn acrobot_trajectory() {
    let policy = GaussianPolicy {
        mean: 0.0,
        std: 1.0,
    };
    let trajectory = roll(&Acrobot::default(), &policy, 1);
    insta::assert_json_snapshot!(lines(&trajectory, |o| numbers(o), |a| numbers(a)));
}

/// x rounded to 1e-9, so snapshots do not depend on the last bits of libm.
fn round9(x: f64) -> f64 {
    (x * 1e9).round() / 1e9
}
