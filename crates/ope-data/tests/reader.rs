//! The JSON Lines reader: hand-computed estimates from good files, and one row per kind of bad
//! input, each asserting the error names the line (1-based), the step and the field.

use ope_core::Estimator;
use ope_data::{Error, LoggedData, LoggedValue, MAX_LINE_BYTES, Shape};

const STEP: &str =
    r#"{"state": 0, "action": 1, "reward": 1.0, "behavior_prob": 0.5, "target_prob": 0.5}"#;

/// A file whose line 1 is a good trajectory and whose line 2 has the step `step`.
fn second_line(step: &str) -> String {
    format!("{{\"steps\": [{STEP}]}}\n{{\"steps\": [{STEP}, {step}]}}\n")
}

fn read(text: &str) -> ope_data::Result<LoggedData> {
    LoggedData::read(text.as_bytes())
}

#[test]
fn estimates_match_the_hand_computation() {
    // Line 1: ratios 2 and 0.5, return 3, IS = 3 · 1 = 3. Line 2: ratio 1, IS = 3.
    let text = concat!(
        r#"{"steps": [{"state": 0, "action": 1, "reward": 1.0, "behavior_prob": 0.5, "target_prob": 1.0, "v_hat": 1.0, "q_hat": 2.0}, "#,
        r#"{"state": 1, "action": 0, "reward": 2.0, "behavior_prob": 0.5, "target_prob": 0.25, "v_hat": 0.5, "q_hat": 1.0}]}"#,
        "\n\n",
        r#"{"steps": [{"state": 2, "action": 1, "reward": 3.0, "behavior_log_prob": -1.0, "target_log_prob": -1.0, "v_hat": 2.0, "q_hat": 2.0}]}"#,
        "\n"
    );
    let data = read(text).unwrap();
    assert_eq!((data.len(), data.line(0), data.line(1)), (2, 1, 3));
    let is = data.estimate(Estimator::Is, 1.0).unwrap();
    assert_eq!((is.value, is.std_error), (3.0, Some(0.0)));
    // DR, γ = 1: line 1: δ0 = 1 − 2 + 0.5 = −0.5, δ1 = 2 − 1 = 1, DR = 1 + 2·(−0.5) + 1·1 = 1;
    // line 3: 2 + (3 − 2) = 3. Mean 2, standard error 1.
    let dr = data.estimate(Estimator::Dr, 1.0).unwrap();
    assert_eq!((dr.value, dr.std_error), (2.0, Some(1.0)));
    // PDIS with γ = 0.5: line 1: 2·1 + 0.5·(2·0.5)·2 = 3; line 3: 3. MC: (1 + 0.5·2 + 3) / 2.
    assert_eq!(data.estimate(Estimator::Pdis, 0.5).unwrap().value, 3.0);
    assert_eq!(data.estimate(Estimator::Mc, 0.5).unwrap().value, 2.5);
    // WIS: weights 1 and 1, returns 3 and 3.
    let wis = data.estimate(Estimator::Wis, 1.0).unwrap();
    assert_eq!((wis.value, wis.std_error), (3.0, None));
}

