//! Behavior policy search on the 4x4 gridworld with a softmax πe, against exact values from
//! dynamic programming and the exact MSE oracle: unbiasedness over many trials, the variance
//! going down, MC equal to the plain mean of returns, BPG's sampled gradient equal to the exact
//! gradient in expectation, thread-count independence, and the robustness terminations.

use bps::exact::ExactOracle;
use bps::stopping::{StallAction, VarianceStalled};
use bps::{
    BaselineRule, Bpg, BpgConfig, BpgEstimator, Executor, OnPolicy, OracleCem, OracleCemConfig,
    Problem, Refusal, RunReport, SgdConfig, Termination, Update, UpdateConfig, WarningKind,
    check_unbiasedness,
};
use ope_core::seeding::rng_for;
use ope_core::stats::Summary;
use ope_core::{DifferentiablePolicy, Estimator, Trajectory, rollout_into};
use ope_envs::Gridworld;
use ope_models::{MaximumLikelihoodConfig, MaximumLikelihoodModel};
use ope_policies::SoftmaxTable;
use rayon::prelude::*;

/// ρ(uniform) on the 4x4 gridworld (pinned in ope-envs' tests).
const UNIFORM_VALUE: f64 = -72.41272259825301;

fn uniform() -> SoftmaxTable {
    SoftmaxTable::uniform(16, 4).unwrap()
}

fn run(method: &str, step_size: f64, iterations: usize, batch_size: usize, seed: u64) -> RunReport {
    run_with_baseline(
        method,
        step_size,
        iterations,
        batch_size,
        seed,
        BaselineRule::PreviousBatchMean,
    )
}

fn run_with_baseline(
    method: &str,
    step_size: f64,
    iterations: usize,
    batch_size: usize,
    seed: u64,
    baseline: BaselineRule,
) -> RunReport {
    let gridworld = Gridworld::deterministic();
    let evaluation = uniform();
    let problem = Problem {
        environment: &gridworld,
        evaluation_policy: &evaluation,
        batch_size,
        seed,
    };
    let config = |estimator| BpgConfig {
        estimator,
        update: UpdateConfig::sgd(step_size),
        baseline,
        ..BpgConfig::default()
    };
    match method {
        "mc" => Executor::new(problem, OnPolicy::monte_carlo(&evaluation), iterations).run(),
        "bpg" => return run_bpg(config(BpgEstimator::Is), iterations, batch_size, seed),
        "pdis-bpg" => return run_bpg(config(BpgEstimator::Pdis), iterations, batch_size, seed),
        "dr-bpg" => {
            let model = MaximumLikelihoodModel::with_policy(
                MaximumLikelihoodConfig::for_mdp(gridworld.mdp()),
                &evaluation,
            )
            .unwrap();
            let bpg =
                Bpg::with_model(&evaluation, config(BpgEstimator::Dr), Box::new(model)).unwrap();
            Executor::new(problem, bpg, iterations).run()
        }
        other => panic!("unknown method {other}"),
    }
    .unwrap()
}

/// BPG with `config` on the 4x4 gridworld from the uniform πe.
fn run_bpg(config: BpgConfig, iterations: usize, batch_size: usize, seed: u64) -> RunReport {
    let gridworld = Gridworld::deterministic();
    let evaluation = uniform();
    let problem = Problem {
        environment: &gridworld,
        evaluation_policy: &evaluation,
        batch_size,
        seed,
    };
    Executor::new(problem, Bpg::new(&evaluation, config).unwrap(), iterations)
        .run()
        .unwrap()
}

#[test]
fn bpg_pdis_bpg_and_dr_bpg_estimates_are_unbiased_over_200_trials() {
    // 200 independent trials of 5 iterations of 20 trajectories. The mean final estimate must
    // lie within its 99% interval (2.576 standard errors over trials) of the exact value: a
    // correct implementation fails this for a given seed set with probability 1%, and the seeds
    // are fixed. The step size moves the behavior policy visibly (checked below), so the test
    // is about off-policy estimates, not on-policy ones.
    for method in ["bpg", "pdis-bpg", "dr-bpg"] {
        let reports: Vec<RunReport> = (0..200)
            .into_par_iter()
            .map(|t| run(method, 2e-5, 5, 20, t))
            .collect();
        let check = check_unbiasedness(&reports, UNIFORM_VALUE, 0.0, 0.99).unwrap();
        let last = check.iterations.last().unwrap();
        assert!(
            (last.mean_estimate - UNIFORM_VALUE).abs() <= 2.576 * last.std_error,
            "{method}: mean {} ± {} vs truth {UNIFORM_VALUE}",
            last.mean_estimate,
            last.std_error
        );
        let moved = reports
            .iter()
            .map(|r| r.last().kl_divergence.unwrap())
            .sum::<f64>()
            / 200.0;
        assert!(
            moved > 1e-3,
            "{method}: the behavior policy moved (mean KL {moved})"
        );
    }
}

