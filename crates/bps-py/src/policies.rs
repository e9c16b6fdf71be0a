//! The policy classes `SoftmaxTable` and `GaussianMlp`, thin wrappers of `ope_policies`' types
//! that check every input before it reaches them (a wrong index or length is a Python
//! exception, never a panic).

use ope_core::Policy;
use ope_policies::{Activation, GaussianMlp, MlpConfig, MlpWorkspace, SoftmaxTable};
use pyo3::exceptions::{PyKeyError, PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use crate::batch;
use crate::envs::{float_vector, numpy_array, type_name};
use crate::state_dict::linear_layers;
use crate::{optional_whole, rust_error, whole};
use ope_core::stats::compact;

/// A softmax policy over a finite state and action space: π(a|s) = softmax(θ_s / τ)_a.
// `==` compares the class and every parameter exactly (as `bps.search`'s results are compared).
#[pyclass(name = "SoftmaxTable", module = "bps", from_py_object, eq)]
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct PySoftmaxTable {
    pub(crate) inner: SoftmaxTable,
}

pub(crate) fn check_index(index: &Bound<'_, PyAny>, size: usize, what: &str) -> PyResult<usize> {
    let index: usize = whole(index, what)?;
    if index >= size {
        return Err(PyValueError::new_err(format!(
            "{what} {index} is outside 0..{size}"
        )));
    }
    Ok(index)
}

impl PySoftmaxTable {
    /// One entry of `row(table, s)` at the action, for one (state, action) or for arrays of
    /// them.
    fn lookup<'py>(
        &self,
        state: &Bound<'py, PyAny>,
        action: &Bound<'py, PyAny>,
        row: impl Fn(&SoftmaxTable, usize) -> &[f64],
    ) -> PyResult<Bound<'py, PyAny>> {
        let py = state.py();
        let (n_states, n_actions) = (self.inner.n_states(), self.inner.n_actions());
        if batch::is_batch(state, 1) || batch::is_batch(action, 1) {
            let states = batch::index_batch(state, n_states, "state")?;
            let actions = batch::index_batch(action, n_actions, "action")?;
            batch::same_length(states.len(), actions.len(), "state", "action")?;
            let values = states
                .iter()
                .zip(&actions)
                .map(|(&s, &a)| row(&self.inner, s)[a])
                .collect();
            return batch::array_out(py, values, None);
        }
        let state = check_index(state, n_states, "state")?;
        let action = check_index(action, n_actions, "action")?;
        Ok(pyo3::types::PyFloat::new(py, row(&self.inner, state)[action]).into_any())
    }
}

#[pymethods]
impl PySoftmaxTable {
    /// A table from its logits θ, a 2-D array of shape (n_states, n_actions), and a temperature
    /// τ > 0.
    #[new]
    #[pyo3(signature = (theta, temperature = 1.0))]
    fn new(theta: &Bound<'_, PyAny>, temperature: f64) -> PyResult<Self> {
        let rows: Vec<Bound<'_, PyAny>> = theta
            .try_iter()
            .map_err(|_| {
                pyo3::exceptions::PyTypeError::new_err(format!(
                    "theta must be a 2-D array of shape (n_states, n_actions), got {}",
                    type_name(theta)
                ))
            })?
            .collect::<PyResult<_>>()?;
        let mut flat = Vec::new();
        let mut n_actions = None;
        for (s, row) in rows.iter().enumerate() {
            let row = float_vector(row, &format!("theta[{s}]"))?;
            match n_actions {
                None => n_actions = Some(row.len()),
                Some(n) if n != row.len() => {
                    return Err(PyValueError::new_err(format!(
                        "theta must be a 2-D array: row 0 has {n} actions, row {s} has {}",
                        row.len()
                    )));
                }
                Some(_) => {}
            }
            flat.extend(row);
        }
        let inner = SoftmaxTable::new(rows.len(), n_actions.unwrap_or(0), temperature, flat)
            .map_err(rust_error)?;
        Ok(Self { inner })
    }

    /// The number of states.
    #[getter]
    fn n_states(&self) -> usize {
        self.inner.n_states()
    }

    /// The number of actions.
    #[getter]
    fn n_actions(&self) -> usize {
        self.inner.n_actions()
    }

    /// The temperature τ.
    #[getter]
    fn temperature(&self) -> f64 {
        self.inner.temperature()
    }

    /// π(a|s); with arrays of states and actions, a NumPy array of π(a_i|s_i).
    fn prob<'py>(
        &self,
        state: &Bound<'py, PyAny>,
        action: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyAny>> {
        self.lookup(state, action, |table, s| table.probabilities(s))
    }

