//! Logged trajectories in memory ([`LoggedData`]): their validation, and their conversion to
//! and from `ope-core`'s [`Dataset`] and [`OffPolicyData`].

use ope_core::estimators::MAX_LOG_WEIGHT;
use ope_core::{
    Dataset, Estimate, Estimator, OffPolicyData, OffPolicyStep, Policy, Step, Trajectory,
    ValueModel,
};

use crate::error::{Error, Location, Result, field_error};
use crate::value::{Loggable, LoggedValue, Shape};

/// One logged decision. Only `reward` is always needed; the probabilities are needed by the
/// importance-sampling estimators, `v_hat` and `q_hat` by the doubly robust ones.
#[derive(Debug, Clone, PartialEq)]
pub struct LoggedStep {
    /// S_t, if logged.
    pub state: Option<LoggedValue>,
    /// A_t, if logged.
    pub action: Option<LoggedValue>,
    /// R_t.
    pub reward: f64,
    /// log πb(A_t|S_t) of the behavior policy that chose the action (a log-density for
    /// continuous actions). Finite.
    pub behavior_log_prob: Option<f64>,
    /// log πe(A_t|S_t) of the target (evaluation) policy; `-inf` when πe never takes A_t.
    pub target_log_prob: Option<f64>,
    /// v̂(S_t) with L − t steps left, for DR and WDR.
    pub v_hat: Option<f64>,
    /// q̂(S_t, A_t) with L − t steps left, for DR and WDR.
    pub q_hat: Option<f64>,
}

impl LoggedStep {
    /// A step with only a reward.
    pub fn from_reward(reward: f64) -> Self {
        Self {
            state: None,
            action: None,
            reward,
            behavior_log_prob: None,
            target_log_prob: None,
            v_hat: None,
            q_hat: None,
        }
    }
}

/// One logged episode: one line of a JSON Lines file.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct LoggedTrajectory {
    /// The decisions, in order. May be empty: an episode that started in a terminal state
    /// (return 0, importance weight 1).
    pub steps: Vec<LoggedStep>,
    /// S_T, the state after the last action, if logged.
    pub final_state: Option<LoggedValue>,
    /// Whether S_T is terminal (`false` when the episode was cut by the horizon or unknown).
    pub terminated: bool,
}

impl LoggedTrajectory {
    /// The logged form of a trajectory recorded by the library, with the target policy's
    /// log-probability of each step's action.
    ///
    /// # Errors
    /// [`ope_core::Error::LengthMismatch`] if `target_log_probs` does not have one entry per
    /// step.
    pub fn from_trajectory<O: Loggable, A: Loggable>(
        trajectory: &Trajectory<O, A>,
        target_log_probs: &[f64],
    ) -> Result<Self> {
        if target_log_probs.len() != trajectory.len() {
            return Err(ope_core::Error::LengthMismatch {
                what: "target_log_probs",
                expected: trajectory.len(),
                found: target_log_probs.len(),
            }
            .into());
        }
        let steps = trajectory
            .steps
            .iter()
            .zip(target_log_probs)
            .map(|(step, &target)| LoggedStep {
                state: Some(step.observation.to_logged()),
                action: Some(step.action.to_logged()),
                reward: step.reward,
                behavior_log_prob: Some(step.behavior_log_prob),
                target_log_prob: Some(target),
                v_hat: None,
                q_hat: None,
            })
            .collect();
        Ok(Self {
            steps,
            final_state: trajectory.final_observation.as_ref().map(O::to_logged),
            terminated: trajectory.terminated,
        })
    }
}

/// Which fields a data set has, learnt from its first trajectories: every step gives a state
/// or none does, every state has one shape (the final states included); the same for actions.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
struct Layout {
    state: FieldLayout,
    action: FieldLayout,
}

/// What the first step seen said about one field.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
struct FieldLayout {
    /// Whether the first step gave the field, and where that step is.
    presence: Option<(bool, Location)>,
    /// The first shape seen, and where.
    shape: Option<(Shape, Location)>,
}

