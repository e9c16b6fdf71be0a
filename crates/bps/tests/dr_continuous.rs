//! DR on a small continuous problem whose value is worked out by hand, through bps' own
//! collection: the start-state control variate keeps DR unbiased off-policy with a deliberately
//! wrong v̂, and so does a deliberately wrong action-value model q̂; the control variate replaces
//! exactly DR's leading v̂(S₀) by the mean of v̂ over the documented independent draws, and
//! removes the initial state's variance on-policy; on-policy DR's model is fitted on earlier
//! batches only (a test that fails if the current batch leaks in), each batch records that
//! model's held-out R², and a failed refit keeps the last good model with a warning. Lemma 1's
//! gradient of DR with q̂ equals a finite difference of E[DR²] computed by quadrature, and the
//! collector's sampled gradient agrees with it.
//!
//! Statistical checks use fixed seeds, so they cannot flake; each states the confidence its
//! bound would have for a fresh seed. Each test takes well under a second in the dev profile.

use bps::collect::{Batch, BatchSpec, Collector, GradientRequest, InitialStateDraws};
use bps::{Executor, OnPolicy, Problem, RefitFailure, WarningKind};
use ope_core::gradient::{BatchCoefficients, OnOverflow, mse_gradient_coefficients};
use ope_core::seeding::rng_for;
use ope_core::stats::Summary;
use ope_core::{
    DifferentiablePolicy, DoublyRobust, Environment, Estimator, OffPolicyStep, Policy, Step,
    StepValues, Trajectory, Transition, UnbiasedEstimator, ValueModel,
};
use ope_models::{
    LearnedModel, RidgeActionValueModel, RidgeStateValueModel, ValueRegressionConfig,
};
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
        logged: None,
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
            logged: None,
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

/// An action-value model for the Drift problem fitted on `n` behavior trajectories whose rewards
/// were all raised by `shift` (0: an honest fit), seeded by `seed`.
fn action_model(shift: f64, n: u64, seed: u64) -> RidgeActionValueModel {
    let behavior = behavior_policy();
    let mut workspace = ope_policies::MlpWorkspace::default();
    let mut batch: Vec<_> = (0..n)
        .map(|i| ope_core::rollout(&Drift, &behavior, &mut rng_for(seed, &[i]), &mut workspace))
        .collect::<Result<_, _>>()
        .unwrap();
    for step in batch.iter_mut().flat_map(|h| h.steps.iter_mut()) {
        step.reward += shift;
    }
    let config = ValueRegressionConfig::new(1, 2, 1.0)
        .with_time_knots(2)
        .with_ridge(1e-3);
    let mut model = RidgeActionValueModel::new(config, evaluation_policy()).unwrap();
    model.add_batch(&batch).unwrap();
    model.refit().unwrap();
    model
}

#[test]
fn dr_with_a_wrong_action_value_model_is_unbiased_off_policy() {
    // Fitted on rewards 5 too high: v̂ and q̂ are off by about 5 per step left, and q̂'s action
    // terms are fitted too (q̂ ≠ v̂), with v̂ = E_πe q̂ by construction.
    let wrong = action_model(5.0, 2000, 21);
    assert!(wrong.value(&[0.0], 2) > TRUE_VALUE + 5.0);
    let behavior = behavior_policy();
    for draws in [0, 4] {
        let values = dr_values(&collect(&behavior, &wrong, draws, 20_000));
        let (mean, std_error) = mean_and_std_error(&values);
        // Power: a bias of 0.4 (16% of the value) would be caught (measured 0.04–0.07).
        assert!(std_error < 0.09, "M = {draws}: std error {std_error}");
        assert!(
            (mean - TRUE_VALUE).abs() < Z * std_error,
            "DR with a wrong q̂ (M = {draws}) {mean} ± {std_error}, exact {TRUE_VALUE}"
        );
    }
}

