//! Benchmarks of the estimators over 10^5 logged trajectories: every [`Estimator`] (MC, IS,
//! PDIS, DR, WIS, WPDIS, WDR) through `Estimator::estimate`, the Lemma 1 coefficients of the
//! three unbiased ones through `batch_gradient_coefficients`, and building the data with
//! `OffPolicyData::push` (its validation included).
//!
//! The data is synthetic, from a fixed seed and built outside the timed closures: trajectory
//! lengths uniform in 1..=20 (about 10.5 steps on average, 1.05 million steps in all),
//! rewards uniform in [−1, 1], log-ratios uniform in [−0.1, 0.1] (weights stay near 1, as
//! under a behavior policy close to πe), v̂ and q̂ uniform in [−5, 5].
//! Run with `cargo bench -p ope-core --bench estimators`.

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use ope_core::gradient::{Baseline, BatchCoefficients, batch_gradient_coefficients};
use ope_core::seeding::rng_for;
use ope_core::{Estimator, OffPolicyData, OffPolicyStep};
use rand::RngExt;

const N_TRAJECTORIES: usize = 100_000;

fn logged_trajectories() -> Vec<Vec<OffPolicyStep>> {
    let mut rng = rng_for(5, &[]);
    (0..N_TRAJECTORIES)
        .map(|_| {
            let len = rng.random_range(1..=20);
            (0..len)
                .map(|_| OffPolicyStep {
                    reward: rng.random_range(-1.0..=1.0),
                    log_ratio: rng.random_range(-0.1..=0.1),
                    v_hat: rng.random_range(-5.0..=5.0),
                    q_hat: rng.random_range(-5.0..=5.0),
                })
                .collect()
        })
        .collect()
}

fn bench_estimators(c: &mut Criterion) {
    let trajectories = logged_trajectories();
    let mut data = OffPolicyData::new(0.99).expect("a valid discount");
    for steps in &trajectories {
        data.push(steps.iter().copied()).expect("valid steps");
    }
    let mut group = c.benchmark_group("estimators/100000-trajectories");
    group.sample_size(20);
    for estimator in Estimator::ALL {
        group.bench_function(format!("estimate/{}", estimator.name()), |b| {
            b.iter(|| black_box(estimator.estimate(black_box(&data)).expect("finite")))
        });
    }
    let mut coefficients = BatchCoefficients::default();
    for estimator in [Estimator::Is, Estimator::Pdis, Estimator::Dr] {
        let unbiased = estimator.as_unbiased().expect("an unbiased estimator");
        group.bench_function(
            format!("mse-gradient-coefficients/{}", estimator.name()),
            |b| {
                b.iter(|| {
                    batch_gradient_coefficients(
                        unbiased,
                        black_box(&data),
                        Baseline::Constant(1.0),
                        &mut coefficients,
                    )
                    .expect("finite");
                    black_box(coefficients.mean_coefficient)
                })
            },
        );
    }
    group.bench_function("push-validated", |b| {
        b.iter(|| {
            data.clear();
            for steps in &trajectories {
                data.push(steps.iter().copied()).expect("valid steps");
            }
            black_box(data.n_steps())
        })
    });
    group.finish();
}

criterion_group!(benches, bench_estimators);
criterion_main!(benches);
