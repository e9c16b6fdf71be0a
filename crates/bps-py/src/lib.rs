//! # bps-py
//!
//! The Python module `bps` (`pip install ./crates/bps-py`): off-policy estimates from logged
//! trajectories, the softmax-table and Gaussian-MLP policies, behavior policy search on the
//! built-in domains or on any Python object with gymnasium's API, ask/tell for batches the user runs (`BehaviorSearch`), the exact MSE oracle and the
//! closed-form variance-optimal behavior of the gridworlds or of a user's tabular MDP (NumPy
//! arrays, an MDP file, or a gymnasium toy-text environment's `env.unwrapped.P`). Every function is a thin layer over the `bps` command line's library
//! (`bps_cli`), so results and messages are the command line's; `bps.pyi` documents the API.
//!
//! Every Rust error becomes a `bps.BpsError` (a `ValueError`) carrying the Rust message; an
//! exception raised by a Python environment or callback propagates as itself, with its
//! traceback.

mod ask_tell;
mod batch;
mod categorical;
mod columnar;
mod envs;
mod policies;
mod search;
mod sequential;
mod state_dict;
mod tabular;
mod vector;

use std::io::Cursor;

use bps_cli::args::ExactEstimatorArg;
use bps_cli::domains::{self, Domain, DomainPolicy, ShippedPolicies};
use bps_cli::exact_mse::{ExactQuery, Model};
use bps_cli::tabular::Behavior;
use ope_core::Estimator;
use ope_data::LoggedData;
use pyo3::create_exception;
use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList, PyString};

use crate::policies::{PyGaussianMlp, PySoftmaxTable};

create_exception!(
    bps,
    BpsError,
    PyValueError,
    "An error of the Rust library, with its message (bad data, a policy that does not fit, \
     invalid settings)."
);

/// A Rust error as a `bps.BpsError` with the command line's one-line message.
pub(crate) fn rust_error(error: impl Into<anyhow::Error>) -> PyErr {
    BpsError::new_err(bps_cli::error_message(&error.into()))
}

/// A whole-number argument: a Python `int` or anything with `__index__` (NumPy integers), not
/// negative and within `T`'s range; the message names the argument, which PyO3's own
/// conversion does not ("can't convert negative int to unsigned").
pub(crate) fn whole<'py, T>(value: &Bound<'py, PyAny>, name: &str) -> PyResult<T>
where
    T: pyo3::conversion::FromPyObjectOwned<'py> + std::fmt::Display + num_bound::Max,
{
    if value.is_instance_of::<pyo3::types::PyBool>() {
        return Err(PyTypeError::new_err(format!(
            "{name} must be an integer, got bool"
        )));
    }
    let index = value.call_method0("__index__").map_err(|_| {
        PyTypeError::new_err(format!(
            "{name} must be an integer, got {}",
            envs::type_name(value)
        ))
    })?;
    if index.lt(0)? {
        return Err(PyValueError::new_err(format!(
            "{name} must be a whole number of at least 0, got {index}"
        )));
    }
    index.extract::<T>().map_err(|_| {
        PyValueError::new_err(format!(
            "{name} = {index} is too large (at most {})",
            T::MAX_VALUE
        ))
    })
}

/// [`whole`] of an optional argument.
pub(crate) fn optional_whole<'py, T>(
    value: Option<&Bound<'py, PyAny>>,
    name: &str,
) -> PyResult<Option<T>>
where
    T: pyo3::conversion::FromPyObjectOwned<'py> + std::fmt::Display + num_bound::Max,
{
    value
        .filter(|v| !v.is_none())
        .map(|v| whole(v, name))
        .transpose()
}

/// The largest value of an unsigned integer type, for messages.
pub(crate) mod num_bound {
    /// `T::MAX`.
    pub(crate) trait Max {
        /// The largest value.
        const MAX_VALUE: Self;
    }
    impl Max for usize {
        const MAX_VALUE: Self = usize::MAX;
    }
    impl Max for u64 {
        const MAX_VALUE: Self = u64::MAX;
    }
}

/// Parses a JSON text into Python objects.
pub(crate) fn json_to_python<'py>(py: Python<'py>, json: &str) -> PyResult<Bound<'py, PyAny>> {
    py.import("json")?.call_method1("loads", (json,))
}

/// The update flags of `bps.search` and `bps.BehaviorSearch`, as `bps bpg` takes them.
pub(crate) fn update_flags(
    update: Option<&str>,
    step_size: Option<f64>,
    kl_radius: Option<f64>,
    kappa: Option<f64>,
) -> PyResult<bps_cli::bpg::UpdateFlags> {
    Ok(bps_cli::bpg::UpdateFlags {
        update: update
            .map(|u| parse_choice::<bps_cli::bpg::Rule>(u, "update"))
            .transpose()?,
        step_size,
        kl_radius,
        kappa,
    })
}

