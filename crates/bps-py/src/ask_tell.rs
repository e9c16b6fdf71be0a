//! `bps.BehaviorSearch`: ask/tell over `bps::AskTell`, for batches run in the user's own
//! system; `bps.Behavior`, the policy it hands out; `bps.Generator`, the generator `bps.search`
//! gives each trajectory, for a client that wants `bps.search`'s numbers to the bit.
//!
//! The policy is wrapped in [`Sequential`] as `bps.search` wraps it on a Python environment,
//! so a told batch is reduced in the same row order as `bps.search`'s: the same trajectories
//! give the same estimate and the same next behavior.

use std::path::PathBuf;
use std::sync::{Arc, Mutex};

use bps::ask_tell::{AskTell, LoggedSystem, ModelFactory, SearchMethod, saved_metadata};
use bps::{BpgConfig, BpgEstimator};
use bps_cli::bpg::{self, Method, RunLabels};
use bps_cli::domains::{Domain, DomainPolicy};
use bps_cli::search::{default_step_size, default_update};
use ope_core::seeding::SeedRng;
use ope_core::{DifferentiablePolicy, Policy};
use ope_models::{MaximumLikelihoodConfig, MaximumLikelihoodModel};
use ope_policies::{CategoricalMlp, GaussianMlp, SoftmaxTable};
use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};
use rand::RngExt;
use serde::{Deserialize, Serialize};

use crate::categorical::PyCategoricalMlp;
use crate::envs::{PyValue, type_name};
use crate::policies::{PyGaussianMlp, PySoftmaxTable};
use crate::sequential::Sequential;
use crate::{RenameFlags, domain_policy, json_to_python, optional_whole, parse_choice, rust_error};

type Search<O, A, P> = AskTell<LoggedSystem<O, A>, Sequential<P>>;

/// A search of one of the three policy classes.
enum AnySearch {
    Table(Search<usize, usize, SoftmaxTable>),
    Gaussian(Search<Vec<f64>, Vec<f64>, GaussianMlp>),
    Categorical(Search<Vec<f64>, usize, CategoricalMlp>),
}

/// `$body` with `$s` bound to the search, whatever its policy class.
macro_rules! each {
    ($search:expr, $s:ident => $body:expr) => {
        match $search {
            AnySearch::Table($s) => $body,
            AnySearch::Gaussian($s) => $body,
            AnySearch::Categorical($s) => $body,
        }
    };
}

/// What a saved state records beside the library's payload, to be loaded again.
#[derive(Serialize, Deserialize)]
struct Metadata {
    /// `softmax-table`, `gaussian-mlp` or `categorical-mlp`.
    policy_class: String,
    /// The most steps a told episode may have; `None`: no limit.
    horizon: Option<usize>,
    gamma: f64,
}

/// A behavior search whose batches the caller runs; see `bps.pyi`.
#[pyclass(name = "BehaviorSearch", module = "bps")]
pub(crate) struct PyBehaviorSearch {
    search: Mutex<AnySearch>,
}

/// A policy handed out by a search, for batch `batch`; see `bps.pyi`.
#[pyclass(name = "Behavior", module = "bps", frozen)]
pub(crate) struct PyBehavior {
    policy: BehaviorPolicy,
    batch: usize,
}

#[derive(Clone)]
enum BehaviorPolicy {
    Table(SoftmaxTable),
    Gaussian(GaussianMlp),
    Categorical(CategoricalMlp),
}

/// The generator `bps.search` gives one trajectory; see `bps.pyi`.
#[pyclass(name = "Generator", module = "bps")]
pub(crate) struct PyGenerator {
    rng: SeedRng,
}

fn system<O, A>(horizon: Option<usize>, gamma: f64) -> PyResult<LoggedSystem<O, A>> {
    LoggedSystem::new(horizon.unwrap_or(usize::MAX), gamma, None, None).map_err(rust_error)
}

