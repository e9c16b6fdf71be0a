//! DR on a small continuous problem whose value is worked out by hand, through bps' own
//! collection: the start-state control variate keeps DR unbiased off-policy with a deliberately
//! wrong v̂, replaces exactly DR's leading v̂(S₀) by the mean of v̂ over the documented
//! independent draws, and removes the initial state's variance on-policy; on-policy DR's model
//! is fitted on earlier batches only (a test that fails if the current batch leaks in).
//!
//! Statistical checks use fixed seeds, so they cannot flake; each states the confidence its
//! bound would have for a fresh seed. Each test takes well under a second in the dev profile.

use bps::collect::{Batch, BatchSpec, Collector, InitialStateDraws};
use bps::{Executor, OnPolicy, Problem};
use ope_core::seeding::rng_for;
use ope_core::stats::Summary;
use ope_core::{Environment, Estimator, Transition, ValueModel};
use ope_models::{LearnedModel, RidgeStateValueModel, ValueRegressionConfig};
use ope_policies::{GaussianMlp, MlpConfig};
use rand::{Rng, RngExt};

/// x_0 ~ U[−1, 1), x_{t+1} = x_t + a_t, R_t = x_{t+1}; horizon 2, γ = 1.
struct Drift;

impl Environment for Drift {
    type Observation = [f64; 1];
    type Action = [f64; 1];
    type State = f64;
    fn horizon(&self) -> usize {
        2
    }
    fn discount(&self) -> f64 {
        1.0
    }
    fn reset<R: Rng + ?Sized>(&self, rng: &mut R) -> f64 {
        2.0 * rng.random::<f64>() - 1.0
    }
    fn observe(&self, x: &f64) -> [f64; 1] {
        [*x]
    }
    fn step<R: Rng + ?Sized>(
        &self,
        x: &mut f64,
        action: &[f64; 1],
        _rng: &mut R,
    ) -> ope_core::Result<Transition> {
        *x += action[0];
        Ok(Transition {
            reward: *x,
            terminated: false,
        })
    }
}

/// a ~ N(slope·x + intercept, std²): a Gaussian MLP without hidden layers.
fn linear_policy(slope: f64, intercept: f64, std: f64) -> GaussianMlp {
    let config = MlpConfig::new(1, 1).with_hidden_sizes(vec![]);
    GaussianMlp::from_parameters(config, vec![slope, intercept, std.ln()]).unwrap()
}

/// πe: a ~ N(−0.5x + 1, 0.5²). By hand: x_1 = 0.5x_0 + 1 + 0.5ε_0 and
/// x_2 = 0.25x_0 + 1.5 + 0.25ε_0 + 0.5ε_1, so g = x_1 + x_2 = 0.75x_0 + 2.5 + 0.75ε_0 + 0.5ε_1:
/// v(S₀) = 0.75x_0 + 2.5, ρ = 2.5, Var(v(S₀)) = 0.75²/3 = 0.1875 and
/// Var(g) = 0.1875 + 0.5625 + 0.25 = 1.
fn evaluation_policy() -> GaussianMlp {
    linear_policy(-0.5, 1.0, 0.5)
}

const TRUE_VALUE: f64 = 2.5;
const START_VARIANCE: f64 = 0.1875;
const RETURN_VARIANCE: f64 = 1.0;

/// πb: a ~ N(−0.5x + 1.3, 0.7²); σb > σe bounds every ratio (by 1.4·e^0.1875 ≈ 1.69).
fn behavior_policy() -> GaussianMlp {
    linear_policy(-0.5, 1.3, 0.7)
}

/// A fixed v̂_k(x) = offset + slope·x for every k ≥ 1 (q̂ = v̂: state-only DR).
struct Affine {
    offset: f64,
    slope: f64,
}

impl ValueModel<[f64; 1], [f64; 1]> for Affine {
    fn state_value(&self, x: &[f64; 1], steps_left: usize) -> f64 {
        if steps_left == 0 {
            0.0
        } else {
            self.offset + self.slope * x[0]
        }
    }
    fn action_value(&self, x: &[f64; 1], _a: &[f64; 1], steps_left: usize) -> f64 {
        self.state_value(x, steps_left)
    }
}

