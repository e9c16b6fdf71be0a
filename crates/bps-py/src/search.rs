//! `bps.search`: one behavior-policy-search run on a built-in domain or a Python environment,
//! returning the `bps bpg --json` record.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Condvar, Mutex};
use std::time::Duration;

use bps_cli::bpg::{self, Method, RunLabels};
use bps_cli::domains::{Domain, DomainPolicy, Loaded};
use bps_cli::search::{
    MethodKind, RunSpec, ValueModelKind, default_step_size, default_update, no_model,
};
use ope_core::DifferentiablePolicy;
use ope_models::{MaximumLikelihoodConfig, MaximumLikelihoodModel};
use ope_policies::{CategoricalMlp, SoftmaxTable, TimeDependentTable};
use pyo3::exceptions::PyRuntimeError;
use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::prelude::*;

use crate::categorical::PyCategoricalMlp;
use crate::envs::{PyEnv, PyValue, PythonEnvironment};
use crate::sequential::Sequential;
use crate::vector::PyVecEnv;
use crate::{RenameFlags, domain_policy, json_to_python, optional_whole, parse_choice, rust_error};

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
    env, policy, method = "bpg", iterations = None, batch = None, seed = None, *,
    horizon = None, gamma = None, callback = None,
    update = None, step_size = None, kl_radius = None, kappa = None, epsilon = None, model = None,
    ci = None, lower_bound = None
))]
#[allow(clippy::too_many_arguments)]
pub(crate) fn search<'py>(
    py: Python<'py>,
    env: &Bound<'py, PyAny>,
    policy: &Bound<'py, PyAny>,
    method: &str,
    iterations: Option<&Bound<'py, PyAny>>,
    batch: Option<&Bound<'py, PyAny>>,
    seed: Option<&Bound<'py, PyAny>>,
    horizon: Option<&Bound<'py, PyAny>>,
    gamma: Option<f64>,
    callback: Option<Py<PyAny>>,
    update: Option<&str>,
    step_size: Option<f64>,
    kl_radius: Option<f64>,
    kappa: Option<f64>,
    epsilon: Option<f64>,
    model: Option<&str>,
    ci: Option<&str>,
    lower_bound: Option<f64>,
) -> PyResult<Bound<'py, PyAny>> {
    let method: Method = parse_choice(method, "method")?;
    let intervals = crate::interval_flags(ci, lower_bound)?;
    intervals
        .check()
        .map_err(|e| rust_error(e).rename_flags())?;
    let epsilon = bpg::design_epsilon(method, epsilon).map_err(|e| rust_error(e).rename_flags())?;
    let model: Option<ValueModelKind> = model.map(|m| parse_choice(m, "model")).transpose()?;
    // Whole numbers are read here, so that a negative one is refused naming its argument.
    let iterations: usize = optional_whole(iterations, "iterations")?.unwrap_or(100);
    let batch: Option<usize> = optional_whole(batch, "batch")?;
    let seed: u64 = optional_whole(seed, "seed")?.unwrap_or(0);
    let horizon: Option<usize> = optional_whole(horizon, "horizon")?;
    let flags = crate::update_flags(update, step_size, kl_radius, kappa)?;
    if let Some(callback) = &callback {
        if !callback.bind(py).is_callable() {
            return Err(PyTypeError::new_err("callback must be callable"));
        }
    }
    let callback = Callback {
        function: callback,
        error: Mutex::new(None),
    };
    let per_decision = method.is_per_decision();
    let (json, behavior) = if let Ok(name) = env.extract::<String>() {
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
            default_update(domain),
            default_step_size(domain, &label, per_decision),
        )
        .map_err(|e| rust_error(e).rename_flags())?;
        // DR's start-state control variate takes the domain's default number of draws.
        let draws = bpg::initial_state_draws(method, None, domain).map_err(rust_error)?;
        let model =
            bpg::value_model(method, model, domain).map_err(|e| rust_error(e).rename_flags())?;
        let kind = bpg::method_kind_with_epsilon(method, update, draws, model, epsilon);
        let batch = batch.unwrap_or_else(|| bps_cli::search::batch_size(domain));
        bpg::check_counts(batch, iterations).map_err(|e| rust_error(e).rename_flags())?;
        let evaluation = domain_policy(policy, Some(domain))?;
        let loaded = Loaded::new(domain, evaluation.clone()).map_err(rust_error)?;
        bpg::check_memory(batch, iterations, loaded.horizon())
            .map_err(|e| rust_error(e).rename_flags())?;
        let value_bounds = bps_cli::intervals::value_bounds(&loaded, &kind);
        bps_cli::intervals::check_bounds(&intervals, value_bounds, method.name())
            .map_err(|e| rust_error(e).rename_flags())?;
        let spec = RunSpec {
            kind,
            iterations,
            batch_size: batch,
            seed,
        };
        let interrupt = AtomicBool::new(false);
        let (report, signal) = interruptible(
            py,
            &interrupt,
            |_| {},
            || {
                bps_cli::search::run_search_until(
                    &loaded,
                    &spec,
                    &mut |r| callback.call(r),
                    &interrupt,
                )
            },
        );
        if let Some(signal) = signal {
            return Err(signal);
        }
        let report = report.map_err(rust_error);
        if let Some(error) = callback.take_error() {
            return Err(error);
        }
        let labels = RunLabels {
            method: method.name(),
            domain: domain.name(),
            policy: &label,
            update,
            initial_state_draws: draws,
            epsilon,
            model: bpg::model_label(method, model),
            seed,
            batch_size: batch,
            intervals,
            value_bounds,
        };
        let report = report?;
        let json = bpg::to_json(&labels, &report).map_err(rust_error)?;
        let behavior = final_behavior(
            py,
            &EnvPolicy::Domain(evaluation),
            &report.behavior_parameters,
        )?;
        (json, behavior)
    } else {
        let policy = env_policy(policy)?;
        // A Python environment gets the defaults of the built-in domains of its policy class
        // (a categorical MLP the neural ones).
        let like = match policy {
            EnvPolicy::Domain(DomainPolicy::Table(_)) => Domain::Gridworld,
            _ => Domain::CartPoleSwingUp,
        };
        let update = bpg::update_rule(
            &flags,
            method,
            default_update(like),
            default_step_size(like, "", per_decision),
        )
        .map_err(|e| rust_error(e).rename_flags())?;
        if let Some(kind) = model {
            if !matches!(method, Method::Dr | Method::DrBpg) {
                bpg::value_model(method, Some(kind), like)
                    .map_err(|e| rust_error(e).rename_flags())?;
            }
            return Err(PyValueError::new_err(format!(
                "model=\"{}\" is for the built-in continuous domains: on a Python environment \
                 {} uses the maximum-likelihood model of its Discrete states and actions, which \
                 already has a value for every action",
                kind.name(),
                method.name()
            )));
        }
        let kind = bpg::method_kind_with_epsilon(method, update, None, None, epsilon);
        let tabular = matches!(policy, EnvPolicy::Domain(DomainPolicy::Table(_)));
        if !tabular && matches!(kind, MethodKind::DrBpg { .. } | MethodKind::Dr { .. }) {
            return Err(PyValueError::new_err(format!(
                "{} needs a model of the environment: on a Python environment only with a \
                 SoftmaxTable policy (the maximum-likelihood model of a Discrete environment)",
                method.name()
            )));
        }
        if !tabular && kind.design_config().is_some() {
            return Err(PyValueError::new_err(format!(
                "{} needs a tabular problem: a SoftmaxTable policy on an environment with \
                 Discrete observations and actions",
                method.name()
            )));
        }
        if matches!(kind, MethodKind::DesignExact { .. }) {
            return Err(PyValueError::new_err(
                "design-exact needs the true MDP: it is a reference row of the built-in \
                 gridworlds; use method=\"design\" or \"dr-design\" on your environment",
            ));
        }
        let batch = batch.unwrap_or(100);
        bpg::check_counts(batch, iterations).map_err(|e| rust_error(e).rename_flags())?;
        bps_cli::intervals::check_bounds(&intervals, None, method.name())
            .map_err(|e| rust_error(e).rename_flags())?;
        let copies = crate::vector::vector_width(env)?;
        let horizon = match horizon {
            Some(0) => return Err(PyValueError::new_err("horizon must be at least 1")),
            Some(h) => h,
            None => spec_horizon(env, copies.is_some())?,
        };
        bpg::check_memory(batch, iterations, horizon).map_err(|e| rust_error(e).rename_flags())?;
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
        check_spaces(env, &policy, copies.is_some())?;
        let _in_use = InUse::claim(env)?;
        let run = PythonRun {
            env: env.clone().unbind(),
            horizon,
            gamma,
            spec,
            callback: &callback,
            copies,
        };
        let evaluation = policy.clone();
        let report = match policy {
            EnvPolicy::Domain(DomainPolicy::Table(table)) => run.run_table(py, table),
            EnvPolicy::Domain(DomainPolicy::Gaussian(mlp)) => {
                let size = mlp.observation_dim();
                run.run::<Vec<f64>, Vec<f64>, _>(py, mlp, size)
            }
            EnvPolicy::Categorical(mlp) => {
                let size = mlp.observation_dim();
                run.run::<Vec<f64>, usize, _>(py, mlp, size)
            }
        }?;
        let class = crate::envs::type_name(env);
        let labels = RunLabels {
            method: method.name(),
            domain: &class,
            policy: "custom",
            update,
            initial_state_draws: None,
            epsilon,
            // dr and dr-bpg here use the maximum-likelihood model of the Discrete environment.
            model: bpg::model_label(method, None),
            seed,
            batch_size: batch,
            intervals,
            value_bounds: None,
        };
        let json = bpg::to_json(&labels, &report).map_err(rust_error)?;
        (
            json,
            final_behavior(py, &evaluation, &report.behavior_parameters)?,
        )
    };
    let result = json_to_python(py, &json)?;
    result.set_item("behavior", behavior)?;
    Ok(result)
}

