//! Benchmark of one TRPO update (`ope_policies::training::trpo_update`: the policy gradient,
//! ten conjugate-gradient iterations on the analytic Fisher-vector product, and the line
//! search) for the default 2×32 Gaussian MLP on a batch of 5000 steps, the size of one cart-pole
//! iteration (100 paths of up to 50 steps; a full iteration with its roll-outs is in bps'
//! `trpo_iteration` bench, which can use the real environment).
//!
//! The batch is built from a fixed seed outside the timed routine: observations uniform in
//! cart-pole's initial box, actions sampled from the policy, advantages a − μ(o) standardised
//! (so the surrogate can improve and the line search accepts a step). Every sample starts from
//! the same initial policy. Run with `cargo bench -p ope-policies --bench trpo`.

use std::hint::black_box;

use criterion::{BatchSize, Criterion, criterion_group, criterion_main};
use ope_core::Policy;
use ope_core::seeding::rng_for;
use ope_policies::MlpWorkspace;
use ope_policies::training::{TrpoBatch, TrpoConfig, initial_policy, trpo_update};
use rand::RngExt;

fn batch(policy: &ope_policies::GaussianMlp, n: usize) -> TrpoBatch<[f64; 4], [f64; 1]> {
    let mut rng = rng_for(7, &[n as u64]);
    let mut workspace = MlpWorkspace::default();
    let (low, high) = ([-1.0, -2.0, 2.14, -3.0], [1.0, 2.0, 4.14, 3.0]);
    let mut batch = TrpoBatch::default();
    for _ in 0..n {
        let observation: [f64; 4] = std::array::from_fn(|i| rng.random_range(low[i]..high[i]));
        let (action, _): ([f64; 1], f64) = policy.sample(&observation, &mut rng, &mut workspace);
        let mut mean = [0.0];
        policy.mean_batch(&[observation], &mut mean, &mut workspace);
        batch.observations.push(observation);
        batch.actions.push(action);
        batch.advantages.push(action[0] - mean[0]);
    }
    let n = batch.advantages.len() as f64;
    let mean = batch.advantages.iter().sum::<f64>() / n;
    let std = (batch
        .advantages
        .iter()
        .map(|a| (a - mean).powi(2))
        .sum::<f64>()
        / n)
        .sqrt();
    for a in &mut batch.advantages {
        *a = (*a - mean) / (std + 1e-8);
    }
    batch
}

fn bench_trpo_update(c: &mut Criterion) {
    let policy = initial_policy(4, 1, 3).expect("a valid architecture");
    let batch = batch(&policy, 5000);
    let config = TrpoConfig::default();
    let mut workspace = MlpWorkspace::default();
    c.bench_function(
        "trpo-update/cartpole-obs4-hidden32x32/5000-steps/cg10",
        |b| {
            b.iter_batched_ref(
                || policy.clone(),
                |policy| {
                    let step = trpo_update(policy, black_box(&batch), &config, &mut workspace);
                    black_box(step.n_tries)
                },
                BatchSize::SmallInput,
            )
        },
    );
}

criterion_group!(benches, bench_trpo_update);
criterion_main!(benches);