    /// log π(a|s); with arrays of states and actions, a NumPy array of log π(a_i|s_i).
    fn log_prob<'py>(
        &self,
        state: &Bound<'py, PyAny>,
        action: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyAny>> {
        self.lookup(state, action, |table, s| table.log_probabilities(s))
    }

    /// π(·|s), a NumPy array of n_actions probabilities; with an array of n states, one of
    /// shape (n, n_actions).
    fn probs<'py>(
        &self,
        py: Python<'py>,
        state: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyAny>> {
        if batch::is_batch(state, 1) {
            let states = batch::index_batch(state, self.inner.n_states(), "state")?;
            let values = states
                .iter()
                .flat_map(|&s| self.inner.probabilities(s).iter().copied())
                .collect();
            return batch::array_out(py, values, Some(self.inner.n_actions()));
        }
        let state = check_index(state, self.inner.n_states(), "state")?;
        numpy_array(py, self.inner.probabilities(state))
    }

    /// θ flattened state-major (θ[s·n_actions + a]) as a NumPy array; assigning an array of
    /// n_states·n_actions logits replaces it (as `set_params`).
    #[getter]
    fn parameters<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        batch::array_out(py, self.inner.theta().to_vec(), None)
    }

    #[setter(parameters)]
    fn set_parameters(&mut self, params: &Bound<'_, PyAny>) -> PyResult<()> {
        self.set_params(params)
    }

    /// θ flattened state-major (θ[s·n_actions + a]), a NumPy array.
    fn get_params<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        numpy_array(py, self.inner.theta())
    }

    /// Replaces θ by a flat array of n_states·n_actions logits (the layout of `get_params`).
    fn set_params(&mut self, params: &Bound<'_, PyAny>) -> PyResult<()> {
        let theta = float_vector(params, "params")?;
        let table = SoftmaxTable::new(
            self.inner.n_states(),
            self.inner.n_actions(),
            self.inner.temperature(),
            theta,
        )
        .map_err(rust_error)?;
        self.inner = table;
        Ok(())
    }

    /// The table as the JSON of a policy file (`bps.load_policy` reads it back).
    fn to_json(&self) -> String {
        self.inner.to_json()
    }

    fn __repr__(&self) -> String {
        format!(
            "SoftmaxTable(n_states={}, n_actions={}, temperature={})",
            self.inner.n_states(),
            self.inner.n_actions(),
            self.inner.temperature()
        )
    }
}

/// A Gaussian policy whose mean is a multilayer perceptron: a ~ N(μ(o), diag(σ²)), log σ a
/// learned vector independent of the observation.
// `==` compares the class and every parameter exactly (as `bps.search`'s results are compared).
#[pyclass(name = "GaussianMlp", module = "bps", from_py_object, eq)]
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct PyGaussianMlp {
    pub(crate) inner: GaussianMlp,
}

pub(crate) fn activation(name: &str) -> PyResult<Activation> {
    match name {
        "tanh" => Ok(Activation::Tanh),
        "relu" => Ok(Activation::Relu),
        _ => Err(PyValueError::new_err(format!(
            "unknown activation {name:?}: expected \"tanh\" or \"relu\""
        ))),
    }
}

impl PyGaussianMlp {
    fn observation(&self, observation: &Bound<'_, PyAny>) -> PyResult<Vec<f64>> {
        let o = float_vector(observation, "obs")?;
        let dim = self.inner.observation_dim();
        if o.len() != dim {
            return Err(PyValueError::new_err(format!(
                "obs has {} components, but the policy expects {dim}",
                o.len()
            )));
        }
        Ok(o)
    }