/// The behavior policy a run ended with, from its parameters: an object of the evaluation
/// policy's class (the evaluation policy itself for the on-policy methods), or for the design
/// methods, whose behavior is a time-dependent table of the evaluation table's temperature,
/// its probabilities as a NumPy array of shape (n_steps, n_states, n_actions), as
/// `bps.optimal_behavior` gives them.
fn final_behavior(
    py: Python<'_>,
    evaluation: &EnvPolicy,
    parameters: &[f64],
) -> PyResult<Py<PyAny>> {
    fn with<P: DifferentiablePolicy<O, A> + Clone, O, A>(
        policy: &P,
        parameters: &[f64],
    ) -> PyResult<P> {
        let mut behavior = policy.clone();
        behavior.set_parameters(parameters).map_err(rust_error)?;
        Ok(behavior)
    }
    Ok(match evaluation {
        EnvPolicy::Domain(DomainPolicy::Table(table)) => {
            let cells = table.n_states() * table.n_actions();
            if parameters.len() == cells {
                let inner: SoftmaxTable = with::<_, usize, usize>(table, parameters)?;
                Py::new(py, crate::policies::PySoftmaxTable { inner })?.into_any()
            } else {
                let n_steps = parameters.len() / cells;
                let design = TimeDependentTable::new(
                    n_steps,
                    table.n_states(),
                    table.n_actions(),
                    table.temperature(),
                    parameters.to_vec(),
                )
                .map_err(rust_error)?;
                crate::envs::numpy_array(py, design.probability_layers())?
                    .call_method1("reshape", ((n_steps, table.n_states(), table.n_actions()),))?
                    .unbind()
            }
        }
        EnvPolicy::Domain(DomainPolicy::Gaussian(mlp)) => {
            let inner = with::<_, Vec<f64>, Vec<f64>>(mlp, parameters)?;
            Py::new(py, crate::policies::PyGaussianMlp { inner })?.into_any()
        }
        EnvPolicy::Categorical(mlp) => {
            let inner = with::<_, Vec<f64>, usize>(mlp, parameters)?;
            Py::new(py, PyCategoricalMlp { inner })?.into_any()
        }
    })
}

