//! Every estimator, the Lemma 1 coefficients and the baselines on a two-trajectory example
//! worked out by hand (the arithmetic is in the comments), plus the numerical edge cases of
//! log-space weights.

use ope_core::gradient::{
    Baseline, BatchCoefficients, batch_gradient_coefficients, mse_gradient_coefficients,
};
use ope_core::{
    DoublyRobust, Error, Estimator, ImportanceSampling, OffPolicyData, OffPolicyStep,
    PerDecisionImportanceSampling, UnbiasedEstimator,
};

const GAMMA: f64 = 0.5;

fn step(reward: f64, ratio: f64, v_hat: f64, q_hat: f64) -> OffPolicyStep {
    OffPolicyStep {
        reward,
        log_ratio: ratio.ln(),
        v_hat,
        q_hat,
    }
}

/// A: (R=1, ratio 2, v̂=1, q̂=1.5), (R=2, ratio 0.5, v̂=0.5, q̂=1).
/// B: (R=3, ratio 0.25, v̂=2, q̂=2.5).
fn example() -> OffPolicyData {
    let mut data = OffPolicyData::new(GAMMA).unwrap();
    data.push([step(1.0, 2.0, 1.0, 1.5), step(2.0, 0.5, 0.5, 1.0)])
        .unwrap();
    data.push([step(3.0, 0.25, 2.0, 2.5)]).unwrap();
    data
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() < 1e-12
}

#[test]
fn every_estimator_matches_the_hand_computation() {
    let data = example();
    // Weights: A has w0 = 2, w1 = 2·0.5 = 1; B has w0 = 0.25.
    // Returns: g_A = 1 + 0.5·2 = 2; g_B = 3.
    let expected = [
        // MC: (2 + 3) / 2.
        (Estimator::Mc, 2.5),
        // IS: A 2·1 = 2, B 3·0.25 = 0.75; mean 1.375.
        (Estimator::Is, 1.375),
        // PDIS: A 1·2·1 + 0.5·1·2 = 3, B 0.75; mean 1.875.
        (Estimator::Pdis, 1.875),
        // WIS: (1·2 + 0.25·3) / (1 + 0.25) = 2.75 / 1.25.
        (Estimator::Wis, 2.2),
        // WPDIS: t=0: (2·1 + 0.25·3)/(2 + 0.25) = 2.75/2.25; t=1: B has ended and keeps its
        // weight 0.25 in the normaliser: 0.5 · (1·2)/(1 + 0.25) = 0.8.
        (Estimator::Wpdis, 2.75 / 2.25 + 0.8),
        // DR: δ_A0 = 1 − 1.5 + 0.5·0.5 = −0.25, δ_A1 = 2 − 1 + 0 = 1, δ_B0 = 3 − 2.5 = 0.5.
        // A: 1 + 2·(−0.25) + 0.5·1·1 = 1; B: 2 + 0.25·0.5 = 2.125; mean 1.5625.
        (Estimator::Dr, 1.5625),
        // WDR: mean v̂0 = 1.5; t=0: (2·(−0.25) + 0.25·0.5)/2.25 = −0.375/2.25;
        // t=1: 0.5 · (1·1)/(1 + 0.25) = 0.4.
        (Estimator::Wdr, 1.5 - 0.375 / 2.25 + 0.4),
    ];
    for (estimator, value) in expected {
        let estimate = estimator.estimate(&data).unwrap();
        assert!(
            close(estimate.value, value),
            "{}: {} vs {value}",
            estimator.name(),
            estimate.value
        );
        assert_eq!(estimate.n_trajectories, 2);
        assert_eq!(estimate.std_error.is_some(), estimator.is_unbiased());
    }
}

#[test]
fn standard_error_and_interval_match_the_hand_computation() {
    // IS values 2 and 0.75: mean 1.375, sample variance (0.625² + 0.625²)/1 = 0.78125,
    // standard error √(0.78125/2) = 0.625, interval 1.375 ± 1.959964·0.625.
    let estimate = Estimator::Is.estimate(&example()).unwrap();
    assert!(close(estimate.std_error.unwrap(), 0.625));
    let [lo, hi] = estimate.ci95.unwrap();
    assert!(close(lo, 1.375 - 1.959963984540054 * 0.625));
    assert!(close(hi, 1.375 + 1.959963984540054 * 0.625));
}

