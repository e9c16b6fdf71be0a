//! BPG's default update rule on tables (SPEC §3.4), judged by the exact MSE oracle: on the 4x4
//! gridworld's π2, where the natural rule used to collapse, it stays reliable and lowers the
//! exact MSE; on FrozenLake, whose rewards are 0 and 1, it moves where plain descent at the
//! step size tuned to the paper's rewards does not.
//!
//! The measure is the exact per-trajectory MSE of every behavior policy a run collected with,
//! averaged over its iterations: given the run's path, the expected per-trajectory squared error
//! of its estimates (each batch's behavior depends only on earlier batches), computed exactly by
//! the oracle, so the only randomness left is the path itself.

use std::sync::{Arc, Mutex};

use bps::exact::ExactOracle;
use bps::{
    BehaviorSearch, Bpg, BpgConfig, Context, Executor, IterationOutcome, Problem, RunReport,
    UpdateConfig,
};
use ope_core::{DifferentiablePolicy, Environment, Estimator};
use ope_envs::{Gridworld, Outcome, TabularMdp};
use ope_policies::SoftmaxTable;
use rayon::prelude::*;

/// Wraps a method and records the parameters of the behavior policy of every batch.
struct Recorder<M> {
    method: M,
    behaviors: Arc<Mutex<Vec<Vec<f64>>>>,
}

impl<E, M> BehaviorSearch<E, SoftmaxTable> for Recorder<M>
where
    E: Environment<Observation = usize, Action = usize>,
    M: BehaviorSearch<E, SoftmaxTable>,
{
    fn name(&self) -> &'static str {
        self.method.name()
    }

    fn iterate(
        &mut self,
        context: &mut Context<'_, E, SoftmaxTable>,
        iteration: usize,
    ) -> bps::Result<IterationOutcome> {
        let parameters = self.method.behavior_policy().parameters().to_vec();
        self.behaviors.lock().unwrap().push(parameters);
        self.method.iterate(context, iteration)
    }

    fn behavior_policy(&self) -> &SoftmaxTable {
        self.method.behavior_policy()
    }

    fn freeze(&mut self, parameters: &[f64]) -> bps::Result<()> {
        self.method.freeze(parameters)
    }
}

/// One IS-BPG run on `mdp` with `update`; returns the report and the exact per-trajectory MSE
/// of every batch's behavior policy, divided by Monte Carlo's.
fn run(
    mdp: &TabularMdp,
    evaluation: &SoftmaxTable,
    update: UpdateConfig,
    iterations: usize,
    seed: u64,
) -> (RunReport, Vec<f64>) {
    let oracle = ExactOracle::new(mdp, evaluation.probability_matrix(), Estimator::Is, None)
        .expect("an oracle for the table");
    let monte_carlo = oracle
        .mse(evaluation.probability_matrix())
        .unwrap()
        .mse_per_trajectory;
    let behaviors = Arc::new(Mutex::new(Vec::new()));
    let config = BpgConfig {
        update,
        ..BpgConfig::default()
    };
    let method = Recorder {
        method: Bpg::new(evaluation, config).unwrap(),
        behaviors: behaviors.clone(),
    };
    let problem = Problem {
        environment: mdp,
        evaluation_policy: evaluation,
        batch_size: 100,
        seed,
    };
    let report = Executor::new(problem, method, iterations).run().unwrap();
    let mut behavior = evaluation.clone();
    let ratios = behaviors
        .lock()
        .unwrap()
        .iter()
        .map(|theta| {
            behavior.set_parameters(theta).unwrap();
            oracle
                .mse(behavior.probability_matrix())
                .map_or(f64::INFINITY, |m| m.mse_per_trajectory / monte_carlo)
        })
        .collect();
    (report, ratios)
}

fn mean(values: &[f64]) -> f64 {
    values.iter().sum::<f64>() / values.len() as f64
}

/// gymnasium's FrozenLake-v1 with its default 4x4 map SFFF/FHFH/FFFH/HFFG and
/// `is_slippery=True`: state row·4 + column, actions left, down, right, up; each goes the
/// intended way or to either perpendicular direction with probability 1/3 each (a move off the
/// grid stays); entering G pays 1; holes and G end the episode; `gymnasium.make` caps an
/// episode at 100 steps.
fn frozen_lake() -> TabularMdp {
    const MAP: [&[u8; 4]; 4] = [b"SFFF", b"FHFH", b"FFFH", b"HFFG"];
    let cell = |s: usize| MAP[s / 4][s % 4];
    let mut builder = TabularMdp::builder(16, 4);
    builder.horizon(100).start_state(0);
    for s in 0..16 {
        if matches!(cell(s), b'H' | b'G') {
            builder.terminal(s);
            continue;
        }
        let (row, column) = (s / 4, s % 4);
        for action in 0..4 {
            for direction in [(action + 3) % 4, action, (action + 1) % 4] {
                let (r, c) = match direction {
                    0 => (row, column.saturating_sub(1)),
                    1 => ((row + 1).min(3), column),
                    2 => (row, (column + 1).min(3)),
                    _ => (row.saturating_sub(1), column),
                };
                let next = 4 * r + c;
                let reward = if cell(next) == b'G' { 1.0 } else { 0.0 };
                builder.outcome(s, action, Outcome::new(next, 1.0 / 3.0, reward));
            }
        }
    }
    builder.build().unwrap()
}