/// DR's model for a softmax table, as `bps.search` fits it on a Discrete environment: the
/// maximum-likelihood model of the MDP with the table's states and actions, the horizon and γ.
/// It needs a horizon (its values are indexed by steps left); without one, the DR methods are
/// refused when the search is made, and this is never called.
fn table_model(
    horizon: Option<usize>,
    gamma: f64,
) -> ModelFactory<usize, usize, Sequential<SoftmaxTable>> {
    Arc::new(move |policy: &Sequential<SoftmaxTable>| {
        let horizon = horizon.ok_or_else(|| ope_models::Error::InvalidParameter {
            name: "horizon",
            reason: "DR's maximum-likelihood model needs a horizon".into(),
        })?;
        let config =
            MaximumLikelihoodConfig::new(policy.0.n_states(), policy.0.n_actions(), horizon, gamma);
        Ok(Box::new(MaximumLikelihoodModel::with_policy(
            config, policy,
        )?))
    })
}

impl AnySearch {
    fn metadata(&self) -> PyResult<Metadata> {
        let value = each!(self, s => s.metadata().clone());
        serde_json::from_value(value).map_err(rust_error)
    }
}

#[pymethods]
impl PyBehaviorSearch {
    #[new]
    #[pyo3(signature = (
        policy, method = "bpg", batch = None, seed = None, *,
        horizon = None, gamma = 1.0, update = None, step_size = None, kl_radius = None,
        kappa = None
    ))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        policy: &Bound<'_, PyAny>,
        method: &str,
        batch: Option<&Bound<'_, PyAny>>,
        seed: Option<&Bound<'_, PyAny>>,
        horizon: Option<&Bound<'_, PyAny>>,
        gamma: f64,
        update: Option<&str>,
        step_size: Option<f64>,
        kl_radius: Option<f64>,
        kappa: Option<f64>,
    ) -> PyResult<Self> {
        let method_arg: Method = parse_choice(method, "method")?;
        let batch: usize = optional_whole(batch, "batch")?.unwrap_or(100);
        let seed: u64 = optional_whole(seed, "seed")?.unwrap_or(0);
        let horizon: Option<usize> = optional_whole(horizon, "horizon")?;
        if horizon == Some(0) {
            return Err(PyValueError::new_err("horizon must be at least 1"));
        }
        let flags = crate::update_flags(update, step_size, kl_radius, kappa)?;
        let policy = any_policy(policy)?;
        // The defaults of bps.search on a Python environment: the gridworlds' for a table, the
        // neural domains' for a network.
        let like = match policy {
            BehaviorPolicy::Table(_) => Domain::Gridworld,
            _ => Domain::CartPoleSwingUp,
        };
        let estimator = match method_arg {
            Method::Mc | Method::Dr => None,
            Method::Bpg => Some(BpgEstimator::Is),
            Method::PdisBpg => Some(BpgEstimator::Pdis),
            Method::DrBpg => Some(BpgEstimator::Dr),
            other => {
                return Err(PyValueError::new_err(format!(
                    "method=\"{}\" is not available in ask/tell, which runs mc, dr, bpg, \
                     pdis-bpg and dr-bpg (Oracle-CEM and the designs need a simulator or the \
                     MDP)",
                    other.name()
                )));
            }
        };
        let dr = matches!(method_arg, Method::Dr | Method::DrBpg);
        if dr && !matches!(policy, BehaviorPolicy::Table(_)) {
            return Err(PyValueError::new_err(format!(
                "method=\"{}\" takes a SoftmaxTable, as in bps.search: its model is the \
                 maximum-likelihood model of a Discrete environment",
                method_arg.name()
            )));
        }
        if dr && horizon.is_none() {
            return Err(PyValueError::new_err(format!(
                "method=\"{}\" needs horizon=...: its maximum-likelihood model's values are \
                 indexed by steps left",
                method_arg.name()
            )));
        }
        let update = bpg::update_rule(
            &flags,
            method_arg,
            default_update(like),
            default_step_size(like, "", method_arg.is_per_decision()),
        )
        .map_err(|e| rust_error(e).rename_flags())?;
        let method = match (estimator, update) {
            (Some(estimator), Some(update)) => SearchMethod::Bpg(BpgConfig {
                estimator,
                update,
                ..BpgConfig::default()
            }),
            _ if method_arg == Method::Dr => SearchMethod::Dr,
            _ => SearchMethod::Mc,
        };
        let (class, search) = match policy {
            BehaviorPolicy::Table(p) => (
                "softmax-table",
                AnySearch::Table(
                    AskTell::new_with_model(
                        system(horizon, gamma)?,
                        Sequential(p),
                        method,
                        batch,
                        seed,
                        table_model(horizon, gamma),
                    )
                    .map_err(rust_error)?,
                ),
            ),
            BehaviorPolicy::Gaussian(p) => (
                "gaussian-mlp",
                AnySearch::Gaussian(
                    AskTell::new(system(horizon, gamma)?, Sequential(p), method, batch, seed)
                        .map_err(rust_error)?,
                ),
            ),
            BehaviorPolicy::Categorical(p) => (
                "categorical-mlp",
                AnySearch::Categorical(
                    AskTell::new(system(horizon, gamma)?, Sequential(p), method, batch, seed)
                        .map_err(rust_error)?,
                ),
            ),
        };
        let metadata = serde_json::to_value(Metadata {
            policy_class: class.into(),
            horizon,
            gamma,
        })
        .map_err(rust_error)?;
        let search = match search {
            AnySearch::Table(s) => AnySearch::Table(s.with_metadata(metadata)),
            AnySearch::Gaussian(s) => AnySearch::Gaussian(s.with_metadata(metadata)),
            AnySearch::Categorical(s) => AnySearch::Categorical(s.with_metadata(metadata)),
        };
        Ok(Self {
            search: Mutex::new(search),
        })
    }

    /// The policy to run for the next batch (after the last batch: the behavior the search
    /// ended with).
    fn behavior(&self) -> PyResult<PyBehavior> {
        let search = self.lock()?;
        let batch = each!(&*search, s => s.n_batches());
        let policy = match &*search {
            AnySearch::Table(s) => BehaviorPolicy::Table(s.behavior().0.clone()),
            AnySearch::Gaussian(s) => BehaviorPolicy::Gaussian(s.behavior().0.clone()),
            AnySearch::Categorical(s) => BehaviorPolicy::Categorical(s.behavior().0.clone()),
        };
        Ok(PyBehavior { policy, batch })
    }

    /// The generator `bps.search` with this seed gives trajectory `j` of the next batch.
    fn generator(&self, j: &Bound<'_, PyAny>) -> PyResult<PyGenerator> {
        let j: usize = crate::whole(j, "j")?;
        let search = self.lock()?;
        Ok(PyGenerator {
            rng: each!(&*search, s => s.trajectory_rng(j)),
        })
    }

    /// The number of batches told.
    #[getter]
    fn n_batches(&self) -> PyResult<usize> {
        Ok(each!(&*self.lock()?, s => s.n_batches()))
    }

    /// k, the batch size.
    #[getter]
    fn batch(&self) -> PyResult<usize> {
        Ok(each!(&*self.lock()?, s => s.batch_size()))
    }

    /// Runs the method's iteration on the batch as it was run; returns its record.
    fn tell<'py>(
        &self,
        py: Python<'py>,
        trajectories: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyAny>> {
        if !(trajectories.is_instance_of::<PyList>() || trajectories.is_instance_of::<PyDict>()) {
            return Err(PyTypeError::new_err(format!(
                "trajectories must be a list of {{\"steps\": [...]}} dicts or a dict of \
                 columns, got {}",
                type_name(trajectories)
            )));
        }
        // Every step's state, action and behavior log-probability are required by the
        // conversion below, which names the first step without one; MC's check reads rewards.
        let logged = crate::logged_data(trajectories, ope_core::Estimator::Mc)?;
        let mut search = self.lock()?;
        let record = each!(&mut *search, s => {
            let dataset = logged.to_dataset().map_err(rust_error)?;
            s.tell(dataset.trajectories).map_err(rust_error)?.clone()
        });
        json_to_python(py, &bpg::iteration_json(&record).map_err(rust_error)?)
    }

    /// The estimate so far, as `bps.search` returns it, with `"behavior"`: the policy to run
    /// next.
    fn estimate<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let json = {
            let search = self.lock()?;
            each!(&*search, s => {
                let report = s.report().map_err(rust_error)?;
                let update = match s.method() {
                    SearchMethod::Bpg(config) => Some(config.update),
                    SearchMethod::Mc | SearchMethod::Dr => None,
                };
                let labels = RunLabels {
                    method: s.method().name(),
                    domain: "ask-tell",
                    policy: "custom",
                    update,
                    initial_state_draws: None,
                    epsilon: None,
                    // Only a table's search has DR, with the maximum-likelihood model.
                    model: s.method().needs_model().then_some("maximum-likelihood"),
                    seed: s.seed(),
                    batch_size: s.batch_size(),
                    intervals: bps_cli::intervals::IntervalFlags::default(),
                    value_bounds: None,
                };
                bpg::to_json(&labels, &report).map_err(rust_error)?
            })
        };
        let result = json_to_python(py, &json)?;
        result.set_item("behavior", self.behavior()?.policy(py)?)?;
        Ok(result)
    }

    /// Writes the state to `path` (a temporary file beside it, renamed over it).
    fn save(&self, path: PathBuf) -> PyResult<()> {
        let mut bytes = Vec::new();
        each!(&*self.lock()?, s => s.save(&mut bytes).map_err(rust_error)?);
        let name = path
            .file_name()
            .map_or_else(|| "state".into(), |n| n.to_string_lossy().into_owned());
        let temporary = path.with_file_name(format!(".{name}.tmp-{}", std::process::id()));
        let written =
            std::fs::write(&temporary, &bytes).and_then(|()| std::fs::rename(&temporary, &path));
        if let Err(error) = written {
            let _ = std::fs::remove_file(&temporary);
            return Err(rust_error(anyhow::anyhow!(
                "cannot write {}: {error}",
                path.display()
            )));
        }
        Ok(())
    }

    /// A search saved by `save`, its batches told again.
    #[staticmethod]
    fn load(path: PathBuf) -> PyResult<Self> {
        let bytes = std::fs::read(&path)
            .map_err(|e| rust_error(anyhow::anyhow!("cannot read {}: {e}", path.display())))?;
        let shown = path.display();
        let metadata =
            saved_metadata(&bytes[..]).map_err(|e| rust_error(anyhow::anyhow!("{shown}: {e}")))?;
        let metadata: Metadata = serde_json::from_value(metadata).map_err(|_| {
            rust_error(anyhow::anyhow!(
                "{shown} is not a bps.BehaviorSearch state (no policy_class in its metadata)"
            ))
        })?;
        let (h, g) = (metadata.horizon, metadata.gamma);
        let failed = |e: bps::Error| rust_error(anyhow::anyhow!("{shown}: {e}"));
        let search = match metadata.policy_class.as_str() {
            "softmax-table" => AnySearch::Table(
                AskTell::load_with_model(&bytes[..], system(h, g)?, table_model(h, g))
                    .map_err(failed)?,
            ),
            "gaussian-mlp" => {
                AnySearch::Gaussian(AskTell::load(&bytes[..], system(h, g)?).map_err(failed)?)
            }
            "categorical-mlp" => {
                AnySearch::Categorical(AskTell::load(&bytes[..], system(h, g)?).map_err(failed)?)
            }
            other => {
                return Err(rust_error(anyhow::anyhow!(
                    "{shown}: unknown policy class {other:?}"
                )));
            }
        };
        search.metadata()?;
        Ok(Self {
            search: Mutex::new(search),
        })
    }

    fn __repr__(&self) -> PyResult<String> {
        let search = self.lock()?;
        Ok(each!(&*search, s => format!(
            "BehaviorSearch(method={:?}, batch={}, seed={}, batches told={})",
            s.method().name(),
            s.batch_size(),
            s.seed(),
            s.n_batches()
        )))
    }
}

