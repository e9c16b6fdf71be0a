//! The policy class `CategoricalMlp`: a thin wrapper of `ope_policies::CategoricalMlp` that
//! checks every input before it reaches it (a wrong length or action is a Python exception,
//! never a panic).

use ope_policies::{CategoricalMlp, CategoricalMlpConfig, MlpWorkspace};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use crate::batch;
use crate::envs::{float_vector, numpy_array};
use crate::policies::{activation, check_index, check_network_memory, hidden_sizes};
use crate::state_dict::linear_layers;
use crate::{optional_whole, rust_error, whole};

/// A softmax policy over n_actions actions whose logits are a multilayer perceptron of a
/// continuous observation: π(·|o) = softmax(MLP(o)).
// `==` compares the class and every parameter exactly (as `bps.search`'s results are compared).
#[pyclass(name = "CategoricalMlp", module = "bps", from_py_object, eq)]
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct PyCategoricalMlp {
    pub(crate) inner: CategoricalMlp,
}

impl PyCategoricalMlp {
    /// `map(log π(a|o))` of one (observation, action) or of arrays of them.
    fn log_probs<'py>(
        &self,
        obs: &Bound<'py, PyAny>,
        action: &Bound<'py, PyAny>,
        map: fn(f64) -> f64,
    ) -> PyResult<Bound<'py, PyAny>> {
        let py = obs.py();
        let mut workspace = MlpWorkspace::default();
        if batch::is_batch(obs, 2) || batch::is_batch(action, 1) {
            let dim = self.inner.observation_dim();
            let (observations, n) = batch::float_rows(obs, dim, "obs")?;
            let actions = batch::index_batch(action, self.inner.n_actions(), "action")?;
            batch::same_length(n, actions.len(), "obs", "action")?;
            let values = actions
                .iter()
                .enumerate()
                .map(|(i, &a)| {
                    self.inner
                        .try_log_prob(&observations[i * dim..(i + 1) * dim], a, &mut workspace)
                        .map(map)
                        .map_err(rust_error)
                })
                .collect::<PyResult<Vec<f64>>>()?;
            return batch::array_out(py, values, None);
        }
        let o = self.observation(obs)?;
        let action = check_index(action, self.inner.n_actions(), "action")?;
        let log_prob = self
            .inner
            .try_log_prob(&o, action, &mut workspace)
            .map_err(rust_error)?;
        Ok(pyo3::types::PyFloat::new(py, map(log_prob)).into_any())
    }

    fn observation(&self, observation: &Bound<'_, PyAny>) -> PyResult<Vec<f64>> {
        let o = float_vector(observation, "obs")?;
        self.inner.check_observation(&o).map_err(rust_error)?;
        Ok(o)
    }
}

#[pymethods]
impl PyCategoricalMlp {
    /// A network with Glorot-uniform weights drawn from `seed` and zero biases.
    #[new]
    #[pyo3(signature = (obs_dim, n_actions, hidden = None, seed = None, activation = "tanh"))]
    fn new(
        obs_dim: &Bound<'_, PyAny>,
        n_actions: &Bound<'_, PyAny>,
        hidden: Option<&Bound<'_, PyAny>>,
        seed: Option<&Bound<'_, PyAny>>,
        activation: &str,
    ) -> PyResult<Self> {
        let obs_dim: usize = whole(obs_dim, "obs_dim")?;
        let n_actions: usize = whole(n_actions, "n_actions")?;
        let seed: u64 = optional_whole(seed, "seed")?.unwrap_or(0);
        let hidden = hidden_sizes(hidden)?;
        check_network_memory("CategoricalMlp", obs_dim, &hidden, n_actions, 0)?;
        let config = CategoricalMlpConfig::new(obs_dim, n_actions)
            .with_hidden_sizes(hidden)
            .with_activation(self::activation(activation)?);
        let mut rng = ope_core::seeding::rng_for(seed, &[]);
        let inner = CategoricalMlp::new(config, &mut rng).map_err(rust_error)?;
        Ok(Self { inner })
    }

    /// A network from a dict of arrays named like the `state_dict()` of a PyTorch module: its
    /// `nn.Linear` layers from the observation side, `"layers.{l}.weight"` of shape (out, in) and
    /// `"layers.{l}.bias"` of shape (out,) for `layers = nn.ModuleList([...])`, or `"0.weight"`,
    /// `"2.weight"`, ... for an `nn.Sequential` of linear layers and activations (any one prefix,
    /// increasing indices), the last layer giving the n_actions logits. The hidden sizes are
    /// read from the shapes; the hidden layers use `activation`.
    #[staticmethod]
    #[pyo3(signature = (state_dict, activation = "tanh"))]
    fn from_state_dict(state_dict: &Bound<'_, PyDict>, activation: &str) -> PyResult<Self> {
        let (sizes, parameters) = linear_layers(state_dict, &[])?;
        let n_actions = *sizes.last().expect("at least one layer");
        let config = CategoricalMlpConfig::new(sizes[0], n_actions)
            .with_hidden_sizes(sizes[1..sizes.len() - 1].to_vec())
            .with_activation(self::activation(activation)?);
        let inner = CategoricalMlp::from_parameters(config, parameters).map_err(rust_error)?;
        Ok(Self { inner })
    }

    /// The length of an observation.
    #[getter]
    fn obs_dim(&self) -> usize {
        self.inner.observation_dim()
    }

    /// The number of actions.
    #[getter]
    fn n_actions(&self) -> usize {
        self.inner.n_actions()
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

    /// θ = [W_0, b_0, W_1, b_1, ...] as a flat NumPy array; W_l is input-major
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

    /// π(·|o), a NumPy array of n_actions probabilities; with a 2-D array of n observations,
    /// one of shape (n, n_actions).
    fn probs<'py>(&self, py: Python<'py>, obs: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyAny>> {
        if batch::is_batch(obs, 2) {
            let dim = self.inner.observation_dim();
            let (observations, n) = batch::float_rows(obs, dim, "obs")?;
            let mut workspace = MlpWorkspace::default();
            let mut values = Vec::with_capacity(n * self.inner.n_actions());
            for o in observations.chunks(dim.max(1)).take(n) {
                values.extend(
                    self.inner
                        .probabilities(o, &mut workspace)
                        .map_err(rust_error)?,
                );
            }
            return batch::array_out(py, values, Some(self.inner.n_actions()));
        }
        let o = self.observation(obs)?;
        let probabilities = self
            .inner
            .probabilities(&o, &mut MlpWorkspace::default())
            .map_err(rust_error)?;
        numpy_array(py, &probabilities)
    }

    /// log π(a|o); with a 2-D array of n observations and an array of n actions, a NumPy
    /// array of n log-probabilities.
    fn log_prob<'py>(
        &self,
        obs: &Bound<'py, PyAny>,
        action: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyAny>> {
        self.log_probs(obs, action, |x| x)
    }

    /// π(a|o); batched as `log_prob`.
    fn prob<'py>(
        &self,
        obs: &Bound<'py, PyAny>,
        action: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyAny>> {
        self.log_probs(obs, action, f64::exp)
    }

    /// The policy as JSON (`{"kind": "categorical-mlp", "config": ..., "parameters": ...}`).
    fn to_json(&self) -> PyResult<String> {
        serde_json::to_string(&self.inner).map_err(rust_error)
    }

    fn __repr__(&self) -> String {
        format!(
            "CategoricalMlp(obs_dim={}, n_actions={}, hidden={:?})",
            self.inner.observation_dim(),
            self.inner.n_actions(),
            self.inner.config().hidden_sizes
        )
    }
}
