//! Columnar data: the same trajectories as the JSON Lines reader builds, and every malformed
//! input refused with a message naming the column and the row.

use ope_core::Estimator;
use ope_data::{Columns, Error, LoggedData, ValueColumn};

const EPISODE: [i64; 5] = [4, 4, 4, 0, 0];
const REWARD: [f64; 5] = [1.0, -0.5, 2.25, 3.0, 0.1];
const BEHAVIOR: [f64; 5] = [-0.7, -1.2, -0.3, -0.9, -0.05];
const TARGET: [f64; 5] = [-0.2, -2.0, f64::NEG_INFINITY, -0.4, -0.6];
const V_HAT: [f64; 5] = [0.5, 1.5, -1.0, 2.0, 0.25];
const Q_HAT: [f64; 5] = [0.75, 1.0, -2.0, 1.5, 0.3];
const STATE: [f64; 10] = [0.0, 1.0, 0.5, -0.5, 1.5, 2.0, -1.0, 0.0, 0.25, 0.75];
const ACTION: [i64; 5] = [1, 0, 2, 1, 1];

fn columns() -> Columns<'static> {
    Columns {
        episode: Some(&EPISODE),
        reward: Some(&REWARD),
        behavior_log_prob: Some(&BEHAVIOR),
        target_log_prob: Some(&TARGET),
        v_hat: Some(&V_HAT),
        q_hat: Some(&Q_HAT),
        state: Some(ValueColumn::Continuous {
            values: &STATE,
            dim: 2,
        }),
        action: Some(ValueColumn::Discrete(&ACTION)),
    }
}

/// The same five steps as two JSON lines, written by hand from the constants above.
fn jsonl() -> String {
    let step = |r: usize| {
        let target = if TARGET[r].is_finite() {
            format!("\"target_log_prob\": {:?}", TARGET[r])
        } else {
            "\"target_prob\": 0".to_owned()
        };
        format!(
            "{{\"state\": [{:?}, {:?}], \"action\": {}, \"reward\": {:?}, \"behavior_log_prob\": \
             {:?}, {target}, \"v_hat\": {:?}, \"q_hat\": {:?}}}",
            STATE[2 * r],
            STATE[2 * r + 1],
            ACTION[r],
            REWARD[r],
            BEHAVIOR[r],
            V_HAT[r],
            Q_HAT[r]
        )
    };
    let line = |rows: std::ops::Range<usize>| {
        format!(
            "{{\"steps\": [{}]}}\n",
            rows.map(step).collect::<Vec<_>>().join(", ")
        )
    };
    line(0..3) + &line(3..5)
}

#[test]
fn columns_give_the_trajectories_and_estimates_of_json_lines() {
    let from_columns = LoggedData::from_columns(&columns()).unwrap();
    let from_lines = LoggedData::read(jsonl().as_bytes()).unwrap();
    assert_eq!(from_columns.trajectories(), from_lines.trajectories());
    for estimator in Estimator::ALL {
        let a = from_columns.estimate(estimator, 0.9).unwrap();
        let b = from_lines.estimate(estimator, 0.9).unwrap();
        assert_eq!(a.value.to_bits(), b.value.to_bits(), "{}", estimator.name());
        assert_eq!(a.std_error.map(f64::to_bits), b.std_error.map(f64::to_bits));
    }
    // MC by hand: episode 4 returns 1 - 0.5 + 2.25 = 2.75, episode 0 returns 3.1.
    let mc = from_columns.estimate(Estimator::Mc, 1.0).unwrap().value;
    assert!((mc - (2.75 + 3.1) / 2.0).abs() < 1e-12);
}

fn message(columns: Columns<'_>) -> String {
    LoggedData::from_columns(&columns).unwrap_err().to_string()
}

#[test]
fn malformed_columns_are_refused_naming_column_and_row() {
    let short = [1.0; 4];
    assert_eq!(
        message(Columns {
            v_hat: Some(&short),
            ..columns()
        }),
        "column \"v_hat\" has 4 rows, but column \"episode\" has 5: every column has one row per \
         step"
    );
    assert!(
        message(Columns {
            reward: None,
            ..columns()
        })
        .starts_with("column \"reward\" is missing")
    );
    assert!(
        message(Columns {
            episode: None,
            ..Columns::default()
        })
        .starts_with("column \"episode\" is missing")
    );
    assert!(
        message(Columns {
            episode: Some(&[]),
            reward: Some(&[]),
            ..Columns::default()
        })
        .starts_with("column \"episode\" has no rows")
    );
    let mut reward = REWARD;
    reward[4] = f64::INFINITY;
    assert_eq!(
        message(Columns {
            reward: Some(&reward),
            ..columns()
        }),
        "row 4 (episode 0, step 1): column \"reward\" is not finite (inf)"
    );
    let mut state = STATE;
    state[5] = f64::NAN;
    assert!(
        message(Columns {
            state: Some(ValueColumn::Continuous {
                values: &state,
                dim: 2
            }),
            ..columns()
        })
        .starts_with(
            "row 2 (episode 4, step 2): column \"state\" has a coordinate that is not finite"
        )
    );
    let mut action = ACTION;
    action[3] = -1;
    assert!(
        message(Columns {
            action: Some(ValueColumn::Discrete(&action)),
            ..columns()
        })
        .starts_with("row 3 (episode 0, step 0): column \"action\" is -1, a negative number")
    );
    let mut behavior = BEHAVIOR;
    behavior[1] = 0.5;
    assert!(
        message(Columns {
            behavior_log_prob: Some(&behavior),
            ..columns()
        })
        .starts_with("row 1 (episode 4, step 1): column \"behavior_log_prob\" is 0.5, above 0")
    );
    let episode = [4, 4, 0, 0, 4];
    assert_eq!(
        message(Columns {
            episode: Some(&episode),
            ..columns()
        }),
        "column \"episode\" has episode 4 again at row 4, but its rows ended at row 1: the rows \
         of an episode must be contiguous and in step order"
    );
    assert!(
        message(Columns {
            state: Some(ValueColumn::Continuous {
                values: &STATE[..9],
                dim: 2
            }),
            ..columns()
        })
        .starts_with("column \"state\" has a length that is not a whole number of rows")
    );
}

#[test]
fn an_estimator_names_the_column_it_lacks() {
    let columns = Columns {
        q_hat: None,
        ..columns()
    };
    columns.check_needed(Estimator::Pdis).unwrap();
    let error = columns.check_needed(Estimator::Dr).unwrap_err();
    assert!(matches!(error, Error::Column { .. }));
    assert_eq!(
        error.to_string(),
        "column \"q_hat\" is missing, and DR needs it"
    );
}
