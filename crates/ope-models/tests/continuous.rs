//! The ridge-regression value models on small continuous problems whose values are worked out
//! by hand: the doubly robust estimator with a deliberately wrong model stays unbiased off-policy
//! (and a model breaking v̂ = E_πe q̂ is caught), the action-value model's v̂ is its q̂'s mean
//! under πe and brings on-policy DR down to the start state's variance, the regression recovers
//! value functions it can represent, incremental fitting equals fitting at once, and data
//! without a refit changes nothing.
//!
//! Statistical checks use fixed seeds, so they cannot flake; each states the confidence its
//! bound would have for a fresh seed.

use ope_core::stats::Summary;
use ope_core::{
    Environment, Estimator, OffPolicyData, Step, Trajectory, Transition, ValueModel, rollout,
    seeding::rng_for,
};
use ope_models::{
    AdvantageBasis, LinearSolver, ObservationScaling, RidgeActionValueModel, RidgeStateValueModel,
    ValueRegressionConfig,
};
use ope_policies::{GaussianMlp, MlpConfig};
use rand::{Rng, RngExt};

/// The mean of `values` and its standard error.
fn mean_and_std_error(values: &[f64]) -> (f64, Option<f64>) {
    let summary = Summary::of(values).expect("at least one value");
    (summary.mean, summary.std_error())
}

/// A 1-D linear system: x_0 ~ U[−1, 1), x_{t+1} = x_t + a_t, R_t = x_{t+1}; horizon 3,
/// γ = 0.9.
struct LinearSystem;

const HORIZON: usize = 3;
const DISCOUNT: f64 = 0.9;

impl Environment for LinearSystem {
    type Observation = [f64; 1];
    type Action = [f64; 1];
    type State = f64;
    fn horizon(&self) -> usize {
        HORIZON
    }
    fn discount(&self) -> f64 {
        DISCOUNT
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

/// a ~ N(slope·x + intercept, std²): a Gaussian MLP without hidden layers (θ = [W, b, log σ]).
fn linear_policy(slope: f64, intercept: f64, std: f64) -> GaussianMlp {
    let config = MlpConfig::new(1, 1).with_hidden_sizes(vec![]);
    GaussianMlp::from_parameters(config, vec![slope, intercept, std.ln()]).unwrap()
}

/// πe: a ~ N(−0.5x + 1, 0.5²), so x_{t+1} = 0.5 x_t + 1 + 0.5 ε_t.
fn evaluation_policy() -> GaussianMlp {
    linear_policy(-0.5, 1.0, 0.5)
}

/// πb: a ~ N(−0.5x + 1.3, 0.7²). σb > σe bounds every ratio by
/// (σb/σe)·exp(0.3² / (2(σb² − σe²))) = 1.4·e^0.1875 ≈ 1.69, so DR has a finite variance.
fn behavior_policy() -> GaussianMlp {
    linear_policy(-0.5, 1.3, 0.7)
}

/// By hand under πe: E x_{t+1} = 0.5 E x_t + 1 from E x_0 = 0 gives E x_1, x_2, x_3 = 1, 1.5,
/// 1.75, so v = 1 + 0.9·1.5 + 0.81·1.75 = 3.7675.
const TRUE_VALUE: f64 = 3.7675;

/// With x_1 = 0.5x_0 + 1 + 0.5ε_0, x_2 = 0.25x_0 + 1.5 + 0.25ε_0 + 0.5ε_1 and
/// x_3 = 0.125x_0 + 1.75 + 0.125ε_0 + 0.25ε_1 + 0.5ε_2, the return is
/// g = 0.82625 x_0 + 0.82625 ε_0 + 0.6525 ε_1 + 0.405 ε_2 + const, so
/// Var(v(S_0)) = 0.82625² / 3 and Var(g) = Var(v(S_0)) + 0.82625² + 0.6525² + 0.405².
const START_VARIANCE: f64 = 0.82625 * 0.82625 / 3.0;
const RETURN_VARIANCE: f64 = START_VARIANCE + 0.82625 * 0.82625 + 0.6525 * 0.6525 + 0.405 * 0.405;

fn trajectories(policy: &GaussianMlp, seed: u64, n: u64) -> Vec<Trajectory<[f64; 1], [f64; 1]>> {
    let mut workspace = ope_policies::MlpWorkspace::default();
    (0..n)
        .map(|i| {
            rollout(
                &LinearSystem,
                policy,
                &mut rng_for(seed, &[i]),
                &mut workspace,
            )
            .unwrap()
        })
        .collect()
}

/// The same trajectories with every reward increased by `shift`: data for a wrong model.
fn shifted(
    mut batch: Vec<Trajectory<[f64; 1], [f64; 1]>>,
    shift: f64,
) -> Vec<Trajectory<[f64; 1], [f64; 1]>> {
    for step in batch.iter_mut().flat_map(|h| h.steps.iter_mut()) {
        step.reward += shift;
    }
    batch
}

fn config() -> ValueRegressionConfig {
    ValueRegressionConfig::new(1, HORIZON, DISCOUNT)
}

/// Per-trajectory estimates of `estimator` on `batch` with `model`.
fn estimates(
    batch: &[Trajectory<[f64; 1], [f64; 1]>],
    model: &dyn ValueModel<[f64; 1], [f64; 1]>,
    estimator: Estimator,
) -> Vec<f64> {
    let evaluation = evaluation_policy();
    let mut workspace = ope_policies::MlpWorkspace::default();
    let mut data = OffPolicyData::new(DISCOUNT).unwrap();
    for h in batch {
        data.push_logged_with_model(h, &evaluation, model, HORIZON, &mut workspace)
            .unwrap();
    }
    estimator.per_trajectory_values(&data).unwrap()
}

fn variance(values: &[f64]) -> f64 {
    ope_core::stats::sample_variance(values).expect("at least two values")
}

/// A model that breaks v̂ = E_πe q̂ by adding 1 to every q̂.
struct ShiftedActionValues<'a>(&'a RidgeStateValueModel);

impl ValueModel<[f64; 1], [f64; 1]> for ShiftedActionValues<'_> {
    fn state_value(&self, o: &[f64; 1], k: usize) -> f64 {
        ValueModel::<[f64; 1], [f64; 1]>::state_value(self.0, o, k)
    }
    fn action_value(&self, o: &[f64; 1], a: &[f64; 1], k: usize) -> f64 {
        ValueModel::<[f64; 1], [f64; 1]>::action_value(self.0, o, a, k) + 1.0
    }
}

