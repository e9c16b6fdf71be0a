//! The library's trajectories and the file format agree: a `Dataset` written with its target
//! log-probabilities reads back bit for bit, the estimate from the file equals the one from
//! `OffPolicyData::from_dataset`, and in-memory data gets the checks a file gets.

use ope_core::{Dataset, Estimator, OffPolicyData, Policy, Step, Trajectory};
use ope_data::{Error, LoggedData, LoggedStep, LoggedTrajectory, LoggedValue};

/// π(a|s) over 3 actions with probabilities (s + 1 + a) / Σ, and probability 0 for action 2 in
/// state 0 (so that a weight of 0 is written and read).
struct Target;

impl Policy<usize, usize> for Target {
    type Workspace = ();

    fn workspace(&self) {}

    fn log_prob(&self, state: &usize, action: &usize, _: &mut ()) -> f64 {
        if *state == 0 && *action == 2 {
            return f64::NEG_INFINITY;
        }
        let weights: Vec<f64> = (0..3)
            .map(|a| {
                if *state == 0 && a == 2 {
                    0.0
                } else {
                    (*state + 1 + a) as f64
                }
            })
            .collect();
        (weights[*action] / weights.iter().sum::<f64>()).ln()
    }

    fn sample<R: rand::Rng + ?Sized>(&self, _: &usize, _: &mut R, _: &mut ()) -> (usize, f64) {
        unreachable!("the tests only evaluate log-probabilities")
    }
}

/// A continuous target: log-density −|a − o₀|.
struct Laplace;

impl Policy<[f64; 2], [f64; 1]> for Laplace {
    type Workspace = ();

    fn workspace(&self) {}

    fn log_prob(&self, observation: &[f64; 2], action: &[f64; 1], _: &mut ()) -> f64 {
        -(action[0] - observation[0]).abs() - 2f64.ln()
    }

    fn sample<R: rand::Rng + ?Sized>(
        &self,
        _: &[f64; 2],
        _: &mut R,
        _: &mut (),
    ) -> ([f64; 1], f64) {
        unreachable!("the tests only evaluate log-probabilities")
    }
}

fn tabular_dataset() -> Dataset<usize, usize> {
    let step = |observation, action, reward: f64| Step {
        observation,
        action,
        reward,
        behavior_log_prob: (1.0f64 / 3.0).ln(),
    };
    [
        Trajectory {
            steps: vec![step(0, 1, -1.0), step(1, 0, 0.1 + 0.2), step(2, 2, 10.0)],
            final_observation: Some(3),
            terminated: true,
        },
        Trajectory {
            steps: vec![step(0, 2, 5.0)],
            final_observation: None,
            terminated: false,
        },
        Trajectory::new(),
    ]
    .into_iter()
    .collect()
}

fn write(data: &LoggedData) -> String {
    let mut out = Vec::new();
    data.write(&mut out).unwrap();
    String::from_utf8(out).unwrap()
}