impl FieldLayout {
    /// Checks one step's value of the field against the layout, and learns from it.
    fn check_step(
        &mut self,
        value: Option<&LoggedValue>,
        at: Location,
        field: &'static str,
    ) -> Result<()> {
        match self.presence {
            None => self.presence = Some((value.is_some(), at)),
            Some((present, first)) if present != value.is_some() => {
                let reason = if present {
                    format!("is missing, but {first} gives one: give it on every step or on none")
                } else {
                    format!("is given, but {first} has none: give it on every step or on none")
                };
                return Err(field_error(at, field, reason));
            }
            Some(_) => {}
        }
        match value {
            Some(value) => self.check_shape(value, at, field),
            None => Ok(()),
        }
    }

    /// Checks a value's shape against the first one seen, and its numbers.
    fn check_shape(
        &mut self,
        value: &LoggedValue,
        at: Location,
        field: &'static str,
    ) -> Result<()> {
        if let LoggedValue::Continuous(x) = value {
            if x.is_empty() {
                return Err(field_error(
                    at,
                    field,
                    "is an empty array: a continuous value has at least one coordinate",
                ));
            }
            if let Some(i) = x.iter().position(|v| !v.is_finite()) {
                return Err(field_error(
                    at,
                    field,
                    format!(
                        "has a coordinate that is not finite ({} at index {i})",
                        x[i]
                    ),
                ));
            }
        }
        let shape = value.shape();
        match self.shape {
            None => self.shape = Some((shape, at)),
            Some((first, first_at)) if first != shape => {
                return Err(field_error(
                    at,
                    field,
                    format!(
                        "is {shape}, but {first_at} gives one that is {first}: every one must \
                         have the same kind and dimension"
                    ),
                ));
            }
            Some(_) => {}
        }
        Ok(())
    }
}

/// Logged trajectories, checked: every number finite, every probability possible, states and
/// actions of one kind and dimension throughout. Read one from JSON Lines with
/// [`LoggedData::read`] or [`LoggedData::load`], or build one with [`LoggedData::push`] or
/// [`LoggedData::from_dataset`]; write it with [`LoggedData::write`] or [`LoggedData::save`].
#[derive(Debug, Clone, PartialEq, Default)]
pub struct LoggedData {
    trajectories: Vec<LoggedTrajectory>,
    /// Where each trajectory came from: its 1-based line in the file it was read from, and for
    /// columnar data its episode's rows.
    origins: Vec<Location>,
    layout: Layout,
}

impl LoggedData {
    /// No trajectories.
    pub fn new() -> Self {
        Self::default()
    }

    /// The trajectories, in order.
    pub fn trajectories(&self) -> &[LoggedTrajectory] {
        &self.trajectories
    }

    /// The number of trajectories.
    pub fn len(&self) -> usize {
        self.trajectories.len()
    }

    /// Whether there are no trajectories.
    pub fn is_empty(&self) -> bool {
        self.trajectories.is_empty()
    }

    /// The 1-based line trajectory `index` was read from (for data built in memory, `index + 1`,
    /// its line once written).
    ///
    /// # Panics
    /// If `index >= self.len()`.
    pub fn line(&self, index: usize) -> usize {
        self.origins[index].line
    }

    /// Where trajectory `index` came from: its line, or for columnar data its episode's rows.
    ///
    /// # Panics
    /// If `index >= self.len()`.
    pub fn location(&self, index: usize) -> Location {
        self.origins[index]
    }

    /// The shape of the states, if any step gives one.
    pub fn state_shape(&self) -> Option<Shape> {
        self.layout.state.shape.map(|(shape, _)| shape)
    }

    /// The shape of the actions, if any step gives one.
    pub fn action_shape(&self) -> Option<Shape> {
        self.layout.action.shape.map(|(shape, _)| shape)
    }

