//! Bad input to the continuous value models gives errors naming the problem and records
//! nothing; the standardisation is the one documented; the models round-trip through serde and
//! reject inconsistent saved files.

use ope_core::{Step, Trajectory, ValueModel};
use ope_models::{
    Error, ObservationScaling, RidgeActionValueModel, RidgeStateValueModel, Standardisation,
    ValueRegressionConfig,
};
use ope_policies::{GaussianMlp, MlpConfig};

type Observation = Vec<f64>;
type Action = Vec<f64>;

fn step(observation: &[f64], action: f64, reward: f64) -> Step<Observation, Action> {
    Step {
        observation: observation.to_vec(),
        action: vec![action],
        reward,
        behavior_log_prob: 0.0,
    }
}

/// Horizon 2, 2-D observations: three trajectories, one of them terminating after one step.
fn batch() -> Vec<Trajectory<Observation, Action>> {
    vec![
        Trajectory {
            steps: vec![step(&[0.0, 1.0], 0.5, 1.0), step(&[1.0, 1.0], -0.5, 2.0)],
            final_observation: Some(vec![2.0, 1.0]),
            terminated: false,
        },
        Trajectory {
            steps: vec![step(&[2.0, 1.0], 0.1, -1.0)],
            final_observation: Some(vec![3.0, 1.0]),
            terminated: true,
        },
        Trajectory {
            steps: vec![step(&[-1.0, 3.0], 0.0, 0.0), step(&[0.0, 5.0], 1.0, 4.0)],
            final_observation: None,
            terminated: false,
        },
    ]
}

fn config() -> ValueRegressionConfig {
    ValueRegressionConfig::new(2, 2, 0.9).with_fourier_features(4, 1.0)
}

fn policy() -> GaussianMlp {
    let config = MlpConfig::new(2, 1).with_hidden_sizes(vec![]);
    GaussianMlp::from_parameters(config, vec![0.5, -0.25, 0.1, 0.0]).unwrap()
}

fn invalid_parameter(result: Result<impl std::fmt::Debug, Error>) -> &'static str {
    match result {
        Err(Error::InvalidParameter { name, .. }) => name,
        other => panic!("expected an invalid parameter, got {other:?}"),
    }
}

#[test]
fn invalid_configurations_name_their_field() {
    let cases: [(ValueRegressionConfig, &str); 9] = [
        (ValueRegressionConfig::new(0, 2, 0.9), "observation_dim"),
        (ValueRegressionConfig::new(2, 0, 0.9), "horizon"),
        (ValueRegressionConfig::new(2, 2, 1.5), "discount"),
        (config().with_fourier_features(4, 0.0), "bandwidth"),
        (config().with_fourier_features(4, f64::NAN), "bandwidth"),
        (config().with_time_knots(0), "n_time_knots"),
        (config().with_time_knots(3), "n_time_knots"),
        (config().with_ridge(-1.0), "ridge"),
        (
            config().with_scaling(ObservationScaling::Fixed(Standardisation {
                offset: vec![0.0, 0.0],
                scale: vec![1.0, 0.0],
            })),
            "scaling",
        ),
    ];
    for (config, field) in cases {
        assert_eq!(
            invalid_parameter(RidgeStateValueModel::new(config.clone())),
            field
        );
        assert_eq!(
            invalid_parameter(RidgeActionValueModel::new(config, policy())),
            field
        );
    }
    let wrong_length = ObservationScaling::Fixed(Standardisation {
        offset: vec![0.0],
        scale: vec![1.0],
    });
    assert_eq!(
        invalid_parameter(RidgeStateValueModel::new(
            config().with_scaling(wrong_length)
        )),
        "scaling"
    );
    // A policy reading 3-D observations for a 2-D model.
    let three =
        GaussianMlp::from_parameters(MlpConfig::new(3, 1).with_hidden_sizes(vec![]), vec![0.0; 5])
            .unwrap();
    assert_eq!(
        invalid_parameter(RidgeActionValueModel::new(config(), three)),
        "policy"
    );
    // Defaults for a short horizon stay valid: m = min(5, L).
    assert_eq!(ValueRegressionConfig::new(2, 2, 0.9).n_time_knots, 2);
}

