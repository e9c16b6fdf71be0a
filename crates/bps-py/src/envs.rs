//! A Python object with gymnasium's API as an [`Environment`]: Rust drives the episode and calls
//! `reset(seed=...)` and `step(action)` one at a time, attaching to the interpreter (taking the
//! GIL) only for the call.
//!
//! `reset` cannot fail in the [`Environment`] trait, and `step` fails with a Rust error: the
//! Python exception is kept here, with its traceback, and raised by the caller when the run
//! stops ([`PyEnv::take_error`]). Once an exception is kept, every further step fails at once,
//! so the run stops at the next step.

use std::marker::PhantomData;
use std::sync::Mutex;

use ope_core::{Environment, Transition};
use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::sync::PyOnceLock;
use pyo3::types::{PyDict, PyFloat, PyInt, PyList, PyTuple};
use rand::{Rng, RngExt};

/// An observation or action as it crosses to Python: a state index (softmax tables) or a
/// vector of floats (Gaussian MLPs).
pub(crate) trait PyValue: Clone + Default + Send + Sync + Sized {
    /// Reads a value from Python; `size` is the number of states (an index) or the length (a
    /// vector); `what` names it in messages.
    fn extract(value: &Bound<'_, PyAny>, size: usize, what: &str) -> PyResult<Self>;
    /// The value for Python.
    fn to_python<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>>;
    /// Values for a vector environment's `step`: one NumPy array whose first axis is the copy.
    fn batch_to_python<'py>(py: Python<'py>, values: &[Self]) -> PyResult<Bound<'py, PyAny>>;
    /// A stand-in observation for an episode whose `reset` raised (it is never stepped).
    fn placeholder(size: usize) -> Self;
}

impl PyValue for usize {
    fn extract(value: &Bound<'_, PyAny>, size: usize, what: &str) -> PyResult<Self> {
        // Python floats and bools are refused: a table is indexed by integer states.
        if value.is_instance_of::<PyFloat>() || value.is_instance_of::<pyo3::types::PyBool>() {
            return Err(PyTypeError::new_err(format!(
                "{what} must be an integer state index for a SoftmaxTable policy, got {}",
                type_name(value)
            )));
        }
        let index: i64 = value.extract().map_err(|_| {
            PyTypeError::new_err(format!(
                "{what} must be an integer state index for a SoftmaxTable policy, got {}",
                type_name(value)
            ))
        })?;
        if index < 0 || index as u64 >= size as u64 {
            return Err(PyValueError::new_err(format!(
                "{what} {index} is outside the policy's states 0..{size}"
            )));
        }
        Ok(index as usize)
    }

    fn to_python<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        Ok(PyInt::new(py, *self).into_any())
    }

    fn batch_to_python<'py>(py: Python<'py>, values: &[Self]) -> PyResult<Bound<'py, PyAny>> {
        numpy_array_of(py, PyList::new(py, values)?.into_any(), "int64")
    }

    fn placeholder(_size: usize) -> Self {
        0
    }
}

impl PyValue for Vec<f64> {
    fn extract(value: &Bound<'_, PyAny>, size: usize, what: &str) -> PyResult<Self> {
        let vector = float_vector(value, what)?;
        if vector.len() != size {
            return Err(PyValueError::new_err(format!(
                "{what} has {} components, but the policy expects {size}",
                vector.len()
            )));
        }
        Ok(vector)
    }

    fn to_python<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        numpy_array(py, self)
    }

    fn batch_to_python<'py>(py: Python<'py>, values: &[Self]) -> PyResult<Bound<'py, PyAny>> {
        let rows = values
            .iter()
            .map(|v| PyList::new(py, v))
            .collect::<PyResult<Vec<_>>>()?;
        numpy_array_of(py, PyList::new(py, rows)?.into_any(), "float64")
    }

    fn placeholder(size: usize) -> Self {
        vec![0.0; size]
    }
}