/// 4 standard errors: a two-sided normal bound that a fresh seed would violate with
/// probability 6·10⁻⁵ (the per-trajectory estimates are i.i.d. with bounded weights, and
/// 40,000 of them make the mean's distribution normal to well within that).
const Z: f64 = 4.0;

/// The mean DR estimate on `batch` is within Z standard errors of the exact value, and that
/// standard error is small enough that a bias of 0.3 (8% of the value) would be caught (a wrong
/// model makes each estimate vary by about 10; measured standard errors 0.05–0.055).
fn assert_dr_unbiased(
    batch: &[Trajectory<[f64; 1], [f64; 1]>],
    model: &dyn ValueModel<[f64; 1], [f64; 1]>,
) {
    let (mean, std_error) = mean_and_std_error(&estimates(batch, model, Estimator::Dr));
    let std_error = std_error.unwrap();
    assert!(std_error < 0.075, "std error {std_error}");
    assert!(
        (mean - TRUE_VALUE).abs() < Z * std_error,
        "DR {mean} ± {std_error}, exact {TRUE_VALUE}"
    );
}

#[test]
fn state_only_dr_with_a_wrong_model_is_unbiased_off_policy() {
    let behavior = behavior_policy();
    // Fitted on behavior data whose rewards are all 5 too high: v̂ is wrong by about 5k.
    let mut model = RidgeStateValueModel::new(config()).unwrap();
    model
        .add_batch(&shifted(trajectories(&behavior, 1, 2000), 5.0))
        .unwrap();
    model.refit().unwrap();
    let v0 = model.value(&[0.0], HORIZON);
    assert!(
        v0 > TRUE_VALUE + 10.0,
        "the model is wrong on purpose: {v0}"
    );

    let batch = trajectories(&behavior, 2, 40_000);
    assert_dr_unbiased(&batch, &model);
    let (pdis, pdis_error) = mean_and_std_error(&estimates(&batch, &model, Estimator::Pdis));
    assert!((pdis - TRUE_VALUE).abs() < Z * pdis_error.unwrap());

    // The check has power: breaking v̂ = E_πe q̂ by q̂ += 1 biases DR by −Σ_t γ^t E[w_t] =
    // −(1 + 0.9 + 0.81), and the same test finds that bias.
    let biased = estimates(&batch, &ShiftedActionValues(&model), Estimator::Dr);
    let (biased_mean, biased_error) = mean_and_std_error(&biased);
    let expected = TRUE_VALUE - (1.0 + 0.9 + 0.81);
    assert!((biased_mean - expected).abs() < Z * biased_error.unwrap());
    assert!((biased_mean - TRUE_VALUE).abs() > 20.0 * biased_error.unwrap());
}

