//! The closed-form design (`bps::design`) against independent computations: the exact oracle's
//! forward recursion, enumeration of every trajectory with ope-core's estimators, finite
//! perturbations of the optimum, and the best stationary softmax behavior.

use bps::design::{DesignConfig, optimal_behavior};
use bps::exact::{DescentConfig, ExactOracle, softmax_table};
use bps::{Error, Result};
use ope_core::seeding::rng_for;
use ope_core::{
    DoublyRobust, Estimator, OffPolicyStep, PerDecisionImportanceSampling, UnbiasedEstimator,
};
use ope_envs::{FiniteHorizonValues, Gridworld, Outcome, TabularMdp};
use ope_policies::SoftmaxTable;
use rand::RngExt;

/// A random MDP: `n_states` states (the last terminal), 2 actions, 2–3 outcomes per pair with
/// random rewards (a random variance on every other outcome), horizon `horizon`, discount γ.
fn random_mdp(seed: u64, n_states: usize, horizon: usize, gamma: f64) -> TabularMdp {
    let mut rng = rng_for(seed, &[]);
    let mut builder = TabularMdp::builder(n_states, 2);
    builder
        .horizon(horizon)
        .discount(gamma)
        .start_distribution({
            let mut start = vec![0.0; n_states];
            start[0] = 0.7;
            start[1] = 0.3;
            start
        })
        .terminal(n_states - 1);
    for s in 0..n_states - 1 {
        for a in 0..2 {
            let targets: Vec<usize> = (0..n_states)
                .filter(|_| rng.random::<f64>() < 0.7)
                .collect();
            let targets = if targets.is_empty() { vec![s] } else { targets };
            let raw: Vec<f64> = targets.iter().map(|_| rng.random::<f64>() + 0.2).collect();
            let total: f64 = raw.iter().sum();
            for (i, (&next, r)) in targets.iter().zip(&raw).enumerate() {
                let mut outcome = Outcome::new(next, r / total, rng.random_range(-2.0..3.0));
                if i % 2 == 1 {
                    outcome = outcome.with_reward_variance(rng.random_range(0.0..2.0));
                }
                builder.outcome(s, a, outcome);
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

fn shipped(name: &str) -> SoftmaxTable {
    let path = format!(
        "{}/../../data/policies/{name}.json",
        env!("CARGO_MANIFEST_DIR")
    );
    SoftmaxTable::load_json(path).unwrap()
}

/// E[OPE²] by enumerating every trajectory of `mdp` under the time-dependent `behavior` (step t
/// uses table min(t, n − 1)), each random reward as its two values mean ± √variance with
/// probability ½ (the MDP's own sampler), with ope-core's estimators.
fn enumerate_second_moment(
    mdp: &TabularMdp,
    evaluation: &[f64],
    behavior: &[f64],
    estimator: &dyn UnbiasedEstimator,
    model: Option<&FiniteHorizonValues>,
) -> f64 {
    let (n_states, n_actions, horizon) = (mdp.n_states(), mdp.n_actions(), mdp.horizon());
    let n_layers = behavior.len() / (n_states * n_actions);
    let mut total = 0.0;
    for (start, &p0) in mdp.start_distribution().iter().enumerate() {
        if p0 == 0.0 {
            continue;
        }
        let mut stack = vec![(start, p0, Vec::<OffPolicyStep>::new())];
        while let Some((s, p, steps)) = stack.pop() {
            if steps.len() == horizon || mdp.is_terminal(s) {
                let value = if steps.is_empty() {
                    // No step taken: DR's estimate is v̂(S_0), as in the oracle.
                    model.map_or(0.0, |m| m.state_values(horizon)[s])
                } else {
                    estimator.value(&steps, mdp.discount())
                };
                total += p * value * value;
                continue;
            }
            let t = steps.len();
            let layer = t.min(n_layers - 1);
            for a in 0..n_actions {
                let e = evaluation[s * n_actions + a];
                let b = behavior[(layer * n_states + s) * n_actions + a];
                if b == 0.0 {
                    continue;
                }
                for outcome in mdp.outcomes(s, a) {
                    let spread = outcome.reward_variance.sqrt();
                    let rewards: Vec<(f64, f64)> = if spread > 0.0 {
                        vec![
                            (outcome.reward - spread, 0.5),
                            (outcome.reward + spread, 0.5),
                        ]
                    } else {
                        vec![(outcome.reward, 1.0)]
                    };
                    for (reward, q) in rewards {
                        let mut next = steps.clone();
                        next.push(OffPolicyStep {
                            reward,
                            log_ratio: e.ln() - b.ln(),
                            v_hat: model.map_or(0.0, |m| m.state_values(horizon - t)[s]),
                            q_hat: model
                                .map_or(0.0, |m| m.action_values(horizon - t)[s * n_actions + a]),
                        });
                        stack.push((outcome.next_state, p * b * outcome.probability * q, next));
                    }
                }
            }
        }
    }
    total
}

#[test]
fn the_backward_pass_and_the_forward_recursion_give_the_same_mse() -> Result<()> {
    for seed in 0..6 {
        let gamma = if seed % 2 == 0 { 1.0 } else { 0.9 };
        let mdp = random_mdp(seed, 5, 6, gamma);
        let evaluation = random_table(5, 2, 100 + seed);
        // DR's model: values of a different random MDP, fixed and wrong.
        let model = random_mdp(200 + seed, 5, 6, gamma).evaluate_table(&evaluation)?;
        for (estimator, model) in [(Estimator::Pdis, None), (Estimator::Dr, Some(&model))] {
            for epsilon in [1e-6, 0.1, 1.0] {
                let config = DesignConfig {
                    epsilon,
                    ..DesignConfig::default()
                };
                let design = optimal_behavior(&mdp, &evaluation, estimator, model, config)?;
                let oracle = ExactOracle::new(&mdp, &evaluation, estimator, model)?;
                let forward = oracle.mse_time_dependent(&design.behavior)?;
                let on_policy = oracle.mse(&evaluation)?;
                for (backward, forward) in [
                    (design.mse.second_moment, forward.second_moment),
                    (design.on_policy.second_moment, on_policy.second_moment),
                ] {
                    assert!(
                        (backward - forward).abs() <= 1e-9 * forward.abs(),
                        "seed {seed} {} ε {epsilon}: backward {backward}, forward {forward}",
                        estimator.name()
                    );
                }
                assert!(design.mse.mse_per_trajectory <= design.on_policy.mse_per_trajectory);
            }
        }
    }
    Ok(())
}

#[test]
fn the_design_second_moment_equals_enumeration_of_every_trajectory() -> Result<()> {
    let mdp = random_mdp(11, 4, 4, 0.95);
    let evaluation = random_table(4, 2, 12);
    let model = random_mdp(13, 4, 4, 0.95).evaluate_table(&evaluation)?;
    let cases: [(
        Estimator,
        &dyn UnbiasedEstimator,
        Option<&FiniteHorizonValues>,
    ); 2] = [
        (Estimator::Pdis, &PerDecisionImportanceSampling, None),
        (Estimator::Dr, &DoublyRobust, Some(&model)),
    ];
    for (estimator, reference, model) in cases {
        let design =
            optimal_behavior(&mdp, &evaluation, estimator, model, DesignConfig::default())?;
        let enumerated =
            enumerate_second_moment(&mdp, &evaluation, &design.behavior, reference, model);
        let backward = design.mse.second_moment;
        assert!(
            (backward - enumerated).abs() <= 1e-10 * enumerated.abs(),
            "{}: design {backward}, enumeration {enumerated}",
            estimator.name()
        );
    }
    Ok(())
}

#[test]
fn no_perturbation_of_the_optimum_lowers_the_exact_mse() -> Result<()> {
    // 2 states (state 1 terminal is not allowed to absorb everything: both live), 2 actions,
    // horizon 3: μ_t(·|s) has one free coordinate per (t, s).
    let mut builder = TabularMdp::builder(2, 2);
    builder.horizon(3).start_state(0);
    builder
        .outcomes(
            0,
            0,
            [Outcome::new(0, 0.6, 1.0), Outcome::new(1, 0.4, -2.0)],
        )
        .outcomes(0, 1, [Outcome::new(1, 1.0, 3.0).with_reward_variance(1.5)])
        .outcomes(1, 0, [Outcome::new(0, 0.5, 0.5), Outcome::new(1, 0.5, 2.0)])
        .outcomes(1, 1, [Outcome::new(0, 1.0, -1.0)]);
    let mdp = builder.build()?;
    let evaluation = vec![0.3, 0.7, 0.55, 0.45];
    let model = {
        let mut other = TabularMdp::builder(2, 2);
        other.horizon(3).start_state(0);
        other
            .outcome(0, 0, Outcome::new(1, 1.0, 0.5))
            .outcome(0, 1, Outcome::new(0, 1.0, 1.0))
            .outcome(1, 0, Outcome::new(1, 1.0, 1.0))
            .outcome(1, 1, Outcome::new(0, 1.0, 0.0));
        other.build()?.evaluate_table(&evaluation)?
    };
    // ε → 0: the mixture is the optimum itself to within 1e-12.
    let config = DesignConfig {
        epsilon: 1e-12,
        ..DesignConfig::default()
    };
    for (estimator, model) in [(Estimator::Pdis, None), (Estimator::Dr, Some(&model))] {
        let design = optimal_behavior(&mdp, &evaluation, estimator, model, config)?;
        let oracle = ExactOracle::new(&mdp, &evaluation, estimator, model)?;
        let best = oracle.mse_time_dependent(&design.behavior)?.second_moment;
        for row in 0..design.behavior.len() / 2 {
            for h in [1e-3, -1e-3, 0.05, -0.05] {
                let mut perturbed = design.behavior.clone();
                let p = (perturbed[2 * row] + h).clamp(1e-6, 1.0 - 1e-6);
                perturbed[2 * row] = p;
                perturbed[2 * row + 1] = 1.0 - p;
                let moved = oracle.mse_time_dependent(&perturbed)?.second_moment;
                assert!(
                    moved >= best - 1e-12 * best.abs(),
                    "{}: moving row {row} by {h} lowers E[OPE²] from {best} to {moved}",
                    estimator.name()
                );
            }
        }
    }
    Ok(())
}

#[test]
fn the_design_is_at_least_as_good_as_the_best_stationary_softmax_on_every_grid() -> Result<()> {
    let settings = [
        (Gridworld::deterministic(), "gridworld-pi1"),
        (Gridworld::deterministic(), "gridworld-pi2"),
        (Gridworld::stochastic(), "stochastic-gridworld-pi1"),
    ];
    for (grid, name) in settings {
        let policy = shipped(name);
        let table = policy.probability_matrix();
        let oracle = ExactOracle::new(grid.mdp(), table, Estimator::Pdis, None)?;
        let stationary = oracle
            .best_behavior(policy.theta(), 1.0, DescentConfig::default())?
            .mse
            .mse_per_trajectory;
        let design = optimal_behavior(
            grid.mdp(),
            table,
            Estimator::Pdis,
            None,
            DesignConfig::default(),
        )?;
        let designed = design.mse.mse_per_trajectory;
        assert!(
            designed <= stationary,
            "{name}: design {designed} above the best stationary softmax {stationary}"
        );
        if name == "gridworld-pi2" {
            // The time-dependent optimum is far below the stationary one on π2 (0.0017 against
            // 0.054 per trajectory): time is what a stationary table cannot use there.
            assert!(designed < 0.2 * stationary, "{designed} vs {stationary}");
        }
        // Every ratio is bounded by the floor.
        for (i, &mu) in design.behavior.iter().enumerate() {
            let pi = table[i % (table.len())];
            assert!(
                mu >= DesignConfig::default().epsilon * pi * (1.0 - 1e-12),
                "{name}: μ[{i}] = {mu} below ε π = {}",
                DesignConfig::default().epsilon * pi
            );
        }
    }
    Ok(())
}

#[test]
fn dr_with_an_exact_model_of_a_deterministic_grid_keeps_the_evaluation_policy() -> Result<()> {
    // Every correction is 0 in exact arithmetic. With v̂, q̂ that are exact to rounding (each
    // value moved by an ulp or two, as a model computed another way would be), the corrections
    // are rounding noise, and so is every U: the design must not build a behavior on it
    // (ratios of 10³⁰ on near-zero corrections would explode with any model error). It keeps
    // μ = π.
    let grid = Gridworld::deterministic();
    let policy = shipped("gridworld-pi1");
    let table = policy.probability_matrix();
    let exact = grid.mdp().evaluate_table(table)?;
    let (n_states, n_actions, horizon) = (16, 4, grid.mdp().horizon());
    let nudge = |i: usize, v: f64| v * (1.0 + [0.0, 2.2e-16, -2.2e-16, 4.4e-16][i % 4]);
    let model = FiniteHorizonValues::from_tables(
        n_states,
        n_actions,
        horizon,
        (0..=horizon)
            .flat_map(|k| exact.state_values(k).to_vec())
            .enumerate()
            .map(|(i, v)| nudge(i, v))
            .collect(),
        (0..=horizon)
            .flat_map(|k| exact.action_values(k).to_vec())
            .enumerate()
            .map(|(i, v)| nudge(i + 1, v))
            .collect(),
        exact.value(),
    )?;
    let design = |zero_tolerance| {
        optimal_behavior(
            grid.mdp(),
            table,
            Estimator::Dr,
            Some(&model),
            DesignConfig {
                zero_tolerance,
                ..DesignConfig::default()
            },
        )
    };
    let moved = |behavior: &[f64]| {
        behavior
            .iter()
            .enumerate()
            .filter(|&(i, &mu)| (mu - table[i % table.len()]).abs() > 1e-3)
            .count()
    };
    let kept = design(DesignConfig::default().zero_tolerance)?;
    assert_eq!(moved(&kept.behavior), 0, "μ = π everywhere");
    assert!(kept.mse.mse_per_trajectory < 1e-9, "{:?}", kept.mse);
    // Without the tolerance the rounding noise decides the behavior at many states.
    let noisy = design(0.0)?;
    assert!(
        moved(&noisy.behavior) > 100,
        "{} entries moved",
        moved(&noisy.behavior)
    );
    Ok(())
}

#[test]
fn bad_settings_and_inputs_are_refused_naming_the_problem() {
    let grid = Gridworld::deterministic();
    let mdp = grid.mdp();
    let uniform = vec![0.25; 64];
    for epsilon in [0.0, -0.1, 1.5, f64::NAN] {
        let config = DesignConfig {
            epsilon,
            ..DesignConfig::default()
        };
        let error = optimal_behavior(mdp, &uniform, Estimator::Pdis, None, config).unwrap_err();
        assert!(
            matches!(
                error,
                Error::InvalidConfig {
                    name: "epsilon",
                    ..
                }
            ),
            "{error}"
        );
        assert!(error.to_string().contains("(0, 1]"), "{error}");
    }
    let error =
        optimal_behavior(mdp, &uniform, Estimator::Is, None, DesignConfig::default()).unwrap_err();
    assert!(error.to_string().contains("pdis and dr"), "{error}");
    let error =
        optimal_behavior(mdp, &uniform, Estimator::Dr, None, DesignConfig::default()).unwrap_err();
    assert!(error.to_string().contains("model"), "{error}");
    let error = optimal_behavior(
        mdp,
        &uniform[..60],
        Estimator::Pdis,
        None,
        DesignConfig::default(),
    )
    .unwrap_err();
    assert!(error.to_string().contains("60"), "{error}");
    let mut not_a_distribution = uniform.clone();
    not_a_distribution[5] = 0.5;
    let error = optimal_behavior(
        mdp,
        &not_a_distribution,
        Estimator::Pdis,
        None,
        DesignConfig::default(),
    )
    .unwrap_err();
    assert!(error.to_string().contains("state 1"), "{error}");
    let small = TabularMdp::builder(2, 4)
        .horizon(3)
        .start_state(0)
        .terminal(1)
        .outcomes(0, 0, [Outcome::new(1, 1.0, 0.0)])
        .outcomes(0, 1, [Outcome::new(1, 1.0, 0.0)])
        .outcomes(0, 2, [Outcome::new(1, 1.0, 0.0)])
        .outcomes(0, 3, [Outcome::new(1, 1.0, 0.0)])
        .build()
        .unwrap();
    let model = small.evaluate_table(&[0.25; 8]).unwrap();
    let error = optimal_behavior(
        mdp,
        &uniform,
        Estimator::Dr,
        Some(&model),
        DesignConfig::default(),
    )
    .unwrap_err();
    assert!(error.to_string().contains("does not fit"), "{error}");
}

#[test]
fn the_oracle_handles_random_rewards_for_every_estimator() -> Result<()> {
    // Random rewards (a variance on every other outcome): the oracle's IS, PDIS and DR second
    // moments under a stationary behavior equal enumeration with the two-point rewards.
    let mdp = random_mdp(21, 4, 4, 0.9);
    let evaluation = random_table(4, 2, 22);
    let behavior = random_table(4, 2, 23);
    let model = random_mdp(24, 4, 4, 0.9).evaluate_table(&evaluation)?;
    let cases: [(
        Estimator,
        &dyn UnbiasedEstimator,
        Option<&FiniteHorizonValues>,
    ); 3] = [
        (Estimator::Is, &ope_core::ImportanceSampling, None),
        (Estimator::Pdis, &PerDecisionImportanceSampling, None),
        (Estimator::Dr, &DoublyRobust, Some(&model)),
    ];
    for (estimator, reference, model) in cases {
        let exact = ExactOracle::new(&mdp, &evaluation, estimator, model)?
            .mse(&behavior)?
            .second_moment;
        let enumerated = enumerate_second_moment(&mdp, &evaluation, &behavior, reference, model);
        assert!(
            (exact - enumerated).abs() <= 1e-10 * enumerated.abs(),
            "{}: oracle {exact}, enumeration {enumerated}",
            estimator.name()
        );
    }
    Ok(())
}