/// The name of a Python object's type, for messages.
pub(crate) fn type_name(value: &Bound<'_, PyAny>) -> String {
    value
        .get_type()
        .name()
        .map_or_else(|_| "an object".to_string(), |n| n.to_string())
}

/// A 1-D array-like of finite floats (a NumPy array of any float dtype, a list).
pub(crate) fn float_vector(value: &Bound<'_, PyAny>, what: &str) -> PyResult<Vec<f64>> {
    let wrong = || {
        PyTypeError::new_err(format!(
            "{what} must be a 1-D array of floats, got {}",
            type_name(value)
        ))
    };
    if value.is_instance_of::<PyInt>() || value.is_instance_of::<PyFloat>() {
        return Err(wrong());
    }
    // `tolist` turns a NumPy array into Python floats in one call (much faster than iterating);
    // a list is read as it is (a failed attribute lookup would build an exception).
    let list = if value.is_instance_of::<PyList>() || value.is_instance_of::<PyTuple>() {
        value.clone()
    } else {
        match value.getattr(pyo3::intern!(value.py(), "tolist")) {
            Ok(tolist) => tolist.call0()?,
            Err(_) => value.clone(),
        }
    };
    let vector: Vec<f64> = list.extract().map_err(|_| wrong())?;
    if let Some(bad) = vector.iter().find(|v| !v.is_finite()) {
        return Err(PyValueError::new_err(format!(
            "{what} is not finite: {bad}"
        )));
    }
    Ok(vector)
}

/// A float64 NumPy array holding `values`.
pub(crate) fn numpy_array<'py>(py: Python<'py>, values: &[f64]) -> PyResult<Bound<'py, PyAny>> {
    numpy_array_of(py, PyList::new(py, values)?.into_any(), "float64")
}

/// `numpy.array(list, dtype)` for dtype `"float64"` or `"int64"`, with `numpy.array` and the
/// dtype objects looked up once (NumPy parses a dtype given as a string on every call).
fn numpy_array_of<'py>(
    py: Python<'py>,
    list: Bound<'py, PyAny>,
    dtype: &'static str,
) -> PyResult<Bound<'py, PyAny>> {
    static ARRAY: PyOnceLock<Py<PyAny>> = PyOnceLock::new();
    static FLOAT64: PyOnceLock<Py<PyAny>> = PyOnceLock::new();
    static INT64: PyOnceLock<Py<PyAny>> = PyOnceLock::new();
    let array = ARRAY.get_or_try_init(py, || -> PyResult<_> {
        Ok(py.import("numpy")?.getattr("array")?.unbind())
    })?;
    let cell = if dtype == "int64" { &INT64 } else { &FLOAT64 };
    let dtype = cell.get_or_try_init(py, || -> PyResult<_> {
        Ok(py
            .import("numpy")?
            .call_method1("dtype", (dtype,))?
            .unbind())
    })?;
    array.bind(py).call1((list, dtype.bind(py)))
}

/// A returned value for a message: its type, and its length when it is a tuple or list.
pub(crate) fn describe_result(result: &Bound<'_, PyAny>) -> String {
    match result.len() {
        Ok(n) if result.is_instance_of::<PyTuple>() || result.is_instance_of::<PyList>() => {
            format!("a {} of {n} values", type_name(result))
        }
        _ => type_name(result),
    }
}

