//! The initial state's share of the variance of a return, by nested Monte Carlo, on a problem
//! whose share is known by hand, and its errors. Fixed seeds; the bound states its confidence.

use ope_core::testing::GaussianPolicy;
use ope_core::{Environment, Transition};
use ope_envs::{Error, initial_state_share};
use rand::{Rng, RngExt};

/// One step: x_0 ~ U[−1, 1), R_0 = x_0 + a_0. With a ~ N(0, 1), g = x_0 + a, so
/// Var(v(S₀)) = Var(x_0) = 1/3, E[Var(g | S₀)] = 1 and the share is (1/3)/(4/3) = 0.25.
struct OneStep;

impl Environment for OneStep {
    type Observation = f64;
    type Action = [f64; 1];
    type State = f64;
    fn horizon(&self) -> usize {
        1
    }
    fn discount(&self) -> f64 {
        1.0
    }
    fn reset<R: Rng + ?Sized>(&self, rng: &mut R) -> f64 {
        2.0 * rng.random::<f64>() - 1.0
    }
    fn observe(&self, x: &f64) -> f64 {
        *x
    }
    fn step<R: Rng + ?Sized>(
        &self,
        x: &mut f64,
        action: &[f64; 1],
        _rng: &mut R,
    ) -> ope_core::Result<Transition> {
        Ok(Transition {
            reward: *x + action[0],
            terminated: true,
        })
    }
}

const STANDARD: GaussianPolicy = GaussianPolicy {
    mean: 0.0,
    std: 1.0,
};

#[test]
fn the_share_of_a_known_problem_is_recovered() {
    // 2,000 starts × 4 returns: 8,000 one-step roll-outs, a few milliseconds.
    let share = initial_state_share(&OneStep, &STANDARD, 2000, 4, 5).unwrap();
    // The jackknife standard error is about 0.015 here; 4 of them is a two-sided bound a
    // fresh seed would break with probability 6·10⁻⁵.
    assert!(share.share_std_error < 0.03, "{share:?}");
    assert!(
        (share.share - 0.25).abs() < 4.0 * share.share_std_error,
        "{share:?}"
    );
    assert!((share.within_variance - 1.0).abs() < 0.08, "{share:?}");
    assert!(
        (share.between_variance - 1.0 / 3.0).abs() < 0.06,
        "{share:?}"
    );
    // Without the between/within correction the share would be biased up: B alone estimates
    // 1/3 + 1/4, a share of 0.37.
    let uncorrected = share.between_variance + share.within_variance / 4.0;
    assert!(uncorrected / (uncorrected + share.within_variance) > 0.33);
    // Deterministic for a seed.
    assert_eq!(
        share,
        initial_state_share(&OneStep, &STANDARD, 2000, 4, 5).unwrap()
    );
}

#[test]
fn too_few_starts_or_returns_are_refused() {
    for (starts, returns) in [(2, 4), (10, 1)] {
        let error = initial_state_share(&OneStep, &STANDARD, starts, returns, 1).unwrap_err();
        assert!(matches!(error, Error::InvalidParameter { .. }));
        assert!(
            error
                .to_string()
                .contains("at least 3 starts and 2 returns"),
            "{error}"
        );
    }
}

#[test]
fn a_policy_of_the_wrong_shape_is_refused_with_both_shapes() {
    // The nested roll-outs start from fixed states through a wrapper environment, which must
    // still declare the real environment's spaces: five actions against the grid's four.
    let five_actions = ope_core::testing::UniformPolicy { n_actions: 5 };
    let error = initial_state_share(
        &ope_envs::Gridworld::deterministic(),
        &five_actions,
        10,
        2,
        1,
    )
    .unwrap_err()
    .to_string();
    assert!(
        error.contains("5 discrete values") && error.contains("4 discrete values"),
        "{error}"
    );
}