/// The policy of a search on a Python environment: a class the built-in domains take too, or
/// a categorical MLP (continuous observations, discrete actions), which only Python
/// environments take.
#[derive(Clone)]
enum EnvPolicy {
    Domain(DomainPolicy),
    Categorical(CategoricalMlp),
}

fn env_policy(policy: &Bound<'_, PyAny>) -> PyResult<EnvPolicy> {
    match policy.extract::<PyCategoricalMlp>() {
        Ok(categorical) => Ok(EnvPolicy::Categorical(categorical.inner)),
        Err(_) => Ok(EnvPolicy::Domain(domain_policy(policy, None)?)),
    }
}

/// The episode cap of a gymnasium environment made with `gymnasium.make`:
/// `env.spec.max_episode_steps`; for a vector environment without a spec (a `SyncVectorEnv`
/// built from functions), its first copy's, `env.get_attr("spec")[0].max_episode_steps`.
pub(crate) fn spec_horizon(env: &Bound<'_, PyAny>, vector: bool) -> PyResult<usize> {
    let missing = || {
        PyValueError::new_err(
            "horizon= is required for a Python environment without spec.max_episode_steps",
        )
    };
    let own = env
        .getattr("spec")
        .and_then(|spec| spec.getattr("max_episode_steps"))
        .ok()
        .filter(|steps| !steps.is_none());
    let steps = match own {
        Some(steps) => steps,
        None if vector => env
            .call_method1("get_attr", ("spec",))
            .and_then(|specs| specs.get_item(0))
            .and_then(|spec| spec.getattr("max_episode_steps"))
            .map_err(|_| missing())?,
        None => return Err(missing()),
    };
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
    /// The number of copies of a gymnasium vector environment, `None` for a single one.
    copies: Option<usize>,
}