/// gymnasium's `(observation, reward, terminated, truncated, info)`, each element checked, so
/// that a wrong tuple is named by its length or by the element that is wrong.
fn step_result<'py>(result: &Bound<'py, PyAny>) -> PyResult<(Bound<'py, PyAny>, f64, bool, bool)> {
    const SHAPE: &str = "(observation, reward, terminated, truncated, info)";
    let Ok(tuple) = result.cast::<PyTuple>() else {
        return Err(PyTypeError::new_err(format!(
            "step(action) must return the tuple {SHAPE}, got {}",
            describe_result(result)
        )));
    };
    if tuple.len() != 5 {
        let old_api = if tuple.len() == 4 {
            " ((observation, reward, done, info) is the old gym API: gymnasium's step returns \
             terminated and truncated apart)"
        } else {
            ""
        };
        return Err(PyTypeError::new_err(format!(
            "step(action) must return the 5 values {SHAPE}, got a tuple of {}{old_api}",
            tuple.len()
        )));
    }
    let element = |i: usize| tuple.get_item(i);
    let reward_value = element(1)?;
    let wrong = |name: &str, i: usize, expected: &str, value: &Bound<'_, PyAny>| {
        PyTypeError::new_err(format!(
            "step(action) returned {SHAPE} with {name} (element {i}) {}, which is not {expected}",
            short_repr(value)
        ))
    };
    if reward_value.is_instance_of::<pyo3::types::PyBool>() {
        return Err(wrong("reward", 1, "a float", &reward_value));
    }
    let reward: f64 = reward_value
        .extract()
        .map_err(|_| wrong("reward", 1, "a float", &reward_value))?;
    let flag = |i: usize, name: &str| -> PyResult<bool> {
        let value = element(i)?;
        value
            .extract::<bool>()
            .map_err(|_| wrong(name, i, "a bool", &value))
    };
    Ok((
        element(0)?,
        reward,
        flag(2, "terminated")?,
        flag(3, "truncated")?,
    ))
}

/// `repr(value)` cut to 60 characters, with its type.
pub(crate) fn short_repr(value: &Bound<'_, PyAny>) -> String {
    let text = value
        .repr()
        .map_or_else(|_| "?".to_string(), |r| r.to_string());
    let text = if text.chars().count() > 60 {
        format!("{}…", text.chars().take(60).collect::<String>())
    } else {
        text
    };
    format!("{text} ({})", type_name(value))
}

/// An environment whose steps call Python and keep the first exception to raise when the run
/// stops: [`PyEnv`] and [`crate::vector::PyVecEnv`].
pub(crate) trait PythonEnvironment: Environment {
    /// Keeps `error` (a signal's, or Python's) unless one is kept already: the next step fails.
    fn keep_error(&self, error: PyErr);
    /// The exception that stopped the run, if one did.
    fn take_python_error(&self) -> Option<PyErr>;
}

impl<O: PyValue, A: PyValue> PythonEnvironment for PyEnv<O, A> {
    fn keep_error(&self, error: PyErr) {
        self.keep(error)
    }

    fn take_python_error(&self) -> Option<PyErr> {
        self.take_error()
    }
}

impl<O: PyValue, A: PyValue> PythonEnvironment for crate::vector::PyVecEnv<O, A> {
    fn keep_error(&self, error: PyErr) {
        self.keep(error)
    }

    fn take_python_error(&self) -> Option<PyErr> {
        self.take_error()
    }
}

/// One episode's state: the last observation, or a failed `reset`.
#[derive(Debug, Clone)]
pub(crate) struct EpisodeState<O> {
    observation: O,
    failed: bool,
    /// Actions taken in the episode so far.
    steps: usize,
}

/// A Python environment with gymnasium's API, for a policy whose observations and actions are
/// `O` and `A`.
pub(crate) struct PyEnv<O, A> {
    env: Py<PyAny>,
    horizon: usize,
    discount: f64,
    observation_size: usize,
    /// The first Python exception of the run.
    error: Mutex<Option<PyErr>>,
    values: PhantomData<fn() -> (O, A)>,
}

impl<O: PyValue, A: PyValue> PyEnv<O, A> {
    /// `env` capped at `horizon` steps, with discount γ, for observations of `observation_size`
    /// (states of a table, the length of a vector).
    pub(crate) fn new(
        env: Py<PyAny>,
        horizon: usize,
        discount: f64,
        observation_size: usize,
    ) -> Self {
        Self {
            env,
            horizon,
            discount,
            observation_size,
            error: Mutex::new(None),
            values: PhantomData,
        }
    }

    /// The Python exception that stopped the run, if one did.
    pub(crate) fn take_error(&self) -> Option<PyErr> {
        self.error.lock().map_or(None, |mut e| e.take())
    }