/// Q*(s, a) of `mdp` with discount γ, by value iteration to a fixed point (the infinite-horizon
/// values a user would compute for FrozenLake).
fn optimal_action_values(mdp: &TabularMdp, gamma: f64) -> Vec<f64> {
    let (n_states, n_actions) = (mdp.n_states(), mdp.n_actions());
    let mut values = vec![0.0; n_states];
    let mut q = vec![0.0; n_states * n_actions];
    loop {
        for s in (0..n_states).filter(|&s| !mdp.is_terminal(s)) {
            for a in 0..n_actions {
                q[s * n_actions + a] = mdp
                    .outcomes(s, a)
                    .iter()
                    .map(|o| o.probability * (o.reward + gamma * values[o.next_state]))
                    .sum();
            }
        }
        let mut change: f64 = 0.0;
        for s in (0..n_states).filter(|&s| !mdp.is_terminal(s)) {
            let best = q[s * n_actions..(s + 1) * n_actions]
                .iter()
                .copied()
                .fold(f64::NEG_INFINITY, f64::max);
            change = change.max((best - values[s]).abs());
            values[s] = best;
        }
        if change < 1e-13 {
            return q;
        }
    }
}

#[test]
fn the_default_moves_on_frozen_lake_where_the_old_step_size_does_not() {
    // The user: πe = softmax(Q*/0.05) with Q* of discount 0.99, whose value (undiscounted,
    // 100 steps) is 0.307. Exact: 0.30701.
    let mdp = frozen_lake();
    let theta: Vec<f64> = optimal_action_values(&mdp, 0.99)
        .iter()
        .map(|q| q / 0.05)
        .collect();
    let evaluation = SoftmaxTable::new(16, 4, 1.0, theta).unwrap();
    let value = mdp.evaluate_policy(&evaluation).unwrap().value();
    assert!((value - 0.307).abs() < 5e-4, "ρ(πe) = {value}");
    // Four seeds × 20 iterations × 100 trajectories. Over 40 seeds × 40 iterations the
    // default's path average is 0.971 of MC's exact MSE, ± 0.001 (95%), with a seed-to-seed
    // standard deviation of about 0.003, and its first iterations are at 1: a mean of four
    // seeds above 0.99 is many standard deviations from what the rule does. Plain descent at
    // α = 1e-4 (the gridworlds' old default, tuned to rewards of ±1 to ±10 over 100 steps)
    // takes steps of KL about 1e-11 here and stays at MC's MSE to within 1e-3.
    let seeds = [0u64, 1, 2, 3];
    let default: Vec<(RunReport, Vec<f64>)> = seeds
        .par_iter()
        .map(|&seed| run(&mdp, &evaluation, BpgConfig::default().update, 20, seed))
        .collect();
    let old: Vec<(RunReport, Vec<f64>)> = seeds
        .par_iter()
        .map(|&seed| run(&mdp, &evaluation, UpdateConfig::sgd(1e-4), 20, seed))
        .collect();
    for (report, _) in default.iter().chain(&old) {
        assert!(report.diagnostics.reliable, "{:?}", report.diagnostics);
    }
    let path_mean = |runs: &[(RunReport, Vec<f64>)]| {
        mean(
            &runs
                .iter()
                .map(|(_, ratios)| mean(ratios))
                .collect::<Vec<_>>(),
        )
    };
    let moved = path_mean(&default);
    let stayed = path_mean(&old);
    assert!(moved < 0.99, "default: {moved} of MC's exact MSE");
    assert!((stayed - 1.0).abs() < 1e-3, "sgd(1e-4): {stayed}");
    // Every seed ends below MC: over 40 seeds the final behavior's exact MSE has a median of
    // 0.97 after 40 iterations, and 1.02 at worst.
    for (report, ratios) in &default {
        assert!(
            *ratios.last().unwrap() < 1.05,
            "{:?}: {ratios:?}",
            report.termination
        );
    }
}

#[test]
fn the_default_does_not_collapse_on_pi2_and_lowers_its_exact_mse() {
    // The 4x4 gridworld's π2 walks the same four cells at t = 1, 2, 3 in every trajectory and
    // then farms the +1 cell until step 100, so every trajectory is 100 steps long. The natural
    // rule on 2,500 evenly spaced states of the batch (stride 4) never saw those cells, stepped
    // there by ĝ/λ and collapsed in 21 of 40 quick-profile trials; with every step it collapsed
    // in none of 40 × 100 or 40 × 300. After 60 iterations the exact MSE of its behavior
    // averages 0.81 of MC's over 40 seeds (0.90 at worst after 100): each of these four seeds
    // must stay reliable and end below MC.
    let gridworld = Gridworld::deterministic();
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../data/policies/gridworld-pi2.json"
    );
    let pi2 = SoftmaxTable::load_json(path).unwrap();
    let runs: Vec<(RunReport, Vec<f64>)> = [1000u64, 1001, 1002, 1003]
        .par_iter()
        .map(|&seed| run(gridworld.mdp(), &pi2, BpgConfig::default().update, 60, seed))
        .collect();
    for (report, ratios) in &runs {
        assert!(report.diagnostics.reliable, "{:?}", report.diagnostics);
        let last = *ratios.last().unwrap();
        assert!(last < 1.0, "final exact MSE / MC {last}");
    }
}
