//! The exact MSE oracle against independent computations: enumeration of every trajectory of
//! a small MDP with the estimators of ope-core, the variance of the exact return distribution,
//! and central finite differences of the MSE.

use bps::Error;
use bps::exact::{DescentConfig, DescentStop, ExactOracle, return_distribution, softmax_table};
use ope_core::seeding::rng_for;
use ope_core::{
    DoublyRobust, Estimator, ImportanceSampling, OffPolicyStep, PerDecisionImportanceSampling,
    UnbiasedEstimator,
};
use ope_envs::{FiniteHorizonValues, Gridworld, GridworldConfig, Outcome, TabularMdp};
use rand::RngExt;

/// A random MDP: 4 states (3 terminal), 2 actions, 2–3 outcomes per pair, horizon 4, γ = 0.9.
fn tiny_mdp(seed: u64) -> TabularMdp {
    let mut rng = rng_for(seed, &[]);
    let mut builder = TabularMdp::builder(4, 2);
    builder.horizon(4).discount(0.9).start_state(0).terminal(3);
    for s in 0..3 {
        for a in 0..2 {
            let raw: Vec<f64> = (0..4).map(|_| rng.random::<f64>() + 0.1).collect();
            let total: f64 = raw.iter().sum();
            for (next, r) in raw.iter().enumerate() {
                builder.outcome(
                    s,
                    a,
                    Outcome::new(next, r / total, rng.random_range(-2.0..3.0)),
                );
            }
        }
    }
    builder.build().unwrap()
}

fn random_table(n_states: usize, n_actions: usize, seed: u64) -> Vec<f64> {
    let mut rng = rng_for(seed, &[]);
    let logits: Vec<f64> = (0..n_states * n_actions)
        .map(|_| rng.random_range(-1.5..1.5))
        .collect();
    softmax_table(&logits, n_actions, 1.0).unwrap()
}

/// E_{πb}[OPE²] by enumerating every trajectory, with the estimators of ope-core.
fn enumerate_second_moment(
    mdp: &TabularMdp,
    evaluation: &[f64],
    behavior: &[f64],
    estimator: &dyn UnbiasedEstimator,
    model: Option<&FiniteHorizonValues>,
) -> f64 {
    let n_actions = mdp.n_actions();
    let horizon = mdp.horizon();
    let mut total = 0.0;
    // Stack of (state, probability, steps so far).
    let mut stack = vec![(0usize, 1.0f64, Vec::<OffPolicyStep>::new())];
    while let Some((s, p, steps)) = stack.pop() {
        if steps.len() == horizon || mdp.is_terminal(s) {
            let v = estimator.value(&steps, mdp.discount());
            total += p * v * v;
            continue;
        }
        let t = steps.len();
        for a in 0..n_actions {
            let (e, b) = (evaluation[s * n_actions + a], behavior[s * n_actions + a]);
            for outcome in mdp.outcomes(s, a) {
                let mut next = steps.clone();
                next.push(OffPolicyStep {
                    reward: outcome.reward,
                    log_ratio: e.ln() - b.ln(),
                    v_hat: model.map_or(0.0, |m| m.state_values(horizon - t)[s]),
                    q_hat: model.map_or(0.0, |m| m.action_values(horizon - t)[s * n_actions + a]),
                });
                stack.push((outcome.next_state, p * b * outcome.probability, next));
            }
        }
    }
    total
}

#[test]
fn second_moments_equal_enumeration_on_and_off_policy() {
    let mdp = tiny_mdp(1);
    let evaluation = random_table(4, 2, 2);
    let off_policy = random_table(4, 2, 3);
    // DR's model: the DP under πe of a different random MDP, so v̂ and q̂ are wrong but fixed.
    let model = tiny_mdp(9).evaluate_table(&evaluation).unwrap();
    let cases: [(
        Estimator,
        &dyn UnbiasedEstimator,
        Option<&FiniteHorizonValues>,
    ); 3] = [
        (Estimator::Is, &ImportanceSampling, None),
        (Estimator::Pdis, &PerDecisionImportanceSampling, None),
        (Estimator::Dr, &DoublyRobust, Some(&model)),
    ];
    for (estimator, reference, model) in cases {
        let oracle = ExactOracle::new(&mdp, &evaluation, estimator, model).unwrap();
        for behavior in [&evaluation, &off_policy] {
            let exact = oracle.mse(behavior).unwrap().second_moment;
            let enumerated = enumerate_second_moment(&mdp, &evaluation, behavior, reference, model);
            assert!(
                (exact - enumerated).abs() <= 1e-10 * enumerated.abs(),
                "{}: oracle {exact}, enumeration {enumerated}",
                estimator.name()
            );
        }
    }
}

