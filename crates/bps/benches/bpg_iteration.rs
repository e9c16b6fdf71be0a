//! Benchmarks of one BPG iteration through the real code path (`Bpg::iterate` on a
//! `Context`, as the executor calls it): roll out k trajectories with the behavior policy,
//! compute πe's log-probabilities, the IS-BPG coefficients and the weighted gradient, the
//! monitored KL and support check, and apply the step.
//!
//! - gridworld (4x4) and stochastic-gridworld (10x10), uniform softmax πe, k = 100;
//! - cart-pole swing-up and acrobot, a fresh Gaussian MLP πe with two hidden layers of 32
//!   tanh units, k = 500.
//!
//! The behavior policy starts a little away from πe (θe plus fixed-seed noise), so πe's
//! log-probabilities are computed as in every iteration after the first; a fresh `Bpg` is
//! built outside the timed routine for every iteration, so every sample times the same work
//! (same seeds, same trajectories). Each iteration runs in a one-thread rayon pool, so the
//! numbers do not depend on what else the machine is doing with its other cores. Run with `cargo bench -p bps --bench bpg_iteration`.

use std::hint::black_box;

use bps::collect::{Batch, Collector};
use bps::{BehaviorSearch, Bpg, BpgConfig, BpgEstimator, Context, UpdateConfig};
use criterion::{BatchSize, Criterion, criterion_group, criterion_main};
use ope_core::seeding::rng_for;
use ope_core::{DifferentiablePolicy, Environment};
use ope_envs::{Acrobot, CartPoleSwingUp, Gridworld};
use ope_policies::{GaussianMlp, MlpConfig, SoftmaxTable};
use rand_distr::{Distribution, Normal};

const SEED: u64 = 11;

/// `policy` with every parameter moved by N(0, std²) noise from a fixed seed.
fn perturbed<P: Clone + DifferentiablePolicy<O, A>, O, A>(policy: &P, std: f64) -> P {
    let mut rng = rng_for(SEED, &[1]);
    let noise = Normal::new(0.0, std).expect("a valid standard deviation");
    let parameters: Vec<f64> = policy
        .parameters()
        .iter()
        .map(|p| p + noise.sample(&mut rng))
        .collect();
    let mut moved = policy.clone();
    moved
        .set_parameters(&parameters)
        .expect("finite parameters");
    moved
}

fn bench_domain<E, P>(
    c: &mut Criterion,
    id: &str,
    environment: &E,
    evaluation: &P,
    batch_size: usize,
    update: UpdateConfig,
    noise: f64,
) where
    E: Environment,
    E::Observation: 'static,
    E::Action: 'static,
    P: DifferentiablePolicy<E::Observation, E::Action> + Clone + 'static,
{
    let behavior = perturbed(evaluation, noise);
    let config = BpgConfig {
        estimator: BpgEstimator::Is,
        update,
        ..BpgConfig::default()
    };
    let mut context = Context {
        environment,
        evaluation_policy: evaluation,
        batch_size,
        seed: SEED,
        collector: Collector::new(bps::collect::DEFAULT_N_CHUNKS),
        batch: Batch::new(),
        logged: None,
    };
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .expect("a one-thread pool");
    c.bench_function(&format!("{id}/threads1"), |b| {
        b.iter_batched_ref(
            || Bpg::new(&behavior, config).expect("a valid configuration"),
            |bpg| {
                let outcome = pool
                    .install(|| bpg.iterate(&mut context, 1))
                    .expect("the iteration succeeds");
                black_box(outcome.n_steps)
            },
            BatchSize::SmallInput,
        )
    });
}

fn bench_tabular(c: &mut Criterion) {
    for (name, gridworld) in [
        ("gridworld-4x4", Gridworld::deterministic()),
        ("stochastic-gridworld-10x10", Gridworld::stochastic()),
    ] {
        let evaluation = SoftmaxTable::uniform(gridworld.n_states(), Gridworld::N_ACTIONS)
            .expect("a valid table");
        bench_domain(
            c,
            &format!("bpg-iteration/{name}/uniform-softmax/is/k100"),
            &gridworld,
            &evaluation,
            100,
            UpdateConfig::sgd(1e-6),
            0.1,
        );
    }
}

fn bench_continuous(c: &mut Criterion) {
    let mlp = |observation_dim: usize| {
        GaussianMlp::new(
            MlpConfig::new(observation_dim, 1),
            &mut rng_for(SEED, &[observation_dim as u64]),
        )
        .expect("a valid architecture")
    };
    bench_domain(
        c,
        "bpg-iteration/cartpole-swingup/mlp-2x32/is/k500",
        &CartPoleSwingUp::default(),
        &mlp(4),
        500,
        UpdateConfig::natural_automatic(0.01),
        1e-3,
    );
    bench_domain(
        c,
        "bpg-iteration/acrobot/mlp-2x32/is/k500",
        &Acrobot::default(),
        &mlp(6),
        500,
        UpdateConfig::natural_automatic(0.01),
        1e-3,
    );
}

criterion_group!(benches, bench_tabular, bench_continuous);
criterion_main!(benches);