    /// `map(log π(a|o))` of one (observation, action) or of 2-D arrays of them.
    fn log_densities<'py>(
        &self,
        obs: &Bound<'py, PyAny>,
        action: &Bound<'py, PyAny>,
        map: fn(f64) -> f64,
    ) -> PyResult<Bound<'py, PyAny>> {
        let py = obs.py();
        let mut workspace = MlpWorkspace::default();
        let mut log_prob = |o: &[f64], a: &[f64]| {
            Policy::<&[f64], Vec<f64>>::log_prob(&self.inner, &o, &a.to_vec(), &mut workspace)
        };
        if batch::is_batch(obs, 2) || batch::is_batch(action, 2) {
            let (obs_dim, action_dim) = (self.inner.observation_dim(), self.inner.action_dim());
            let (observations, n) = batch::float_rows(obs, obs_dim, "obs")?;
            let (actions, m) = batch::float_rows(action, action_dim, "action")?;
            batch::same_length(n, m, "obs", "action")?;
            let values = (0..n)
                .map(|i| {
                    map(log_prob(
                        &observations[i * obs_dim..(i + 1) * obs_dim],
                        &actions[i * action_dim..(i + 1) * action_dim],
                    ))
                })
                .collect();
            return batch::array_out(py, values, None);
        }
        let o = self.observation(obs)?;
        let a = self.action(action)?;
        Ok(pyo3::types::PyFloat::new(py, map(log_prob(&o, &a))).into_any())
    }

    fn action(&self, action: &Bound<'_, PyAny>) -> PyResult<Vec<f64>> {
        let a = float_vector(action, "action")?;
        let dim = self.inner.action_dim();
        if a.len() != dim {
            return Err(PyValueError::new_err(format!(
                "action has {} components, but the policy expects {dim}",
                a.len()
            )));
        }
        Ok(a)
    }
}

#[pymethods]
impl PyGaussianMlp {
    /// A network with Glorot-uniform weights drawn from `seed`, zero biases and log σ =
    /// `log_std`.
    #[new]
    #[pyo3(signature = (obs_dim, action_dim, hidden = None, seed = None, activation = "tanh", log_std = 0.0))]
    fn new(
        obs_dim: &Bound<'_, PyAny>,
        action_dim: &Bound<'_, PyAny>,
        hidden: Option<&Bound<'_, PyAny>>,
        seed: Option<&Bound<'_, PyAny>>,
        activation: &str,
        log_std: f64,
    ) -> PyResult<Self> {
        let obs_dim: usize = whole(obs_dim, "obs_dim")?;
        let action_dim: usize = whole(action_dim, "action_dim")?;
        let seed: u64 = optional_whole(seed, "seed")?.unwrap_or(0);
        let hidden = hidden_sizes(hidden)?;
        // log σ: action_dim more parameters.
        check_network_memory("GaussianMlp", obs_dim, &hidden, action_dim, action_dim)?;
        let config = MlpConfig::new(obs_dim, action_dim)
            .with_hidden_sizes(hidden)
            .with_activation(self::activation(activation)?)
            .with_initial_log_std(log_std);
        let mut rng = ope_core::seeding::rng_for(seed, &[]);
        let inner = GaussianMlp::new(config, &mut rng).map_err(rust_error)?;
        Ok(Self { inner })
    }

    /// A network from a dict of arrays named like the `state_dict()` of a PyTorch module: its
    /// `nn.Linear` layers from the observation side, `"layers.{l}.weight"` of shape (out, in) and
    /// `"layers.{l}.bias"` of shape (out,) for `layers = nn.ModuleList([...])`, or `"0.weight"`,
    /// `"2.weight"`, ... for an `nn.Sequential` of linear layers and activations (any one prefix,
    /// increasing indices), and `"log_std"` of shape (action_dim,) for `log_std = nn.Parameter`.
    /// The hidden sizes are read from the shapes; the hidden layers use `activation`.
    #[staticmethod]
    #[pyo3(signature = (state_dict, activation = "tanh"))]
    fn from_state_dict(state_dict: &Bound<'_, PyDict>, activation: &str) -> PyResult<Self> {
        let (sizes, mut parameters) = linear_layers(state_dict, &["log_std"])?;
        let log_std = state_dict
            .get_item("log_std")?
            .ok_or_else(|| PyKeyError::new_err("state_dict has no \"log_std\""))?;
        let log_std = float_vector(&log_std, "log_std")?;
        let action_dim = *sizes.last().expect("at least one layer");
        if log_std.len() != action_dim {
            return Err(PyValueError::new_err(format!(
                "log_std has {} values, but the last layer has {action_dim} outputs",
                log_std.len()
            )));
        }
        parameters.extend(log_std);
        let hidden = sizes[1..sizes.len() - 1].to_vec();
        let config = MlpConfig::new(sizes[0], action_dim)
            .with_hidden_sizes(hidden)
            .with_activation(self::activation(activation)?);
        let inner = GaussianMlp::from_parameters(config, parameters).map_err(rust_error)?;
        Ok(Self { inner })
    }

    /// The length of an observation.
    #[getter]
    fn obs_dim(&self) -> usize {
        self.inner.observation_dim()
    }

    /// The length of an action.
    #[getter]
    fn action_dim(&self) -> usize {
        self.inner.action_dim()
    }

    /// The hidden layers' widths.
    #[getter]
    fn hidden(&self) -> Vec<usize> {
        self.inner.config().hidden_sizes.clone()
    }

