//! Behavior policy search with a categorical MLP (continuous observations, discrete actions)
//! in Rust alone, through the batched collector (the policy prefers batches, so trajectories
//! advance in lock-step and the gradient reuses the recorded forward passes): MC and BPG with
//! the default natural rule are unbiased against a value computed by quadrature, BPG moves the
//! behavior policy, and results do not depend on the number of threads.

use bps::{Bpg, BpgConfig, Executor, OnPolicy, Problem, RunReport, check_unbiasedness};
use ope_core::seeding::rng_for;
use ope_core::space::Space;
use ope_core::{Environment, Policy, Result, Transition};
use ope_policies::{CategoricalMlp, CategoricalMlpConfig, MlpWorkspace};
use rand::{Rng, RngExt};
use rayon::prelude::*;

/// Steps per episode.
const HORIZON: usize = 4;

/// A contextual bandit over four steps: each observation o is uniform on [−1, 1]², drawn
/// afresh after every step, and action a pays r(o, a) = (1 + o₀, 1 + o₁, 1.25)[a].
struct Contexts;

fn reward(observation: &[f64; 2], action: usize) -> f64 {
    [1.0 + observation[0], 1.0 + observation[1], 1.25][action]
}

impl Environment for Contexts {
    type Observation = [f64; 2];
    type Action = usize;
    type State = ([f64; 2], usize);

    fn horizon(&self) -> usize {
        HORIZON
    }

    fn discount(&self) -> f64 {
        1.0
    }

    fn reset<R: Rng + ?Sized>(&self, rng: &mut R) -> Self::State {
        (
            [rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)],
            0,
        )
    }

    fn observe(&self, state: &Self::State) -> [f64; 2] {
        state.0
    }

    fn step<R: Rng + ?Sized>(
        &self,
        state: &mut Self::State,
        action: &usize,
        rng: &mut R,
    ) -> Result<Transition> {
        let reward = reward(&state.0, *action);
        state.0 = [rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)];
        state.1 += 1;
        Ok(Transition {
            reward,
            terminated: false,
        })
    }

    fn observation_space(&self) -> Option<Space> {
        Some(Space::Continuous(2))
    }

    fn action_space(&self) -> Option<Space> {
        Some(Space::Discrete(3))
    }
}

/// πe: 2 → 4 tanh units → 3 logits, seeded Glorot weights doubled so that π varies strongly
/// with o.
fn evaluation_policy() -> CategoricalMlp {
    let config = CategoricalMlpConfig::new(2, 3).with_hidden_sizes([4]);
    let mut policy = CategoricalMlp::new(config, &mut rng_for(41, &[])).unwrap();
    let doubled: Vec<f64> = policy.parameters().iter().map(|w| 2.0 * w + 0.1).collect();
    policy.set_parameters(&doubled).unwrap();
    policy
}

/// ρ = H · E_o[Σ_a π(a|o) r(o, a)] by the midpoint rule on a 400 × 400 grid of [−1, 1]²: the
/// integrand is smooth, so the rule's error is O(h²) ≈ 1e-5, far below the tests' standard
/// errors (about 1e-2).
fn value_by_quadrature(policy: &CategoricalMlp) -> f64 {
    let n = 400;
    let h = 2.0 / n as f64;
    let mut workspace = MlpWorkspace::default();
    let mut total = 0.0;
    for i in 0..n {
        for j in 0..n {
            let o = [-1.0 + (i as f64 + 0.5) * h, -1.0 + (j as f64 + 0.5) * h];
            let probabilities = policy.probabilities(&o, &mut workspace).unwrap();
            total += (0..3)
                .map(|a| probabilities[a] * reward(&o, a))
                .sum::<f64>();
        }
    }
    HORIZON as f64 * total / (n * n) as f64
}

fn run(method: &str, seed: u64) -> RunReport {
    let evaluation = evaluation_policy();
    let problem = Problem {
        environment: &Contexts,
        evaluation_policy: &evaluation,
        batch_size: 40,
        seed,
    };
    match method {
        "mc" => Executor::new(problem, OnPolicy::monte_carlo(&evaluation), 5).run(),
        "bpg" => Executor::new(
            problem,
            Bpg::new(&evaluation, BpgConfig::default()).unwrap(),
            5,
        )
        .run(),
        other => panic!("unknown method {other}"),
    }
    .unwrap()
}

#[test]
fn mc_and_bpg_are_unbiased_with_a_categorical_mlp() {
    let policy = evaluation_policy();
    let rho = value_by_quadrature(&policy);
    // Uniform over actions would give H · (1 + 1 + 1.25)/3 = 4.33; πe prefers some.
    assert!((rho - 4.333).abs() > 0.05, "ρ = {rho}");
    for method in ["mc", "bpg"] {
        let reports: Vec<RunReport> = (0..60).into_par_iter().map(|t| run(method, t)).collect();
        // 99.9% family-wise over the five iterations (Bonferroni, Student's t over 60 trials):
        // a correct implementation fails for a given seed set with probability 0.1%, and the
        // seeds are fixed.
        let check = check_unbiasedness(&reports, rho, 1e-5, 0.999).unwrap();
        assert!(
            check.passed,
            "{method}: smallest p-value {} against ρ = {rho}",
            check.min_p_value
        );
        if method == "bpg" {
            let moved = reports
                .iter()
                .map(|r| r.last().kl_divergence.unwrap())
                .sum::<f64>()
                / reports.len() as f64;
            assert!(moved > 1e-6, "the behavior policy moved (mean KL {moved})");
        }
    }
}

#[test]
fn results_do_not_depend_on_the_number_of_threads() {
    let in_pool = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| ["mc", "bpg"].map(|m| run(m, 3)))
    };
    let (one, two) = (in_pool(1), in_pool(2));
    for (a, b) in one.iter().zip(&two) {
        assert_eq!(a.behavior_parameters, b.behavior_parameters);
        assert_eq!(a.last().estimate.to_bits(), b.last().estimate.to_bits());
    }
    // The policy the run ended with is a valid categorical MLP of πe's shape.
    let policy = evaluation_policy();
    assert_eq!(one[1].behavior_parameters.len(), policy.n_parameters());
    assert!(Policy::<[f64; 2], usize>::prefers_batches(&policy));
}
