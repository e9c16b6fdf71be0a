//! `bps.search`: one behavior-policy-search run on a built-in domain or a Python environment,
//! returning the `bps bpg --json` record.

use std::sync::Mutex;

use bps_cli::bpg::{self, Method, Rule, RunLabels, UpdateFlags};
use bps_cli::domains::{Domain, DomainPolicy, Loaded};
use bps_cli::search::{MethodKind, RunSpec, default_step_size, default_update, no_model};
use ope_core::DifferentiablePolicy;
use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::prelude::*;

use crate::envs::{PyEnv, PyValue};
use crate::sequential::Sequential;
use crate::{RenameFlags, domain_policy, json_to_python, parse_choice, rust_error};

/// A callback of each iteration's record, and the first exception it raised (after which it
/// is not called again; the exception is raised when the run ends).
struct Callback {
    function: Option<Py<PyAny>>,
    error: Mutex<Option<PyErr>>,
}

impl Callback {
    fn call(&self, record: &bps::IterationRecord) {
        let Some(function) = &self.function else {
            return;
        };
        let Ok(mut error) = self.error.lock() else {
            return;
        };
        if error.is_some() {
            return;
        }
        let called = Python::attach(|py| -> PyResult<()> {
            let json = bpg::iteration_json(record).map_err(rust_error)?;
            function.bind(py).call1((json_to_python(py, &json)?,))?;
            Ok(())
        });
        if let Err(e) = called {
            *error = Some(e);
        }
    }

    fn take_error(&self) -> Option<PyErr> {
        self.error.lock().map_or(None, |mut e| e.take())
    }
}

/// One behavior-policy-search run (`bps bpg --json` as a dict); see `bps.pyi`.
#[pyfunction]
#[pyo3(signature = (
    env, policy, method = "bpg", iterations = 100, batch = None, seed = 0, *,
    horizon = None, gamma = None, callback = None,
    update = None, step_size = None, kl_radius = None, kappa = None,
    ci = None, lower_bound = None
))]
#[allow(clippy::too_many_arguments)]
pub(crate) fn search<'py>(
    py: Python<'py>,
    env: &Bound<'py, PyAny>,
    policy: &Bound<'py, PyAny>,
    method: &str,
    iterations: usize,
    batch: Option<usize>,
    seed: u64,
    horizon: Option<usize>,
    gamma: Option<f64>,
    callback: Option<Py<PyAny>>,
    update: Option<&str>,
    step_size: Option<f64>,
    kl_radius: Option<f64>,
    kappa: Option<f64>,
    ci: Option<&str>,
    lower_bound: Option<f64>,
) -> PyResult<Bound<'py, PyAny>> {
    let method: Method = parse_choice(method, "method")?;
    let intervals = crate::interval_flags(ci, lower_bound)?;
    intervals
        .check()
        .map_err(|e| rust_error(e).rename_flags())?;
    let flags = UpdateFlags {
        update: update
            .map(|u| parse_choice::<Rule>(u, "update"))
            .transpose()?,
        step_size,
        kl_radius,
        kappa,
    };
    if let Some(callback) = &callback {
        if !callback.bind(py).is_callable() {
            return Err(PyTypeError::new_err("callback must be callable"));
        }
    }
    let callback = Callback {
        function: callback,
        error: Mutex::new(None),
    };
    let per_decision = matches!(method, Method::PdisBpg | Method::DrBpg);
    let json = if let Ok(name) = env.extract::<String>() {
        let domain = Domain::from_name(&name).map_err(rust_error)?;
        for (given, what) in [(horizon.is_some(), "horizon"), (gamma.is_some(), "gamma")] {
            if given {
                return Err(PyValueError::new_err(format!(
                    "{what}= applies to Python environments only: {name} has its own"
                )));
            }
        }
        let label = policy
            .extract::<String>()
            .unwrap_or_else(|_| "custom".to_string());
        let update = bpg::update_rule(
            &flags,
            method,
            default_update(domain, &label, per_decision),
            default_step_size(domain, &label, per_decision),
        )
        .map_err(|e| rust_error(e).rename_flags())?;
        // DR's start-state control variate takes the domain's default number of draws.
        let draws = bpg::initial_state_draws(method, None, domain).map_err(rust_error)?;
        let kind = bpg::method_kind(method, update, draws);
        let batch = batch.unwrap_or_else(|| bps_cli::search::batch_size(domain));
        bpg::check_counts(batch, iterations).map_err(|e| rust_error(e).rename_flags())?;
        let loaded =
            Loaded::new(domain, domain_policy(policy, Some(domain))?).map_err(rust_error)?;
        let value_bounds = bps_cli::intervals::value_bounds(&loaded, &kind);
        bps_cli::intervals::check_bounds(&intervals, value_bounds, method.name())
            .map_err(|e| rust_error(e).rename_flags())?;
        let spec = RunSpec {
            kind,
            iterations,
            batch_size: batch,
            seed,
        };
        let report = py
            .detach(|| bps_cli::search::run_search(&loaded, &spec, &mut |r| callback.call(r)))
            .map_err(rust_error);
        if let Some(error) = callback.take_error() {
            return Err(error);
        }
        let labels = RunLabels {
            method: method.name(),
            domain: domain.name(),
            policy: &label,
            update,
            initial_state_draws: draws,
            seed,
            batch_size: batch,
            intervals,
            value_bounds,
        };
        bpg::to_json(&labels, &report?).map_err(rust_error)?
    } else {
        let policy = domain_policy(policy, None)?;
        // A Python environment gets the defaults of the built-in domains of its policy class.
        let like = match policy {
            DomainPolicy::Table(_) => Domain::Gridworld,
            DomainPolicy::Gaussian(_) => Domain::CartPoleSwingUp,
        };
        let update = bpg::update_rule(
            &flags,
            method,
            default_update(like, "", per_decision),
            default_step_size(like, "", per_decision),
        )
        .map_err(|e| rust_error(e).rename_flags())?;
        let kind = bpg::method_kind(method, update, None);
        if matches!(kind, MethodKind::DrBpg { .. } | MethodKind::Dr { .. }) {
            return Err(PyValueError::new_err(format!(
                "{} needs a model of the environment: use it on the built-in domains",
                method.name()
            )));
        }
        let batch = batch.unwrap_or(100);
        bpg::check_counts(batch, iterations).map_err(|e| rust_error(e).rename_flags())?;
        bps_cli::intervals::check_bounds(&intervals, None, method.name())
            .map_err(|e| rust_error(e).rename_flags())?;
        let horizon = match horizon {
            Some(0) => return Err(PyValueError::new_err("horizon must be at least 1")),
            Some(h) => h,
            None => spec_horizon(env)?,
        };
        let gamma = gamma.unwrap_or(1.0);
        if !(0.0..=1.0).contains(&gamma) {
            return Err(PyValueError::new_err(format!(
                "gamma must lie in [0, 1], got {gamma}"
            )));
        }
        let spec = RunSpec {
            kind,
            iterations,
            batch_size: batch,
            seed,
        };
        let run = PythonRun {
            env: env.clone().unbind(),
            horizon,
            gamma,
            spec,
            callback: &callback,
        };
        let report = match policy {
            DomainPolicy::Table(table) => {
                let size = table.n_states();
                run.run::<usize, usize, _>(py, table, size)
            }
            DomainPolicy::Gaussian(mlp) => {
                let size = mlp.observation_dim();
                run.run::<Vec<f64>, Vec<f64>, _>(py, mlp, size)
            }
        }?;
        let class = crate::envs::type_name(env);
        let labels = RunLabels {
            method: method.name(),
            domain: &class,
            policy: "custom",
            update,
            initial_state_draws: None,
            seed,
            batch_size: batch,
            intervals,
            value_bounds: None,
        };
        bpg::to_json(&labels, &report).map_err(rust_error)?
    };
    json_to_python(py, &json)
}