#[test]
fn action_value_dr_with_a_wrong_model_is_unbiased_off_policy() {
    let behavior = behavior_policy();
    let mut model = RidgeActionValueModel::new(config(), evaluation_policy()).unwrap();
    model
        .add_batch(&shifted(trajectories(&behavior, 3, 2000), 5.0))
        .unwrap();
    model.refit().unwrap();
    assert!(model.value(&[0.0], HORIZON) > TRUE_VALUE + 10.0);
    assert_dr_unbiased(&trajectories(&behavior, 4, 40_000), &model);
}

/// E_{c∼N(0,1)} f(c) by the 3-point Gauss–Hermite rule (nodes 0, ±√3, weights 2/3, 1/6, 1/6),
/// exact for polynomials of degree up to 5.
fn gauss_hermite(f: impl Fn(f64) -> f64) -> f64 {
    let node = 3f64.sqrt();
    2.0 / 3.0 * f(0.0) + (f(node) + f(-node)) / 6.0
}

#[test]
fn action_value_model_state_value_is_the_mean_of_q_under_the_evaluation_policy() {
    // A 3-D observation, a 2-D action and a non-linear mean, on arbitrary data: the identity
    // holds for any coefficients.
    let config = MlpConfig::new(3, 2)
        .with_hidden_sizes(vec![5])
        .with_initial_log_std(-0.3);
    let policy = GaussianMlp::new(config, &mut rng_for(11, &[])).unwrap();
    let mut rng = rng_for(12, &[]);
    let horizon = 4;
    let batch: Vec<Trajectory<Vec<f64>, Vec<f64>>> = (0..300)
        .map(|_| Trajectory {
            steps: (0..horizon)
                .map(|_| Step {
                    observation: (0..3).map(|_| rng.random_range(-2.0..2.0)).collect(),
                    action: (0..2).map(|_| rng.random_range(-3.0..3.0)).collect(),
                    reward: rng.random_range(-1.0..1.0),
                    behavior_log_prob: 0.0,
                })
                .collect(),
            final_observation: None,
            terminated: false,
        })
        .collect();
    for basis in [AdvantageBasis::Affine, AdvantageBasis::Full] {
        let config = ValueRegressionConfig::new(3, horizon, 0.95)
            .with_fourier_features(16, 1.0)
            .with_time_knots(2)
            .with_advantage_basis(basis);
        let mut model = RidgeActionValueModel::new(config, policy.clone()).unwrap();
        model.add_batch(&batch).unwrap();
        model.refit().unwrap();
        let mut workspace = ope_policies::MlpWorkspace::default();
        let (s0, s1) = (policy.std()[0], policy.std()[1]);
        for (i, o) in [[0.1, -0.5, 1.2], [1.9, 0.0, -1.7], [-0.4, 0.8, 0.3]]
            .iter()
            .enumerate()
        {
            let mut mean = [0.0; 2];
            policy.mean_batch(&[o.to_vec()], &mut mean, &mut workspace);
            for k in 1..=horizon {
                // The product rule over the two (independent) action components.
                let expected = gauss_hermite(|c0| {
                    gauss_hermite(|c1| {
                        let a = [mean[0] + s0 * c0, mean[1] + s1 * c1];
                        model.action_value(o, &a, k)
                    })
                });
                let v = model.value(o, k);
                assert!(
                    (v - expected).abs() < 1e-10 * (1.0 + v.abs()),
                    "{basis:?}, observation {i}, k = {k}: v̂ {v}, E q̂ {expected}"
                );
                // And q̂ does depend on the action, so the identity is not trivial.
                let far = model.action_value(o, &[mean[0] + 2.0, mean[1]], k);
                assert!((far - v).abs() > 1e-6, "{basis:?}: q̂ ignores the action");
            }
        }
    }
}