/// A name among a clap value enum's values, or a `ValueError` listing them.
pub(crate) fn parse_choice<T: clap::ValueEnum>(name: &str, what: &str) -> PyResult<T> {
    T::from_str(name, false).map_err(|_| {
        let names: Vec<String> = T::value_variants()
            .iter()
            .filter_map(|v| v.to_possible_value().map(|p| p.get_name().to_owned()))
            .collect();
        PyValueError::new_err(format!(
            "unknown {what} {name:?}; expected one of {}",
            names.join(", ")
        ))
    })
}

/// A policy object or, with a built-in domain, a policy name (uniform, pi1, pi2, pie, a file).
pub(crate) fn domain_policy(
    policy: &Bound<'_, PyAny>,
    domain: Option<Domain>,
) -> PyResult<DomainPolicy> {
    let object = if let Ok(table) = policy.extract::<PySoftmaxTable>() {
        Some(DomainPolicy::Table(table.inner))
    } else if let Ok(mlp) = policy.extract::<PyGaussianMlp>() {
        Some(DomainPolicy::Gaussian(mlp.inner))
    } else {
        None
    };
    if let Some(object) = object {
        if let Some(domain) = domain {
            domains::check_fits(domain, &object).map_err(|e| {
                rust_error(e.context(format!("the policy does not fit {}", domain.name())))
            })?;
        }
        return Ok(object);
    }
    if policy.extract::<categorical::PyCategoricalMlp>().is_ok() {
        return Err(PyTypeError::new_err(
            "a CategoricalMlp runs on Python environments with a Box observation space and a \
             Discrete action space (gymnasium's CartPole-v1); the built-in domains take a \
             SoftmaxTable, a GaussianMlp or a policy name",
        ));
    }
    match (policy.extract::<String>(), domain) {
        (Ok(name), Some(domain)) => {
            domains::resolve_policy(domain, &name, ShippedPolicies::Embedded).map_err(rust_error)
        }
        (Ok(name), None) => Err(PyTypeError::new_err(format!(
            "a policy by name ({name:?}) needs a built-in domain; give a SoftmaxTable or a \
             GaussianMlp for a Python environment"
        ))),
        (Err(_), _) => Err(PyTypeError::new_err(format!(
            "policy must be a SoftmaxTable, a GaussianMlp or a policy name, got {}",
            envs::type_name(policy)
        ))),
    }
}

/// A policy as its Python class.
fn policy_to_python(py: Python<'_>, policy: DomainPolicy) -> PyResult<Py<PyAny>> {
    Ok(match policy {
        DomainPolicy::Table(inner) => Py::new(py, PySoftmaxTable { inner })?.into_any(),
        DomainPolicy::Gaussian(inner) => Py::new(py, PyGaussianMlp { inner })?.into_any(),
    })
}

/// Logged trajectories from a path, from a list of `{"steps": [...]}` dicts, read by the
/// same reader as a JSON Lines file (the n-th dict is line n), or from a dict of columns (one
/// row per step), checked for what `estimator` reads.
pub(crate) fn logged_data(
    trajectories: &Bound<'_, PyAny>,
    estimator: Estimator,
) -> PyResult<LoggedData> {
    let py = trajectories.py();
    if let Ok(columns) = trajectories.cast::<PyDict>() {
        return columnar::columnar_data(columns, estimator);
    }
    let os = py.import("os")?;
    if trajectories.is_instance_of::<PyString>()
        || trajectories.is_instance(&os.getattr("PathLike")?)?
    {
        let path: std::path::PathBuf = os.call_method1("fspath", (trajectories,))?.extract()?;
        return LoggedData::load(&path).map_err(rust_error);
    }
    let Ok(list) = trajectories.cast::<PyList>() else {
        return Err(PyTypeError::new_err(format!(
            "trajectories must be a list of {{\"steps\": [...]}} dicts, a dict of columns (one \
             row per step) or the path of a JSON Lines file, got {}",
            envs::type_name(trajectories)
        )));
    };
    let dumps = py.import("json")?.getattr("dumps")?;
    let kwargs = PyDict::new(py);
    // NumPy scalars and arrays are written as the numbers they hold.
    kwargs.set_item("default", wrap_pyfunction!(json_default, py)?)?;
    let mut text = String::new();
    for trajectory in list.iter() {
        let line: String = dumps.call((trajectory,), Some(&kwargs))?.extract()?;
        text.push_str(&line);
        text.push('\n');
    }
    LoggedData::read(Cursor::new(text)).map_err(rust_error)
}

