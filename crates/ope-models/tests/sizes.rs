//! A model whose tables would not fit in memory is an error naming the horizon, never an
//! allocation that aborts the process (a user's own system can declare any horizon).

use ope_models::{
    MAX_TABLE_VALUES, MaximumLikelihoodConfig, MaximumLikelihoodModel, RidgeStateValueModel,
    ValueRegressionConfig,
};
use ope_policies::SoftmaxTable;

#[test]
fn a_maximum_likelihood_model_too_large_to_hold_is_refused_naming_the_horizon() {
    let table = SoftmaxTable::uniform(5, 2).unwrap();
    // (L + 1)(S + 1)A = (L + 1)·12: the largest horizon that fits is ⌊2²⁷ / 12⌋ − 1.
    let largest = MAX_TABLE_VALUES / 12 - 1;
    let fits = MaximumLikelihoodConfig::new(5, 2, 1_000, 1.0);
    assert!(MaximumLikelihoodModel::with_policy(fits, &table).is_ok());
    assert!(
        MaximumLikelihoodConfig::new(5, 2, largest, 1.0)
            .validate()
            .is_ok()
    );
    for horizon in [largest + 1, 1 << 40, usize::MAX] {
        let config = MaximumLikelihoodConfig::new(5, 2, horizon, 1.0);
        let Err(error) = MaximumLikelihoodModel::with_policy(config, &table) else {
            panic!("a horizon of {horizon} was accepted");
        };
        let error = error.to_string();
        assert!(
            error.contains("horizon") && error.contains("shorter horizon"),
            "{error}"
        );
    }
}

#[test]
fn a_ridge_model_too_large_to_hold_is_refused_naming_the_horizon() {
    // The state model's rows hold at least its 64 Fourier features (the default), so a Gram
    // matrix per steps-left count needs at least 64² · L values: 4.1 · 10⁸ for L = 10⁵, over
    // 2²⁷ ≈ 1.3 · 10⁸, while L = 50 needs a few hundred thousand.
    assert!(RidgeStateValueModel::new(ValueRegressionConfig::new(3, 50, 1.0)).is_ok());
    for horizon in [100_000, 1 << 40] {
        let Err(error) = RidgeStateValueModel::new(ValueRegressionConfig::new(3, horizon, 1.0))
        else {
            panic!("a horizon of {horizon} was accepted");
        };
        let error = error.to_string();
        assert!(
            error.contains("horizon") && error.contains("Gram matrix"),
            "{error}"
        );
    }
}
