//! Benchmark of exact finite-horizon dynamic programming on the stochastic 10x10 gridworld
//! (100 states, 4 actions, horizon 100): `TabularMdp::evaluate_table` for a softmax-like
//! policy table drawn from a fixed seed, and `Gridworld::evaluate_policy` for the uniform
//! policy through the `Policy` trait (which adds reading the table from the policy).
//! Run with `cargo bench -p ope-envs --bench dynamic_programming`.

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use ope_core::seeding::rng_for;
use ope_core::testing::UniformPolicy;
use ope_envs::Gridworld;
use rand::RngExt;

fn bench_dynamic_programming(c: &mut Criterion) {
    let gridworld = Gridworld::stochastic();
    let mut rng = rng_for(3, &[]);
    let table: Vec<f64> = (0..gridworld.n_states())
        .flat_map(|_| {
            let preferences: Vec<f64> = (0..Gridworld::N_ACTIONS)
                .map(|_| rng.random_range(-2.0f64..2.0).exp())
                .collect();
            let total: f64 = preferences.iter().sum();
            preferences.into_iter().map(move |p| p / total)
        })
        .collect();
    c.bench_function(
        "dynamic-programming/stochastic-gridworld-10x10/horizon100/evaluate-table",
        |b| {
            b.iter(|| {
                let values = gridworld
                    .mdp()
                    .evaluate_table(black_box(&table))
                    .expect("a valid table");
                black_box(values.value())
            })
        },
    );
    c.bench_function(
        "dynamic-programming/stochastic-gridworld-10x10/horizon100/evaluate-uniform-policy",
        |b| {
            b.iter(|| {
                let values = gridworld
                    .evaluate_policy(black_box(&UniformPolicy {
                        n_actions: Gridworld::N_ACTIONS,
                    }))
                    .expect("a valid policy");
                black_box(values.value())
            })
        },
    );
}

criterion_group!(benches, bench_dynamic_programming);
criterion_main!(benches);
