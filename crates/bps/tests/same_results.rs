//! In-process runs give the same results to the bit as before the executor became a loop over
//! the state that ask/tell advances (issue 24: "one code path", results unchanged).
//!
//! The snapshot holds a 64-bit FNV-1a digest of each whole report's JSON (serde_json writes
//! the shortest decimal that round-trips, so equal text is equal bits) and the final estimate.
//! It was recorded at 396311f, the commit before that change, and must never be updated to
//! hide a change of results: a change that is meant to move numbers says so in docs/SPEC.md
//! and updates it on purpose.
//!
//! DR's models are left out: their faer kernels may differ in the last bits across CPU models
//! (docs/SPEC.md §7), and this test must hold on any machine. Everything here is hand-written
//! arithmetic.

use bps::stopping::{StallAction, VarianceStalled};
use bps::{
    BehaviorSearch, Bpg, BpgConfig, BpgEstimator, Executor, OnPolicy, OracleCem, OracleCemConfig,
    Problem, RunReport, SgdConfig, UpdateConfig,
};
use ope_core::seeding::rng_for;
use ope_core::{DifferentiablePolicy, Environment};
use ope_envs::{CartPoleSwingUp, Gridworld};
use ope_policies::{GaussianMlp, MlpConfig, SoftmaxTable};

fn fnv1a(text: &str) -> u64 {
    text.bytes().fold(0xcbf2_9ce4_8422_2325, |hash, byte| {
        (hash ^ u64::from(byte)).wrapping_mul(0x0100_0000_01b3)
    })
}

fn line(name: &str, report: &RunReport) -> String {
    let json = serde_json::to_string(report).unwrap();
    format!(
        "{name}: {:016x} estimate {:e} after {} trajectories, {}",
        fnv1a(&json),
        report.last().estimate,
        report.last().n_trajectories,
        report.termination.name()
    )
}

fn run<E, P, M>(
    environment: &E,
    evaluation: &P,
    method: M,
    batch_size: usize,
    iterations: usize,
    seed: u64,
) -> RunReport
where
    E: Environment,
    P: DifferentiablePolicy<E::Observation, E::Action>,
    M: BehaviorSearch<E, P>,
{
    let problem = Problem {
        environment,
        evaluation_policy: evaluation,
        batch_size,
        seed,
    };
    Executor::new(problem, method, iterations).run().unwrap()
}

fn bpg(estimator: BpgEstimator) -> BpgConfig {
    BpgConfig {
        estimator,
        ..BpgConfig::default()
    }
}

#[test]
fn in_process_runs_are_the_same_as_before_to_the_bit() {
    let mut lines = Vec::new();
    let gridworld = Gridworld::deterministic();
    let uniform = SoftmaxTable::uniform(16, 4).unwrap();
    lines.push(line(
        "gridworld mc",
        &run(
            &gridworld,
            &uniform,
            OnPolicy::monte_carlo(&uniform),
            20,
            3,
            1,
        ),
    ));
    for (name, config) in [
        ("gridworld bpg", bpg(BpgEstimator::Is)),
        ("gridworld pdis-bpg", bpg(BpgEstimator::Pdis)),
        (
            "gridworld bpg-sgd",
            BpgConfig {
                update: UpdateConfig::Sgd(SgdConfig {
                    step_size: 1e-4,
                    ..SgdConfig::default()
                }),
                ..bpg(BpgEstimator::Is)
            },
        ),
    ] {
        let method = Bpg::new(&uniform, config).unwrap();
        lines.push(line(name, &run(&gridworld, &uniform, method, 20, 6, 2)));
    }
    // A stopping rule that freezes the behavior: the rules are consulted as before.
    let frozen = {
        let problem = Problem {
            environment: &gridworld,
            evaluation_policy: &uniform,
            batch_size: 20,
            seed: 3,
        };
        let method = Bpg::new(&uniform, bpg(BpgEstimator::Is)).unwrap();
        Executor::new(problem, method, 12)
            .with_rule(VarianceStalled::new(2, 2, StallAction::Freeze))
            .run()
            .unwrap()
    };
    lines.push(format!(
        "{} (frozen at {:?})",
        line("gridworld bpg, stall rule", &frozen),
        frozen.frozen_at
    ));
    let cem = OracleCem::new(&uniform, OracleCemConfig::default()).unwrap();
    lines.push(line(
        "gridworld oracle-cem",
        &run(&gridworld, &uniform, cem, 20, 2, 4),
    ));
    let stochastic = Gridworld::stochastic();
    let uniform_100 = SoftmaxTable::uniform(100, 4).unwrap();
    let method = Bpg::new(&uniform_100, bpg(BpgEstimator::Is)).unwrap();
    lines.push(line(
        "stochastic gridworld bpg",
        &run(&stochastic, &uniform_100, method, 20, 4, 5),
    ));
    let cartpole = CartPoleSwingUp::default();
    let mlp = GaussianMlp::new(
        MlpConfig::new(4, 1).with_hidden_sizes(vec![8]),
        &mut rng_for(5, &[0]),
    )
    .unwrap();
    lines.push(line(
        "cart-pole mc",
        &run(&cartpole, &mlp, OnPolicy::monte_carlo(&mlp), 24, 2, 6),
    ));
    for (name, estimator) in [
        ("cart-pole bpg", BpgEstimator::Is),
        ("cart-pole pdis-bpg", BpgEstimator::Pdis),
    ] {
        let method = Bpg::new(&mlp, bpg(estimator)).unwrap();
        lines.push(line(name, &run(&cartpole, &mlp, method, 24, 3, 7)));
    }
    insta::assert_snapshot!(lines.join("\n"));
}