#[test]
fn per_trajectory_values_and_derivatives_match_the_hand_computation() {
    let data = example();
    let a = data.trajectory(0);
    let mut d = [0.0; 2];
    // IS: ∂IS/∂ℓ_i = −IS = −2 at both steps.
    assert!(close(
        ImportanceSampling.value_and_derivative(a, GAMMA, &mut d),
        2.0
    ));
    assert!(close(d[0], -2.0) && close(d[1], -2.0));
    // PDIS terms γ^t w_t R_t: 2 and 1; derivatives are minus the suffix sums: −3, −1.
    assert!(close(
        PerDecisionImportanceSampling.value_and_derivative(a, GAMMA, &mut d),
        3.0
    ));
    assert!(close(d[0], -3.0) && close(d[1], -1.0));
    // DR terms γ^t w_t δ_t: 2·(−0.25) = −0.5 and 0.5·1·1 = 0.5; suffix sums 0 and 0.5.
    assert!(close(
        DoublyRobust.value_and_derivative(a, GAMMA, &mut d),
        1.0
    ));
    assert!(close(d[0], 0.0) && close(d[1], -0.5));
    // Lemma 1 for PDIS: c_i = 3² + 2·3·d_i = 9 − 18 = −9 and 9 − 6 = 3.
    let mut c = [0.0; 2];
    mse_gradient_coefficients(&PerDecisionImportanceSampling, a, GAMMA, &mut c);
    assert!(close(c[0], -9.0) && close(c[1], 3.0));
}

#[test]
fn batch_coefficients_apply_each_baseline() {
    let data = example();
    let mut out = BatchCoefficients::default();
    // IS coefficients: A −4, −4 (IS_A = 2); B −0.5625 (IS_B = 0.75). Mean over 3 steps:
    // (−8 − 0.5625)/3.
    batch_gradient_coefficients(&ImportanceSampling, &data, Baseline::None, &mut out).unwrap();
    assert_eq!(out.values.len(), 2);
    assert!(close(out.values[0], 2.0) && close(out.values[1], 0.75));
    assert!(close(out.coefficients[0], -4.0) && close(out.coefficients[2], -0.5625));
    assert!(close(out.mean_coefficient, -8.5625 / 3.0));
    assert_eq!(out.log2_scale, 0);

    batch_gradient_coefficients(
        &ImportanceSampling,
        &data,
        Baseline::Constant(-1.0),
        &mut out,
    )
    .unwrap();
    assert!(close(out.coefficients[0], -3.0) && close(out.coefficients[2], 0.4375));

    // Leave-one-out: A's baseline is B's mean coefficient −0.5625, B's is A's mean −4.
    batch_gradient_coefficients(&ImportanceSampling, &data, Baseline::LeaveOneOut, &mut out)
        .unwrap();
    assert!(close(out.coefficients[0], -4.0 + 0.5625));
    assert!(close(out.coefficients[1], -4.0 + 0.5625));
    assert!(close(out.coefficients[2], -0.5625 + 4.0));
}

#[test]
fn a_thousand_small_or_large_ratios_give_a_finite_exact_log_weight() {
    let tiny = vec![step(1.0, 1e-3, 0.0, 0.0); 1000];
    let log_w = ope_core::estimators::log_weight(&tiny);
    assert!(log_w.is_finite());
    assert!((log_w - 1000.0 * (1e-3f64).ln()).abs() < 1e-9, "{log_w}");
    // The weight underflows to 0, which is correct to rounding: IS is 1000 · e^−6907.8 = 0.
    let mut data = OffPolicyData::new(1.0).unwrap();
    data.push(tiny.iter().copied()).unwrap();
    assert_eq!(Estimator::Is.estimate(&data).unwrap().value, 0.0);

    let huge = vec![step(1.0, 1e3, 0.0, 0.0); 1000];
    let log_w = ope_core::estimators::log_weight(&huge);
    assert!((log_w - 1000.0 * (1e3f64).ln()).abs() < 1e-9, "{log_w}");
    // The weight itself is not representable: building the data is an error naming the step.
    match data.push(huge.iter().copied()) {
        Err(Error::WeightOverflow {
            trajectory: 1,
            step,
            log_weight,
        }) => {
            // ln(1e3) = 6.9078; the cumulative log-weight first exceeds 700 at step 101.
            assert_eq!(step, 101);
            assert!(log_weight > 700.0 && log_weight.is_finite());
        }
        other => panic!("expected WeightOverflow, got {other:?}"),
    }
    assert_eq!(data.len(), 1, "a rejected trajectory is not appended");

    // Alternating ratios cancel exactly in log space.
    let alternating: Vec<_> = (0..1000)
        .map(|t| step(1.0, if t % 2 == 0 { 1e3 } else { 1e-3 }, 0.0, 0.0))
        .collect();
    assert!(ope_core::estimators::log_weight(&alternating).abs() < 1e-9);
}