type DriftTrajectory = Trajectory<[f64; 1], [f64; 1]>;

/// The trapezoid rule on [−7, 7] with `n` nodes for an integral against the standard normal
/// density: (node, weight). The integrands below are smooth and decay like a Gaussian (σb > σe
/// bounds the ratios), for which the rule converges exponentially; the tails beyond ±7 carry
/// under 10⁻¹¹ of the mass.
fn normal_nodes(n: usize) -> Vec<(f64, f64)> {
    let h = 14.0 / (n - 1) as f64;
    (0..n)
        .map(|i| {
            let e = -7.0 + h * i as f64;
            let end = if i == 0 || i == n - 1 { 0.5 } else { 1.0 };
            (
                e,
                end * h * (-0.5 * e * e).exp() / (2.0 * std::f64::consts::PI).sqrt(),
            )
        })
        .collect()
}

/// The trajectories of Drift from x₀ under `behavior` at every pair of quadrature nodes
/// (a_t = μ(x_t) + σ ε_t), with their probabilities (x₀ fixed).
fn quadrature_trajectories(
    behavior: &GaussianMlp,
    x0: f64,
    nodes: &[(f64, f64)],
) -> (Vec<DriftTrajectory>, Vec<f64>) {
    let [slope, intercept, log_std] = behavior.parameters() else {
        unreachable!("a linear policy has three parameters")
    };
    let std = log_std.exp();
    let mut workspace = ope_policies::MlpWorkspace::default();
    let (mut trajectories, mut weights) = (Vec::new(), Vec::new());
    for &(e0, w0) in nodes {
        for &(e1, w1) in nodes {
            let mut x = x0;
            let mut steps = Vec::with_capacity(2);
            for e in [e0, e1] {
                let a = slope * x + intercept + std * e;
                let log_prob = behavior.log_prob(&[x], &[a], &mut workspace);
                let observation = [x];
                x += a;
                steps.push(Step {
                    observation,
                    action: [a],
                    reward: x,
                    behavior_log_prob: log_prob,
                });
            }
            trajectories.push(Trajectory {
                steps,
                final_observation: Some([x]),
                terminated: false,
            });
            weights.push(w0 * w1);
        }
    }
    (trajectories, weights)
}

/// DR's inputs for `trajectories` against πe with `model`'s values (batched, as the collector
/// computes them).
fn dr_steps(
    trajectories: &[Trajectory<[f64; 1], [f64; 1]>],
    model: &dyn ValueModel<[f64; 1], [f64; 1]>,
) -> Vec<Vec<OffPolicyStep>> {
    let evaluation = evaluation_policy();
    let mut workspace = ope_policies::MlpWorkspace::default();
    let mut values = StepValues::default();
    model.step_values(trajectories, 2, &mut values);
    let mut index = 0;
    trajectories
        .iter()
        .map(|h| {
            h.steps
                .iter()
                .map(|step| {
                    let target =
                        evaluation.log_prob(&step.observation, &step.action, &mut workspace);
                    let out = OffPolicyStep {
                        reward: step.reward,
                        log_ratio: target - step.behavior_log_prob,
                        v_hat: values.v_hat[index],
                        q_hat: values.q_hat[index],
                    };
                    index += 1;
                    out
                })
                .collect()
        })
        .collect()
}

/// E[DR²] from x₀ under the linear policy with parameters θ, by quadrature.
fn second_moment(
    theta: &[f64],
    x0: f64,
    model: &RidgeActionValueModel,
    nodes: &[(f64, f64)],
) -> f64 {
    let behavior =
        GaussianMlp::from_parameters(evaluation_policy().config().clone(), theta.to_vec()).unwrap();
    let (trajectories, weights) = quadrature_trajectories(&behavior, x0, nodes);
    dr_steps(&trajectories, model)
        .iter()
        .zip(&weights)
        .map(|(steps, w)| {
            let dr = DoublyRobust.value(steps, 1.0);
            w * dr * dr
        })
        .sum()
}