    /// Appends a trajectory after the checks a file's line gets: finite numbers, a finite
    /// behavior log-probability, a target log-probability that is not NaN or +∞, log-probabilities
    /// of discrete actions at most 0, and states and actions consistent with the earlier
    /// trajectories. On error nothing is appended.
    ///
    /// # Errors
    /// [`Error::Field`] naming the line the trajectory would have once written.
    pub fn push(&mut self, trajectory: LoggedTrajectory) -> Result<()> {
        let line = self.origins.last().map_or(1, |last| last.line + 1);
        self.push_at(trajectory, Location::line(line))
    }

    /// [`LoggedData::push`] for a trajectory read from `origin` (a line, or an episode's rows):
    /// the one validator of both the JSON Lines reader and [`LoggedData::from_columns`].
    pub(crate) fn push_at(&mut self, trajectory: LoggedTrajectory, origin: Location) -> Result<()> {
        let mut layout = self.layout;
        for (t, step) in trajectory.steps.iter().enumerate() {
            check_step(step, origin.at_step(t), &mut layout)?;
        }
        if let Some(state) = &trajectory.final_state {
            layout.state.check_shape(state, origin, "final_state")?;
        }
        self.layout = layout;
        self.trajectories.push(trajectory);
        self.origins.push(origin);
        Ok(())
    }

    /// The logged form of a data set recorded by the library, with the target policy's
    /// log-probabilities computed by `target_policy`.
    ///
    /// ```
    /// use ope_core::{Dataset, Policy, Step, Trajectory};
    /// use ope_data::LoggedData;
    ///
    /// /// π(a|s) = ½ for two actions.
    /// struct Coin;
    /// impl Policy<usize, usize> for Coin {
    ///     type Workspace = ();
    ///     fn workspace(&self) {}
    ///     fn log_prob(&self, _: &usize, _: &usize, _: &mut ()) -> f64 { 0.5f64.ln() }
    ///     fn sample<R: rand::Rng + ?Sized>(&self, _: &usize, _: &mut R, _: &mut ()) -> (usize, f64) {
    ///         (0, 0.5f64.ln()) // not used here
    ///     }
    /// }
    ///
    /// let step = Step { observation: 0usize, action: 1usize, reward: 2.0, behavior_log_prob: 0.25f64.ln() };
    /// let dataset: Dataset<usize, usize> =
    ///     [Trajectory { steps: vec![step], final_observation: Some(1), terminated: true }].into_iter().collect();
    /// let logged = LoggedData::from_dataset(&dataset, &Coin)?;
    /// let mut line = Vec::new();
    /// logged.write(&mut line)?;
    /// assert_eq!(
    ///     String::from_utf8(line.clone()).unwrap(),
    ///     format!("{{\"steps\":[{{\"state\":0,\"action\":1,\"reward\":2.0,\"behavior_log_prob\":{},\
    ///              \"target_log_prob\":{}}}],\"final_state\":1,\"terminated\":true}}\n",
    ///             0.25f64.ln(), 0.5f64.ln())
    /// );
    /// assert_eq!(LoggedData::read(&line[..])?.to_dataset::<usize, usize>()?, dataset);
    /// # Ok::<(), ope_data::Error>(())
    /// ```
    ///
    /// # Errors
    /// As [`LoggedData::push`].
    pub fn from_dataset<O, A, P>(dataset: &Dataset<O, A>, target_policy: &P) -> Result<Self>
    where
        O: Loggable,
        A: Loggable,
        P: Policy<O, A>,
    {
        Self::build(dataset, target_policy, |_, _, _| Ok(()))
    }