#[test]
fn bpg_lowers_the_uncentered_variance_over_100_iterations() {
    // The exact oracle gives on-policy E[IS²] = 8632.7 for the uniform πe and 6125.6 for the
    // best softmax behavior policy. After 100 iterations at α = 2e-5, every one of 8 trials
    // must have a behavior policy whose *exact* E[IS²] is below 90% of the on-policy value
    // (deterministic given the seeds), and the sampled uncentered variance averaged over
    // iterations 90–99 and the trials must be below it too (observed: about 6350).
    let gridworld = Gridworld::deterministic();
    let evaluation = uniform();
    let table = evaluation.probability_matrix().to_vec();
    let oracle = ExactOracle::new(gridworld.mdp(), &table, Estimator::Is, None).unwrap();
    let on_policy = oracle.mse(&table).unwrap().second_moment;
    let reports: Vec<RunReport> = (0..8)
        .into_par_iter()
        .map(|t| run("bpg", 2e-5, 100, 50, 100 + t))
        .collect();
    for report in &reports {
        let (exact, _) = oracle
            .mse_and_gradient(&report.behavior_parameters, 1.0)
            .unwrap();
        assert!(
            exact.second_moment < 0.9 * on_policy,
            "{} vs on-policy {on_policy}",
            exact.second_moment
        );
    }
    let late: f64 = reports
        .iter()
        .flat_map(|r| r.records[90..100].iter().map(|rec| rec.uncentered_variance))
        .sum::<f64>()
        / 80.0;
    assert!(
        late < 0.9 * on_policy,
        "sampled uncentered variance {late} vs on-policy {on_policy}"
    );
}

#[test]
fn mc_running_estimate_is_the_plain_mean_of_returns() {
    // Replays every trajectory with ope-core's plain roll-out and the generator the collector
    // documents for it (stream 0, iteration i, trajectory j), and averages the returns.
    let report = run("mc", 1e-4, 3, 10, 7);
    let gridworld = Gridworld::deterministic();
    let policy = uniform();
    let mut total = 0.0;
    let mut trajectory = Trajectory::new();
    for (i, record) in report.records.iter().enumerate() {
        let mut batch_total = 0.0;
        for j in 0..10 {
            let mut rng = rng_for(7, &[0, i as u64, j]);
            rollout_into(&gridworld, &policy, &mut rng, &mut (), &mut trajectory).unwrap();
            batch_total += trajectory.discounted_return(1.0);
        }
        total += batch_total;
        assert!((record.batch_mean - batch_total / 10.0).abs() < 1e-12);
        assert!((record.estimate - total / (10.0 * (i + 1) as f64)).abs() < 1e-12);
    }
}

#[test]
fn the_mean_sampled_bpg_gradient_equals_the_exact_gradient() {
    // One BPG iteration from θ = θe moves θ by −α ĝ, so ĝ = (θ0 − θ1)/α. Over 400 independent
    // batches of 100 trajectories the mean of ĝ must match the exact gradient of E[IS²] (the
    // exact oracle) in every coordinate within 4.5 standard errors of the mean: with 64
    // coordinates and two baselines, a correct implementation fails with probability below
    // 2 · 64 · 6.8e-6 < 1e-3. The first iteration's baseline is leave-one-out (unbiased because
    // it never uses the trajectory it is applied to); without a baseline the mean is the same.
    for baseline in [BaselineRule::PreviousBatchMean, BaselineRule::None] {
        let gridworld = Gridworld::deterministic();
        let evaluation = uniform();
        let alpha = 1e-6;
        let samples: Vec<Vec<f64>> = (0..400u64)
            .into_par_iter()
            .map(|t| {
                let report = run_with_baseline("bpg", alpha, 1, 100, 1000 + t, baseline);
                evaluation
                    .parameters()
                    .iter()
                    .zip(&report.behavior_parameters)
                    .map(|(a, b)| (a - b) / alpha)
                    .collect()
            })
            .collect();
        let table = evaluation.probability_matrix().to_vec();
        let oracle = ExactOracle::new(gridworld.mdp(), &table, Estimator::Is, None).unwrap();
        let (_, exact) = oracle
            .mse_and_gradient(evaluation.parameters(), 1.0)
            .unwrap();
        for k in 0..exact.len() {
            let column: Vec<f64> = samples.iter().map(|g| g[k]).collect();
            let summary = Summary::of(&column).unwrap();
            let (mean, se) = (summary.mean, summary.std_error().unwrap());
            assert!(
                (mean - exact[k]).abs() <= 4.5 * se + 1e-9 * exact[k].abs(),
                "coordinate {k}: sampled mean {mean} ± {se}, exact {}",
                exact[k]
            );
        }
    }
}

