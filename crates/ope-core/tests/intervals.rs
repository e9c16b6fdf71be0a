//! The intervals of `ope_core::intervals` against their promised coverage, over many simulated
//! samples with a fixed seed, and the Pareto k̂ against weights of known tail index.
//!
//! Every coverage count is compared with its level through a binomial bound: with R samples
//! and true coverage c the count has standard deviation √(R c (1 − c)); the bounds below lie
//! at least 4 such deviations away, so a correct method fails them with probability under
//! 10⁻⁴ (and, the seeds being fixed, never flakes).

use ope_core::intervals::{BatchedValues, ConfidenceBounds, IntervalMethod, IntervalOptions};
use ope_core::seeding::{SeedRng, rng_for};
use ope_core::stats::pareto_k_hat;
use rand::RngExt;

/// A standard normal draw (Box–Muller).
fn normal(rng: &mut SeedRng) -> f64 {
    let u: f64 = rng.random::<f64>().max(f64::MIN_POSITIVE);
    let v: f64 = rng.random();
    (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
}

/// The share of `samples` whose interval at 0.95 covers `truth`, and of whose lower bound at
/// 0.95 lies below it.
fn coverage(
    samples: &[BatchedValues],
    method: IntervalMethod,
    options: &IntervalOptions,
    truth: f64,
) -> (f64, f64) {
    let (mut covered, mut below) = (0usize, 0usize);
    for (r, values) in samples.iter().enumerate() {
        let options = IntervalOptions {
            seed: r as u64,
            ..*options
        };
        let bounds = ConfidenceBounds::new(values, method, &options).unwrap();
        let [lo, hi] = bounds.interval(0.95).unwrap();
        covered += usize::from(lo <= truth && truth <= hi);
        below += usize::from(bounds.lower_bound(0.95).unwrap() <= truth);
    }
    let r = samples.len() as f64;
    (covered as f64 / r, below as f64 / r)
}

fn fewer_resamples() -> IntervalOptions {
    IntervalOptions {
        bootstrap_resamples: 500,
        ..IntervalOptions::default()
    }
}

#[test]
fn every_interval_covers_at_its_level_on_normal_data() {
    // 1000 samples of 30 standard normals: each coverage count has standard deviation 6.9
    // (0.0069 as a share) at 0.95, so [0.92, 0.98] is more than 4 deviations wide each way.
    // The bounded methods use the bounds ±6, which no draw here reaches (P(|Z| > 6) ≈ 2e-9).
    let samples: Vec<BatchedValues> = (0..1000)
        .map(|r| {
            let mut rng = rng_for(1, &[r]);
            BatchedValues::single_batch((0..30).map(|_| normal(&mut rng)).collect())
        })
        .collect();
    for method in [
        IntervalMethod::Normal,
        IntervalMethod::T,
        IntervalMethod::Bootstrap,
    ] {
        let (two_sided, lower) = coverage(&samples, method, &fewer_resamples(), 0.0);
        assert!((0.92..=0.98).contains(&two_sided), "{method}: {two_sided}");
        assert!(
            (0.92..=0.98).contains(&lower),
            "{method}: lower bound {lower}"
        );
    }
    let bounded = IntervalOptions {
        bounds: Some([-6.0, 6.0]),
        ..IntervalOptions::default()
    };
    for method in [
        IntervalMethod::Bernstein,
        IntervalMethod::Betting,
        IntervalMethod::BettingCs,
    ] {
        // Valid for every N: at least 0.95 (less 4 deviations).
        let (two_sided, lower) = coverage(&samples, method, &bounded, 0.0);
        assert!(two_sided >= 0.92, "{method}: {two_sided}");
        assert!(lower >= 0.92, "{method}: lower bound {lower}");
    }
}

#[test]
fn the_bounded_methods_hold_on_rare_events_where_the_normal_interval_does_not() {
    // Bernoulli(0.02) in samples of 100: two successes on average, the regime of π2's rare bad
    // returns. The Wald (normal) interval has no width when no success is drawn, which happens
    // with probability 0.98^100 = 0.133, so its expected coverage is at most 0.867 (0.9 is 4
    // deviations of 2000 samples above); the bounded methods hold for every N: at least 0.95
    // less 4 deviations (0.0049 each).
    let p = 0.02;
    let samples: Vec<BatchedValues> = (0..2000)
        .map(|r| {
            let mut rng = rng_for(2, &[r]);
            let values = (0..100)
                .map(|_| f64::from(u8::from(rng.random::<f64>() < p)))
                .collect();
            BatchedValues::single_batch(values)
        })
        .collect();
    let bounded = IntervalOptions {
        bounds: Some([0.0, 1.0]),
        ..IntervalOptions::default()
    };
    let (normal, _) = coverage(&samples, IntervalMethod::Normal, &bounded, p);
    assert!(normal <= 0.9, "normal: {normal}");
    for method in [
        IntervalMethod::Bernstein,
        IntervalMethod::Betting,
        IntervalMethod::BettingCs,
    ] {
        let (two_sided, lower) = coverage(&samples, method, &bounded, p);
        assert!(two_sided >= 0.93, "{method}: {two_sided}");
        assert!(lower >= 0.93, "{method}: lower bound {lower}");
    }
}

#[test]
fn the_bootstrap_covers_skewed_data_better_than_the_normal_interval() {
    // Exponential values (mean 1) in samples of 20: the mean's distribution is skewed to the
    // right, and the normal interval misses on the low side too often. Known coverages of the
    // 95% intervals (Hall, *The Bootstrap and Edgeworth Expansion*, 1992, and simulation):
    // about 0.92 for normal, about 0.945 for the studentized bootstrap. Over 2000 paired
    // samples a count's standard deviation is under 0.0061 as a share; the bootstrap must
    // reach 0.93 and beat the normal interval.
    let samples: Vec<BatchedValues> = (0..2000)
        .map(|r| {
            let mut rng = rng_for(3, &[r]);
            let values = (0..20)
                .map(|_| -(rng.random::<f64>().max(f64::MIN_POSITIVE)).ln())
                .collect();
            BatchedValues::single_batch(values)
        })
        .collect();
    let (normal, normal_lower) =
        coverage(&samples, IntervalMethod::Normal, &fewer_resamples(), 1.0);
    let (bootstrap, bootstrap_lower) =
        coverage(&samples, IntervalMethod::Bootstrap, &fewer_resamples(), 1.0);
    assert!(bootstrap >= 0.93, "bootstrap {bootstrap}");
    assert!(
        bootstrap > normal + 0.01,
        "bootstrap {bootstrap}, normal {normal}"
    );
    // The one-sided lower bound: the normal one holds too often (the skew is to the right),
    // the bootstrap's at its level.
    assert!(
        (0.93..=0.97).contains(&bootstrap_lower),
        "{bootstrap_lower}"
    );
    assert!(normal_lower > 0.95, "{normal_lower}");
}

#[test]
fn resampling_within_batches_covers_adaptive_data() {
    // Ten batches of 10 values with mean 0 whose spread each depends on the batch before it:
    // σ_j = 1 + 4·|mean of batch j − 1|, the kind of dependence a behavior policy chosen from
    // earlier data creates. The centred values are a martingale difference sequence, so the
    // intervals hold at their level: at least 0.92 (4 deviations of 1000 samples below 0.95).
    // A mixture of spreads of symmetric values makes the self-normalised mean conservative
    // (Efron, *Annals of Mathematical Statistics* 1969), so coverage may exceed the level.
    let samples: Vec<BatchedValues> = (0..1000)
        .map(|r| {
            let mut rng = rng_for(4, &[r]);
            let mut values = BatchedValues::new();
            let mut previous_mean = 0.0f64;
            for _ in 0..10 {
                let sigma = 1.0 + 4.0 * previous_mean.abs();
                let batch: Vec<f64> = (0..10).map(|_| sigma * normal(&mut rng)).collect();
                previous_mean = batch.iter().sum::<f64>() / 10.0;
                values.push_batch(&batch);
            }
            values
        })
        .collect();
    for method in [IntervalMethod::Normal, IntervalMethod::Bootstrap] {
        let (two_sided, lower) = coverage(&samples, method, &fewer_resamples(), 0.0);
        assert!(two_sided >= 0.92, "{method}: {two_sided}");
        assert!(lower >= 0.92, "{method}: lower bound {lower}");
    }
}

#[test]
fn the_bootstrap_is_the_same_for_any_number_of_threads() {
    let mut rng = rng_for(5, &[]);
    let mut values = BatchedValues::new();
    for _ in 0..3 {
        let batch: Vec<f64> = (0..50).map(|_| normal(&mut rng).exp()).collect();
        values.push_batch(&batch);
    }
    let interval = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            let options = IntervalOptions {
                seed: 7,
                ..IntervalOptions::default()
            };
            let bounds =
                ConfidenceBounds::new(&values, IntervalMethod::Bootstrap, &options).unwrap();
            (
                bounds.interval(0.95).unwrap(),
                bounds.lower_bound(0.9).unwrap(),
            )
        })
    };
    let one = interval(1);
    assert_eq!(one, interval(2));
    assert_eq!(one, interval(3));
    // Another seed draws other resamples.
    let other = ConfidenceBounds::new(
        &values,
        IntervalMethod::Bootstrap,
        &IntervalOptions {
            seed: 8,
            ..IntervalOptions::default()
        },
    )
    .unwrap()
    .interval(0.95)
    .unwrap();
    assert_ne!(one.0, other);
}

