//! The JSON Lines reader: bounded lines, UTF-8 with an optional byte-order mark, strict JSON
//! (no duplicate keys, no unknown fields) and typed fields, every error naming its line.

use std::fmt;
use std::io::{BufRead, Read};
use std::path::Path;

use serde::de::{self, Deserialize, Deserializer, MapAccess, SeqAccess, Visitor};
use serde_json::{Map, Value};

use crate::data::{LoggedData, LoggedStep, LoggedTrajectory};
use crate::error::{Error, Location, Result, field_error};
use crate::value::LoggedValue;

/// The longest line (one trajectory) the reader accepts, in bytes: 16 MiB, about 80,000 steps
/// of a 6-dimensional continuous domain. Longer lines, and input without line breaks such as
/// `/dev/zero`, are refused after reading this much.
pub const MAX_LINE_BYTES: usize = 16 * 1024 * 1024;

/// The fields of a line (`final_observation` is `ope_core::Trajectory`'s name for
/// `final_state`).
const TRAJECTORY_FIELDS: [&str; 4] = ["steps", "final_state", "final_observation", "terminated"];

/// The fields of a step (`observation` is `ope_core::Step`'s name for `state`).
const STEP_FIELDS: [&str; 10] = [
    "state",
    "observation",
    "action",
    "reward",
    "behavior_prob",
    "behavior_log_prob",
    "target_prob",
    "target_log_prob",
    "v_hat",
    "q_hat",
];

impl LoggedData {
    /// Reads JSON Lines, one trajectory per line (the format is in the crate's documentation).
    /// Blank lines are skipped; a UTF-8 byte-order mark before the first line is accepted.
    ///
    /// # Errors
    /// The first problem found, naming its line: [`Error::LineTooLong`], [`Error::NotUtf8`],
    /// [`Error::Invalid`] (not JSON, a duplicate key, an unknown field), [`Error::Field`] (a
    /// missing, mistyped or impossible value, or one inconsistent with earlier lines),
    /// [`Error::Empty`] when no line holds a trajectory, [`Error::Io`] when reading fails.
    pub fn read(reader: impl BufRead) -> Result<Self> {
        read_lines(reader, "the input")
    }

    /// [`LoggedData::read`] from the file at `path`, naming it in I/O errors.
    ///
    /// # Errors
    /// As [`LoggedData::read`].
    pub fn load(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let io_error = |cause| Error::Io {
            action: "read",
            what: path.display().to_string(),
            cause,
        };
        let file = std::fs::File::open(path).map_err(io_error)?;
        read_lines(std::io::BufReader::new(file), &path.display().to_string())
    }
}

fn read_lines(mut reader: impl BufRead, source: &str) -> Result<LoggedData> {
    let mut data = LoggedData::new();
    let mut buffer = Vec::new();
    for line in 1.. {
        buffer.clear();
        let limit = MAX_LINE_BYTES as u64 + 1;
        let n = (&mut reader)
            .take(limit)
            .read_until(b'\n', &mut buffer)
            .map_err(|cause| Error::Io {
                action: "read",
                what: source.to_owned(),
                cause,
            })?;
        if n == 0 {
            break;
        }
        if buffer.last() == Some(&b'\n') {
            buffer.pop();
            if buffer.last() == Some(&b'\r') {
                buffer.pop();
            }
        }
        if buffer.len() > MAX_LINE_BYTES {
            return Err(Error::LineTooLong {
                line,
                limit: MAX_LINE_BYTES,
            });
        }
        // UTF-16 puts a NUL byte beside every ASCII character, and starts with FF FE or FE FF.
        let utf16_mark =
            line == 1 && (buffer.starts_with(&[0xff, 0xfe]) || buffer.starts_with(&[0xfe, 0xff]));
        if utf16_mark || buffer.contains(&0) {
            return Err(Error::Utf16 { line });
        }
        let mut bytes = &buffer[..];
        if line == 1 {
            bytes = bytes.strip_prefix("\u{feff}".as_bytes()).unwrap_or(bytes);
        }
        let text = std::str::from_utf8(bytes).map_err(|e| Error::NotUtf8 {
            line,
            offset: e.valid_up_to(),
        })?;
        if text.trim().is_empty() {
            continue;
        }
        data.push_at(parse_line(text, line)?, Location::line(line))?;
    }
    if data.is_empty() {
        return Err(Error::Empty);
    }
    Ok(data)
}

