//! The JSON Lines writer: one line per trajectory, log-probabilities written bit for bit, and
//! files never replaced.

use std::io::Write;
use std::path::Path;

use serde::{Serialize, Serializer};

use crate::data::{LoggedData, LoggedStep, LoggedTrajectory};
use crate::error::{Error, Result};
use crate::value::LoggedValue;

/// `3` or `[0.5, -1.0]`.
impl Serialize for LoggedValue {
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        match self {
            Self::Discrete(index) => serializer.serialize_u64(*index as u64),
            Self::Continuous(x) => x.serialize(serializer),
        }
    }
}

/// A line as written; field order as in the format's description.
#[derive(Serialize)]
struct LineOut<'a> {
    steps: Vec<StepOut<'a>>,
    #[serde(skip_serializing_if = "Option::is_none")]
    final_state: Option<&'a LoggedValue>,
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    terminated: bool,
}

#[derive(Serialize)]
struct StepOut<'a> {
    #[serde(skip_serializing_if = "Option::is_none")]
    state: Option<&'a LoggedValue>,
    #[serde(skip_serializing_if = "Option::is_none")]
    action: Option<&'a LoggedValue>,
    reward: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    behavior_log_prob: Option<f64>,
    /// Only for a target log-probability of −∞, which JSON cannot spell: probability 0.
    #[serde(skip_serializing_if = "Option::is_none")]
    target_prob: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    target_log_prob: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    v_hat: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    q_hat: Option<f64>,
}

impl<'a> From<&'a LoggedStep> for StepOut<'a> {
    fn from(step: &'a LoggedStep) -> Self {
        let never = step.target_log_prob == Some(f64::NEG_INFINITY);
        Self {
            state: step.state.as_ref(),
            action: step.action.as_ref(),
            reward: step.reward,
            behavior_log_prob: step.behavior_log_prob,
            target_prob: never.then_some(0.0),
            target_log_prob: step.target_log_prob.filter(|_| !never),
            v_hat: step.v_hat,
            q_hat: step.q_hat,
        }
    }
}

impl<'a> From<&'a LoggedTrajectory> for LineOut<'a> {
    fn from(trajectory: &'a LoggedTrajectory) -> Self {
        Self {
            steps: trajectory.steps.iter().map(StepOut::from).collect(),
            final_state: trajectory.final_state.as_ref(),
            terminated: trajectory.terminated,
        }
    }
}

impl LoggedData {
    /// Writes one line per trajectory. Every number was checked finite when the data was
    /// built, so every line is valid JSON; [`LoggedData::read`] reads back the same data.
    ///
    /// # Errors
    /// [`Error::Io`] if writing fails.
    pub fn write(&self, mut writer: impl Write) -> Result<()> {
        let io_error = |cause| Error::Io {
            action: "write",
            what: "the output".to_owned(),
            cause,
        };
        for trajectory in self.trajectories() {
            serde_json::to_writer(&mut writer, &LineOut::from(trajectory))
                .map_err(|e| io_error(e.into()))?;
            writer.write_all(b"\n").map_err(io_error)?;
        }
        writer.flush().map_err(io_error)
    }

    /// Writes the data to a new file at `path`; an existing file is never replaced.
    ///
    /// # Errors
    /// [`Error::Io`] if `path` exists or cannot be written.
    pub fn save(&self, path: impl AsRef<Path>) -> Result<()> {
        let path = path.as_ref();
        let io_error = |action, cause| Error::Io {
            action,
            what: path.display().to_string(),
            cause,
        };
        let file = std::fs::File::create_new(path).map_err(|cause| io_error("create", cause))?;
        let mut writer = std::io::BufWriter::new(file);
        self.write(&mut writer).map_err(|error| match error {
            Error::Io { cause, .. } => io_error("write", cause),
            other => other,
        })
    }
}