    /// [`LoggedData::from_dataset`] with `v_hat` and `q_hat` from `model`, for an environment of
    /// horizon `horizon` (step t has `horizon − t` steps left), so that DR and WDR can be
    /// computed from the file.
    ///
    /// # Errors
    /// As [`LoggedData::push`]; [`Error::Field`] for a trajectory longer than `horizon`.
    pub fn from_dataset_with_model<O, A, P, M>(
        dataset: &Dataset<O, A>,
        target_policy: &P,
        model: &M,
        horizon: usize,
    ) -> Result<Self>
    where
        O: Loggable,
        A: Loggable,
        P: Policy<O, A>,
        M: ValueModel<O, A> + ?Sized,
    {
        Self::build(dataset, target_policy, |trajectory, logged, line| {
            if trajectory.len() > horizon {
                return Err(field_error(
                    Location::line(line),
                    "steps",
                    format!(
                        "has {} steps, more than the horizon {horizon}",
                        trajectory.len()
                    ),
                ));
            }
            for (t, (step, out)) in trajectory.steps.iter().zip(&mut logged.steps).enumerate() {
                out.v_hat = Some(model.state_value(&step.observation, horizon - t));
                out.q_hat = Some(model.action_value(&step.observation, &step.action, horizon - t));
            }
            Ok(())
        })
    }

    fn build<O, A, P>(
        dataset: &Dataset<O, A>,
        target_policy: &P,
        mut complete: impl FnMut(&Trajectory<O, A>, &mut LoggedTrajectory, usize) -> Result<()>,
    ) -> Result<Self>
    where
        O: Loggable,
        A: Loggable,
        P: Policy<O, A>,
    {
        let mut data = Self::new();
        let mut workspace = target_policy.workspace();
        let mut target = Vec::new();
        for (index, trajectory) in dataset.trajectories.iter().enumerate() {
            target.clear();
            target.extend(trajectory.steps.iter().map(|step| {
                target_policy.log_prob(&step.observation, &step.action, &mut workspace)
            }));
            let mut logged = LoggedTrajectory::from_trajectory(trajectory, &target)?;
            complete(trajectory, &mut logged, index + 1)?;
            data.push(logged)?;
        }
        Ok(data)
    }

    /// The data set of `ope-core` these trajectories log: every step must give its state,
    /// action and behavior probability, of the types `O` and `A` ([`Loggable`]).
    ///
    /// # Errors
    /// [`Error::Field`] naming the first step that lacks one, or whose state or action `O` or
    /// `A` cannot hold.
    pub fn to_dataset<O: Loggable, A: Loggable>(&self) -> Result<Dataset<O, A>> {
        self.trajectories
            .iter()
            .zip(&self.origins)
            .map(|(trajectory, &origin)| {
                let steps = trajectory
                    .steps
                    .iter()
                    .enumerate()
                    .map(|(t, step)| {
                        let at = origin.at_step(t);
                        Ok(Step {
                            observation: typed(step.state.as_ref(), at, "state")?,
                            action: typed(step.action.as_ref(), at, "action")?,
                            reward: step.reward,
                            behavior_log_prob: step.behavior_log_prob.ok_or_else(|| {
                                missing_probability(at, "behavior", "a Dataset step")
                            })?,
                        })
                    })
                    .collect::<Result<Vec<_>>>()?;
                let final_observation = trajectory
                    .final_state
                    .as_ref()
                    .map(|state| typed(Some(state), origin, "final_state"))
                    .transpose()?;
                Ok(Trajectory {
                    steps,
                    final_observation,
                    terminated: trajectory.terminated,
                })
            })
            .collect()
    }