#[test]
fn on_policy_dr_reaches_the_start_states_variance_with_the_action_value_model() {
    let evaluation = evaluation_policy();
    // With m = L hats each k has its own fit; Q_k is affine in x and a, which the features
    // (1, z, He₁(c)·1, …) represent exactly, so DR − v(S_0) is nearly constant.
    let config = config().with_time_knots(HORIZON);
    let mut action_model = RidgeActionValueModel::new(config.clone(), evaluation.clone()).unwrap();
    let mut state_model = RidgeStateValueModel::new(config).unwrap();
    let fit = trajectories(&evaluation, 5, 5000);
    action_model.add_batch(&fit).unwrap();
    action_model.refit().unwrap();
    state_model.add_batch(&fit).unwrap();
    state_model.refit().unwrap();

    let test = trajectories(&evaluation, 6, 20_000);
    let returns: Vec<f64> = test.iter().map(|h| h.discounted_return(DISCOUNT)).collect();
    // The sample variance of 20,000 returns has a standard error of about 0.015
    // (Var·√(2/n) for near-normal returns): 0.1 is more than 6 of them.
    let return_variance = variance(&returns);
    assert!(
        (return_variance - RETURN_VARIANCE).abs() < 0.1,
        "Var(g) {return_variance}, exact {RETURN_VARIANCE}"
    );
    // On-policy the state-only DR is the return itself.
    let state_dr = estimates(&test, &state_model, Estimator::Dr);
    for (dr, g) in state_dr.iter().zip(&returns) {
        assert!((dr - g).abs() < 1e-12, "{dr} vs {g}");
    }
    // The action-value model removes the actions' variance, leaving Var(v(S_0)) = 0.2276 (a
    // sixth of Var(g)). No unbiased DR goes below it; the sample variance's standard error is
    // about 0.002, so 15% either way leaves room for the fit's own error and never flakes.
    let action_dr = estimates(&test, &action_model, Estimator::Dr);
    let dr_variance = variance(&action_dr);
    assert!(
        (0.85 * START_VARIANCE..1.15 * START_VARIANCE).contains(&dr_variance),
        "Var(DR) {dr_variance}, Var(v(S_0)) {START_VARIANCE}"
    );
    let (mean, std_error) = mean_and_std_error(&action_dr);
    assert!((mean - TRUE_VALUE).abs() < Z * std_error.unwrap());
}

/// Trajectories of a 2-D observation (x, y) with x_{t+1} = x_t + drift, y drawn afresh each step
/// (a distractor), reward R_t = reward_intercept + reward_slope·x_t and L steps each.
fn drifting(
    n: usize,
    horizon: usize,
    drift: f64,
    reward: (f64, f64),
    seed: u64,
) -> Vec<Trajectory<[f64; 2], [f64; 1]>> {
    let mut rng = rng_for(seed, &[]);
    (0..n)
        .map(|_| {
            let mut x: f64 = rng.random_range(-2.0..2.0);
            let steps = (0..horizon)
                .map(|_| {
                    let step = Step {
                        observation: [x, rng.random_range(-1.0..1.0)],
                        action: [0.0],
                        reward: reward.0 + reward.1 * x,
                        behavior_log_prob: 0.0,
                    };
                    x += drift;
                    step
                })
                .collect();
            Trajectory {
                steps,
                final_observation: Some([x, 0.0]),
                terminated: false,
            }
        })
        .collect()
}