const SEED: u64 = 11;

/// A batch of `n` trajectories of `behavior` with `model`, the control variate drawing `draws`
/// initial states per trajectory from the stream [7] (none for 0).
fn collect(
    behavior: &GaussianMlp,
    model: &dyn ValueModel<[f64; 1], [f64; 1]>,
    draws: usize,
    n: usize,
) -> Batch<[f64; 1], [f64; 1]> {
    let evaluation = evaluation_policy();
    let mut batch = Batch::new();
    let spec = BatchSpec {
        environment: &Drift,
        behavior,
        evaluation: &evaluation,
        model: Some(model),
        initial_states: (draws > 0).then_some(InitialStateDraws {
            draws,
            stream: &[7],
        }),
        n_trajectories: n,
        seed: SEED,
        stream: &[0, 0],
    };
    Collector::new(4).collect(spec, &mut batch).unwrap();
    batch
}

fn dr_values(batch: &Batch<[f64; 1], [f64; 1]>) -> Vec<f64> {
    Estimator::Dr.per_trajectory_values(&batch.data).unwrap()
}

fn mean_and_std_error(values: &[f64]) -> (f64, f64) {
    let summary = Summary::of(values).unwrap();
    (summary.mean, summary.std_error().unwrap())
}

/// 4 standard errors: a two-sided normal bound a fresh seed would violate with probability
/// 6·10⁻⁵ (i.i.d. values with bounded weights; 40,000 of them make the mean normal).
const Z: f64 = 4.0;

/// The model is wrong on purpose: v̂ = 10 + 3x instead of 2.5 + 0.75x.
const WRONG: Affine = Affine {
    offset: 10.0,
    slope: 3.0,
};

#[test]
fn the_control_variate_replaces_the_leading_term_by_independent_draws() {
    let behavior = behavior_policy();
    let plain = collect(&behavior, &WRONG, 0, 50);
    let controlled = collect(&behavior, &WRONG, 5, 50);
    // The same trajectories: the draws come from their own stream.
    for (a, b) in plain.trajectories.iter().zip(&controlled.trajectories) {
        assert_eq!(a.steps[0].observation, b.steps[0].observation);
    }
    for (j, ((h, dr), controlled_dr)) in plain
        .trajectories
        .iter()
        .zip(dr_values(&plain))
        .zip(dr_values(&controlled))
        .enumerate()
    {
        // The documented draws of trajectory j: rng_for(seed, [7, j]), five resets.
        let mut rng = rng_for(SEED, &[7, j as u64]);
        let mean = (0..5)
            .map(|_| WRONG.state_value(&[Drift.reset(&mut rng)], 2))
            .sum::<f64>()
            / 5.0;
        let start = WRONG.state_value(&h.steps[0].observation, 2);
        let expected = dr - start + mean;
        assert!(
            (controlled_dr - expected).abs() < 1e-12,
            "trajectory {j}: {controlled_dr} against DR − v̂(S₀) + mean = {expected}"
        );
    }
}

#[test]
fn dr_with_the_control_variate_and_a_wrong_model_is_unbiased_off_policy() {
    let behavior = behavior_policy();
    let values = dr_values(&collect(&behavior, &WRONG, 4, 40_000));
    let (mean, std_error) = mean_and_std_error(&values);
    // Power: a bias of 0.25 (10% of the value) would be caught (measured 0.044).
    assert!(std_error < 0.05, "std error {std_error}");
    assert!(
        (mean - TRUE_VALUE).abs() < Z * std_error,
        "DR with the control variate {mean} ± {std_error}, exact {TRUE_VALUE}"
    );
    // Without the control variate the same wrong model leaves DR unbiased too.
    let (plain, plain_error) =
        mean_and_std_error(&dr_values(&collect(&behavior, &WRONG, 0, 40_000)));
    assert!((plain - TRUE_VALUE).abs() < Z * plain_error);
}