/// The error of adding `batch()` changed by `spoil` to a fresh model, checking that nothing was
/// recorded.
fn batch_error(
    spoil: impl Fn(&mut Vec<Trajectory<Observation, Action>>),
    action_model: bool,
) -> (usize, Option<usize>, String) {
    let mut batch = batch();
    spoil(&mut batch);
    let result = if action_model {
        let mut model = RidgeActionValueModel::new(config(), policy()).unwrap();
        let before = model.clone();
        let result = model.add_batch(&batch);
        assert_eq!(model, before, "nothing recorded");
        result
    } else {
        let mut model = RidgeStateValueModel::new(config()).unwrap();
        let before = model.clone();
        let result = model.add_batch(&batch);
        assert_eq!(model, before, "nothing recorded");
        assert!(model.standardisation().is_none());
        result
    };
    match result {
        Err(Error::InvalidTrajectory {
            trajectory,
            step,
            reason,
        }) => (trajectory, step, reason),
        other => panic!("expected an invalid trajectory, got {other:?}"),
    }
}

#[test]
fn bad_trajectories_are_rejected_whole_with_their_index() {
    for action_model in [false, true] {
        let too_long = batch_error(
            |b| b[2].steps.push(step(&[0.0, 0.0], 0.0, 0.0)),
            action_model,
        );
        assert_eq!((too_long.0, too_long.1), (2, None));
        assert!(
            too_long.2.contains("more than the horizon 2"),
            "{}",
            too_long.2
        );
        let incomplete = batch_error(|b| b[1].terminated = false, action_model);
        assert_eq!((incomplete.0, incomplete.1), (1, None));
        assert!(
            incomplete.2.contains("without terminating"),
            "{}",
            incomplete.2
        );
        let reward = batch_error(|b| b[2].steps[1].reward = f64::NAN, action_model);
        assert_eq!((reward.0, reward.1), (2, Some(1)));
        assert!(reward.2.contains("reward"), "{}", reward.2);
        let observation = batch_error(
            |b| b[0].steps[1].observation[1] = f64::INFINITY,
            action_model,
        );
        assert_eq!((observation.0, observation.1), (0, Some(1)));
        assert!(observation.2.contains("component 1"), "{}", observation.2);
        let dimension = batch_error(|b| b[2].steps[0].observation.push(0.0), action_model);
        assert_eq!((dimension.0, dimension.1), (2, Some(0)));
        assert!(dimension.2.contains("3 components"), "{}", dimension.2);
    }
    // Actions matter to the action-value model only.
    let action = batch_error(|b| b[0].steps[0].action.push(1.0), true);
    assert_eq!((action.0, action.1), (0, Some(0)));
    assert!(action.2.contains("2 components"), "{}", action.2);
    let action = batch_error(|b| b[1].steps[0].action[0] = f64::NAN, true);
    assert_eq!((action.0, action.1), (1, Some(0)));
    let mut batch = batch();
    batch[0].steps[0].action = vec![];
    let mut model = RidgeStateValueModel::new(config()).unwrap();
    model.add_batch(&batch).unwrap();
}

#[test]
fn the_first_non_empty_batch_fixes_the_standardisation() {
    let mut model = RidgeStateValueModel::new(config()).unwrap();
    model.add_batch::<Observation, Action>(&[]).unwrap();
    assert!(model.standardisation().is_none());
    model.add_batch(&batch()).unwrap();
    // The five step observations (0,1), (1,1), (2,1), (−1,3), (0,5): means 0.4 and 2.2,
    // population variances (0.16 + 0.36 + 2.56 + 1.96 + 0.16)/5 = 1.04 and
    // (1.44·3 + 0.64 + 7.84)/5 = 2.56.
    let standardisation = model.standardisation().unwrap().clone();
    let close = |a: &[f64], b: &[f64]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-12);
    assert!(
        close(&standardisation.offset, &[0.4, 2.2]),
        "{standardisation:?}"
    );
    assert!(
        close(&standardisation.scale, &[1.04f64.sqrt(), 1.6]),
        "{standardisation:?}"
    );
    // Later batches do not move it.
    let mut other = batch();
    for step in other.iter_mut().flat_map(|h| h.steps.iter_mut()) {
        step.observation[0] += 100.0;
    }
    model.add_batch(&other).unwrap();
    assert_eq!(model.standardisation(), Some(&standardisation));
    // A fixed one is used as given, before any data.
    let fixed = Standardisation {
        offset: vec![1.0, -1.0],
        scale: vec![2.0, 0.5],
    };
    let model =
        RidgeStateValueModel::new(config().with_scaling(ObservationScaling::Fixed(fixed.clone())))
            .unwrap();
    assert_eq!(model.standardisation(), Some(&fixed));
}