    /// The input of `estimator`, with returns discounted by `discount`: MC reads only the
    /// rewards; IS, PDIS, WIS and WPDIS also both probabilities; DR and WDR also `v_hat` and
    /// `q_hat`.
    ///
    /// # Errors
    /// [`Error::Empty`] without trajectories; [`Error::Field`] for the first step that lacks a
    /// field the estimator needs; [`Error::WeightOverflow`] for a trajectory whose cumulative
    /// log-weight exceeds [`MAX_LOG_WEIGHT`]; [`Error::Core`] for a discount outside \[0, 1\].
    pub fn off_policy_data(&self, estimator: Estimator, discount: f64) -> Result<OffPolicyData> {
        let mut data = OffPolicyData::new(discount)?;
        if self.is_empty() {
            return Err(Error::Empty);
        }
        let who = estimator.name().to_uppercase();
        let mut steps = Vec::new();
        for (trajectory, &origin) in self.trajectories.iter().zip(&self.origins) {
            steps.clear();
            for (t, step) in trajectory.steps.iter().enumerate() {
                let at = origin.at_step(t);
                // MC never reads the probabilities: they cannot make it fail.
                let log_ratio = if estimator == Estimator::Mc {
                    0.0
                } else {
                    let target = step
                        .target_log_prob
                        .ok_or_else(|| missing_probability(at, "target", &who))?;
                    let behavior = step
                        .behavior_log_prob
                        .ok_or_else(|| missing_probability(at, "behavior", &who))?;
                    target - behavior
                };
                let (v_hat, q_hat) = if estimator.uses_model() {
                    let needed = |value: Option<f64>, field| {
                        value.ok_or_else(|| {
                            field_error(at, field, format!("is missing, and {who} needs it"))
                        })
                    };
                    (needed(step.v_hat, "v_hat")?, needed(step.q_hat, "q_hat")?)
                } else {
                    (0.0, 0.0)
                };
                steps.push(OffPolicyStep {
                    reward: step.reward,
                    log_ratio,
                    v_hat,
                    q_hat,
                });
            }
            data.push(steps.iter().copied())
                .map_err(|e| locate_core_error(e, origin))?;
        }
        Ok(data)
    }

    /// The estimate of the target policy's value by `estimator`, with returns discounted by
    /// `discount`; unbiased estimators with at least two trajectories also give a standard
    /// error and a 95% interval ([`Estimator::estimate`]).
    ///
    /// ```
    /// use ope_core::Estimator;
    /// use ope_data::LoggedData;
    /// let logs = r#"{"steps": [{"reward": 1.0, "behavior_prob": 0.5, "target_prob": 1.0}]}
    /// {"steps": [{"reward": 3.0, "behavior_prob": 0.5, "target_prob": 0.5}]}"#;
    /// let data = LoggedData::read(logs.as_bytes())?;
    /// assert_eq!(data.estimate(Estimator::Is, 1.0)?.value, (1.0 * 2.0 + 3.0 * 1.0) / 2.0);
    /// assert_eq!(data.estimate(Estimator::Mc, 1.0)?.value, 2.0);
    /// # Ok::<(), ope_data::Error>(())
    /// ```
    ///
    /// # Errors
    /// As [`LoggedData::off_policy_data`]; [`Error::NotFinite`] when a trajectory's value, the
    /// estimate or its standard error overflows `f64` (rather than an infinite or missing
    /// standard error).
    pub fn estimate(&self, estimator: Estimator, discount: f64) -> Result<Estimate> {
        let data = self.off_policy_data(estimator, discount)?;
        let name = estimator.name().to_uppercase();
        let rescale = "rescale the rewards (and v_hat, q_hat): dividing them by c divides the \
                       estimate and its standard error by c";
        if estimator.is_unbiased() {
            let values = estimator.per_trajectory_values(&data)?;
            if let Some(j) = values.iter().position(|v| !v.is_finite()) {
                return Err(Error::NotFinite {
                    what: format!("the {name} value of the trajectory on {}", self.origins[j]),
                    value: values[j],
                    reason: format!("it overflows f64; {rescale}"),
                });
            }
        }
        let estimate = estimator.estimate(&data).map_err(|e| match e {
            ope_core::Error::NonFinite { value, .. } => Error::NotFinite {
                what: format!("the {name} estimate"),
                value,
                reason: format!("the trajectories' values are too large to average; {rescale}"),
            },
            other => Error::Core(other),
        })?;
        let interval_finite = estimate
            .ci95
            .is_none_or(|[lo, hi]| lo.is_finite() && hi.is_finite());
        if let Some(se) = estimate.std_error {
            if !se.is_finite() || !interval_finite {
                return Err(Error::NotFinite {
                    what: format!("the standard error of the {name} estimate"),
                    value: se,
                    reason: format!(
                        "the trajectories' values are too large for their variance (or the \
                         interval) to be represented in f64; {rescale}"
                    ),
                });
            }
        }
        Ok(estimate)
    }
}