#[test]
fn on_policy_is_and_pdis_agree_and_equal_the_variance_of_the_return() {
    // 4x4 gridworld, uniform πe: integer rewards and γ = 1, so the exact return distribution
    // is available and gives Var(g) by a different route.
    let gridworld = Gridworld::deterministic();
    let mdp = gridworld.mdp();
    let uniform = vec![0.25; mdp.n_states() * 4];
    let is = ExactOracle::new(mdp, &uniform, Estimator::Is, None)
        .unwrap()
        .mse(&uniform)
        .unwrap();
    let pdis = ExactOracle::new(mdp, &uniform, Estimator::Pdis, None)
        .unwrap()
        .mse(&uniform)
        .unwrap();
    assert!((is.second_moment - pdis.second_moment).abs() <= 1e-9 * is.second_moment);
    let distribution = return_distribution(mdp, &uniform).unwrap();
    let total: f64 = distribution.iter().map(|(_, p)| p).sum();
    let mean: f64 = distribution.iter().map(|(g, p)| g * p).sum();
    let variance: f64 = distribution
        .iter()
        .map(|(g, p)| (g - mean).powi(2) * p)
        .sum();
    assert!((total - 1.0).abs() < 1e-12);
    // The pinned exact value of the uniform policy (ope-envs tests).
    assert!((mean - -72.41272259825301).abs() < 1e-9, "{mean}");
    assert!((is.value - mean).abs() < 1e-9);
    assert!(
        (is.mse_per_trajectory - variance).abs() <= 1e-8 * variance,
        "{} vs {variance}",
        is.mse_per_trajectory
    );
}

#[test]
fn exact_gradient_matches_finite_differences_on_both_gridworlds() {
    for (name, config) in [
        ("4x4", GridworldConfig::deterministic()),
        ("10x10", GridworldConfig::stochastic()),
    ] {
        let gridworld = Gridworld::new(config.clone()).unwrap();
        let mdp = gridworld.mdp();
        let n = mdp.n_states() * 4;
        let mut rng = rng_for(5, &[]);
        let evaluation_logits: Vec<f64> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
        let behavior_logits: Vec<f64> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
        let evaluation = softmax_table(&evaluation_logits, 4, 1.0).unwrap();
        // DR's model: the same grid with the wrong slip (with exact deterministic dynamics δ_t = 0
        // and DR would not depend on the behavior policy at all).
        let wrong = Gridworld::new(GridworldConfig {
            slip: 0.3,
            ..config
        })
        .unwrap();
        let model = wrong.mdp().evaluate_table(&evaluation).unwrap();
        for (estimator, model) in [
            (Estimator::Is, None),
            (Estimator::Pdis, None),
            (Estimator::Dr, Some(&model)),
        ] {
            let oracle = ExactOracle::new(mdp, &evaluation, estimator, model).unwrap();
            let (mse, gradient) = oracle.mse_and_gradient(&behavior_logits, 1.0).unwrap();
            let scale = gradient.iter().fold(0.0f64, |m, g| m.max(g.abs()));
            assert!(scale > 0.0 && mse.second_moment.is_finite());
            // A sample of coordinates (every 7th) keeps the test fast; h = 1e-5 central steps.
            for k in (0..n).step_by(7) {
                let h = 1e-5;
                let mut plus = behavior_logits.clone();
                plus[k] += h;
                let mut minus = behavior_logits.clone();
                minus[k] -= h;
                let f = |theta: &[f64]| {
                    oracle
                        .mse(&softmax_table(theta, 4, 1.0).unwrap())
                        .unwrap()
                        .second_moment
                };
                let finite_difference = (f(&plus) - f(&minus)) / (2.0 * h);
                let error = (gradient[k] - finite_difference).abs();
                assert!(
                    error <= 1e-6 * scale.max(finite_difference.abs()),
                    "{name} {}: parameter {k}: exact {} vs finite difference {finite_difference}",
                    estimator.name(),
                    gradient[k]
                );
            }
        }
    }
}

#[test]
fn descent_lowers_the_mse_monotonically_below_on_policy() {
    // Uniform πe on the 4x4 gridworld (the shipped π1 and π2 are tested in xtask/tests/exact_cli.rs).
    let gridworld = Gridworld::deterministic();
    let mdp = gridworld.mdp();
    let uniform_logits = vec![0.0; mdp.n_states() * 4];
    let uniform = softmax_table(&uniform_logits, 4, 1.0).unwrap();
    let oracle = ExactOracle::new(mdp, &uniform, Estimator::Is, None).unwrap();
    let config = DescentConfig {
        max_iterations: 60,
        ..DescentConfig::default()
    };
    let best = oracle.best_behavior(&uniform_logits, 1.0, config).unwrap();
    assert!(
        best.history.windows(2).all(|w| w[1] <= w[0]),
        "never increases: {:?}",
        best.history
    );
    assert!(best.mse.mse_per_trajectory < 0.9 * best.initial.mse_per_trajectory);
    // No behavior distribution beats the trajectory-level optimum.
    let floor = oracle.importance_sampling_floor().unwrap();
    assert!(
        floor <= best.mse.mse_per_trajectory,
        "{floor} vs {}",
        best.mse.mse_per_trajectory
    );
}