#[test]
fn regression_recovers_a_linear_value_function_it_can_represent() {
    // Case 1: one hat per k (m = L = 4), γ = 0.8, R_t = x_t with x drifting by 0.5 per step:
    // v_k(x, y) = x·(1 − γ^k)/(1 − γ) + 0.5·Σ_{i<k} i γ^i, affine in the observation for each k.
    let (horizon, gamma, drift) = (4, 0.8, 0.5);
    let config = ValueRegressionConfig::new(2, horizon, gamma)
        .with_fourier_features(8, 1.0)
        .with_time_knots(horizon)
        .with_ridge(1e-9);
    let mut model = RidgeStateValueModel::new(config).unwrap();
    model
        .add_batch(&drifting(500, horizon, drift, (0.0, 1.0), 21))
        .unwrap();
    model.refit().unwrap();
    let summary = model.summary().unwrap();
    assert_eq!(summary.solver, LinearSolver::Cholesky);
    assert!(summary.mean_squared_residual < 1e-12 * summary.target_variance);
    for (x, y) in [(-1.7, 0.9), (0.0, 0.0), (0.3, -0.6), (1.95, 0.2)] {
        for k in 1..=horizon {
            let geometric = (1.0 - gamma.powi(k as i32)) / (1.0 - gamma);
            let drift_part: f64 = (0..k)
                .map(|i| drift * i as f64 * gamma.powi(i as i32))
                .sum();
            let exact = x * geometric + drift_part;
            let v = model.value(&[x, y], k);
            assert!(
                (v - exact).abs() < 1e-6,
                "x {x}, y {y}, k {k}: v̂ {v}, exact {exact}"
            );
        }
        assert_eq!(model.value(&[x, y], 0), 0.0);
    }

    // Case 2: two hats for L = 4 (knots at k = 2, 4), γ = 1, x constant, R = 1 + 2x:
    // v_k = k(1 + 2x), linear in k, which hats interpolating k exactly represent.
    let config = ValueRegressionConfig::new(2, horizon, 1.0)
        .with_fourier_features(8, 1.0)
        .with_time_knots(2)
        .with_ridge(1e-9);
    let mut model = RidgeStateValueModel::new(config).unwrap();
    model
        .add_batch(&drifting(500, horizon, 0.0, (1.0, 2.0), 22))
        .unwrap();
    model.refit().unwrap();
    for (x, y) in [(-1.2, 0.4), (0.7, -0.9)] {
        for k in 1..=horizon {
            let exact = k as f64 * (1.0 + 2.0 * x);
            let v = model.value(&[x, y], k);
            assert!(
                (v - exact).abs() < 1e-6,
                "x {x}, k {k}: v̂ {v}, exact {exact}"
            );
        }
    }
}

#[test]
fn rank_deficient_normal_equations_fall_back_to_the_eigendecomposition() {
    // Every observation is the same point and λ = 0: each k's rows are identical, so the
    // least-squares fit at that point is the mean return-to-go, by any solution.
    let horizon = 2;
    let config = ValueRegressionConfig::new(1, horizon, 1.0)
        .with_fourier_features(6, 1.0)
        .with_time_knots(horizon)
        .with_ridge(0.0);
    let mut model = RidgeStateValueModel::new(config).unwrap();
    let mut rng = rng_for(31, &[]);
    let batch: Vec<Trajectory<[f64; 1], [f64; 1]>> = (0..50)
        .map(|_| Trajectory {
            steps: (0..horizon)
                .map(|_| Step {
                    observation: [0.3],
                    action: [0.0],
                    reward: rng.random_range(0.0..1.0),
                    behavior_log_prob: 0.0,
                })
                .collect(),
            final_observation: None,
            terminated: false,
        })
        .collect();
    model.add_batch(&batch).unwrap();
    model.refit().unwrap();
    assert_eq!(model.summary().unwrap().solver, LinearSolver::Eigen);
    let n = batch.len() as f64;
    let last = batch.iter().map(|h| h.steps[1].reward).sum::<f64>() / n;
    let both = batch
        .iter()
        .map(|h| h.steps[0].reward + h.steps[1].reward)
        .sum::<f64>()
        / n;
    assert!((model.value(&[0.3], 1) - last).abs() < 1e-9);
    assert!((model.value(&[0.3], 2) - both).abs() < 1e-9);
}

