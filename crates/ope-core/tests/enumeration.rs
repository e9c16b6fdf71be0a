//! Exact checks on a small random MDP where every trajectory can be enumerated: the unbiased
//! estimators have expectation ρ(πe) under the behavior policy, and the Lemma 1 gradient equals
//! a central finite difference of the exact MSE. No sampling anywhere.

mod common;

use common::{ArbitraryModel, Softmax, TinyMdp, enumerate, exact_value, off_policy_steps};
use ope_core::gradient::mse_gradient_coefficients;
use ope_core::{
    DoublyRobust, ImportanceSampling, PerDecisionImportanceSampling, UnbiasedEstimator,
};

const DISCOUNT: f64 = 0.9;

struct Setup {
    mdp: TinyMdp,
    evaluation: Softmax,
    behavior: Softmax,
    model: ArbitraryModel,
}

fn setup() -> Setup {
    // 3 states (state 2 terminal), 2 actions, horizon 4: 6^4 = 1296 trajectories at most.
    let mdp = TinyMdp::random(3, 2, 4, 11);
    let evaluation = Softmax::random(3, 2, 3.0, 12);
    let behavior = Softmax::random(3, 2, 3.0, 13);
    let model = ArbitraryModel::random(&mdp, &evaluation, 14);
    Setup {
        mdp,
        evaluation,
        behavior,
        model,
    }
}

fn estimators() -> [(&'static dyn UnbiasedEstimator, bool); 3] {
    [
        (&ImportanceSampling, false),
        (&PerDecisionImportanceSampling, false),
        (&DoublyRobust, true),
    ]
}

#[test]
fn unbiased_estimators_have_expectation_rho_exactly() {
    let s = setup();
    let truth = exact_value(&s.mdp, &s.evaluation, DISCOUNT);
    let trajectories = enumerate(&s.mdp, &s.behavior);
    let total_probability: f64 = trajectories.iter().map(|h| h.probability).sum();
    assert!(
        (total_probability - 1.0).abs() < 1e-12,
        "enumeration covers every trajectory"
    );
    for (estimator, uses_model) in estimators() {
        let model = uses_model.then_some(&s.model);
        let expectation: f64 = trajectories
            .iter()
            .map(|h| {
                let steps = off_policy_steps(h, &s.evaluation, &s.behavior, model, s.mdp.horizon);
                h.probability * estimator.value(&steps, DISCOUNT)
            })
            .sum();
        assert!(
            (expectation - truth).abs() < 1e-10,
            "{}: E[OPE] = {expectation}, ρ(πe) = {truth}",
            estimator.name()
        );
    }
}

#[test]
fn doubly_robust_with_a_zero_model_is_pdis_on_every_trajectory() {
    // With v̂ = q̂ = 0 DR is PDIS, trajectory by trajectory.
    let s = setup();
    for h in enumerate(&s.mdp, &s.behavior) {
        let steps = off_policy_steps(&h, &s.evaluation, &s.behavior, None, s.mdp.horizon);
        let dr = DoublyRobust.value(&steps, DISCOUNT);
        let pdis = PerDecisionImportanceSampling.value(&steps, DISCOUNT);
        assert!((dr - pdis).abs() < 1e-12);
    }
}

/// E_{H~πθ}[OPE(H,θ)²] by enumeration.
fn second_moment(
    s: &Setup,
    behavior: &Softmax,
    estimator: &dyn UnbiasedEstimator,
    uses_model: bool,
) -> f64 {
    let model = uses_model.then_some(&s.model);
    enumerate(&s.mdp, behavior)
        .iter()
        .map(|h| {
            let steps = off_policy_steps(h, &s.evaluation, behavior, model, s.mdp.horizon);
            let v = estimator.value(&steps, DISCOUNT);
            h.probability * v * v
        })
        .sum()
}

/// E[Σ_i (c_i − β) ∇θ log πθ(A_i|S_i)] by enumeration.
fn lemma1_gradient(
    s: &Setup,
    estimator: &dyn UnbiasedEstimator,
    uses_model: bool,
    beta: f64,
) -> Vec<f64> {
    let model = uses_model.then_some(&s.model);
    let n_params = s.mdp.n_states * s.mdp.n_actions;
    let mut gradient = vec![0.0; n_params];
    for h in enumerate(&s.mdp, &s.behavior) {
        let steps = off_policy_steps(&h, &s.evaluation, &s.behavior, model, s.mdp.horizon);
        let mut c = vec![0.0; steps.len()];
        mse_gradient_coefficients(estimator, &steps, DISCOUNT, &mut c);
        for (i, &(state, action, _, _)) in h.steps.iter().enumerate() {
            let score = s.behavior.score(state, action);
            for k in 0..n_params {
                gradient[k] += h.probability * (c[i] - beta) * score[k];
            }
        }
    }
    gradient
}

#[test]
fn lemma1_gradient_equals_finite_difference_of_exact_mse() {
    let s = setup();
    let n_states = s.mdp.n_states;
    let n_actions = s.mdp.n_actions;
    for (estimator, uses_model) in estimators() {
        // MSE = E[OPE²] − ρ², and ρ does not depend on θ: differentiate the second moment.
        let step = 1e-5;
        let mut finite_difference = vec![0.0; n_states * n_actions];
        for s_ in 0..n_states {
            for a in 0..n_actions {
                let mut plus = s.behavior.clone();
                plus.theta[s_][a] += step;
                let mut minus = s.behavior.clone();
                minus.theta[s_][a] -= step;
                finite_difference[s_ * n_actions + a] =
                    (second_moment(&s, &plus, estimator, uses_model)
                        - second_moment(&s, &minus, estimator, uses_model))
                        / (2.0 * step);
            }
        }
        let scale = finite_difference
            .iter()
            .map(|g| g.abs())
            .fold(0.0, f64::max);
        assert!(
            scale > 1e-3,
            "{}: the gradient is not trivially zero",
            estimator.name()
        );
        for beta in [0.0, 7.5, -3.0] {
            let analytic = lemma1_gradient(&s, estimator, uses_model, beta);
            for (k, (a, f)) in analytic.iter().zip(&finite_difference).enumerate() {
                assert!(
                    (a - f).abs() <= 1e-6 * scale,
                    "{} with baseline {beta}, parameter {k}: Lemma 1 gives {a}, finite difference {f}",
                    estimator.name()
                );
            }
        }
    }
}