#[test]
fn descent_from_uniform_logits_reaches_the_same_stationary_point_as_from_theta_e() {
    // π1 on the 4x4 gridworld is nearly deterministic, so uniform logits start at
    // E[IS²] ≈ 1.9e42. The descent once stalled at an MSE of 9.8e11 with a gradient norm of
    // 3.5e13 and called it converged, its line search accepting steps lost in rounding. It must
    // now either reach the optimum found from θe (MSE 23.386, relative gradient norm 1e-5) or
    // say it did not converge.
    let gridworld = Gridworld::deterministic();
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../data/policies/gridworld-pi1.json"
    );
    let pi1 = ope_policies::SoftmaxTable::load_json(path).unwrap();
    let oracle = ExactOracle::new(
        gridworld.mdp(),
        pi1.probability_matrix(),
        Estimator::Is,
        None,
    )
    .unwrap();
    let config = DescentConfig::default();
    let from_theta_e = oracle
        .best_behavior(pi1.theta(), pi1.temperature(), config)
        .unwrap();
    let uniform = vec![0.0; pi1.theta().len()];
    let from_uniform = oracle
        .best_behavior(&uniform, pi1.temperature(), config)
        .unwrap();
    for best in [&from_theta_e, &from_uniform] {
        assert!(best.converged, "{:?} {:?}", best.stop, best.mse);
        assert_eq!(best.stop, DescentStop::Tolerance);
        let (mse, gradient) = oracle
            .mse_and_gradient(&best.logits, pi1.temperature())
            .unwrap();
        let norm = gradient.iter().map(|g| g * g).sum::<f64>().sqrt();
        assert_eq!(norm, best.gradient_norm);
        assert!(norm <= config.gradient_tolerance * mse.second_moment);
    }
    assert!(from_uniform.initial.mse_per_trajectory > 1e40);
    let (a, b) = (
        from_theta_e.mse.mse_per_trajectory,
        from_uniform.mse.mse_per_trajectory,
    );
    assert!((a - b).abs() < 1e-7 * a, "{a} vs {b}");

    // Stopped after two steps, far from the optimum, it says so.
    let short = DescentConfig {
        max_iterations: 2,
        ..config
    };
    let early = oracle
        .best_behavior(&uniform, pi1.temperature(), short)
        .unwrap();
    assert_eq!(early.stop, DescentStop::IterationLimit);
    assert!(!early.converged, "{early:?}");
    assert!(early.gradient_norm > config.gradient_tolerance * early.mse.second_moment);
}

#[test]
fn a_behavior_policy_that_never_takes_an_action_of_pi_e_is_an_error() {
    let mdp = tiny_mdp(1);
    let evaluation = random_table(4, 2, 2);
    let mut behavior = evaluation.clone();
    behavior[2] = 0.0; // state 1, action 0
    behavior[3] = 1.0;
    let oracle = ExactOracle::new(&mdp, &evaluation, Estimator::Is, None).unwrap();
    match oracle.mse(&behavior) {
        Err(Error::InfiniteSecondMoment {
            state: 1,
            action: 0,
            ..
        }) => {}
        other => panic!("expected InfiniteSecondMoment, got {other:?}"),
    }
    assert!(
        ExactOracle::new(&mdp, &evaluation, Estimator::Dr, None).is_err(),
        "DR needs a model"
    );
    assert!(ExactOracle::new(&mdp, &evaluation, Estimator::Wis, None).is_err());
}

#[test]
fn dr_with_the_exact_model_of_deterministic_dynamics_has_zero_mse() {
    // On the deterministic 4x4 grid, q̂(s,a) = R(s,a) + v̂(s') exactly, so every δ_t is 0 and
    // DR = v̂(S_0) = ρ(πe) for every trajectory and every behavior policy: MSE 0. (Rounding in δ,
    // multiplied by E[W²] ~ 1e39 for a distant behavior policy, once made this 1e28.)
    let gridworld = Gridworld::deterministic();
    let mdp = gridworld.mdp();
    let n = mdp.n_states() * 4;
    let evaluation = random_table(mdp.n_states(), 4, 21);
    let model = mdp.evaluate_table(&evaluation).unwrap();
    let oracle = ExactOracle::new(mdp, &evaluation, Estimator::Dr, Some(&model)).unwrap();
    for seed in 22..26 {
        let behavior = random_table(mdp.n_states(), 4, seed);
        let mse = oracle.mse(&behavior).unwrap();
        // E[DR²] = ρ² up to the rounding of two sums of ~10⁴: relative 1e-12.
        let rho2 = mse.value * mse.value;
        assert!(
            mse.mse_per_trajectory <= 1e-12 * rho2,
            "seed {seed}: {mse:?}"
        );
    }
    let (mse, gradient) = oracle.mse_and_gradient(&vec![0.3; n], 1.0).unwrap();
    let rho2 = mse.value * mse.value;
    assert!(
        gradient.iter().all(|g| g.abs() <= 1e-12 * rho2),
        "no behavior policy changes a zero MSE: {gradient:?}"
    );
}