impl PythonRun<'_> {
    /// A run with a softmax-table policy: the design methods in the time-indexed environment,
    /// the DR methods with the maximum-likelihood model of the environment's states and
    /// actions, the others as [`PythonRun::run`] does.
    fn run_table(self, py: Python<'_>, table: SoftmaxTable) -> PyResult<bps::RunReport> {
        let size = table.n_states();
        let uses_model = matches!(
            self.spec.kind,
            MethodKind::Dr { .. } | MethodKind::DrBpg { .. }
        );
        if self.spec.kind.design_config().is_none() && !uses_model {
            return self.run::<usize, usize, _>(py, table, size);
        }
        match self.copies {
            None => {
                let environment =
                    PyEnv::new(self.env.clone_ref(py), self.horizon, self.gamma, size);
                self.run_table_in(py, environment, table)
            }
            Some(n) => {
                let environment =
                    PyVecEnv::new(self.env.clone_ref(py), n, self.horizon, self.gamma, size);
                self.run_table_in(py, environment, table)
            }
        }
    }

    /// [`PythonRun::run_table`]'s design and DR methods in `environment`.
    fn run_table_in<E>(
        self,
        py: Python<'_>,
        environment: E,
        table: SoftmaxTable,
    ) -> PyResult<bps::RunReport>
    where
        E: PythonEnvironment<Observation = usize, Action = usize>,
    {
        let (callback, spec) = (self.callback, self.spec);
        let config = MaximumLikelihoodConfig::new(
            table.n_states(),
            table.n_actions(),
            self.horizon,
            self.gamma,
        );
        self.on_worker(py, &environment, |interrupt| {
            if spec.kind.design_config().is_some() {
                bps_cli::search::run_design_until(
                    &environment,
                    &table,
                    &spec,
                    None,
                    &mut |r| callback.call(r),
                    interrupt,
                )
            } else {
                let model = || {
                    Ok(
                        Box::new(MaximumLikelihoodModel::with_policy(config, &table)?)
                            as bps_cli::search::BoxedModel<usize, usize>,
                    )
                };
                bps_cli::search::run_generic_until(
                    &environment,
                    &Sequential(table.clone()),
                    &spec,
                    model,
                    &mut |r| callback.call(r),
                    interrupt,
                )
            }
        })
    }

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
        let (env, horizon, gamma) = (self.env.clone_ref(py), self.horizon, self.gamma);
        match self.copies {
            None => {
                let environment = PyEnv::<O, A>::new(env, horizon, gamma, observation_size);
                self.run_in(py, environment, policy)
            }
            Some(n) => {
                let environment = PyVecEnv::<O, A>::new(env, n, horizon, gamma, observation_size);
                self.run_in(py, environment, policy)
            }
        }
    }

    /// [`PythonRun::run`] in `environment` (a single or a vector environment): a vector
    /// environment's copies advance in lock-step groups, one `step` call per time step.
    fn run_in<E, P>(self, py: Python<'_>, environment: E, policy: P) -> PyResult<bps::RunReport>
    where
        E: PythonEnvironment,
        E::Observation: 'static,
        E::Action: 'static,
        P: DifferentiablePolicy<E::Observation, E::Action> + Clone + 'static,
    {
        let policy = Sequential(policy);
        let (callback, spec) = (self.callback, self.spec);
        self.on_worker(py, &environment, |interrupt| {
            bps_cli::search::run_generic_until(
                &environment,
                &policy,
                &spec,
                no_model,
                &mut |r| callback.call(r),
                interrupt,
            )
        })
    }

    /// Runs `work` on one worker thread, in a one-thread pool (one Python object holds one
    /// episode at a time), with the interpreter released except inside each call to Python.
    /// The worker attaches once and detaches for the run, so that it keeps its Python thread
    /// state: each step's attach then only takes the GIL (an attach from a thread without one
    /// creates and destroys a thread state, several times the cost of a step). Ctrl-C is kept
    /// by `environment`, so the step under way is the last. A Python error of the environment,
    /// then one of the callback, comes before the run's own result.
    fn on_worker<E, W>(&self, py: Python<'_>, environment: &E, work: W) -> PyResult<bps::RunReport>
    where
        E: PythonEnvironment,
        W: FnOnce(&AtomicBool) -> anyhow::Result<bps::RunReport> + Send,
    {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .map_err(rust_error)?;
        let interrupt = AtomicBool::new(false);
        let (report, _) = interruptible(
            py,
            &interrupt,
            |signal| environment.keep_error(signal),
            || pool.install(|| Python::attach(|py| py.detach(|| work(&interrupt)))),
        );
        if let Some(error) = environment.take_python_error() {
            return Err(error);
        }
        if let Some(error) = self.callback.take_error() {
            return Err(error);
        }
        report.map_err(rust_error)
    }
}

/// Runs `work` on a thread of its own while this thread, the interpreter's main thread when
/// `bps.search` is called from it, checks for signals every 20 ms: Python runs signal handlers
/// only there, so a run that blocked it would ignore Ctrl-C until it ended. A signal's
/// exception (`KeyboardInterrupt`) sets `interrupt` (the run ends after its batch), is shown to
/// `on_signal`, and is returned beside `work`'s result.
fn interruptible<T: Send>(
    py: Python<'_>,
    interrupt: &AtomicBool,
    on_signal: impl Fn(PyErr),
    work: impl FnOnce() -> T + Send,
) -> (T, Option<PyErr>) {
    let mut signal = None;
    let finished = (Mutex::new(false), Condvar::new());
    let result = std::thread::scope(|scope| {
        let handle = scope.spawn(|| {
            let result = work();
            let (done, wake) = &finished;
            *done.lock().unwrap_or_else(|e| e.into_inner()) = true;
            wake.notify_all();
            result
        });
        loop {
            let done = py.detach(|| {
                let (done, wake) = &finished;
                let guard = done.lock().unwrap_or_else(|e| e.into_inner());
                let (guard, _) = wake
                    .wait_timeout_while(guard, Duration::from_millis(20), |done| !*done)
                    .unwrap_or_else(|e| e.into_inner());
                *guard
            });
            if done {
                break;
            }
            if signal.is_none() {
                if let Err(error) = py.check_signals() {
                    interrupt.store(true, Ordering::Relaxed);
                    on_signal(error.clone_ref(py));
                    signal = Some(error);
                }
            }
        }
        handle.join()
    });
    match result {
        Ok(value) => (value, signal),
        Err(panic) => std::panic::resume_unwind(panic),
    }
}

/// The Python environments that a `bps.search` is running on, by object identity: one object
/// holds one episode, so a second search on it (from another thread, or from a callback)
/// would interleave episodes and give wrong numbers without any error.
static IN_USE: Mutex<Vec<usize>> = Mutex::new(Vec::new());

/// A claim on a Python environment for the length of one run.
struct InUse(usize);

impl InUse {
    fn claim(env: &Bound<'_, PyAny>) -> PyResult<Self> {
        let id = env.as_ptr() as usize;
        let mut in_use = IN_USE.lock().unwrap_or_else(|e| e.into_inner());
        if in_use.contains(&id) {
            return Err(PyRuntimeError::new_err(format!(
                "this {} object is already in use by another bps.search (in another thread, \
                 or in a callback of this one): one environment object holds one episode at a \
                 time, so give each concurrent search an environment of its own",
                crate::envs::type_name(env)
            )));
        }
        in_use.push(id);
        Ok(Self(id))
    }
}

impl Drop for InUse {
    fn drop(&mut self) {
        let mut in_use = IN_USE.lock().unwrap_or_else(|e| e.into_inner());
        in_use.retain(|&id| id != self.0);
    }
}

/// Refuses a policy that does not fit the environment's declared `action_space` and
/// `observation_space` (gymnasium's `Discrete(n, start)` and `Box` shapes), before the first
/// step: otherwise the environment fails on the first wrong action, inside its own code
/// (`KeyError: 4`, an `AssertionError` of gymnasium's checker). An environment without the
/// attributes is not checked.
fn check_spaces(env: &Bound<'_, PyAny>, policy: &EnvPolicy, vector: bool) -> PyResult<()> {
    // A vector environment's own spaces are batched; one copy's are `single_*`.
    let prefix = if vector { "single_" } else { "" };
    let space = |name: &str| {
        env.getattr(format!("{prefix}{name}"))
            .ok()
            .filter(|s| !s.is_none())
    };
    let discrete = |space: &Bound<'_, PyAny>| -> PyResult<Option<(usize, i64)>> {
        let Ok(n) = space.getattr("n") else {
            return Ok(None);
        };
        let start = match space.getattr("start") {
            Ok(start) => start.extract::<i64>().unwrap_or(0),
            Err(_) => 0,
        };
        Ok(n.extract::<usize>().ok().map(|n| (n, start)))
    };
    let width = |space: &Bound<'_, PyAny>| -> Option<usize> {
        let shape: Vec<usize> = space.getattr("shape").ok()?.extract().ok()?;
        Some(shape.iter().product())
    };
    let describe = |space: &Bound<'_, PyAny>| {
        space
            .repr()
            .map_or_else(|_| crate::envs::type_name(space), |r| r.to_string())
    };
    let refuse = |message: String| Err(PyValueError::new_err(message));
    match policy {
        EnvPolicy::Domain(DomainPolicy::Table(table)) => {
            if let Some(actions) = space("action_space") {
                match discrete(&actions)? {
                    Some((_, start)) if start != 0 => {
                        return refuse(format!(
                            "env.{prefix}action_space is {}, whose actions start at {start}; a \
                             SoftmaxTable's actions are 0..{}",
                            describe(&actions),
                            table.n_actions()
                        ));
                    }
                    Some((n, _)) if n != table.n_actions() => {
                        return refuse(format!(
                            "the policy has {} actions, but env.{prefix}action_space is {} ({n} \
                             actions): give a SoftmaxTable of shape (n_states, {n})",
                            table.n_actions(),
                            describe(&actions)
                        ));
                    }
                    Some(_) => {}
                    None => {
                        return refuse(format!(
                            "env.{prefix}action_space is {}, not Discrete: a SoftmaxTable takes \
                             integer actions; use a GaussianMlp for continuous actions",
                            describe(&actions)
                        ));
                    }
                }
            }
            if let Some(observations) = space("observation_space") {
                if let Some((n, start)) = discrete(&observations)? {
                    if start != 0 || n > table.n_states() {
                        return refuse(format!(
                            "env.{prefix}observation_space is {}, but the policy has states \
                             0..{}: give a SoftmaxTable with a row for every state",
                            describe(&observations),
                            table.n_states()
                        ));
                    }
                }
            }
        }
        EnvPolicy::Categorical(mlp) => {
            if let Some(actions) = space("action_space") {
                match discrete(&actions)? {
                    Some((_, start)) if start != 0 => {
                        return refuse(format!(
                            "env.{prefix}action_space is {}, whose actions start at {start}; a \
                             CategoricalMlp's actions are 0..{}",
                            describe(&actions),
                            mlp.n_actions()
                        ));
                    }
                    Some((n, _)) if n != mlp.n_actions() => {
                        return refuse(format!(
                            "the policy has {} actions, but env.{prefix}action_space is {} ({n} \
                             actions): give a CategoricalMlp with n_actions={n}",
                            mlp.n_actions(),
                            describe(&actions)
                        ));
                    }
                    Some(_) => {}
                    None => {
                        return refuse(format!(
                            "env.{prefix}action_space is {}, not Discrete: a CategoricalMlp gives \
                             integer actions; use a GaussianMlp for continuous actions",
                            describe(&actions)
                        ));
                    }
                }
            }
            if let Some(observations) = space("observation_space") {
                if discrete(&observations)?.is_some() {
                    return refuse(format!(
                        "env.{prefix}observation_space is {}, which is discrete: a CategoricalMlp \
                         reads vectors of floats; use a SoftmaxTable for discrete states",
                        describe(&observations)
                    ));
                }
                if let Some(width) = width(&observations) {
                    if width != mlp.observation_dim() {
                        return refuse(format!(
                            "the policy's obs_dim is {}, but env.{prefix}observation_space is {} \
                             ({width} value{})",
                            mlp.observation_dim(),
                            describe(&observations),
                            if width == 1 { "" } else { "s" }
                        ));
                    }
                }
            }
        }
        EnvPolicy::Domain(DomainPolicy::Gaussian(mlp)) => {
            for (name, dim, what) in [
                ("action_space", mlp.action_dim(), "action_dim"),
                ("observation_space", mlp.observation_dim(), "obs_dim"),
            ] {
                let Some(declared) = space(name) else {
                    continue;
                };
                if discrete(&declared)?.is_some() {
                    let instead = if name == "action_space" {
                        "a CategoricalMlp for Discrete actions"
                    } else {
                        "a SoftmaxTable for discrete spaces"
                    };
                    return refuse(format!(
                        "env.{prefix}{name} is {}, which is discrete: a GaussianMlp takes and gives \
                         vectors of floats; use {instead}",
                        describe(&declared)
                    ));
                }
                if let Some(width) = width(&declared) {
                    if width != dim {
                        return refuse(format!(
                            "the policy's {what} is {dim}, but env.{prefix}{name} is {} ({width} \
                             value{})",
                            describe(&declared),
                            if width == 1 { "" } else { "s" }
                        ));
                    }
                }
            }
        }
    }
    Ok(())
}