impl PyBehaviorSearch {
    fn lock(&self) -> PyResult<std::sync::MutexGuard<'_, AnySearch>> {
        self.search
            .lock()
            .map_err(|_| rust_error(anyhow::anyhow!("the search was poisoned by a panic")))
    }
}

/// The policy object of a search's policy argument.
fn any_policy(policy: &Bound<'_, PyAny>) -> PyResult<BehaviorPolicy> {
    if let Ok(categorical) = policy.extract::<PyCategoricalMlp>() {
        return Ok(BehaviorPolicy::Categorical(categorical.inner));
    }
    if policy.extract::<String>().is_ok() {
        return Err(PyTypeError::new_err(
            "policy must be a SoftmaxTable, a GaussianMlp or a CategoricalMlp object",
        ));
    }
    Ok(match domain_policy(policy, None)? {
        DomainPolicy::Table(table) => BehaviorPolicy::Table(table),
        DomainPolicy::Gaussian(mlp) => BehaviorPolicy::Gaussian(mlp),
    })
}

#[pymethods]
impl PyBehavior {
    /// The batch this behavior is to run (0 for the first).
    #[getter]
    fn batch(&self) -> usize {
        self.batch
    }

    /// The policy as its class (SoftmaxTable, GaussianMlp or CategoricalMlp).
    fn policy(&self, py: Python<'_>) -> PyResult<Py<PyAny>> {
        Ok(match &self.policy {
            BehaviorPolicy::Table(inner) => Py::new(
                py,
                PySoftmaxTable {
                    inner: inner.clone(),
                },
            )?
            .into_any(),
            BehaviorPolicy::Gaussian(inner) => Py::new(
                py,
                PyGaussianMlp {
                    inner: inner.clone(),
                },
            )?
            .into_any(),
            BehaviorPolicy::Categorical(inner) => Py::new(
                py,
                PyCategoricalMlp {
                    inner: inner.clone(),
                },
            )?
            .into_any(),
        })
    }