/// Log-weights of `n` draws with a Pareto tail of index `k`: w = u^(−k), P(w > x) = x^(−1/k).
fn pareto_log_weights(k: f64, n: usize, seed: u64) -> Vec<f64> {
    let mut rng = rng_for(seed, &[]);
    (0..n)
        .map(|_| -k * rng.random::<f64>().max(f64::MIN_POSITIVE).ln())
        .collect()
}

#[test]
fn pareto_k_hat_finds_the_tail_index_and_separates_light_from_heavy_tails() {
    // With S = 100,000 weights the fit uses the M = 949 largest; the estimator's standard
    // deviation is about (1 + k)/√M ≤ 0.06 (Zhang and Stephens 2009), so ±0.15 is over 2.5
    // deviations, and each case is drawn once with a fixed seed.
    for (k, seed) in [(0.2, 10), (0.5, 11), (0.9, 12)] {
        let k_hat = pareto_k_hat(&pareto_log_weights(k, 100_000, seed)).unwrap();
        assert!((k_hat - k).abs() < 0.15, "k = {k}: k̂ = {k_hat}");
    }
    // A light tail, exponential weights (k = 0), against a heavy one, Pareto with k = 0.9, at
    // the size of a run (10,000 weights, M = 300, standard deviation about 0.1): either side
    // of the thresholds 0.5 and 0.7 by more than 2 deviations.
    let mut rng = rng_for(13, &[]);
    let exponential: Vec<f64> = (0..10_000)
        .map(|_| (-(rng.random::<f64>().max(f64::MIN_POSITIVE)).ln()).ln())
        .collect();
    let light = pareto_k_hat(&exponential).unwrap();
    assert!(light < 0.3, "exponential weights: k̂ = {light}");
    let heavy = pareto_k_hat(&pareto_log_weights(0.9, 10_000, 14)).unwrap();
    assert!(heavy > 0.7, "Pareto(0.9) weights: k̂ = {heavy}");
    // Equal weights have no tail, and too few weights no fit.
    assert_eq!(pareto_k_hat(&[0.0; 1000]), None);
    assert_eq!(pareto_k_hat(&[0.0, 1.0, 2.0]), None);
}