#[test]
fn a_tabular_dataset_round_trips_bit_for_bit() {
    let dataset = tabular_dataset();
    let logged = LoggedData::from_dataset(&dataset, &Target).unwrap();
    let text = write(&logged);
    assert_eq!(text.lines().count(), 3);
    // A target probability of 0 is written as such (JSON has no −∞).
    assert!(
        text.lines().nth(1).unwrap().contains("\"target_prob\":0.0"),
        "{text}"
    );
    assert_eq!(text.lines().nth(2).unwrap(), r#"{"steps":[]}"#);
    let read = LoggedData::read(text.as_bytes()).unwrap();
    assert_eq!(read, logged);
    assert_eq!(read.to_dataset::<usize, usize>().unwrap(), dataset);
    assert_eq!(write(&read), text);

    // The file's estimate is the library's, for every estimator that needs no model.
    for estimator in [
        Estimator::Mc,
        Estimator::Is,
        Estimator::Pdis,
        Estimator::Wis,
        Estimator::Wpdis,
    ] {
        let direct = estimator
            .estimate(&OffPolicyData::from_dataset(&dataset, &Target, 0.9).unwrap())
            .unwrap();
        let from_file = read.estimate(estimator, 0.9).unwrap();
        assert_eq!(from_file.value, direct.value, "{}", estimator.name());
        assert_eq!(
            from_file.std_error,
            direct.std_error,
            "{}",
            estimator.name()
        );
    }
    // IS by hand: trajectory 1 takes actions 1, 0, 2 in states 0, 1, 2 under a uniform πb;
    // trajectory 2 takes action 2 in state 0, which πe never does (weight 0); trajectory 3 is
    // empty (return 0).
    let ratio = |s: usize, a: usize| Target.log_prob(&s, &a, &mut ()).exp() * 3.0;
    let first = (-1.0 + (0.1 + 0.2) + 10.0) * ratio(0, 1) * ratio(1, 0) * ratio(2, 2);
    let expected = (first + 5.0 * 0.0 + 0.0) / 3.0;
    let is = read.estimate(Estimator::Is, 1.0).unwrap().value;
    assert!(
        (is - expected).abs() <= 1e-12 * expected.abs(),
        "{is} vs {expected}"
    );
}

#[test]
fn a_continuous_dataset_round_trips_bit_for_bit() {
    let step = |o: [f64; 2], a: f64| Step {
        observation: o,
        action: [a],
        reward: o[1] * a,
        behavior_log_prob: -0.5 * a * a - 0.5 * (2.0 * std::f64::consts::PI).ln(),
    };
    let dataset: Dataset<[f64; 2], [f64; 1]> = [Trajectory {
        steps: vec![step([0.1, -2.5e-300], 1.0 / 3.0), step([1e300, 7.0], -0.0)],
        final_observation: Some([f64::MIN_POSITIVE, -1.0]),
        terminated: false,
    }]
    .into_iter()
    .collect();
    let logged = LoggedData::from_dataset(&dataset, &Laplace).unwrap();
    let read = LoggedData::read(write(&logged).as_bytes()).unwrap();
    let back: Dataset<[f64; 2], [f64; 1]> = read.to_dataset().unwrap();
    assert_eq!(back, dataset);
    // −0.0 keeps its sign.
    assert!(back.trajectories[0].steps[1].action[0].is_sign_negative());
    // The same file as vectors.
    let as_vectors: Dataset<Vec<f64>, Vec<f64>> = read.to_dataset().unwrap();
    assert_eq!(
        as_vectors.trajectories[0].steps[0].observation,
        vec![0.1, -2.5e-300]
    );
    // ... but not as a tabular data set, nor with the wrong dimension.
    let error = read.to_dataset::<usize, usize>().unwrap_err();
    assert!(
        error.to_string().starts_with(
            "line 1, steps[0]: field \"state\" is continuous of dimension 2, which the \
             requested type usize cannot hold"
        ),
        "{error}"
    );
    assert!(read.to_dataset::<[f64; 3], [f64; 1]>().is_err());
}

#[test]
fn in_memory_data_gets_the_checks_of_a_file() {
    let step = |state: LoggedValue, reward: f64| LoggedStep {
        state: Some(state),
        action: Some(LoggedValue::Discrete(0)),
        reward,
        behavior_log_prob: Some(-1.0),
        target_log_prob: Some(-1.0),
        v_hat: None,
        q_hat: None,
    };
    let trajectory = |steps| LoggedTrajectory {
        steps,
        final_state: None,
        terminated: false,
    };
    let mut data = LoggedData::new();
    data.push(trajectory(vec![step(LoggedValue::Discrete(2), 1.0)]))
        .unwrap();
    let cases = [
        (
            step(LoggedValue::Discrete(1), f64::NAN),
            "line 2, steps[0]: field \"reward\" is not finite (NaN)",
        ),
        (
            step(LoggedValue::Continuous(vec![1.0]), 1.0),
            "line 2, steps[0]: field \"state\" is continuous of dimension 1, but line 1, \
             steps[0] gives one that is discrete (an integer)",
        ),
        (
            step(LoggedValue::Continuous(vec![]), 1.0),
            "line 2, steps[0]: field \"state\" is an empty array",
        ),
        (
            LoggedStep {
                behavior_log_prob: Some(f64::NEG_INFINITY),
                ..step(LoggedValue::Discrete(1), 1.0)
            },
            "line 2, steps[0]: field \"behavior_log_prob\" is not finite (-inf)",
        ),
        (
            LoggedStep {
                target_log_prob: Some(0.25),
                ..step(LoggedValue::Discrete(1), 1.0)
            },
            "line 2, steps[0]: field \"target_log_prob\" is 0.25, above 0",
        ),
    ];
    for (bad, expected) in cases {
        let error = data.push(trajectory(vec![bad])).unwrap_err();
        assert!(matches!(error, Error::Field { .. }), "{error}");
        assert!(
            error.to_string().starts_with(expected),
            "{error} should start with {expected}"
        );
        assert_eq!(data.len(), 1, "nothing is appended on error");
    }
    // A refused trajectory taught the layout nothing: a good discrete one still fits.
    data.push(trajectory(vec![step(LoggedValue::Discrete(1), 2.0)]))
        .unwrap();
    assert_eq!(data.line(1), 2);
}

#[test]
fn save_never_replaces_a_file() {
    let dir = std::env::temp_dir().join(format!("ope-data-save-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("logs.jsonl");
    let _ = std::fs::remove_file(&path);
    let data = LoggedData::from_dataset(&tabular_dataset(), &Target).unwrap();
    data.save(&path).unwrap();
    let before = std::fs::read(&path).unwrap();
    let error = data.save(&path).unwrap_err();
    assert!(
        error
            .to_string()
            .starts_with(&format!("cannot create {}: ", path.display())),
        "{error}"
    );
    assert_eq!(std::fs::read(&path).unwrap(), before);
    assert_eq!(LoggedData::load(&path).unwrap(), data);
    let error = LoggedData::load(&dir).unwrap_err();
    assert_eq!(
        error.to_string(),
        format!(
            "cannot read {}: Is a directory (os error 21)",
            dir.display()
        )
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn the_serde_form_of_library_trajectories_is_a_line_of_the_format() {
    // One `serde_json::to_string(&trajectory)` per line: `observation` and
    // `final_observation` (null or not) are the format's `state` and `final_state`.
    let dataset = tabular_dataset();
    let text: String = dataset
        .trajectories
        .iter()
        .map(|t| serde_json::to_string(t).unwrap() + "\n")
        .collect();
    assert!(text.contains("\"final_observation\":null"), "{text}");
    let read = LoggedData::read(text.as_bytes()).unwrap();
    assert_eq!(read.to_dataset::<usize, usize>().unwrap(), dataset);
    // MC needs nothing more: ((−1 + 0.3 + 10) + 5 + 0) / 3.
    let mc = read.estimate(Estimator::Mc, 1.0).unwrap().value;
    assert!(
        (mc - (-1.0 + (0.1 + 0.2) + 10.0 + 5.0) / 3.0).abs() < 1e-12,
        "{mc}"
    );
    // IS needs the target policy's probabilities, which a Trajectory does not hold.
    let error = read.estimate(Estimator::Is, 1.0).unwrap_err();
    assert!(
        error
            .to_string()
            .starts_with("line 1, steps[0]: field \"target_prob\" is missing"),
        "{error}"
    );
    let both = r#"{"steps": [{"state": 1, "observation": 1, "reward": 0}]}"#;
    let error = LoggedData::read(both.as_bytes()).unwrap_err();
    assert_eq!(
        error.to_string(),
        "line 1, steps[0]: field \"state\" and \"observation\" (its other name) are both given: give one"
    );
}