#[test]
fn on_policy_the_control_variate_removes_the_initial_states_variance() {
    // With the exact v̂ = 2.5 + 0.75x, on-policy DR without the control variate is the return
    // (variance 1); with it, g − v(S₀) + mean of M draws has variance
    // 1 − 0.1875 + 0.1875/M = 0.859375 for M = 4. With 40,000 values the sample variance has a
    // relative standard error of about √(2/40,000)·√(kurtosis term) < 1%, so 5% bounds are
    // more than 5 standard errors.
    let evaluation = evaluation_policy();
    let exact = Affine {
        offset: TRUE_VALUE,
        slope: 0.75,
    };
    let variance = |draws| {
        let values = dr_values(&collect(&evaluation, &exact, draws, 40_000));
        Summary::of(&values).unwrap().sample_variance.unwrap()
    };
    let plain = variance(0);
    assert!(
        (plain - RETURN_VARIANCE).abs() < 0.05 * RETURN_VARIANCE,
        "{plain}"
    );
    let expected = RETURN_VARIANCE - START_VARIANCE + START_VARIANCE / 4.0;
    let controlled = variance(4);
    assert!(
        (controlled - expected).abs() < 0.05 * expected,
        "{controlled}"
    );
}

/// A state-value model for the Drift problem: the ridge regression of ope-models with two time
/// knots (L = 2) and a small ridge.
fn ridge_model() -> RidgeStateValueModel {
    RidgeStateValueModel::new(
        ValueRegressionConfig::new(1, 2, 1.0)
            .with_time_knots(2)
            .with_ridge(1e-3),
    )
    .unwrap()
}

#[test]
fn on_policy_dr_uses_a_model_fitted_on_earlier_batches_only() {
    let evaluation = evaluation_policy();
    let (k, seed, draws) = (200, 3, 8);
    let problem = Problem {
        environment: &Drift,
        evaluation_policy: &evaluation,
        batch_size: k,
        seed,
    };
    let method = OnPolicy::doubly_robust(&evaluation, Box::new(ridge_model()))
        .with_initial_state_draws(draws);
    let report = Executor::new(problem, method, 3).run().unwrap();

    // The same batches collected by hand: batch i from [0, i], its draws from [3, i].
    let batch = |i: u64, model: &RidgeStateValueModel| {
        let mut batch = Batch::new();
        let spec = BatchSpec {
            environment: &Drift,
            behavior: &evaluation,
            evaluation: &evaluation,
            model: Some(model),
            initial_states: Some(InitialStateDraws {
                draws,
                stream: &[3, i],
            }),
            n_trajectories: k,
            seed,
            stream: &[0, i],
        };
        Collector::new(8).collect(spec, &mut batch).unwrap();
        batch
    };
    let mean = |values: Vec<f64>| values.iter().sum::<f64>() / values.len() as f64;
    let mut model = ridge_model();
    let first = batch(0, &model);
    // No earlier batch: v̂ = 0, and DR is the mean return.
    let returns: Vec<f64> = first
        .trajectories
        .iter()
        .map(|h| h.discounted_return(1.0))
        .collect();
    assert!((report.records[0].batch_mean - mean(returns)).abs() < 1e-12);
    // Batch 1 with the model of batch 0 only.
    LearnedModel::add_batch(&mut model, &first.trajectories).unwrap();
    model.refit().unwrap();
    let second = batch(1, &model);
    let honest = mean(dr_values(&second));
    assert!(
        (report.records[1].batch_mean - honest).abs() < 1e-12,
        "{} against {honest}",
        report.records[1].batch_mean
    );
    // Had batch 1 leaked into its own model, its DR mean would differ by far more than
    // rounding: the test above would fail.
    let mut leaked = model.clone();
    LearnedModel::add_batch(&mut leaked, &second.trajectories).unwrap();
    leaked.refit().unwrap();
    let leaked_mean = mean(dr_values(&batch(1, &leaked)));
    assert!(
        (leaked_mean - honest).abs() > 1e-6,
        "{leaked_mean} {honest}"
    );
}