    fn failed(&self) -> bool {
        self.error.lock().map_or(true, |e| e.is_some())
    }

    pub(crate) fn keep(&self, error: PyErr) {
        if let Ok(mut kept) = self.error.lock() {
            kept.get_or_insert(error);
        }
    }

    fn call_reset(&self, seed: u64) -> PyResult<O> {
        Python::attach(|py| {
            let kwargs = PyDict::new(py);
            kwargs.set_item(pyo3::intern!(py, "seed"), seed)?;
            let result =
                self.env
                    .bind(py)
                    .call_method(pyo3::intern!(py, "reset"), (), Some(&kwargs))?;
            let (observation, _info): (Bound<'_, PyAny>, Bound<'_, PyAny>) =
                result.extract().map_err(|_| {
                    PyTypeError::new_err(format!(
                        "reset(seed=...) must return (observation, info), got {}",
                        describe_result(&result)
                    ))
                })?;
            O::extract(
                &observation,
                self.observation_size,
                "the observation from reset",
            )
        })
    }

    /// The observation, the transition and whether the environment truncated the episode.
    fn call_step(&self, action: &A) -> PyResult<(O, Transition, bool)> {
        Python::attach(|py| {
            let result = self
                .env
                .bind(py)
                .call_method1(pyo3::intern!(py, "step"), (action.to_python(py)?,))?;
            let (observation, reward, terminated, truncated) = step_result(&result)?;
            if !reward.is_finite() {
                return Err(PyValueError::new_err(format!(
                    "step(action) returned a reward that is not finite: {reward}"
                )));
            }
            let observation = O::extract(
                &observation,
                self.observation_size,
                "the observation from step",
            )?;
            let transition = Transition { reward, terminated };
            Ok((observation, transition, truncated))
        })
    }
}

impl<O: PyValue, A: PyValue> Environment for PyEnv<O, A> {
    type Observation = O;
    type Action = A;
    type State = EpisodeState<O>;

    fn horizon(&self) -> usize {
        self.horizon
    }

    fn discount(&self) -> f64 {
        self.discount
    }

    /// Calls `reset(seed=s)` with s drawn from the trajectory's own generator, so that a run is
    /// deterministic for its seed.
    fn reset<R: Rng + ?Sized>(&self, rng: &mut R) -> Self::State {
        let seed = rng.random::<u64>() >> 1;
        if self.failed() {
            return EpisodeState {
                observation: O::placeholder(self.observation_size),
                failed: true,
                steps: 0,
            };
        }
        match self.call_reset(seed) {
            Ok(observation) => EpisodeState {
                observation,
                failed: false,
                steps: 0,
            },
            Err(error) => {
                self.keep(error);
                EpisodeState {
                    observation: O::placeholder(self.observation_size),
                    failed: true,
                    steps: 0,
                }
            }
        }
    }

    fn observe(&self, state: &Self::State) -> Self::Observation {
        state.observation.clone()
    }

    fn step<R: Rng + ?Sized>(
        &self,
        state: &mut Self::State,
        action: &Self::Action,
        _rng: &mut R,
    ) -> ope_core::Result<Transition> {
        let python_failed = || ope_core::Error::InvalidAction {
            reason: "the Python environment raised an exception".to_string(),
        };
        if state.failed || self.failed() {
            return Err(python_failed());
        }
        match self.call_step(action) {
            Ok((observation, transition, truncated)) => {
                state.observation = observation;
                state.steps += 1;
                // A truncation at the horizon (gymnasium's time limit, which sets the horizon by
                // default) is where the roll-out stops anyway: the state is not terminal, which
                // matters to a model learned from the data. A truncation before the horizon
                // ends the episode like a terminal state, since the environment cannot go on.
                Ok(Transition {
                    terminated: transition.terminated || (truncated && state.steps < self.horizon),
                    ..transition
                })
            }
            Err(error) => {
                self.keep(error);
                Err(python_failed())
            }
        }
    }
}