/// The largest |a − b| / (1 + max |b|) over the coefficients and over values at a few points.
fn largest_difference(
    a: &dyn Fn(&[f64], usize) -> f64,
    b: &dyn Fn(&[f64], usize) -> f64,
    theta_a: &[f64],
    theta_b: &[f64],
) -> f64 {
    assert_eq!(theta_a.len(), theta_b.len());
    let scale = 1.0 + theta_b.iter().fold(0.0f64, |m, x| m.max(x.abs()));
    let mut largest = theta_a
        .iter()
        .zip(theta_b)
        .fold(0.0f64, |m, (x, y)| m.max((x - y).abs()))
        / scale;
    for x in [-1.5, -0.2, 0.4, 2.0] {
        for k in 1..=HORIZON {
            let (va, vb) = (a(&[x], k), b(&[x], k));
            largest = largest.max((va - vb).abs() / (1.0 + vb.abs()));
        }
    }
    largest
}

#[test]
fn several_batches_fit_like_all_the_data_at_once() {
    let behavior = behavior_policy();
    let all = trajectories(&behavior, 41, 400);
    let parts = [&all[..100], &all[100..350], &all[350..]];
    // Sums in a different order: the coefficients agree to rounding, 1e-9 relative (measured
    // differences are below 1e-13).
    let tolerance = 1e-9;

    // The standardisation comes from the first batch; the one-shot fit is given it.
    let mut incremental = RidgeStateValueModel::new(config()).unwrap();
    for part in parts {
        incremental.add_batch(part).unwrap();
    }
    incremental.refit().unwrap();
    let fixed = ObservationScaling::Fixed(incremental.standardisation().unwrap().clone());
    let mut at_once = RidgeStateValueModel::new(config().with_scaling(fixed.clone())).unwrap();
    at_once.add_batch(&all).unwrap();
    at_once.refit().unwrap();
    assert_eq!(incremental.n_trajectories(), 400);
    assert_eq!(
        incremental.summary().unwrap().n_steps,
        at_once.summary().unwrap().n_steps
    );
    let difference = largest_difference(
        &|o, k| incremental.value(o, k),
        &|o, k| at_once.value(o, k),
        incremental.coefficients().unwrap(),
        at_once.coefficients().unwrap(),
    );
    assert!(difference < tolerance, "state-value model: {difference}");

    // The action-value model, with refits in between (they must not matter).
    let config = config().with_scaling(fixed);
    let mut incremental = RidgeActionValueModel::new(config.clone(), evaluation_policy()).unwrap();
    for part in parts {
        incremental.add_batch(part).unwrap();
        incremental.refit().unwrap();
    }
    let mut at_once = RidgeActionValueModel::new(config, evaluation_policy()).unwrap();
    at_once.add_batch(&all).unwrap();
    at_once.refit().unwrap();
    let difference = largest_difference(
        &|o, k| incremental.action_value(&o.to_vec(), &[0.7], k),
        &|o, k| at_once.action_value(&o.to_vec(), &[0.7], k),
        incremental.coefficients().unwrap(),
        at_once.coefficients().unwrap(),
    );
    assert!(difference < tolerance, "action-value model: {difference}");
}

#[test]
fn a_batch_added_without_refit_changes_nothing_until_the_refit() {
    let behavior = behavior_policy();
    let points = [[-1.0], [0.0], [0.5], [1.5]];
    let values = |model: &dyn ValueModel<[f64; 1], [f64; 1]>| -> Vec<f64> {
        points
            .iter()
            .flat_map(|o| {
                (0..=HORIZON)
                    .flat_map(move |k| [model.state_value(o, k), model.action_value(o, &[0.3], k)])
            })
            .collect()
    };
    let first = trajectories(&behavior, 51, 300);
    // Rewards 10 higher: a leak of this batch would move v̂ by about 10 per step left.
    let second = shifted(trajectories(&behavior, 52, 300), 10.0);

    let mut state_model = RidgeStateValueModel::new(config()).unwrap();
    let mut action_model = RidgeActionValueModel::new(config(), evaluation_policy()).unwrap();
    let models: [&mut dyn ope_models::LearnedModel<[f64; 1], [f64; 1]>; 2] =
        [&mut state_model, &mut action_model];
    for model in models {
        // Before the first refit the model is zero, data or not (DR = PDIS).
        model.add_batch(&first).unwrap();
        assert!(values(model.value_model()).iter().all(|&v| v == 0.0));
        model.refit().unwrap();
        let fitted = values(model.value_model());
        model.add_batch(&second).unwrap();
        assert_eq!(values(model.value_model()), fitted, "bit for bit");
        model.refit().unwrap();
        let refitted = values(model.value_model());
        let at_start = |v: &[f64]| v[2 * HORIZON]; // v̂_L(−1)
        assert!(at_start(&refitted) - at_start(&fitted) > 5.0);
        // v̂_0 = q̂_0 = 0 always.
        assert_eq!(refitted[0], 0.0);
        assert_eq!(refitted[1], 0.0);
    }
    assert!(!state_model.needs_refit() && !action_model.needs_refit());
}