    /// Draws an action for `obs` with `generator`; returns `(action, log_prob)`.
    fn sample<'py>(
        &self,
        py: Python<'py>,
        obs: &Bound<'py, PyAny>,
        generator: &Bound<'py, PyGenerator>,
    ) -> PyResult<(Bound<'py, PyAny>, f64)> {
        let mut generator = generator.borrow_mut();
        let rng = &mut generator.rng;
        match &self.policy {
            BehaviorPolicy::Table(p) => {
                let o = <usize as PyValue>::extract(obs, p.n_states(), "observation")?;
                let (a, lp) = p.sample(&o, rng, &mut p.workspace());
                Ok((a.to_python(py)?, lp))
            }
            BehaviorPolicy::Gaussian(p) => {
                let o = <Vec<f64> as PyValue>::extract(obs, p.observation_dim(), "observation")?;
                let mut workspace = <GaussianMlp as Policy<Vec<f64>, Vec<f64>>>::workspace(p);
                let (a, lp): (Vec<f64>, f64) = p.sample(&o, rng, &mut workspace);
                Ok((a.to_python(py)?, lp))
            }
            BehaviorPolicy::Categorical(p) => {
                let o = <Vec<f64> as PyValue>::extract(obs, p.observation_dim(), "observation")?;
                let mut workspace = <CategoricalMlp as Policy<Vec<f64>, usize>>::workspace(p);
                let (a, lp): (usize, f64) = p.sample(&o, rng, &mut workspace);
                Ok((a.to_python(py)?, lp))
            }
        }
    }

    /// log π(action | obs), as `tell` checks it.
    fn log_prob(&self, obs: &Bound<'_, PyAny>, action: &Bound<'_, PyAny>) -> PyResult<f64> {
        Ok(match &self.policy {
            BehaviorPolicy::Table(p) => {
                let o = <usize as PyValue>::extract(obs, p.n_states(), "observation")?;
                let a = <usize as PyValue>::extract(action, p.n_actions(), "action")?;
                p.log_prob(&o, &a, &mut p.workspace())
            }
            BehaviorPolicy::Gaussian(p) => {
                let o = <Vec<f64> as PyValue>::extract(obs, p.observation_dim(), "observation")?;
                let a = <Vec<f64> as PyValue>::extract(action, p.action_dim(), "action")?;
                let mut workspace = <GaussianMlp as Policy<Vec<f64>, Vec<f64>>>::workspace(p);
                p.log_prob(&o, &a, &mut workspace)
            }
            BehaviorPolicy::Categorical(p) => {
                let o = <Vec<f64> as PyValue>::extract(obs, p.observation_dim(), "observation")?;
                let a = <usize as PyValue>::extract(action, p.n_actions(), "action")?;
                let mut workspace = <CategoricalMlp as Policy<Vec<f64>, usize>>::workspace(p);
                p.log_prob(&o, &a, &mut workspace)
            }
        })
    }

    /// π(· | obs) as a NumPy array, for discrete actions.
    fn probs<'py>(&self, py: Python<'py>, obs: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyAny>> {
        self.probabilities(obs)?.to_python(py)
    }

    /// θ as a NumPy array, in its class's `parameters` layout.
    #[getter]
    fn parameters<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        self.parameters_vec().to_python(py)
    }

    /// θ, the policy's parameters, in its class's `get_params` layout.
    fn get_params<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        self.parameters_vec().to_python(py)
    }

    fn __repr__(&self) -> String {
        let class = match &self.policy {
            BehaviorPolicy::Table(_) => "SoftmaxTable",
            BehaviorPolicy::Gaussian(_) => "GaussianMlp",
            BehaviorPolicy::Categorical(_) => "CategoricalMlp",
        };
        format!("Behavior({class}, batch={})", self.batch)
    }
}