    /// The number of parameters.
    #[getter]
    fn n_params(&self) -> usize {
        self.inner.n_parameters()
    }

    /// θ = [W_0, b_0, W_1, b_1, ..., log σ] as a flat NumPy array; W_l is input-major
    /// (W_l[i·out + j] is the weight from input i to output j).
    fn get_params<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        numpy_array(py, self.inner.parameters())
    }

    /// Replaces θ by a flat array in the layout of `get_params`.
    fn set_params(&mut self, params: &Bound<'_, PyAny>) -> PyResult<()> {
        let theta = float_vector(params, "params")?;
        self.inner.set_parameters(&theta).map_err(rust_error)
    }

    /// θ as a flat NumPy array (the layout of `get_params`); assigning one replaces it.
    #[getter]
    fn parameters<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        batch::array_out(py, self.inner.parameters().to_vec(), None)
    }

    #[setter(parameters)]
    fn set_parameters(&mut self, params: &Bound<'_, PyAny>) -> PyResult<()> {
        self.set_params(params)
    }

    /// μ(o), a NumPy array of action_dim values; with a 2-D array of n observations, one of
    /// shape (n, action_dim).
    fn mean<'py>(&self, py: Python<'py>, obs: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyAny>> {
        if batch::is_batch(obs, 2) {
            let (observations, n) = batch::float_rows(obs, self.inner.observation_dim(), "obs")?;
            let rows: Vec<&[f64]> = observations
                .chunks(self.inner.observation_dim().max(1))
                .take(n)
                .collect();
            let mut mean = vec![0.0; n * self.inner.action_dim()];
            self.inner
                .mean_batch(&rows, &mut mean, &mut MlpWorkspace::default());
            return batch::array_out(py, mean, Some(self.inner.action_dim()));
        }
        let o = self.observation(obs)?;
        let mut mean = vec![0.0; self.inner.action_dim()];
        self.inner
            .mean_batch(&[o], &mut mean, &mut MlpWorkspace::default());
        numpy_array(py, &mean)
    }

    /// log π(a|o), the log-density Σ_j [−½((a_j − μ_j)/σ_j)² − log σ_j − ½ ln 2π]; with 2-D
    /// arrays of n observations and n actions, a NumPy array of n log-densities.
    fn log_prob<'py>(
        &self,
        obs: &Bound<'py, PyAny>,
        action: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyAny>> {
        self.log_densities(obs, action, |x| x)
    }

    /// π(a|o), the density exp(log_prob); batched as `log_prob`.
    fn prob<'py>(
        &self,
        obs: &Bound<'py, PyAny>,
        action: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyAny>> {
        self.log_densities(obs, action, f64::exp)
    }

    fn __repr__(&self) -> String {
        format!(
            "GaussianMlp(obs_dim={}, action_dim={}, hidden={:?})",
            self.inner.observation_dim(),
            self.inner.action_dim(),
            self.inner.config().hidden_sizes
        )
    }
}

/// The hidden layers' widths of a network class's constructor (default two of 32).
pub(crate) fn hidden_sizes(hidden: Option<&Bound<'_, PyAny>>) -> PyResult<Vec<usize>> {
    match hidden.filter(|h| !h.is_none()) {
        None => Ok(vec![32, 32]),
        Some(hidden) => hidden
            .try_iter()
            .map_err(|_| {
                PyTypeError::new_err(format!(
                    "hidden must be a sequence of layer widths, got {}",
                    type_name(hidden)
                ))
            })?
            .enumerate()
            .map(|(l, width)| whole(&width?, &format!("hidden[{l}]")))
            .collect(),
    }
}

/// Refuses, before allocating, a network of these widths whose Σ (in + 1)·out weights and
/// biases and `extra` further parameters (8 bytes each) would not fit in memory.
pub(crate) fn check_network_memory(
    class: &str,
    obs_dim: usize,
    hidden: &[usize],
    outputs: usize,
    extra: usize,
) -> PyResult<()> {
    let mut widths = vec![obs_dim];
    widths.extend(hidden);
    widths.push(outputs);
    let n_parameters: f64 = widths
        .windows(2)
        .map(|w| (w[0] as f64 + 1.0) * w[1] as f64)
        .sum::<f64>()
        + extra as f64;
    bps_cli::args::check_memory(
        &format!(
            "a {class} of widths {widths:?} ({} parameters)",
            compact(n_parameters)
        ),
        8.0 * n_parameters,
    )
    .map_err(rust_error)
}