/// Both models, fitted on the same behavior data.
fn fitted_models(seed: u64) -> (RidgeStateValueModel, RidgeActionValueModel) {
    let batch = trajectories(&behavior_policy(), seed, 300);
    let mut state = RidgeStateValueModel::new(config()).unwrap();
    state.add_batch(&batch).unwrap();
    state.refit().unwrap();
    let mut action = RidgeActionValueModel::new(config(), evaluation_policy()).unwrap();
    action.add_batch(&batch).unwrap();
    action.refit().unwrap();
    (state, action)
}

#[test]
fn batched_values_are_the_per_step_values() {
    // The batched methods compute the features of all rows at once and take the dot products
    // in another order than one call per step: equal to rounding (1e-12 relative).
    let (state, action) = fitted_models(61);
    let batch = trajectories(&behavior_policy(), 62, 40);
    let models: [&dyn ValueModel<[f64; 1], [f64; 1]>; 2] = [&state, &action];
    for model in models {
        let mut values = ope_core::StepValues::default();
        model.step_values(&batch, HORIZON, &mut values);
        let steps: Vec<_> = batch
            .iter()
            .flat_map(|h| h.steps.iter().enumerate())
            .collect();
        assert_eq!(values.v_hat.len(), steps.len());
        for (i, (t, step)) in steps.iter().enumerate() {
            let k = HORIZON - t;
            let v = model.state_value(&step.observation, k);
            let q = model.action_value(&step.observation, &step.action, k);
            assert!(
                (values.v_hat[i] - v).abs() <= 1e-12 * (1.0 + v.abs()),
                "v̂ {i}"
            );
            assert!(
                (values.q_hat[i] - q).abs() <= 1e-12 * (1.0 + q.abs()),
                "q̂ {i}"
            );
        }
        let starts: Vec<[f64; 1]> = batch.iter().map(|h| h.steps[0].observation).collect();
        let mut at_start = Vec::new();
        model.state_values(&starts, HORIZON, &mut at_start);
        for (o, v) in starts.iter().zip(&at_start) {
            let expected = model.state_value(o, HORIZON);
            assert!((v - expected).abs() <= 1e-12 * (1.0 + expected.abs()));
        }
    }
    // The action terms matter: q̂ differs from v̂ somewhere.
    let mut values = ope_core::StepValues::default();
    ValueModel::step_values(&action, &batch, HORIZON, &mut values);
    assert!(
        values
            .v_hat
            .iter()
            .zip(&values.q_hat)
            .any(|(v, q)| (v - q).abs() > 1e-3)
    );
}

#[test]
fn fitting_reuses_the_evaluated_rows_only_for_the_same_steps() {
    let (state, action) = fitted_models(71);
    check_reuse(state);
    check_reuse(action);
}