/// One line's trajectory, with its fields typed (their consistency is checked by the caller).
fn parse_line(text: &str, line: usize) -> Result<LoggedTrajectory> {
    let at = Location::line(line);
    let object = match parse_json(text, line)? {
        Value::Object(object) => object,
        other => {
            return Err(Error::Invalid {
                at,
                reason: format!(
                    "expected a JSON object such as {{\"steps\": [...]}}, got {}",
                    describe(&other)
                ),
            });
        }
    };
    check_keys(&object, &TRAJECTORY_FIELDS, at, "a line")?;
    let steps = match object.get("steps") {
        None => return Err(field_error(at, "steps", "is missing")),
        Some(Value::Array(steps)) => steps,
        Some(other) => {
            return Err(field_error(
                at,
                "steps",
                format!("must be an array of steps, got {}", describe(other)),
            ));
        }
    };
    let steps = steps
        .iter()
        .enumerate()
        .map(|(t, step)| parse_step(step, Location::step(line, t)))
        .collect::<Result<Vec<_>>>()?;
    // `null` is how serde writes a Trajectory without a final observation.
    let final_state = either(&object, "final_state", "final_observation", at)?
        .filter(|(_, value)| !value.is_null())
        .map(|(field, value)| parse_value(value, at, field))
        .transpose()?;
    let terminated = match object.get("terminated") {
        None => false,
        Some(Value::Bool(terminated)) => *terminated,
        Some(other) => {
            return Err(field_error(
                at,
                "terminated",
                format!("must be true or false, got {}", describe(other)),
            ));
        }
    };
    Ok(LoggedTrajectory {
        steps,
        final_state,
        terminated,
    })
}

fn parse_step(value: &Value, at: Location) -> Result<LoggedStep> {
    let Value::Object(step) = value else {
        return Err(Error::Invalid {
            at,
            reason: format!("expected a JSON object, got {}", describe(value)),
        });
    };
    check_keys(step, &STEP_FIELDS, at, "a step")?;
    let optional = |field| {
        step.get(field)
            .map(|value| finite_number(value, at, field))
            .transpose()
    };
    Ok(LoggedStep {
        state: either(step, "state", "observation", at)?
            .map(|(field, value)| parse_value(value, at, field))
            .transpose()?,
        action: step
            .get("action")
            .map(|v| parse_value(v, at, "action"))
            .transpose()?,
        reward: match step.get("reward") {
            None => return Err(field_error(at, "reward", "is missing")),
            Some(value) => finite_number(value, at, "reward")?,
        },
        behavior_log_prob: log_prob(step, at, "behavior_prob", "behavior_log_prob")?,
        target_log_prob: log_prob(step, at, "target_prob", "target_log_prob")?,
        v_hat: optional("v_hat")?,
        q_hat: optional("q_hat")?,
    })
}

/// The value of `field` or of its other name `alias`, if either is given (both is an error).
fn either<'a>(
    object: &'a Map<String, Value>,
    field: &'static str,
    alias: &'static str,
    at: Location,
) -> Result<Option<(&'static str, &'a Value)>> {
    match (object.get(field), object.get(alias)) {
        (Some(_), Some(_)) => Err(field_error(
            at,
            field,
            format!("and \"{alias}\" (its other name) are both given: give one"),
        )),
        (Some(value), None) => Ok(Some((field, value))),
        (None, Some(value)) => Ok(Some((alias, value))),
        (None, None) => Ok(None),
    }
}