#[test]
fn a_zero_target_probability_gives_weight_zero() {
    let mut data = OffPolicyData::new(1.0).unwrap();
    data.push([
        step(5.0, 1.0, 0.0, 0.0),
        OffPolicyStep {
            reward: 7.0,
            log_ratio: f64::NEG_INFINITY,
            v_hat: 0.0,
            q_hat: 0.0,
        },
    ])
    .unwrap();
    data.push([step(2.0, 2.0, 0.0, 0.0)]).unwrap();
    // IS: (5 + 7)·0 = 0 and 2·2 = 4; PDIS: 5·1 + 7·0 = 5 and 4.
    assert!(close(Estimator::Is.estimate(&data).unwrap().value, 2.0));
    assert!(close(Estimator::Pdis.estimate(&data).unwrap().value, 4.5));
}

#[test]
fn bad_input_is_an_error_naming_the_problem() {
    let mut data = OffPolicyData::new(1.0).unwrap();
    assert_eq!(Estimator::Is.estimate(&data), Err(Error::EmptyDataset));
    let nan_reward = data.push([step(f64::NAN, 1.0, 0.0, 0.0)]).unwrap_err();
    assert!(nan_reward.to_string().contains("reward"), "{nan_reward}");
    let inf_ratio = data.push([OffPolicyStep {
        reward: 0.0,
        log_ratio: f64::INFINITY,
        v_hat: 0.0,
        q_hat: 0.0,
    }]);
    assert!(matches!(
        inf_ratio,
        Err(Error::NonFinite {
            what: "log-ratio",
            ..
        })
    ));
    assert!(OffPolicyData::new(1.5).is_err());
    assert!(OffPolicyData::new(f64::NAN).is_err());
    // Every weight zero: self-normalised estimators are undefined.
    data.push([OffPolicyStep {
        reward: 1.0,
        log_ratio: f64::NEG_INFINITY,
        v_hat: 0.0,
        q_hat: 0.0,
    }])
    .unwrap();
    assert!(Estimator::Wis.estimate(&data).is_err());
    assert!(Estimator::Wis.per_trajectory_values(&data).is_err());
}

#[test]
fn bootstrap_is_seeded_and_agrees_with_the_normal_interval_on_many_trajectories() {
    // 2000 one-step trajectories with rewards t mod 10 and ratio 1: the mean is 4.5 and the
    // standard error 2.8730/√2000 = 0.0642. The percentile bootstrap interval of a mean of this
    // many bounded values should match ±1.96 SE to within 10% of its width (deterministic: the
    // resampling is seeded).
    let mut data = OffPolicyData::new(1.0).unwrap();
    for t in 0..2000 {
        data.push([step((t % 10) as f64, 1.0, 0.0, 0.0)]).unwrap();
    }
    let normal = Estimator::Is.estimate(&data).unwrap().ci95.unwrap();
    let boot = Estimator::Is.bootstrap_ci(&data, 0.95, 2000, 42).unwrap();
    assert_eq!(
        boot,
        Estimator::Is.bootstrap_ci(&data, 0.95, 2000, 42).unwrap()
    );
    let width = normal[1] - normal[0];
    assert!(
        (boot[0] - normal[0]).abs() < 0.1 * width,
        "{boot:?} vs {normal:?}"
    );
    assert!(
        (boot[1] - normal[1]).abs() < 0.1 * width,
        "{boot:?} vs {normal:?}"
    );
    // The weighted estimators bootstrap too.
    let wis = Estimator::Wis.bootstrap_ci(&data, 0.95, 500, 1).unwrap();
    assert!(wis[0] < 4.5 && 4.5 < wis[1]);
}

#[test]
fn weighted_bootstrap_leaves_out_resamples_without_weight() {
    // One trajectory of five carries weight (return 7); the other four have ratio 0. A resample
    // misses it with probability (4/5)^5 = 0.33: it has no WIS estimate and is left out, and
    // every resample that contains it estimates exactly 7, so the interval is [7, 7].
    let mut data = OffPolicyData::new(1.0).unwrap();
    data.push([step(7.0, 2.0, 0.0, 0.0)]).unwrap();
    for _ in 0..4 {
        data.push([step(1.0, 0.0, 0.0, 0.0)]).unwrap();
    }
    assert_eq!(
        Estimator::Wis.bootstrap_ci(&data, 0.95, 400, 3).unwrap(),
        [7.0, 7.0]
    );
    assert_eq!(
        Estimator::Wpdis.bootstrap_ci(&data, 0.95, 400, 3).unwrap(),
        [7.0, 7.0]
    );
}