#[test]
fn monte_carlo_needs_only_rewards() {
    let data =
        read("{\"steps\": [{\"reward\": 1}, {\"reward\": 2}]}\n{\"steps\": [{\"reward\": -1}]}\n")
            .unwrap();
    let mc = data.estimate(Estimator::Mc, 1.0).unwrap();
    assert_eq!(mc.value, 1.0); // (3 + (−1)) / 2
    assert_eq!(mc.std_error, Some(2.0)); // sample sd 2√2, over √2
    let error = data.estimate(Estimator::Is, 1.0).unwrap_err();
    assert_eq!(
        error.to_string(),
        "line 1, steps[0]: field \"target_prob\" is missing (give \"target_prob\" or \
         \"target_log_prob\"), and IS needs it"
    );
    // Huge log-weights do not stop MC, which never reads them; IS refuses them, on the
    // 1-based line of the trajectory.
    let heavy = format!(
        "{{\"steps\": [{STEP}]}}\n{{\"steps\": [{}]}}\n",
        [r#"{"state": 0, "action": 0, "reward": 1, "behavior_log_prob": -400, "target_log_prob": 0}"#; 2].join(", ")
    );
    let data = read(&heavy).unwrap();
    assert_eq!(data.estimate(Estimator::Mc, 1.0).unwrap().value, 1.5);
    let error = data.estimate(Estimator::Is, 1.0).unwrap_err();
    assert!(
        matches!(error, Error::WeightOverflow { at, .. } if at.line == 2 && at.step == Some(1)),
        "{error}"
    );
    assert!(
        error.to_string().starts_with(
            "line 2, steps[1]: the cumulative log importance weight reaches 800.000, above the \
             limit 700"
        ),
        "{error}"
    );
}

#[test]
fn an_empty_trajectory_is_an_episode_with_return_zero() {
    // Documented as accepted, the same as OffPolicyData::push: return 0, weight 1.
    let data = read(&format!("{{\"steps\": []}}\n{{\"steps\": [{STEP}]}}\n")).unwrap();
    assert_eq!(data.trajectories()[0].steps.len(), 0);
    // IS: (0 + 1·1) / 2; WIS: (1·0 + 1·1) / (1 + 1).
    assert_eq!(data.estimate(Estimator::Is, 1.0).unwrap().value, 0.5);
    assert_eq!(data.estimate(Estimator::Wis, 1.0).unwrap().value, 0.5);
}

#[test]
fn a_byte_order_mark_and_crlf_are_accepted() {
    let text = format!("\u{feff}{{\"steps\": [{STEP}]}}\r\n{{\"steps\": [{STEP}]}}\r\n");
    assert_eq!(read(&text).unwrap().len(), 2);
    let late = format!("{{\"steps\": [{STEP}]}}\n\u{feff}{{\"steps\": [{STEP}]}}\n");
    assert_eq!(
        read(&late).unwrap_err().to_string(),
        "line 2: starts with a byte-order mark (U+FEFF): only the first line of a file may"
    );
}

#[test]
fn the_shapes_of_states_and_actions_are_recorded() {
    let data = read(
        r#"{"steps": [{"state": [0.5, -1], "action": [0.1], "reward": 3.0}], "final_state": [1, 2]}"#,
    )
    .unwrap();
    assert_eq!(data.state_shape(), Some(Shape::Continuous(2)));
    assert_eq!(data.action_shape(), Some(Shape::Continuous(1)));
    let trajectory = &data.trajectories()[0];
    assert_eq!(
        trajectory.final_state,
        Some(LoggedValue::Continuous(vec![1.0, 2.0]))
    );
    assert!(!trajectory.terminated);
}

/// Every row: a file, the estimator, and the exact start of the message.
#[test]
fn bad_input_names_the_line_step_and_field() {
    let long_float = "0.".to_owned() + &"1".repeat(60);
    let cases: Vec<(&str, String, Estimator, &str)> = vec![
        (
            "invalid JSON",
            format!("{{\"steps\": [{STEP}]}}\n{{\"steps\": [\n"),
            Estimator::Is,
            "line 2: not valid JSON: EOF while parsing a list (column 11)",
        ),
        (
            "not an object",
            "[1, 2]\n".into(),
            Estimator::Is,
            "line 1: expected a JSON object such as {\"steps\": [...]}, got an array ([1,2])",
        ),
        (
            "missing steps",
            "{}\n".into(),
            Estimator::Mc,
            "line 1: field \"steps\" is missing",
        ),
        (
            "steps not an array",
            "{\"steps\": 3}\n".into(),
            Estimator::Mc,
            "line 1: field \"steps\" must be an array of steps, got a number (3)",
        ),
        (
            "a step not an object",
            "{\"steps\": [3]}\n".into(),
            Estimator::Mc,
            "line 1, steps[0]: expected a JSON object, got a number (3)",
        ),
        (
            "missing reward",
            second_line(r#"{"state": 0, "action": 1}"#),
            Estimator::Mc,
            "line 2, steps[1]: field \"reward\" is missing",
        ),
        (
            "reward a string",
            second_line(r#"{"state": 0, "action": 1, "reward": "NaN"}"#),
            Estimator::Mc,
            "line 2, steps[1]: field \"reward\" must be a number, got a string (\"NaN\")",
        ),
        (
            "reward too large",
            second_line(r#"{"state": 0, "action": 1, "reward": 1e999}"#),
            Estimator::Mc,
            "line 2: field \"reward\" is not a finite number (too large for a 64-bit float",
        ),
        (
            "a float discrete state",
            second_line(r#"{"state": 1.0, "action": 1, "reward": 1}"#),
            Estimator::Mc,
            "line 2, steps[1]: field \"state\" is 1.0, not an integer",
        ),
        (
            "a negative discrete action",
            second_line(r#"{"state": 0, "action": -1, "reward": 1}"#),
            Estimator::Mc,
            "line 2, steps[1]: field \"action\" is -1, a negative number",
        ),
        (
            "an empty action",
            second_line(r#"{"state": 0, "action": [], "reward": 1}"#),
            Estimator::Mc,
            "line 2, steps[1]: field \"action\" is empty",
        ),
        (
            "a string state",
            second_line(r#"{"state": "s0", "action": 1, "reward": 1}"#),
            Estimator::Mc,
            "line 2, steps[1]: field \"state\" is a string (\"s0\")",
        ),
        (
            "an array of arrays",
            second_line(r#"{"state": [[1]], "action": 1, "reward": 1}"#),
            Estimator::Mc,
            "line 2, steps[1]: field \"state\" has an array ([1]) at index 0",
        ),
        (
            "discrete then continuous in one trajectory",
            second_line(r#"{"state": [0.5], "action": 1, "reward": 1}"#),
            Estimator::Mc,
            "line 2, steps[1]: field \"state\" is continuous of dimension 1, but line 1, \
             steps[0] gives one that is discrete (an integer)",
        ),
        (
            "continuous then discrete across lines",
            concat!(
                r#"{"steps": [{"state": [0.5], "action": [1], "reward": 1}]}"#,
                "\n",
                r#"{"steps": [{"state": [0.5], "action": 2, "reward": 1}]}"#
            )
            .into(),
            Estimator::Mc,
            "line 2, steps[0]: field \"action\" is discrete (an integer), but line 1, steps[0] \
             gives one that is continuous of dimension 1",
        ),
        (
            "a dimension that changes",
            concat!(
                r#"{"steps": [{"state": [0.5, 1], "action": [1], "reward": 1}, "#,
                r#"{"state": [0.5, 1, 2], "action": [1], "reward": 1}]}"#
            )
            .into(),
            Estimator::Mc,
            "line 1, steps[1]: field \"state\" is continuous of dimension 3, but line 1, \
             steps[0] gives one that is continuous of dimension 2",
        ),
        (
            "a final state of another shape",
            format!("{{\"steps\": [{STEP}], \"final_state\": [1.0]}}\n"),
            Estimator::Mc,
            "line 1: field \"final_state\" is continuous of dimension 1, but line 1, steps[0] \
             gives one that is discrete (an integer)",
        ),
        (
            "a state on some steps only",
            second_line(r#"{"action": 1, "reward": 1}"#),
            Estimator::Mc,
            "line 2, steps[1]: field \"state\" is missing, but line 1, steps[0] gives one: \
             give it on every step or on none",
        ),
        (
            "a duplicate key in a step",
            second_line(r#"{"state": 0, "action": 1, "reward": 1, "reward": 2}"#),
            Estimator::Mc,
            "line 2: duplicate key \"reward\" (column",
        ),
        (
            "a duplicate key in a line",
            format!("{{\"steps\": [{STEP}], \"steps\": []}}\n"),
            Estimator::Mc,
            "line 1: duplicate key \"steps\" (column",
        ),
        (
            "an unknown step field",
            second_line(r#"{"state": 0, "action": 1, "reward": 1, "behaviour_prob": 0.5}"#),
            Estimator::Mc,
            "line 2, steps[1]: unknown field \"behaviour_prob\" (a step holds only \"state\"",
        ),
        (
            "an unknown line field",
            format!("{{\"steps\": [{STEP}], \"id\": 7}}\n"),
            Estimator::Mc,
            "line 1: unknown field \"id\" (a line holds only \"steps\", \"final_state\", \
             \"final_observation\", \"terminated\")",
        ),
        (
            "terminated not a boolean",
            format!("{{\"steps\": [{STEP}], \"terminated\": 1}}\n"),
            Estimator::Mc,
            "line 1: field \"terminated\" must be true or false, got a number (1)",
        ),
        (
            "a behavior probability of 0",
            second_line(
                r#"{"state": 0, "action": 1, "reward": 1, "behavior_prob": 0, "target_prob": 0.5}"#,
            ),
            Estimator::Mc,
            "line 2, steps[1]: field \"behavior_prob\" must lie in (0, 1], got 0",
        ),
        (
            "a target probability above 1",
            second_line(
                r#"{"state": 0, "action": 1, "reward": 1, "behavior_prob": 0.5, "target_prob": 1.5}"#,
            ),
            Estimator::Is,
            "line 2, steps[1]: field \"target_prob\" must lie in [0, 1], got 1.5",
        ),
        (
            "both forms of a probability",
            second_line(
                r#"{"state": 0, "action": 1, "reward": 1, "behavior_prob": 0.5, "behavior_log_prob": -0.7, "target_prob": 1}"#,
            ),
            Estimator::Is,
            "line 2, steps[1]: field \"behavior_prob\" and \"behavior_log_prob\" are both given",
        ),
        (
            "a log-probability above 0 for a discrete action",
            second_line(
                r#"{"state": 0, "action": 1, "reward": 1, "behavior_log_prob": 0.5, "target_prob": 1}"#,
            ),
            Estimator::Is,
            "line 2, steps[1]: field \"behavior_log_prob\" is 0.5, above 0: the probability of \
             a discrete action cannot exceed 1",
        ),
        (
            "a log-probability too large for f64",
            second_line(
                r#"{"state": 0, "action": 1, "reward": 1, "behavior_log_prob": -1e999, "target_prob": 1}"#,
            ),
            Estimator::Is,
            "line 2: field \"behavior_log_prob\" is not a finite number",
        ),
        (
            "DR without v_hat",
            second_line(
                r#"{"state": 0, "action": 1, "reward": 1, "behavior_prob": 0.5, "target_prob": 1}"#,
            ),
            Estimator::Dr,
            "line 1, steps[0]: field \"v_hat\" is missing, and DR needs it",
        ),
        (
            "a long value is described by its kind",
            second_line(&format!(
                r#"{{"state": 0, "action": 1, "reward": "{long_float}"}}"#
            )),
            Estimator::Mc,
            "line 2, steps[1]: field \"reward\" must be a number, got a string\n",
        ),
        (
            "an empty file",
            String::new(),
            Estimator::Mc,
            "no trajectories",
        ),
        (
            "blank lines only",
            "\n \n\t\n".into(),
            Estimator::Mc,
            "no trajectories",
        ),
    ];
    for (name, text, estimator, expected) in cases {
        let error = match read(&text) {
            Err(error) => error,
            Ok(data) => data
                .estimate(estimator, 1.0)
                .expect_err(&format!("{name}: accepted")),
        };
        // A trailing newline in `expected` asks for the whole message.
        let message = error.to_string() + "\n";
        assert!(
            message.starts_with(expected),
            "{name}: {message:?} should start with {expected:?}"
        );
    }
}

#[test]
fn invalid_utf8_names_its_line() {
    let mut bytes = format!("{{\"steps\": [{STEP}]}}\n{{\"steps\": [").into_bytes();
    bytes.extend_from_slice(&[0xff, 0xfe]);
    bytes.extend_from_slice(b"]}\n");
    let error = LoggedData::read(&bytes[..]).unwrap_err();
    assert_eq!(
        error.to_string(),
        "line 2: not valid UTF-8 (invalid byte at offset 11 of the line)"
    );
}

#[test]
fn endless_input_without_line_breaks_is_refused_after_the_line_limit() {
    // `/dev/zero`: an endless stream of NUL bytes. `take` only bounds this test if the reader
    // fails to.
    let zeros = std::io::Read::take(std::io::repeat(0), 4 * MAX_LINE_BYTES as u64);
    let error = LoggedData::read(std::io::BufReader::new(zeros)).unwrap_err();
    assert!(
        matches!(error, Error::LineTooLong { line: 1, limit } if limit == MAX_LINE_BYTES),
        "{error}"
    );
    assert_eq!(
        error.to_string(),
        "line 1 is longer than 16777216 bytes (the limit of one trajectory); is this a JSON \
         Lines file?"
    );
    // A line of exactly the limit is read (and then judged as JSON).
    let mut exact = vec![b' '; MAX_LINE_BYTES];
    exact[..2].copy_from_slice(b"{}");
    let error = LoggedData::read(&exact[..]).unwrap_err();
    assert_eq!(error.to_string(), "line 1: field \"steps\" is missing");
}

#[test]
fn an_overflowing_standard_error_is_an_error_not_infinity() {
    // Per-trajectory values ±1e200: finite, but their variance (1e400) is not.
    let text = "{\"steps\": [{\"reward\": 1e200}]}\n{\"steps\": [{\"reward\": -1e200}]}\n";
    let error = read(text)
        .unwrap()
        .estimate(Estimator::Mc, 1.0)
        .unwrap_err();
    assert!(matches!(error, Error::NotFinite { .. }), "{error}");
    assert!(
        error
            .to_string()
            .starts_with("the standard error of the MC estimate is not finite (inf)"),
        "{error}"
    );
    // A trajectory's own value overflowing names its line.
    let text =
        "{\"steps\": [{\"reward\": 1}]}\n{\"steps\": [{\"reward\": 1e308}, {\"reward\": 1e308}]}\n";
    let error = read(text)
        .unwrap()
        .estimate(Estimator::Mc, 1.0)
        .unwrap_err();
    assert!(
        error
            .to_string()
            .starts_with("the MC value of the trajectory on line 2 is not finite (inf)"),
        "{error}"
    );
}

#[test]
fn a_discount_outside_the_unit_interval_is_refused() {
    let data = read(&format!("{{\"steps\": [{STEP}]}}\n")).unwrap();
    let error = data.estimate(Estimator::Is, -0.5).unwrap_err();
    assert_eq!(
        error.to_string(),
        "invalid discount: must lie in [0, 1], got -0.5"
    );
}