#[test]
fn results_do_not_depend_on_the_number_of_threads() {
    let in_pool = |threads| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| ["mc", "bpg", "dr-bpg"].map(|m| run(m, 2e-5, 4, 30, 3)))
    };
    assert_eq!(in_pool(1), in_pool(3));
}

/// Plain descent at α without a bound on the step's KL (today's paper rule).
fn unbounded_sgd(step_size: f64) -> UpdateConfig {
    UpdateConfig::Sgd(SgdConfig {
        step_size,
        max_step_kl: None,
        ..SgdConfig::default()
    })
}

/// Every update of a run was refused for `reason`; θ stayed θe and collection went on to the
/// iteration limit (ending on a refusal would make the run's length depend on its data).
fn assert_every_step_refused(report: &RunReport, iterations: usize, reason: Refusal) {
    assert_eq!(report.termination, Termination::MaxIterations);
    assert_eq!(report.records.len(), iterations, "collection goes on");
    assert!(
        report
            .records
            .iter()
            .all(|r| r.update == Update::Refused { reason }),
        "{:?}",
        report.records.iter().map(|r| r.update).collect::<Vec<_>>()
    );
    assert_eq!(
        report.behavior_parameters,
        uniform().parameters(),
        "θ is unchanged"
    );
    assert_eq!(report.diagnostics.refused_steps, iterations);
    assert!(
        report
            .diagnostics
            .warnings
            .iter()
            .any(|w| w.kind == WarningKind::RefusedSteps && w.iteration == Some(0)),
        "{:?}",
        report.diagnostics.warnings
    );
    assert!(report.last().estimate.is_finite());
}

#[test]
fn a_step_that_makes_a_parameter_non_finite_is_refused() {
    let report = run("bpg", f64::MAX, 3, 10, 1);
    assert_every_step_refused(&report, 3, Refusal::NonFinite);
}

#[test]
fn a_step_that_drops_an_action_of_pi_e_is_refused() {
    // A huge but finite step pushes some logits so far that an action the batch took has
    // log-probability ~ −10^4 under the new behavior policy: its ratio would overflow.
    let config = BpgConfig {
        update: unbounded_sgd(1e3),
        ..BpgConfig::default()
    };
    let report = run_bpg(config, 3, 10, 1);
    assert_every_step_refused(&report, 3, Refusal::SupportLost);
}

#[test]
fn lost_support_is_found_at_states_the_batch_did_not_monitor() {
    // With no monitored states, the sampled check sees nothing; a softmax table is checked over
    // its whole table instead, so the step of the test above is still refused.
    let config = BpgConfig {
        update: unbounded_sgd(1e3),
        monitored_states: 0,
        ..BpgConfig::default()
    };
    let report = run_bpg(config, 3, 10, 1);
    assert_every_step_refused(&report, 3, Refusal::SupportLost);
}

#[test]
fn a_bounded_sgd_step_is_halved_until_its_kl_fits() {
    // A step far too large (α = 10: logits move by hundreds) with the default bound of 0.1
    // nats per state is halved until it fits: every update is applied, and none moves the
    // behavior policy by more than the bound.
    let config = BpgConfig {
        update: UpdateConfig::sgd(10.0),
        ..BpgConfig::default()
    };
    let report = run_bpg(config, 3, 10, 1);
    for record in &report.records {
        assert_eq!(record.update, Update::Applied);
        let kl = record.kl_step.unwrap();
        assert!(kl > 0.0 && kl <= 0.1, "{kl}");
    }
}

#[test]
fn freezing_keeps_collecting_with_the_best_policy() {
    let gridworld = Gridworld::deterministic();
    let evaluation = uniform();
    let problem = Problem {
        environment: &gridworld,
        evaluation_policy: &evaluation,
        batch_size: 20,
        seed: 5,
    };
    let bpg = Bpg::new(
        &evaluation,
        BpgConfig {
            update: UpdateConfig::sgd(2e-5),
            ..BpgConfig::default()
        },
    )
    .unwrap();
    let report = Executor::new(problem, bpg, 40)
        .with_rule(VarianceStalled::new(3, 2, StallAction::Freeze))
        .run()
        .unwrap();
    let frozen_at = report
        .frozen_at
        .expect("a noisy variance stalls within 40 iterations");
    assert_eq!(report.records.len(), 40, "freezing does not end the run");
    assert!(
        report.records[frozen_at + 1..]
            .iter()
            .all(|r| r.update == Update::Frozen)
    );
    assert_eq!(report.termination, Termination::MaxIterations);
}