/// Refuses a key that is not one of `known`.
fn check_keys(object: &Map<String, Value>, known: &[&str], at: Location, what: &str) -> Result<()> {
    match object.keys().find(|key| !known.contains(&key.as_str())) {
        None => Ok(()),
        Some(key) => Err(Error::Invalid {
            at,
            reason: format!(
                "unknown field \"{key}\" ({what} holds only {})",
                known
                    .iter()
                    .map(|k| format!("\"{k}\""))
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        }),
    }
}

/// A state or action: a non-negative integer, or a non-empty array of finite numbers.
fn parse_value(value: &Value, at: Location, field: &'static str) -> Result<LoggedValue> {
    let expected = "a discrete value is a non-negative integer and a continuous one a non-empty \
                    array of numbers";
    match value {
        Value::Number(number) => {
            if let Some(index) = number.as_u64() {
                usize::try_from(index)
                    .map(LoggedValue::Discrete)
                    .map_err(|_| field_error(at, field, format!("is {index}, too large an index")))
            } else if number.is_i64() {
                Err(field_error(
                    at,
                    field,
                    format!("is {number}, a negative number: {expected}"),
                ))
            } else {
                Err(field_error(
                    at,
                    field,
                    format!("is {number}, not an integer: {expected}"),
                ))
            }
        }
        Value::Array(items) => {
            if items.is_empty() {
                return Err(field_error(at, field, format!("is empty: {expected}")));
            }
            items
                .iter()
                .enumerate()
                .map(|(i, item)| {
                    item.as_f64().ok_or_else(|| {
                        field_error(
                            at,
                            field,
                            format!("has {} at index {i}: {expected}", describe(item)),
                        )
                    })
                })
                .collect::<Result<Vec<_>>>()
                .map(LoggedValue::Continuous)
        }
        other => Err(field_error(
            at,
            field,
            format!("is {}: {expected}", describe(other)),
        )),
    }
}

/// A JSON number (JSON cannot spell a non-finite one; `1e999` fails earlier, in parsing).
fn finite_number(value: &Value, at: Location, field: &'static str) -> Result<f64> {
    value.as_f64().ok_or_else(|| {
        field_error(
            at,
            field,
            format!("must be a number, got {}", describe(value)),
        )
    })
}

/// The log-probability from `<who>_prob` (in \[0, 1\]; 0 only for the target policy) or
/// `<who>_log_prob`, if either is given.
fn log_prob(
    step: &Map<String, Value>,
    at: Location,
    prob_field: &'static str,
    log_field: &'static str,
) -> Result<Option<f64>> {
    match (step.get(prob_field), step.get(log_field)) {
        (Some(_), Some(_)) => Err(field_error(
            at,
            prob_field,
            format!("and \"{log_field}\" are both given: give one"),
        )),
        (None, None) => Ok(None),
        (None, Some(value)) => finite_number(value, at, log_field).map(Some),
        (Some(value), None) => {
            let p = finite_number(value, at, prob_field)?;
            // The behavior policy took the action, so its probability cannot be 0; the target
            // policy may never take it (weight 0).
            let zero_allowed = prob_field == "target_prob";
            if !(0.0..=1.0).contains(&p) || (p == 0.0 && !zero_allowed) {
                let range = if zero_allowed { "[0, 1]" } else { "(0, 1]" };
                return Err(field_error(
                    at,
                    prob_field,
                    format!("must lie in {range}, got {p}"),
                ));
            }
            Ok(Some(p.ln()))
        }
    }
}

/// A short description of a JSON value for messages: the value itself when short.
fn describe(value: &Value) -> String {
    let kind = match value {
        Value::Null => "null",
        Value::Bool(_) => "a boolean",
        Value::Number(_) => "a number",
        Value::String(_) => "a string",
        Value::Array(_) => "an array",
        Value::Object(_) => "an object",
    };
    let text = value.to_string();
    if text.len() <= 40 {
        format!("{kind} ({text})")
    } else {
        kind.to_owned()
    }
}

/// Parses one line as JSON, refusing duplicate keys at any depth.
fn parse_json(text: &str, line: usize) -> Result<Value> {
    let at = Location::line(line);
    if text.starts_with('\u{feff}') {
        return Err(Error::Invalid {
            at,
            reason: "starts with a byte-order mark (U+FEFF): only the first line of a file may"
                .to_owned(),
        });
    }
    serde_json::from_str::<StrictValue>(text)
        .map(|strict| strict.0)
        .map_err(|e| {
            let column = e.column();
            let message = e.to_string();
            let message = message
                .strip_suffix(&format!(" at line {} column {column}", e.line()))
                .unwrap_or(&message);
            if message.starts_with("duplicate key") {
                return Error::Invalid {
                    at,
                    reason: format!("{message} (column {column})"),
                };
            }
            if message.starts_with("number out of range") {
                // A number too large for f64 (`1e999`) is how JSON spells a non-finite one.
                let before = &text[..column.saturating_sub(1).min(text.len())];
                if let Some(field) = last_key(before) {
                    return Error::Invalid {
                        at,
                        reason: format!(
                            "field \"{field}\" is not a finite number (too large for a 64-bit \
                             float, column {column})"
                        ),
                    };
                }
            }
            // NaN and Infinity are not JSON, but Python's json.dumps writes them.
            let rest = text.get(column.saturating_sub(1)..).unwrap_or("");
            let spelling = ["NaN", "-Infinity", "Infinity"]
                .into_iter()
                .find(|word| rest.starts_with(word));
            if let Some(word) = spelling {
                let before = &text[..column.saturating_sub(1).min(text.len())];
                let field =
                    last_key(before).map_or("a value".to_owned(), |f| format!("field \"{f}\""));
                return Error::Invalid {
                    at,
                    reason: format!(
                        "{field} is {word}, which is not a number of JSON: every value must be \
                         finite (column {column})"
                    ),
                };
            }
            Error::Invalid {
                at,
                reason: format!("not valid JSON: {message} (column {column})"),
            }
        })
}

/// The last `"key":` in a JSON prefix.
fn last_key(prefix: &str) -> Option<&str> {
    let colon = prefix.rfind(':')?;
    let head = prefix[..colon].trim_end().strip_suffix('"')?;
    let start = head.rfind('"')?;
    Some(&head[start + 1..])
}

/// A JSON value whose objects have no duplicate keys (serde_json's own `Value` keeps the last).
struct StrictValue(Value);

impl<'de> Deserialize<'de> for StrictValue {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        deserializer.deserialize_any(StrictVisitor).map(StrictValue)
    }
}

