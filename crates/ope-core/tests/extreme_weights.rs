//! Importance weights at the edges of f64, each checked against a value worked out by hand:
//! self-normalised estimators whose weights would underflow or overflow when exponentiated
//! directly, and Lemma 1 coefficients that overflow at log-weights around 360.

use ope_core::gradient::{
    Baseline, BatchCoefficients, batch_gradient_coefficients, scaled_batch_gradient_coefficients,
};
use ope_core::{
    Error, Estimator, ImportanceSampling, OffPolicyData, OffPolicyStep,
    PerDecisionImportanceSampling,
};

/// A step with reward `reward` and log-ratio `log_ratio`, without a model.
fn step(reward: f64, log_ratio: f64) -> OffPolicyStep {
    OffPolicyStep {
        reward,
        log_ratio,
        ..Default::default()
    }
}

fn relative_error(a: f64, b: f64) -> f64 {
    (a - b).abs() / b.abs()
}

fn one_step_data(steps: &[(f64, f64)]) -> OffPolicyData {
    let mut data = OffPolicyData::new(1.0).unwrap();
    for &(reward, log_ratio) in steps {
        data.push([step(reward, log_ratio)]).unwrap();
    }
    data
}

#[test]
fn weighted_estimators_survive_weights_that_underflow() {
    // Log-weights −801 and −802 (e^−801 underflows to 0), rewards 1 and 3:
    // (1 + 3e^−1) / (1 + e^−1) = 1.537882842739990 (e^−1 = 0.36787944117144233).
    let expected = (1.0 + 3.0 * (-1f64).exp()) / (1.0 + (-1f64).exp());
    assert!((expected - 1.537_882_842_739_99).abs() < 1e-14);
    let data = one_step_data(&[(1.0, -801.0), (3.0, -802.0)]);
    for estimator in [Estimator::Wis, Estimator::Wpdis, Estimator::Wdr] {
        let value = estimator.estimate(&data).unwrap().value;
        assert!(
            relative_error(value, expected) < 1e-14,
            "{}: {value}",
            estimator.name()
        );
    }
    // Below −745 every weight is 0 when exponentiated directly; they are not all zero.
    let data = one_step_data(&[(2.0, -900.0), (4.0, -900.0)]);
    assert_eq!(Estimator::Wis.estimate(&data).unwrap().value, 3.0);
    assert_eq!(Estimator::Wpdis.estimate(&data).unwrap().value, 3.0);
}

#[test]
fn weighted_per_decision_shifts_each_time_step_by_its_own_largest_weight() {
    // Two trajectories of two steps: log-weights (0, −800) and (0, −801) at times 0 and 1,
    // rewards (1, 1) and (3, 3). Time 0: (1 + 3)/2 = 2. Time 1: (1 + 3e^−1)/(1 + e^−1).
    let mut data = OffPolicyData::new(1.0).unwrap();
    data.push([step(1.0, 0.0), step(1.0, -800.0)]).unwrap();
    data.push([step(3.0, 0.0), step(3.0, -801.0)]).unwrap();
    let expected = 2.0 + (1.0 + 3.0 * (-1f64).exp()) / (1.0 + (-1f64).exp());
    let value = Estimator::Wpdis.estimate(&data).unwrap().value;
    assert!(relative_error(value, expected) < 1e-14, "{value}");

    // A trajectory that ended keeps its last weight in later normalisers: a one-step
    // trajectory (reward 5, log-weight −800) beside a two-step one (rewards 1, 2, log-weights
    // −801 then −801). Time 0: (5 + e^−1)/(1 + e^−1); time 1: 2e^−1/(1 + e^−1).
    let mut data = OffPolicyData::new(1.0).unwrap();
    data.push([step(5.0, -800.0)]).unwrap();
    data.push([step(1.0, -801.0), step(2.0, 0.0)]).unwrap();
    let e = (-1f64).exp();
    let expected = (5.0 + e) / (1.0 + e) + 2.0 * e / (1.0 + e);
    let value = Estimator::Wpdis.estimate(&data).unwrap().value;
    assert!(relative_error(value, expected) < 1e-14, "{value}");
}