#[test]
fn oracle_cem_counts_its_scoring_trajectories_separately() {
    let gridworld = Gridworld::deterministic();
    let evaluation = uniform();
    let problem = Problem {
        environment: &gridworld,
        evaluation_policy: &evaluation,
        batch_size: 10,
        seed: 2,
    };
    let config = OracleCemConfig {
        population: 6,
        scoring_trajectories: 4,
        ..OracleCemConfig::default()
    };
    let report = Executor::new(problem, OracleCem::new(&evaluation, config).unwrap(), 3)
        .run()
        .unwrap();
    let last = report.last();
    assert_eq!(last.n_trajectories, 30);
    assert_eq!(last.n_extra_trajectories, 3 * 6 * 4);
    assert!(last.n_extra_steps >= last.n_extra_trajectories);
}

#[test]
fn bad_configurations_are_errors() {
    let evaluation = uniform();
    for alpha in [0.0, -1.0, f64::NAN, f64::INFINITY] {
        let config = BpgConfig {
            update: UpdateConfig::sgd(alpha),
            ..BpgConfig::default()
        };
        assert!(
            Bpg::<usize, usize, _>::new(&evaluation, config).is_err(),
            "α = {alpha}"
        );
    }
    let config = BpgConfig {
        estimator: BpgEstimator::Dr,
        ..BpgConfig::default()
    };
    assert!(
        Bpg::<usize, usize, _>::new(&evaluation, config).is_err(),
        "DR needs a model"
    );
    let gridworld = Gridworld::deterministic();
    let problem = Problem {
        environment: &gridworld,
        evaluation_policy: &evaluation,
        batch_size: 1,
        seed: 0,
    };
    assert!(
        Executor::new(problem, OnPolicy::monte_carlo(&evaluation), 3)
            .run()
            .is_err(),
        "k < 2"
    );
    let _ = BaselineRule::None;
}

/// A one-step bandit whose reward is 1e200 with probability 1%: its squared estimates
/// overflow f64, which a run must report, not average.
struct Jackpot;

impl ope_core::Environment for Jackpot {
    type Observation = usize;
    type Action = usize;
    type State = ();

    fn horizon(&self) -> usize {
        1
    }

    fn discount(&self) -> f64 {
        1.0
    }

    fn reset<R: rand::Rng + ?Sized>(&self, _rng: &mut R) {}

    fn observe(&self, _state: &()) -> usize {
        0
    }

    fn step<R: rand::Rng + ?Sized>(
        &self,
        _state: &mut (),
        _action: &usize,
        rng: &mut R,
    ) -> ope_core::Result<ope_core::Transition> {
        use rand::RngExt;
        let reward = if rng.random::<f64>() < 0.01 {
            1e200
        } else {
            1.0
        };
        Ok(ope_core::Transition {
            reward,
            terminated: true,
        })
    }
}

#[test]
fn an_overflowing_batch_ends_the_run_and_is_not_averaged() {
    let evaluation = SoftmaxTable::uniform(1, 2).unwrap();
    let mut seen = false;
    for seed in 0..40 {
        let problem = Problem {
            environment: &Jackpot,
            evaluation_policy: &evaluation,
            batch_size: 10,
            seed,
        };
        let bpg = Bpg::new(
            &evaluation,
            BpgConfig {
                update: UpdateConfig::sgd(1e-3),
                ..BpgConfig::default()
            },
        )
        .unwrap();
        match Executor::new(problem, bpg, 30).run() {
            Ok(report) => {
                if let Termination::NumericalOverflow { iteration, .. } = report.termination {
                    // The batch of `iteration` is dropped; everything reported stays finite.
                    assert_eq!(report.records.len(), iteration);
                    assert!(
                        report
                            .records
                            .iter()
                            .all(|r| r.estimate.is_finite() && r.uncentered_variance.is_finite())
                    );
                    seen = true;
                } else {
                    assert_eq!(report.termination, Termination::MaxIterations);
                }
            }
            // An overflow in the very first batch leaves nothing to report: an error.
            Err(error) => assert!(error.to_string().contains("not finite"), "{error}"),
        }
    }
    assert!(
        seen,
        "with 30 batches of 10, most seeds meet a jackpot after the first batch"
    );
}