/// The episode cap of a gymnasium environment made with `gymnasium.make`:
/// `env.spec.max_episode_steps`.
fn spec_horizon(env: &Bound<'_, PyAny>) -> PyResult<usize> {
    let missing = || {
        PyValueError::new_err(
            "horizon= is required for a Python environment without spec.max_episode_steps",
        )
    };
    let steps = env
        .getattr("spec")
        .and_then(|spec| spec.getattr("max_episode_steps"))
        .map_err(|_| missing())?;
    match steps.extract::<usize>() {
        Ok(h) if h > 0 => Ok(h),
        _ => Err(missing()),
    }
}

/// A run on a Python environment.
struct PythonRun<'a> {
    env: Py<PyAny>,
    horizon: usize,
    gamma: f64,
    spec: RunSpec,
    callback: &'a Callback,
}

impl PythonRun<'_> {
    /// Runs on one worker thread (one Python object holds one episode at a time), with the
    /// interpreter released except inside each call to Python.
    fn run<O, A, P>(
        self,
        py: Python<'_>,
        policy: P,
        observation_size: usize,
    ) -> PyResult<bps::RunReport>
    where
        O: PyValue + 'static,
        A: PyValue + 'static,
        P: DifferentiablePolicy<O, A> + Clone + 'static,
    {
        let environment = PyEnv::<O, A>::new(self.env, self.horizon, self.gamma, observation_size);
        let policy = Sequential(policy);
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .map_err(rust_error)?;
        let callback = self.callback;
        let spec = self.spec;
        // The worker attaches once and detaches for the run, so that it keeps its Python
        // thread state: each step's attach then only takes the GIL (an attach from a thread
        // without one creates and destroys a thread state, several times the cost of a step).
        let report = py.detach(|| {
            pool.install(|| {
                Python::attach(|py| {
                    py.detach(|| {
                        bps_cli::search::run_generic(
                            &environment,
                            &policy,
                            &spec,
                            no_model,
                            &mut |r| callback.call(r),
                        )
                    })
                })
            })
        });
        if let Some(error) = environment.take_error() {
            return Err(error);
        }
        if let Some(error) = callback.take_error() {
            return Err(error);
        }
        report.map_err(rust_error)
    }
}