#[test]
fn values_are_zero_before_the_first_refit_at_no_steps_left_and_beyond_the_horizon() {
    let mut model = RidgeActionValueModel::new(config(), policy()).unwrap();
    let o = vec![0.3, 1.0];
    // A refit without data: no standardisation yet, still zero.
    model.refit().unwrap();
    assert_eq!(
        ValueModel::<Observation, Action>::state_value(&model, &o, 2),
        0.0
    );
    model.add_batch(&batch()).unwrap();
    assert_eq!(model.action_value(&o, &[0.2], 2), 0.0);
    model.refit().unwrap();
    assert_ne!(model.action_value(&o, &[0.2], 2), 0.0);
    for k in [0, 3, 100] {
        assert_eq!(model.value(&o, k), 0.0);
        assert_eq!(model.action_value(&o, &[0.2], k), 0.0);
    }
}

#[test]
fn models_round_trip_through_serde_and_reject_inconsistent_files() {
    let mut state = RidgeStateValueModel::new(config()).unwrap();
    let mut action = RidgeActionValueModel::new(config(), policy()).unwrap();
    let o = vec![0.3, 1.0];
    for stage in 0..3 {
        if stage == 1 {
            state.add_batch(&batch()).unwrap();
            action.add_batch(&batch()).unwrap();
        } else if stage == 2 {
            state.refit().unwrap();
            action.refit().unwrap();
        }
        let read: RidgeStateValueModel =
            serde_json::from_str(&serde_json::to_string(&state).unwrap()).unwrap();
        assert_eq!(read, state);
        assert_eq!(read.value(&o, 2).to_bits(), state.value(&o, 2).to_bits());
        let read: RidgeActionValueModel =
            serde_json::from_str(&serde_json::to_string(&action).unwrap()).unwrap();
        assert_eq!(read, action);
        assert_eq!(
            read.action_value(&o, &[0.4], 2).to_bits(),
            action.action_value(&o, &[0.4], 2).to_bits()
        );
    }
    assert!(state.value(&o, 2) != 0.0);

    let json = serde_json::to_value(&state).unwrap();
    let read_back = |edit: &dyn Fn(&mut serde_json::Value)| {
        let mut value = json.clone();
        edit(&mut value);
        serde_json::from_value::<RidgeStateValueModel>(value)
            .unwrap_err()
            .to_string()
    };
    let error = read_back(&|v| {
        v["coefficients"].as_array_mut().unwrap().pop();
    });
    assert!(error.contains("`coefficients` has"), "{error}");
    let error = read_back(&|v| {
        v["statistics"]["gram"].as_array_mut().unwrap().pop();
    });
    assert!(error.contains("statistics `gram`"), "{error}");
    let error = read_back(&|v| v["standardisation"]["scale"][0] = (-1.0).into());
    assert!(error.contains("scale 0"), "{error}");
    let error = read_back(&|v| v["standardisation"] = serde_json::Value::Null);
    assert!(error.contains("no `standardisation`"), "{error}");
    let error = read_back(&|v| v["config"]["bandwidth"] = 0.0.into());
    assert!(error.contains("bandwidth"), "{error}");
    let error = read_back(&|v| v["statistics"]["width"] = 3.into());
    assert!(error.contains("rows of 3 features"), "{error}");
    let error = read_back(&|v| v["surplus"] = 1.into());
    assert!(error.contains("unknown field"), "{error}");
    // One model's file is not the other's.
    assert!(serde_json::from_value::<RidgeActionValueModel>(json.clone()).is_err());
    let action_json = serde_json::to_value(&action).unwrap();
    assert!(serde_json::from_value::<RidgeStateValueModel>(action_json.clone()).is_err());
    // An action model whose statistics were made for another basis or policy.
    let mut value = action_json;
    value["regression"]["config"]["advantage_basis"] = "affine".into();
    let error = serde_json::from_value::<RidgeActionValueModel>(value)
        .unwrap_err()
        .to_string();
    assert!(error.contains("rows of"), "{error}");
}