struct StrictVisitor;

impl<'de> Visitor<'de> for StrictVisitor {
    type Value = Value;

    fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("a JSON value")
    }

    fn visit_bool<E>(self, v: bool) -> Result<Value, E> {
        Ok(Value::Bool(v))
    }

    fn visit_i64<E>(self, v: i64) -> Result<Value, E> {
        Ok(Value::from(v))
    }

    fn visit_u64<E>(self, v: u64) -> Result<Value, E> {
        Ok(Value::from(v))
    }

    fn visit_f64<E>(self, v: f64) -> Result<Value, E> {
        // serde_json gives only finite floats.
        Ok(serde_json::Number::from_f64(v).map_or(Value::Null, Value::Number))
    }

    fn visit_str<E>(self, v: &str) -> Result<Value, E> {
        Ok(Value::String(v.to_owned()))
    }

    fn visit_string<E>(self, v: String) -> Result<Value, E> {
        Ok(Value::String(v))
    }

    fn visit_unit<E>(self) -> Result<Value, E> {
        Ok(Value::Null)
    }

    fn visit_seq<S: SeqAccess<'de>>(self, mut seq: S) -> Result<Value, S::Error> {
        let mut items = Vec::new();
        while let Some(StrictValue(item)) = seq.next_element()? {
            items.push(item);
        }
        Ok(Value::Array(items))
    }

    fn visit_map<M: MapAccess<'de>>(self, mut map: M) -> Result<Value, M::Error> {
        let mut object = Map::new();
        while let Some(key) = map.next_key::<String>()? {
            if object.contains_key(&key) {
                return Err(de::Error::custom(format_args!("duplicate key \"{key}\"")));
            }
            let StrictValue(value) = map.next_value()?;
            object.insert(key, value);
        }
        Ok(Value::Object(object))
    }
}
