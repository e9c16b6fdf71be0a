//! Benchmark of exact finite-horizon dynamic programming on the stochastic 10x10 gridworld
//! (100 states, 4 actions, horizon 100): `TabularMdp::evaluate_table` for a softmax-like
//! policy table drawn from a fixed seed, and `Gridworld::evaluate_policy` for the uniform
//! policy through the `Policy` trait (which adds reading the table from the policy).
//! Run with `cargo bench -p ope-envs --bench dynamic_programming`.

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use ope_core::Policy;
use ope_core::seeding::rng_for;
use ope_envs::Gridworld;
use rand::{Rng, RngExt};

/// The uniform policy over the gridworld's four actions.
struct Uniform;

impl Policy<usize, usize> for Uniform {
    type Workspace = ();

    fn workspace(&self) {}

    fn log_prob(&self, _state: &usize, action: &usize, _workspace: &mut ()) -> f64 {
        if *action < Gridworld::N_ACTIONS {
            -(Gridworld::N_ACTIONS as f64).ln()
        } else {
            f64::NEG_INFINITY
        }
    }

    fn sample<R: Rng + ?Sized>(&self, _state: &usize, rng: &mut R, _ws: &mut ()) -> (usize, f64) {
        let action = rng.random_range(0..Gridworld::N_ACTIONS);
        (action, -(Gridworld::N_ACTIONS as f64).ln())
    }
}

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
                    .evaluate_policy(black_box(&Uniform))
                    .expect("a valid policy");
                black_box(values.value())
            })
        },
    );
}

criterion_group!(benches, bench_dynamic_programming);
criterion_main!(benches);