/// Lemma 1's E[Σ_i c_i ∇θ log πθ(A_i|S_i)] from x₀, by the same quadrature, the scores from
/// the policy's weighted backward pass.
fn lemma1_gradient(
    theta: &[f64],
    x0: f64,
    model: &RidgeActionValueModel,
    nodes: &[(f64, f64)],
) -> Vec<f64> {
    let behavior =
        GaussianMlp::from_parameters(evaluation_policy().config().clone(), theta.to_vec()).unwrap();
    let (trajectories, weights) = quadrature_trajectories(&behavior, x0, nodes);
    let (mut observations, mut actions, mut step_weights) = (Vec::new(), Vec::new(), Vec::new());
    for ((h, steps), w) in trajectories
        .iter()
        .zip(dr_steps(&trajectories, model))
        .zip(&weights)
    {
        let mut c = vec![0.0; steps.len()];
        mse_gradient_coefficients(&DoublyRobust, &steps, 1.0, &mut c);
        for (step, c) in h.steps.iter().zip(c) {
            observations.push(step.observation);
            actions.push(step.action);
            step_weights.push(w * c);
        }
    }
    let mut grad = vec![0.0; theta.len()];
    let mut workspace = ope_policies::MlpWorkspace::default();
    behavior.add_weighted_grad_log_probs(
        &observations,
        &actions,
        &step_weights,
        &mut grad,
        &mut workspace,
    );
    grad
}

#[test]
fn lemma_1_with_the_action_value_model_matches_finite_differences_of_the_estimator() {
    // DR with q̂ depends on θ only through the weights (q̂, v̂ are fitted on other data), so
    // ∇ E_θ[DR²] = E_θ[Σ_i c_i ∇ log πθ(A_i|S_i)] with ope-core's DR coefficients: compared with a
    // central difference (h = 10⁻⁵, truncation and rounding below 10⁻⁸ of the scale) of the
    // same quadrature (41 × 41 nodes: its error is far below that), from two starts.
    let model = action_model(0.0, 500, 31);
    let nodes = normal_nodes(41);
    let theta = behavior_policy().parameters().to_vec();
    for x0 in [-0.8, 0.6] {
        let analytic = lemma1_gradient(&theta, x0, &model, &nodes);
        let h = 1e-5;
        let finite: Vec<f64> = (0..theta.len())
            .map(|k| {
                let (mut plus, mut minus) = (theta.clone(), theta.clone());
                plus[k] += h;
                minus[k] -= h;
                (second_moment(&plus, x0, &model, &nodes)
                    - second_moment(&minus, x0, &model, &nodes))
                    / (2.0 * h)
            })
            .collect();
        let scale = finite.iter().fold(0.0f64, |m, g| m.max(g.abs()));
        assert!(
            scale > 0.01,
            "the gradient is not trivially zero: {finite:?}"
        );
        for (k, (a, f)) in analytic.iter().zip(&finite).enumerate() {
            assert!(
                (a - f).abs() <= 1e-6 * scale,
                "x₀ = {x0}, parameter {k}: Lemma 1 gives {a}, finite difference {f}"
            );
        }
    }
}

