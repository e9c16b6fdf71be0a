//! Benchmarks of the Gaussian MLP's batched passes: forward (log-densities), sampling and the
//! weighted backward, at batch 1, 16 and 500, for the default architecture (hidden 32×32) on
//! cart-pole (4 observations) and acrobot (6); and the softmax table's step in BPG's inner loop.
//!
//! Inputs are built from fixed seeds outside the timed closures. Run with
//! `cargo bench -p ope-policies --bench gaussian_mlp`.

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use ope_core::seeding::{SeedRng, rng_for};
use ope_core::{DifferentiablePolicy, Policy};
use ope_policies::{GaussianMlp, MlpConfig, MlpWorkspace, SoftmaxTable};
use rand::RngExt;

type Batch<const D: usize> = (Vec<[f64; D]>, Vec<[f64; 1]>, Vec<f64>);

fn batch<const D: usize>(n: usize, seed: u64) -> Batch<D> {
    let mut rng = rng_for(seed, &[n as u64]);
    let observations = (0..n)
        .map(|_| [0.0; D].map(|_| rng.random_range(-2.0..2.0)))
        .collect();
    let actions = (0..n).map(|_| [rng.random_range(-2.0..2.0)]).collect();
    let weights = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
    (observations, actions, weights)
}

fn bench_domain<const D: usize>(c: &mut Criterion, name: &str) {
    let policy = GaussianMlp::new(MlpConfig::new(D, 1), &mut rng_for(1, &[D as u64])).unwrap();
    for n in [1usize, 16, 500] {
        let (observations, actions, weights) = batch::<D>(n, 2);
        let id = |pass: &str| format!("{name}-obs{D}-hidden32x32/{pass}/batch{n}");
        let mut workspace = MlpWorkspace::default();
        let mut log_probs = vec![0.0; n];
        c.bench_function(&id("forward"), |b| {
            b.iter(|| {
                policy.log_prob_batch(
                    black_box(&observations),
                    &actions,
                    &mut log_probs,
                    &mut workspace,
                );
                black_box(log_probs[0])
            })
        });
        let mut rngs: Vec<SeedRng> = (0..n as u64).map(|i| rng_for(3, &[i])).collect();
        let mut sampled = vec![[0.0]; n];
        c.bench_function(&id("sample"), |b| {
            b.iter(|| {
                policy.sample_batch(
                    black_box(&observations),
                    &mut rngs,
                    &mut sampled,
                    &mut log_probs,
                    &mut workspace,
                );
                black_box(sampled[0])
            })
        });
        let mut grad = vec![0.0; policy.n_parameters()];
        c.bench_function(&id("backward"), |b| {
            b.iter(|| {
                policy.add_weighted_grad_log_probs(
                    black_box(&observations),
                    &actions,
                    &weights,
                    &mut grad,
                    &mut workspace,
                );
                black_box(grad[0])
            })
        });
    }
}

fn bench_mlp(c: &mut Criterion) {
    bench_domain::<4>(c, "cartpole");
    bench_domain::<6>(c, "acrobot");
}

/// The softmax table in BPG's inner loop: one sample, one log-probability and one gradient
/// accumulation per step, on the 10×10 gridworld's table.
fn bench_softmax(c: &mut Criterion) {
    let mut rng = rng_for(5, &[]);
    let theta = (0..400).map(|_| rng.random_range(-2.0..2.0)).collect();
    let table = SoftmaxTable::new(100, 4, 1.0, theta).unwrap();
    let states: Vec<usize> = (0..1000).map(|_| rng.random_range(0..100)).collect();
    let mut sampler = rng_for(6, &[]);
    let mut grad = vec![0.0; table.n_parameters()];
    c.bench_function("softmax-table-100x4/sample+grad/1000-steps", |b| {
        b.iter(|| {
            for &s in black_box(&states) {
                let (a, log_prob) = table.sample(&s, &mut sampler, &mut ());
                table.add_grad_log_prob(&s, &a, log_prob, &mut grad, &mut ());
            }
            black_box(grad[0])
        })
    });
}

criterion_group!(benches, bench_mlp, bench_softmax);
criterion_main!(benches);