/// The checks of [`LoggedData::push`] for one step.
fn check_step(step: &LoggedStep, at: Location, layout: &mut Layout) -> Result<()> {
    layout.state.check_step(step.state.as_ref(), at, "state")?;
    layout
        .action
        .check_step(step.action.as_ref(), at, "action")?;
    let finite = |value: f64, field| {
        if value.is_finite() {
            Ok(())
        } else {
            Err(field_error(at, field, format!("is not finite ({value})")))
        }
    };
    finite(step.reward, "reward")?;
    for (value, field) in [(step.v_hat, "v_hat"), (step.q_hat, "q_hat")] {
        value.map_or(Ok(()), |v| finite(v, field))?;
    }
    let discrete = matches!(step.action, Some(LoggedValue::Discrete(_)));
    if let Some(log_prob) = step.behavior_log_prob {
        // The behavior policy took the action: its probability is positive.
        finite(log_prob, "behavior_log_prob")?;
    }
    if let Some(log_prob) = step.target_log_prob {
        // -inf is a target policy that never takes the action (weight 0).
        if log_prob.is_nan() || log_prob == f64::INFINITY {
            return Err(field_error(
                at,
                "target_log_prob",
                format!(
                    "is {log_prob}: a log-probability is a number below +inf (-inf for probability 0)"
                ),
            ));
        }
    }
    if discrete {
        for (value, field) in [
            (step.behavior_log_prob, "behavior_log_prob"),
            (step.target_log_prob, "target_log_prob"),
        ] {
            if let Some(log_prob) = value.filter(|&l| l > 0.0) {
                return Err(field_error(
                    at,
                    field,
                    format!(
                        "is {log_prob}, above 0: the probability of a discrete action cannot \
                         exceed 1"
                    ),
                ));
            }
        }
    }
    Ok(())
}

/// A missing `<who>_prob` / `<who>_log_prob`.
fn missing_probability(at: Location, who: &str, needed_by: &str) -> Error {
    let (field, alternative) = if who == "behavior" {
        ("behavior_prob", "behavior_log_prob")
    } else {
        ("target_prob", "target_log_prob")
    };
    field_error(
        at,
        field,
        format!("is missing (give \"{field}\" or \"{alternative}\"), and {needed_by} needs it"),
    )
}

/// A state or action of type `T`.
fn typed<T: Loggable>(value: Option<&LoggedValue>, at: Location, field: &'static str) -> Result<T> {
    let value = value.ok_or_else(|| {
        field_error(
            at,
            field,
            "is missing, and a Dataset step needs the state, action and behavior probability",
        )
    })?;
    T::from_logged(value).ok_or_else(|| {
        field_error(
            at,
            field,
            format!(
                "is {}, which the requested type {} cannot hold",
                value.shape(),
                std::any::type_name::<T>()
            ),
        )
    })
}

/// An error of `OffPolicyData::push` for the trajectory from `origin`: its 0-based trajectory
/// index becomes the line (or the rows).
fn locate_core_error(error: ope_core::Error, origin: Location) -> Error {
    match error {
        ope_core::Error::WeightOverflow {
            step, log_weight, ..
        } => Error::WeightOverflow {
            at: origin.at_step(step),
            log_weight,
            limit: MAX_LOG_WEIGHT,
        },
        ope_core::Error::NonFinite {
            what, value, step, ..
        } => Error::Invalid {
            at: origin.at_step(step),
            reason: format!("{what} is not finite ({value})"),
        },
        other => Error::Core(other),
    }
}