/// `json.dumps`' fallback: an object with `tolist` (NumPy) becomes what it returns.
#[pyfunction]
fn json_default<'py>(value: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyAny>> {
    match value.getattr("tolist") {
        Ok(tolist) => tolist.call0(),
        Err(_) => Err(PyTypeError::new_err(format!(
            "Object of type {} is not JSON serializable",
            envs::type_name(value)
        ))),
    }
}

/// The estimate of a policy's value from logged trajectories, as `bps estimate --json`:
/// a dict with estimator, estimate, std_error, ci95, ci_method, lower_bound and
/// n_trajectories.
#[pyfunction]
#[pyo3(signature = (
    trajectories, estimator = "is", gamma = 1.0, *,
    ci = None, lower_bound = None, value_range = None, seed = 0
))]
fn estimate<'py>(
    trajectories: &Bound<'py, PyAny>,
    estimator: &str,
    gamma: f64,
    ci: Option<&str>,
    lower_bound: Option<f64>,
    value_range: Option<(f64, f64)>,
    seed: u64,
) -> PyResult<Bound<'py, PyAny>> {
    let py = trajectories.py();
    let estimator = Estimator::from_name(estimator).ok_or_else(|| {
        let names: Vec<_> = Estimator::ALL.iter().map(|e| e.name()).collect();
        PyValueError::new_err(format!(
            "unknown estimator {estimator:?}; expected one of {}",
            names.join(", ")
        ))
    })?;
    bps_cli::estimate::check_gamma(gamma).map_err(|e| rust_error(e).rename_flags())?;
    let spec = bps_cli::estimate::IntervalSpec {
        flags: interval_flags(ci, lower_bound)?,
        value_range: value_range.map(|(lo, hi)| [lo, hi]),
        seed,
    };
    if let Some((lo, hi)) = value_range {
        if !(lo.is_finite() && hi.is_finite() && lo < hi) {
            return Err(PyValueError::new_err(format!(
                "value_range must be (lo, hi) with finite numbers lo < hi, got ({lo}, {hi})"
            )));
        }
    }
    spec.flags
        .check()
        .map_err(|e| rust_error(e).rename_flags())?;
    let data = logged_data(trajectories, estimator)?;
    let (estimate, intervals) = py
        .detach(|| bps_cli::estimate::estimate_with_intervals(&data, estimator, gamma, &spec))
        .map_err(|e| rust_error(e).rename_flags())?;
    json_to_python(
        py,
        &bps_cli::estimate::to_json(&estimate, intervals.as_ref()).map_err(rust_error)?,
    )
}

/// The interval flags from the keyword arguments `ci` and `lower_bound`.
pub(crate) fn interval_flags(
    ci: Option<&str>,
    lower_bound: Option<f64>,
) -> PyResult<bps_cli::intervals::IntervalFlags> {
    Ok(bps_cli::intervals::IntervalFlags {
        ci: ci
            .map(|c| parse_choice::<bps_cli::intervals::CiArg>(c, "ci"))
            .transpose()?,
        lower_bound,
    })
}

/// Command-line flag names in a message, as the Python keyword arguments.
pub(crate) trait RenameFlags {
    /// `--step-size` becomes `step_size=`, and so on.
    fn rename_flags(self) -> Self;
}

impl RenameFlags for PyErr {
    fn rename_flags(self) -> Self {
        Python::attach(|py| {
            let message = self.value(py).to_string();
            let mut renamed = message.clone();
            for flag in [
                "step-size",
                "kl-radius",
                "kappa",
                "update",
                "method",
                "batch",
                "iterations",
                "gamma",
                "model",
                "estimator",
                "epsilon",
                "mdp",
                "ci",
                "lower-bound",
                "value-range",
            ] {
                renamed = renamed.replace(
                    &format!("--{flag}"),
                    &format!("{}=", flag.replace('-', "_")),
                );
            }
            if renamed == message {
                self
            } else {
                BpsError::new_err(renamed)
            }
        })
    }
}

/// A policy file: a softmax-table or Gaussian-MLP JSON file or `.bin` checkpoint; with
/// `domain`, also a shipped policy by name (uniform, pi1, pi2, pie), checked to fit it.
#[pyfunction]
#[pyo3(signature = (path, domain = None))]
fn load_policy(
    py: Python<'_>,
    path: &Bound<'_, PyAny>,
    domain: Option<&str>,
) -> PyResult<Py<PyAny>> {
    let path: String = py
        .import("os")?
        .call_method1("fspath", (path,))?
        .extract()?;
    let policy = match domain {
        Some(domain) => {
            let domain = Domain::from_name(domain).map_err(rust_error)?;
            domains::resolve_policy(domain, &path, ShippedPolicies::Embedded)
        }
        None => domains::read_policy_file(std::path::Path::new(&path)),
    }
    .map_err(rust_error)?;
    policy_to_python(py, policy)
}