#[test]
fn weighted_estimators_survive_sums_that_overflow() {
    // 20,000 trajectories of log-weight 700: Σ w = 2·10⁴ · e^700 ≈ 2.0e308 overflows f64, but
    // the estimate is the plain mean of the rewards 1 and 3, which alternate: 2.
    let steps: Vec<(f64, f64)> = (0..20_000)
        .map(|j| (if j % 2 == 0 { 1.0 } else { 3.0 }, 700.0))
        .collect();
    let data = one_step_data(&steps);
    assert!(20_000.0 * 700f64.exp() == f64::INFINITY);
    for estimator in [Estimator::Wis, Estimator::Wpdis] {
        let value = estimator.estimate(&data).unwrap().value;
        assert!(
            relative_error(value, 2.0) < 1e-12,
            "{}: {value}",
            estimator.name()
        );
    }
}

#[test]
fn ordinary_weighted_estimates_keep_the_bits_of_plain_exponentiation() {
    // Weights e^−1, e^0.5, e^2: the shift is not applied, so WIS is Σ w g / Σ w to the bit.
    let data = one_step_data(&[(1.0, -1.0), (-2.0, 0.5), (4.0, 2.0)]);
    let w = [(-1f64).exp(), 0.5f64.exp(), 2f64.exp()];
    let plain = (w[0] * 1.0 + w[1] * -2.0 + w[2] * 4.0) / (w[0] + w[1] + w[2]);
    assert_eq!(Estimator::Wis.estimate(&data).unwrap().value, plain);
    assert_eq!(Estimator::Wpdis.estimate(&data).unwrap().value, plain);
}

#[test]
fn every_weight_exactly_zero_is_still_undefined() {
    let data = one_step_data(&[(1.0, f64::NEG_INFINITY), (3.0, f64::NEG_INFINITY)]);
    for estimator in [Estimator::Wis, Estimator::Wpdis, Estimator::Wdr] {
        let error = estimator.estimate(&data).unwrap_err();
        assert!(
            error
                .to_string()
                .contains("every importance weight is zero"),
            "{error}"
        );
    }
}

#[test]
fn is_coefficients_overflow_at_a_log_weight_of_360_unless_scaled() {
    // IS_1 = 1·e^360 and IS_2 = 2·e^361; c = −IS², so c_1 = −e^720 and c_2 = −4e^722, both
    // beyond f64 (e^709.8).
    let data = one_step_data(&[(1.0, 360.0), (2.0, 361.0)]);
    let mut out = BatchCoefficients::default();
    match batch_gradient_coefficients(&ImportanceSampling, &data, Baseline::None, &mut out) {
        Err(Error::NonFinite {
            what: "MSE-gradient coefficient",
            trajectory: 0,
            step: 0,
            ..
        }) => {}
        other => panic!("expected an overflow at trajectory 0, got {other:?}"),
    }
    scaled_batch_gradient_coefficients(&ImportanceSampling, &data, Baseline::None, &mut out)
        .unwrap();
    assert!(
        out.log2_scale > 0 && out.log2_scale % 2 == 0,
        "{}",
        out.log2_scale
    );
    let ln_scale = out.log2_scale as f64 * std::f64::consts::LN_2;
    let true_log = |scaled: f64| (-scaled).ln() + ln_scale;
    assert!((true_log(out.coefficients[0]) - 720.0).abs() < 1e-12);
    assert!((true_log(out.coefficients[1]) - (4f64.ln() + 722.0)).abs() < 1e-12);
    // The values are not scaled: e^360 and 2e^361.
    assert!(relative_error(out.values[0], 360f64.exp()) < 1e-15);
    assert!(relative_error(out.values[1], 2.0 * 361f64.exp()) < 1e-15);
    // mean = (c_1 + c_2)/2 = −e^720 (1 + 4e²)/2, also scaled; its true value overflows.
    let mean_log = (1.0 + 4.0 * 2f64.exp()).ln() - 2f64.ln() + 720.0;
    assert!((true_log(out.mean_coefficient) - mean_log).abs() < 1e-12);
    assert!(matches!(
        out.unscaled_mean_coefficient(),
        Err(Error::NonFinite { .. })
    ));
    // A small enough scaled quantity unscales to a finite value; an overflowing one is an error
    // and leaves the buffer alone.
    // 2^−log2_scale, a subnormal number, built in two halves (2^−1044 at once would be 1/∞).
    let half = out.log2_scale / 2;
    let mut small = [2f64.powi(-half) * 2f64.powi(half - out.log2_scale)];
    out.unscale(&mut small).unwrap();
    assert_eq!(small, [1.0]);
    let mut large = [1.0, out.coefficients[0]];
    assert!(out.unscale(&mut large).is_err());
    assert_eq!(large, [1.0, out.coefficients[0]]);
}