#[test]
fn the_collectors_dr_gradient_with_the_action_value_model_is_lemma_1s() {
    // The mean of the collector's per-batch gradients (DR with q̂, no baseline) over 40 batches
    // of 500 against Lemma 1's exact gradient with x₀ ~ U[−1, 1) integrated by Simpson's rule
    // (11 starts; its error is below 10⁻³ of the scale): within 4 standard errors of the batch
    // mean in every component (a two-sided normal bound a fresh seed would break with
    // probability about 2·10⁻⁴ over the three).
    let model = action_model(0.0, 500, 41);
    let behavior = behavior_policy();
    let theta = behavior.parameters().to_vec();
    let nodes = normal_nodes(41);
    let starts = 11;
    let mut exact = vec![0.0; theta.len()];
    for i in 0..starts {
        let x0 = -1.0 + 2.0 * i as f64 / (starts - 1) as f64;
        let simpson = match i {
            0 => 1.0,
            i if i == starts - 1 => 1.0,
            i if i % 2 == 1 => 4.0,
            _ => 2.0,
        } / (3.0 * (starts - 1) as f64);
        for (e, g) in exact
            .iter_mut()
            .zip(lemma1_gradient(&theta, x0, &model, &nodes))
        {
            *e += simpson * g;
        }
    }
    let evaluation = evaluation_policy();
    let mut collector = Collector::new(4);
    let (mut batch, mut coefficients) = (Batch::new(), BatchCoefficients::default());
    let k = 500;
    let gradients: Vec<Vec<f64>> = (0..40u64)
        .map(|i| {
            let mut grad = vec![0.0; theta.len()];
            let spec = BatchSpec {
                environment: &Drift,
                behavior: &behavior,
                evaluation: &evaluation,
                model: Some(&model),
                initial_states: None,
                n_trajectories: k,
                seed: SEED,
                stream: &[5, i],
                logged: None,
            };
            let request = GradientRequest {
                estimator: &DoublyRobust,
                baseline: 0.0,
                divisor: k as f64,
                on_overflow: OnOverflow::Error,
            };
            collector
                .collect_with_gradient(spec, &mut batch, request, &mut coefficients, &mut grad)
                .unwrap();
            grad
        })
        .collect();
    for (p, e) in exact.iter().enumerate() {
        let component: Vec<f64> = gradients.iter().map(|g| g[p]).collect();
        let (mean, std_error) = mean_and_std_error(&component);
        assert!(
            (mean - e).abs() < Z * std_error,
            "parameter {p}: sampled {mean} ± {std_error}, Lemma 1 {e}"
        );
    }
}

#[test]
fn each_batch_records_the_held_out_r_squared_of_the_earlier_batches_model() {
    let evaluation = evaluation_policy();
    let (k, seed) = (300, 5);
    let config = ValueRegressionConfig::new(1, 2, 1.0)
        .with_time_knots(2)
        .with_ridge(1e-3);
    let fresh = || RidgeActionValueModel::new(config.clone(), evaluation.clone()).unwrap();
    let problem = Problem {
        environment: &Drift,
        evaluation_policy: &evaluation,
        batch_size: k,
        seed,
    };
    let report = Executor::new(
        problem,
        OnPolicy::doubly_robust(&evaluation, Box::new(fresh())),
        3,
    )
    .run()
    .unwrap();
    // Before the first refit there is no model to measure.
    assert_eq!(report.records[0].model_r_squared, None);
    // Batch 1 by hand, with the model of batch 0, and its R² computed here from scratch.
    let batch = |i: u64, model: &RidgeActionValueModel| {
        let mut batch = Batch::new();
        let spec = BatchSpec {
            environment: &Drift,
            behavior: &evaluation,
            evaluation: &evaluation,
            model: Some(model),
            initial_states: None,
            n_trajectories: k,
            seed,
            stream: &[0, i],
            logged: None,
        };
        Collector::new(8).collect(spec, &mut batch).unwrap();
        batch
    };
    let mut model = fresh();
    model.add_batch(&batch(0, &model).trajectories).unwrap();
    model.refit().unwrap();
    let second = batch(1, &model);
    let (mut targets, mut predictions) = (Vec::new(), Vec::new());
    for h in &second.trajectories {
        let to_go = h.returns_to_go(1.0);
        for (t, (step, g)) in h.steps.iter().zip(to_go).enumerate() {
            targets.push(g);
            predictions.push(model.action_value(&step.observation, &step.action, 2 - t));
        }
    }
    let mean = targets.iter().sum::<f64>() / targets.len() as f64;
    let total: f64 = targets.iter().map(|g| (g - mean) * (g - mean)).sum();
    let residual: f64 = targets
        .iter()
        .zip(&predictions)
        .map(|(g, p)| (g - p) * (g - p))
        .sum();
    let by_hand = 1.0 - residual / total;
    let recorded = report.records[1].model_r_squared.unwrap();
    assert!(
        (recorded - by_hand).abs() < 1e-9,
        "{recorded} against {by_hand}"
    );
    // The action terms explain part of the returns-to-go the start state does not.
    assert!(by_hand > 0.3, "{by_hand}");
    assert!(report.records[2].model_r_squared.is_some());
    assert!(report.diagnostics.warnings.is_empty());
}

