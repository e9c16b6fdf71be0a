//! The design on gymnasium's FrozenLake-v1 (slippery), a user's table with rewards 0 and 1: the
//! exact optimum, and how close the adaptive methods, which learn the MDP from their own
//! trajectories, come to it. Measured with the exact oracle along each run's path (the exact
//! per-trajectory MSE of every batch's behavior, averaged over the run), which leaves only the
//! path's own randomness.

use std::sync::{Arc, Mutex};

use bps::design::{DesignConfig, optimal_behavior};
use bps::exact::{ExactOracle, softmax_table};
use bps::{
    AdaptiveDesign, AdaptiveDesignConfig, BehaviorSearch, Context, Executor, IterationOutcome,
    Problem,
};
use ope_core::{DifferentiablePolicy, Environment, Estimator, TimeIndexed};
use ope_envs::TabularMdp;
use ope_models::MaximumLikelihoodConfig;
use ope_policies::{SoftmaxTable, TimeDependentTable};
use rayon::prelude::*;

mod common;
use common::{frozen_lake, optimal_action_values};

/// πe = softmax(Q*/0.05) with Q* of discount 0.99 (ρ = 0.307, the user's policy).
fn evaluation(mdp: &TabularMdp) -> SoftmaxTable {
    let theta = optimal_action_values(mdp, 0.99)
        .iter()
        .map(|q| q / 0.05)
        .collect();
    SoftmaxTable::new(16, 4, 1.0, theta).unwrap()
}

/// Records the behavior of every batch.
struct Recorder {
    method: AdaptiveDesign,
    behaviors: Arc<Mutex<Vec<Vec<f64>>>>,
}

impl<E> BehaviorSearch<TimeIndexed<E>, TimeDependentTable> for Recorder
where
    E: Environment<Observation = usize, Action = usize>,
{
    fn name(&self) -> &'static str {
        BehaviorSearch::<TimeIndexed<E>, _>::name(&self.method)
    }

    fn iterate(
        &mut self,
        context: &mut Context<'_, TimeIndexed<E>, TimeDependentTable>,
        iteration: usize,
    ) -> bps::Result<IterationOutcome> {
        let behavior = BehaviorSearch::<TimeIndexed<E>, _>::behavior_policy(&self.method);
        self.behaviors
            .lock()
            .unwrap()
            .push(behavior.parameters().to_vec());
        self.method.iterate(context, iteration)
    }

    fn behavior_policy(&self) -> &TimeDependentTable {
        BehaviorSearch::<TimeIndexed<E>, _>::behavior_policy(&self.method)
    }

    fn freeze(&mut self, parameters: &[f64]) -> bps::Result<()> {
        BehaviorSearch::<TimeIndexed<E>, _>::freeze(&mut self.method, parameters)
    }
}

/// The path average of the exact per-trajectory MSE / MC of an adaptive design run.
fn path_average(
    mdp: &TabularMdp,
    policy: &SoftmaxTable,
    config: AdaptiveDesignConfig,
    seed: u64,
    iterations: usize,
) -> f64 {
    let table = policy.probability_matrix();
    let oracle = ExactOracle::new(mdp, table, config.estimator, None).unwrap();
    let monte_carlo = oracle.mse(table).unwrap().mse_per_trajectory;
    let behaviors = Arc::new(Mutex::new(Vec::new()));
    let method = Recorder {
        method: AdaptiveDesign::learned(policy, MaximumLikelihoodConfig::for_mdp(mdp), config)
            .unwrap(),
        behaviors: behaviors.clone(),
    };
    let timed = TimeIndexed::new(mdp);
    let evaluation = TimeDependentTable::stationary(policy);
    let problem = Problem {
        environment: &timed,
        evaluation_policy: &evaluation,
        batch_size: 100,
        seed,
    };
    let report = Executor::new(problem, method, iterations)
        .with_collapse_criteria(config.collapse_criteria())
        .run()
        .unwrap();
    assert!(report.diagnostics.reliable, "{:?}", report.diagnostics);
    let behaviors = behaviors.lock().unwrap();
    behaviors
        .iter()
        .map(|theta| {
            let layers = softmax_table(theta, 4, 1.0).unwrap();
            oracle
                .mse_time_dependent(&layers)
                .unwrap()
                .mse_per_trajectory
                / monte_carlo
        })
        .sum::<f64>()
        / behaviors.len() as f64
}

#[test]
fn the_exact_optimum_on_frozen_lake_and_the_adaptive_design_near_it() {
    let mdp = frozen_lake();
    let policy = evaluation(&mdp);
    let table = policy.probability_matrix();
    let value = mdp.evaluate_table(table).unwrap();
    assert!(
        (value.value() - 0.30701).abs() < 1e-5,
        "ρ = {}",
        value.value()
    );
    let ratio = |estimator, model, epsilon| {
        let config = DesignConfig {
            epsilon,
            ..DesignConfig::default()
        };
        let design = optimal_behavior(&mdp, table, estimator, model, config).unwrap();
        let on_policy = ExactOracle::new(&mdp, table, Estimator::Pdis, None)
            .unwrap()
            .mse(table)
            .unwrap()
            .mse_per_trajectory;
        design.mse.mse_per_trajectory / on_policy
    };
    // The numbers for this problem: 0.941 (PDIS) and 0.909 (DR with the exact model).
    let pdis = ratio(Estimator::Pdis, None, 1e-3);
    let dr = ratio(Estimator::Dr, Some(&value), 1e-3);
    assert!((pdis - 0.9411).abs() < 5e-4, "PDIS optimum {pdis}");
    assert!((dr - 0.9093).abs() < 5e-4, "DR optimum {dr}");
    // Eight seeds × 40 iterations × 100 trajectories: the path averages lie in 0.947–0.968
    // (a seed-to-seed standard deviation of about 0.007, so the mean's is 0.0025). No behavior
    // has an exact MSE below the optimum, and the mean must come within 0.02 of it.
    let runs: Vec<f64> = (0..8u64)
        .into_par_iter()
        .map(|seed| path_average(&mdp, &policy, AdaptiveDesignConfig::default(), seed, 40))
        .collect();
    let mean = runs.iter().sum::<f64>() / runs.len() as f64;
    assert!(
        runs.iter().all(|&r| r >= pdis - 1e-6),
        "a behavior below the optimum {pdis}: {runs:?}"
    );
    assert!(
        mean <= pdis + 0.02,
        "design's path average {mean} vs the optimum {pdis}"
    );
}