impl PyBehavior {
    fn probabilities(&self, obs: &Bound<'_, PyAny>) -> PyResult<Vec<f64>> {
        match &self.policy {
            BehaviorPolicy::Table(p) => {
                let o = <usize as PyValue>::extract(obs, p.n_states(), "observation")?;
                Ok(p.probabilities(o).to_vec())
            }
            BehaviorPolicy::Categorical(p) => {
                let o = <Vec<f64> as PyValue>::extract(obs, p.observation_dim(), "observation")?;
                let mut workspace = <CategoricalMlp as Policy<Vec<f64>, usize>>::workspace(p);
                p.probabilities(&o, &mut workspace).map_err(rust_error)
            }
            BehaviorPolicy::Gaussian(_) => Err(PyTypeError::new_err(
                "probs is for discrete actions; a GaussianMlp has densities: use log_prob",
            )),
        }
    }

    fn parameters_vec(&self) -> Vec<f64> {
        match &self.policy {
            BehaviorPolicy::Table(p) => p.parameters().to_vec(),
            BehaviorPolicy::Gaussian(p) => p.parameters().to_vec(),
            BehaviorPolicy::Categorical(p) => p.parameters().to_vec(),
        }
    }
}

#[pymethods]
impl PyGenerator {
    /// The seed `bps.search` passes to `env.reset(seed=...)`: the generator's next 64 bits,
    /// shifted right by one (a non-negative 63-bit integer).
    fn reset_seed(&mut self) -> u64 {
        self.rng.random::<u64>() >> 1
    }

    fn __repr__(&self) -> String {
        "Generator()".into()
    }
}