/// add_evaluated_batch with the rows `model` kept when it evaluated a batch: the fit of
/// add_batch when they belong to the batch, and nothing reused when they do not.
fn check_reuse<M>(model: M)
where
    M: ope_models::LearnedModel<[f64; 1], [f64; 1]> + Clone,
{
    let evaluated_batch = trajectories(&behavior_policy(), 72, 200);
    // The same numbers of steps, other observations and actions.
    let other_batch = trajectories(&behavior_policy(), 73, 200);
    let fit = |batch: &[Trajectory<[f64; 1], [f64; 1]>], evaluated: &[&ope_core::StepValues]| {
        let mut model = model.clone();
        model.add_evaluated_batch(batch, evaluated).unwrap();
        model.refit().unwrap();
        [-1.0, 0.0, 1.3]
            .iter()
            .flat_map(|x| (1..=HORIZON).map(|k| model.value_model().action_value(&[*x], &[0.4], k)))
            .collect::<Vec<f64>>()
    };
    let close = |a: &[f64], b: &[f64]| {
        a.iter()
            .zip(b)
            .all(|(x, y)| (x - y).abs() <= 1e-9 * (1.0 + y.abs()))
    };
    // The rows kept by evaluating two runs of the batch, as a collector's chunks do.
    let (first, second) = evaluated_batch.split_at(120);
    let mut runs = [
        ope_core::StepValues::default(),
        ope_core::StepValues::default(),
    ];
    model
        .value_model()
        .step_values(first, HORIZON, &mut runs[0]);
    model
        .value_model()
        .step_values(second, HORIZON, &mut runs[1]);
    assert!(runs.iter().all(|r| r.scratch.is_some()));
    let evaluated = [&runs[0], &runs[1]];
    // Reused rows are the rows add_batch computes: the fit agrees to rounding (the two runs
    // are summed as two blocks).
    let reused = fit(&evaluated_batch, &evaluated);
    assert!(close(&reused, &fit(&evaluated_batch, &[])));
    // Offered for other steps, the kept rows are not used: the fit is other_batch's.
    let other = fit(&other_batch, &evaluated);
    assert!(close(&other, &fit(&other_batch, &[])));
    assert!(!close(&other, &reused), "the two batches fit differently");
    // Runs that do not cover the batch (the second left out) are not used either.
    assert!(close(&fit(&evaluated_batch, &evaluated[..1]), &reused));
}

#[test]
fn an_ill_conditioned_refit_is_an_error_and_keeps_the_last_fit() {
    // λ > 0 but tiny, and every observation the same point: the normal equations are singular
    // to rounding, which Cholesky cannot solve to the residual check.
    let config = ValueRegressionConfig::new(1, 2, 1.0)
        .with_fourier_features(6, 1.0)
        .with_time_knots(2)
        .with_ridge(1e-300);
    let batch = |reward: f64| -> Vec<Trajectory<[f64; 1], [f64; 1]>> {
        (0..50)
            .map(|i| Trajectory {
                steps: (0..2)
                    .map(|_| Step {
                        observation: [0.3 + 1e-3 * (i % 2) as f64],
                        action: [0.0],
                        reward,
                        behavior_log_prob: 0.0,
                    })
                    .collect(),
                final_observation: None,
                terminated: false,
            })
            .collect()
    };
    let mut model = RidgeStateValueModel::new(config.clone().with_ridge(1.0)).unwrap();
    model.add_batch(&batch(1.0)).unwrap();
    model.refit().unwrap();
    let good = model.clone();
    // The same data under the tiny ridge: the refit fails and the values stay the last fit's.
    let mut singular = RidgeStateValueModel::new(config).unwrap();
    singular.add_batch(&batch(1.0)).unwrap();
    match singular.refit() {
        Err(ope_models::Error::IllConditioned { .. }) => {}
        other => panic!("expected an ill-conditioned refit, got {other:?}"),
    }
    assert!(singular.coefficients().is_none(), "no fit was made");
    assert_eq!(singular.value(&[0.3], 2), 0.0);
    // A model with a good fit keeps it when a later refit fails.
    let mut parts: ope_models::RidgeStateValueModel = good.clone();
    let json = serde_json::to_value(&parts).unwrap();
    let mut tiny = json.clone();
    tiny["config"]["ridge"] = serde_json::json!(1e-300);
    parts = serde_json::from_value(tiny).unwrap();
    parts.add_batch(&batch(1.0)).unwrap();
    assert!(matches!(
        parts.refit(),
        Err(ope_models::Error::IllConditioned { .. })
    ));
    assert_eq!(parts.coefficients(), good.coefficients());
    assert_eq!(parts.value(&[0.3], 2), good.value(&[0.3], 2));
}