fn exact_query(
    mdp: &Bound<'_, PyAny>,
    evaluation: &Bound<'_, PyAny>,
    estimator: &str,
    model: Option<&str>,
) -> PyResult<ExactQuery> {
    let estimator = parse_choice::<ExactEstimatorArg>(estimator, "estimator")?;
    let model = model
        .map(|m| parse_choice::<Model>(m, "model"))
        .transpose()?;
    let problem = tabular::tabular_problem(mdp)?;
    let evaluation = tabular::evaluation_policy(&problem, evaluation)?;
    Ok(ExactQuery {
        problem,
        evaluation,
        estimator,
        model,
    })
}

/// The exact per-trajectory MSE of IS, PDIS or DR under a behavior policy on a gridworld or a
/// user's MDP, as `bps exact-mse --json`: estimator, value, second_moment,
/// mse_per_trajectory, gradient_norm (None for a time-dependent behavior).
#[pyfunction]
#[pyo3(signature = (mdp, evaluation, behavior, estimator = "is", model = None))]
fn exact_mse<'py>(
    py: Python<'py>,
    mdp: &Bound<'py, PyAny>,
    evaluation: &Bound<'py, PyAny>,
    behavior: &Bound<'py, PyAny>,
    estimator: &str,
    model: Option<&str>,
) -> PyResult<Bound<'py, PyAny>> {
    let query = exact_query(mdp, evaluation, estimator, model)?;
    let behavior: Behavior = tabular::behavior_policy(&query.problem, behavior)?;
    let output = py
        .detach(|| bps_cli::exact_mse::exact_mse(&query, &behavior))
        .map_err(|e| rust_error(e).rename_flags())?;
    json_to_python(py, &serde_json::to_string(&output).map_err(rust_error)?)
}

/// The best softmax behavior policy by L-BFGS on the exact MSE, as `bps best-behavior --json`
/// (without `out`), with the policy itself under "policy".
#[pyfunction]
#[pyo3(signature = (mdp, evaluation, estimator = "is", model = None, max_iterations = None))]
fn best_behavior<'py>(
    py: Python<'py>,
    mdp: &Bound<'py, PyAny>,
    evaluation: &Bound<'py, PyAny>,
    estimator: &str,
    model: Option<&str>,
    max_iterations: Option<&Bound<'py, PyAny>>,
) -> PyResult<Bound<'py, PyAny>> {
    let max_iterations: Option<usize> = optional_whole(max_iterations, "max_iterations")?;
    let query = exact_query(mdp, evaluation, estimator, model)?;
    let max_iterations =
        max_iterations.unwrap_or(bps::exact::DescentConfig::default().max_iterations);
    let (policy, output) = py
        .detach(|| bps_cli::exact_mse::best_behavior(&query, max_iterations))
        .map_err(|e| rust_error(e).rename_flags())?;
    let result = json_to_python(py, &serde_json::to_string(&output).map_err(rust_error)?)?;
    result.set_item("policy", policy_to_python(py, DomainPolicy::Table(policy))?)?;
    Ok(result)
}

/// The Python module `bps`.
#[pymodule]
#[pyo3(name = "bps")]
fn bps_module(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("BpsError", m.py().get_type::<BpsError>())?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add_class::<PySoftmaxTable>()?;
    m.add_class::<PyGaussianMlp>()?;
    m.add_class::<categorical::PyCategoricalMlp>()?;
    m.add_class::<ask_tell::PyBehaviorSearch>()?;
    m.add_class::<ask_tell::PyBehavior>()?;
    m.add_class::<ask_tell::PyGenerator>()?;
    m.add_function(wrap_pyfunction!(estimate, m)?)?;
    m.add_function(wrap_pyfunction!(load_policy, m)?)?;
    m.add_function(wrap_pyfunction!(search::search, m)?)?;
    m.add_function(wrap_pyfunction!(exact_mse, m)?)?;
    m.add_function(wrap_pyfunction!(best_behavior, m)?)?;
    m.add_function(wrap_pyfunction!(tabular::optimal_behavior, m)?)?;
    m.add_function(wrap_pyfunction!(tabular::mdp_from_gymnasium, m)?)?;
    Ok(())
}
