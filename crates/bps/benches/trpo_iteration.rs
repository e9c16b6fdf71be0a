//! Benchmark of one full TRPO iteration (`ope_policies::training::trpo` with one iteration) on
//! cart-pole swing-up with rllab's settings: 100 paths of up to 50 steps sampled in parallel,
//! GAE on the linear baseline, the baseline refit and the update (policy gradient, ten
//! conjugate-gradient steps on the Fisher-vector product, line search). It lives here because
//! bps is the lowest crate that sees both the environment (ope-envs) and the trainer
//! (ope-policies); the update alone is ope-policies' `trpo` bench.
//!
//! Every sample trains a clone of the same initial policy (built outside the timed routine)
//! with the same seed, in a one-thread rayon pool. Run with
//! `cargo bench -p bps --bench trpo_iteration`.

use std::hint::black_box;

use criterion::{BatchSize, Criterion, criterion_group, criterion_main};
use ope_envs::CartPoleSwingUp;
use ope_policies::training::{TrpoConfig, initial_policy, trpo};

fn bench_trpo_iteration(c: &mut Criterion) {
    let environment = CartPoleSwingUp::default();
    let policy = initial_policy(4, 1, 3).expect("a valid architecture");
    let config = TrpoConfig {
        n_iterations: 1,
        ..TrpoConfig::default()
    };
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .expect("a one-thread pool");
    c.bench_function(
        "trpo-iteration/cartpole-swingup/mlp-2x32/100-paths/threads1",
        |b| {
            b.iter_batched_ref(
                || policy.clone(),
                |policy| {
                    let curve = pool
                        .install(|| trpo(&environment, policy, &config, |_| {}))
                        .expect("the iteration succeeds");
                    black_box(curve[0].n_steps)
                },
                BatchSize::SmallInput,
            )
        },
    );
}

criterion_group!(benches, bench_trpo_iteration);
criterion_main!(benches);