/// A learned model whose refits fail from the `fail_from`-th call on, as an ill-conditioned
/// fit does: the model keeps the values of its last successful refit.
struct FailingRefits {
    inner: RidgeStateValueModel,
    refits: usize,
    fail_from: usize,
}

impl LearnedModel<[f64; 1], [f64; 1]> for FailingRefits {
    fn add_batch(
        &mut self,
        trajectories: &[Trajectory<[f64; 1], [f64; 1]>],
    ) -> ope_models::Result<()> {
        LearnedModel::add_batch(&mut self.inner, trajectories)
    }
    fn refit(&mut self) -> ope_models::Result<()> {
        self.refits += 1;
        if self.refits >= self.fail_from {
            return Err(ope_models::Error::IllConditioned {
                reason: "a test".into(),
            });
        }
        self.inner.refit()
    }
    fn value_model(&self) -> &dyn ValueModel<[f64; 1], [f64; 1]> {
        &self.inner
    }
}

#[test]
fn a_failed_refit_keeps_the_last_good_model_with_a_warning() {
    let evaluation = evaluation_policy();
    let (k, seed, draws) = (200, 9, 4);
    let problem = Problem {
        environment: &Drift,
        evaluation_policy: &evaluation,
        batch_size: k,
        seed,
    };
    let failing = FailingRefits {
        inner: ridge_model(),
        refits: 0,
        fail_from: 2,
    };
    let method =
        OnPolicy::doubly_robust(&evaluation, Box::new(failing)).with_initial_state_draws(draws);
    let report = Executor::new(problem, method, 4).run().unwrap();
    // The run went on: refits 2, 3, 4 failed and every later batch used the model of batch 0.
    assert_eq!(report.records.len(), 4);
    assert!(report.records[0].model_refit_failure.is_none());
    for record in &report.records[1..] {
        assert_eq!(
            record.model_refit_failure,
            Some(RefitFailure::IllConditioned)
        );
        assert!(record.estimate.is_finite());
    }
    let warnings: Vec<_> = report
        .diagnostics
        .warnings
        .iter()
        .filter(|w| w.kind == WarningKind::ModelRefitFailed)
        .collect();
    assert_eq!(warnings.len(), 1);
    assert_eq!(warnings[0].iteration, Some(1));
    assert!(
        warnings[0].message.contains("3 failed refits")
            && warnings[0].message.contains("singular or ill-conditioned"),
        "{}",
        warnings[0].message
    );
    assert!(
        report.diagnostics.reliable,
        "a kept model does not bias the estimate"
    );
    // Batch 3 by hand with the model fitted on batch 0 alone.
    let mut model = ridge_model();
    let collect_batch = |i: u64, model: &RidgeStateValueModel| {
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
            logged: None,
        };
        Collector::new(8).collect(spec, &mut batch).unwrap();
        batch
    };
    let first = collect_batch(0, &model);
    LearnedModel::add_batch(&mut model, &first.trajectories).unwrap();
    model.refit().unwrap();
    let values = dr_values(&collect_batch(3, &model));
    let mean = values.iter().sum::<f64>() / values.len() as f64;
    assert!((report.records[3].batch_mean - mean).abs() < 1e-12);
}