#[test]
fn scaled_coefficients_are_the_unscaled_ones_of_smaller_weights_times_e_to_the_700() {
    // Multiplying every weight by e^350 multiplies OPE and ∂OPE/∂ℓ by e^350 and every
    // coefficient (and the leave-one-out baseline) by e^700: at log-weights 360 + δ they are
    // those at 10 + δ times e^700, up to the rounding of the weights (relative 1e-12 here).
    let build = |offset: f64| {
        let mut data = OffPolicyData::new(0.9).unwrap();
        data.push([step(1.0, offset + 0.2), step(-2.0, -0.3), step(0.5, 0.1)])
            .unwrap();
        data.push([step(3.0, offset - 0.4), step(1.0, 0.6)])
            .unwrap();
        data.push([step(-1.0, offset)]).unwrap();
        data
    };
    let (small, large) = (build(10.0), build(360.0));
    for estimator in [
        &ImportanceSampling as &dyn ope_core::UnbiasedEstimator,
        &PerDecisionImportanceSampling,
    ] {
        for baseline in [Baseline::None, Baseline::LeaveOneOut] {
            let mut reference = BatchCoefficients::default();
            batch_gradient_coefficients(estimator, &small, baseline, &mut reference).unwrap();
            let mut scaled = BatchCoefficients::default();
            scaled_batch_gradient_coefficients(estimator, &large, baseline, &mut scaled).unwrap();
            assert!(scaled.log2_scale > 0);
            let ln_scale = scaled.log2_scale as f64 * std::f64::consts::LN_2;
            for (s, r) in scaled.coefficients.iter().zip(&reference.coefficients) {
                assert!(s.signum() == r.signum(), "{s} vs {r}");
                let log_ratio = (s / r).ln() + ln_scale;
                assert!(
                    (log_ratio - 700.0).abs() < 1e-12 * 700.0,
                    "{}: {log_ratio}",
                    estimator.name()
                );
            }
        }
    }
}

#[test]
fn coefficients_that_fit_are_the_same_bits_with_or_without_scaling() {
    let data = one_step_data(&[(1.0, 0.3), (2.0, -0.2), (-1.0, 1.5)]);
    for baseline in [
        Baseline::None,
        Baseline::Constant(-1.5),
        Baseline::LeaveOneOut,
    ] {
        let mut plain = BatchCoefficients::default();
        batch_gradient_coefficients(&ImportanceSampling, &data, baseline, &mut plain).unwrap();
        let mut scaled = BatchCoefficients::default();
        scaled_batch_gradient_coefficients(&ImportanceSampling, &data, baseline, &mut scaled)
            .unwrap();
        assert_eq!(plain, scaled);
        assert_eq!(scaled.log2_scale, 0);
        assert_eq!(scaled.scale_factor(), 1.0);
    }
}
