//! A gymnasium vector environment (`gymnasium.vector.SyncVectorEnv`, `AsyncVectorEnv`, what
//! `gymnasium.make_vec` returns) as an [`Environment`] that advances n episodes per call: the
//! collector rolls trajectories out in lock-step groups of at most n (one per copy), and each
//! time step of a group is one `step` call with a NumPy array of n actions.
//!
//! **Seeding.** A group starts with one `reset(seed=[s_0, …, s_{n-1}])`: copy i runs the group's
//! trajectory i, and s_i is the first draw of that trajectory's own generator, the seed a single
//! environment's `reset` gets for the same trajectory (SPEC §3.11). Trajectory j of a run is
//! therefore the same episode whether it runs on a single environment or on any copy of a
//! vector environment of any width, and the results depend on the run's seed only. A vector
//! environment whose `reset` takes one integer seed for all its copies (gymnasium's
//! `CartPoleVectorEnv`, which raises on a list) gets the seed of the group's first trajectory:
//! the run is still deterministic for its seed, but its trajectories are not the single
//! environment's. A group
//! smaller than n (the end of a chunk) leaves the extra copies idle: they are reset with the
//! group's seeds again and stepped with an action of the group, and what they return is not
//! used.
//!
//! **Autoreset.** gymnasium ≥ 1.0 resets a finished copy on the step after its last one
//! ("next-step" autoreset, the default): a copy whose episode ended idles until the group ends,
//! and its reset steps are ignored like its other idle steps. The other modes are refused:
//! "same-step" returns the next episode's first observation in place of the final one, and
//! "disabled" fails on the idle copies' steps.

use std::marker::PhantomData;
use std::sync::Mutex;
use std::sync::atomic::{AtomicU8, Ordering};

use ope_core::{Environment, Transition};
use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::intern;
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList, PyTuple};
use rand::{Rng, RngExt};

use crate::envs::{PyValue, describe_result, short_repr};

/// One episode on one copy: its last observation.
#[derive(Debug, Clone)]
pub(crate) struct CopyState<O> {
    observation: O,
    /// The copy of the vector environment the episode runs on.
    copy: usize,
    /// Actions taken in the episode so far.
    steps: usize,
    /// Whether the group's `reset` raised (the episode is never stepped).
    failed: bool,
}

/// The number of copies of a gymnasium vector environment (`num_envs`), or `None` for an object
/// that is not one (no `num_envs` and `single_action_space`).
pub(crate) fn vector_width(env: &Bound<'_, PyAny>) -> PyResult<Option<usize>> {
    let py = env.py();
    if !env.hasattr(intern!(py, "num_envs"))? || !env.hasattr(intern!(py, "single_action_space"))? {
        return Ok(None);
    }
    let n: usize = env
        .getattr(intern!(py, "num_envs"))?
        .extract()
        .ok()
        .filter(|&n| n > 0)
        .ok_or_else(|| {
            PyValueError::new_err("a vector environment's num_envs must be a positive integer")
        })?;
    // gymnasium 1.0 has no autoreset_mode in the metadata; its only mode is next-step.
    let mode = env
        .getattr(intern!(py, "metadata"))
        .ok()
        .and_then(|m| m.get_item("autoreset_mode").ok());
    if let Some(mode) = mode {
        let name = mode
            .getattr("value")
            .unwrap_or(mode)
            .str()
            .map(|s| s.to_string())
            .unwrap_or_default();
        if name != "NextStep" {
            return Err(PyValueError::new_err(format!(
                "the vector environment's autoreset_mode is {name}: bps.search needs \
                 gymnasium's default NextStep mode (make it with \
                 autoreset_mode=gymnasium.vector.AutoresetMode.NEXT_STEP)"
            )));
        }
    }
    Ok(Some(n))
}

/// A gymnasium vector environment of `n_copies` copies, for a policy whose observations and
/// actions are `O` and `A`.
pub(crate) struct PyVecEnv<O, A> {
    env: Py<PyAny>,
    n_copies: usize,
    horizon: usize,
    discount: f64,
    observation_size: usize,
    /// The first Python exception of the run.
    error: Mutex<Option<PyErr>>,
    /// How `reset` takes its seed: [`SEEDS_UNKNOWN`] before the first call, then
    /// [`SEED_PER_COPY`] (a list) or [`ONE_SEED`] (an integer, for the whole vector).
    seeding: AtomicU8,
    values: PhantomData<fn() -> (O, A)>,
}

const SEEDS_UNKNOWN: u8 = 0;
const SEED_PER_COPY: u8 = 1;
const ONE_SEED: u8 = 2;

impl<O: PyValue, A: PyValue> PyVecEnv<O, A> {
    /// `env` with `n_copies` copies, capped at `horizon` steps, with discount γ, for
    /// observations of `observation_size` (states of a table, the length of a vector).
    pub(crate) fn new(
        env: Py<PyAny>,
        n_copies: usize,
        horizon: usize,
        discount: f64,
        observation_size: usize,
    ) -> Self {
        Self {
            env,
            n_copies,
            horizon,
            discount,
            observation_size,
            error: Mutex::new(None),
            seeding: AtomicU8::new(SEEDS_UNKNOWN),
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

    /// Keeps `error` to raise when the run stops, unless one is kept already.
    pub(crate) fn keep(&self, error: PyErr) {
        if let Ok(mut kept) = self.error.lock() {
            kept.get_or_insert(error);
        }
    }

    /// `reset(seed=seeds)`: the first observation of every copy. A vector environment whose
    /// `reset` takes one integer seed (gymnasium's `CartPoleVectorEnv`: a list raises there)
    /// gets the first copy's seed, from its first call on.
    fn call_reset(&self, seeds: &[u64]) -> PyResult<Vec<O>> {
        Python::attach(|py| {
            let env = self.env.bind(py);
            let reset = |seed: Bound<'_, PyAny>| {
                let kwargs = PyDict::new(py);
                kwargs.set_item(intern!(py, "seed"), seed)?;
                env.call_method(intern!(py, "reset"), (), Some(&kwargs))
            };
            let list = || PyList::new(py, seeds).map(|l| l.into_any());
            let one = || seeds[0].into_pyobject(py).map(|s| s.into_any());
            let result = match self.seeding.load(Ordering::Relaxed) {
                SEED_PER_COPY => reset(list()?)?,
                ONE_SEED => reset(one()?)?,
                _ => match reset(list()?) {
                    Ok(result) => {
                        self.seeding.store(SEED_PER_COPY, Ordering::Relaxed);
                        result
                    }
                    Err(error) => match reset(one()?) {
                        Ok(result) => {
                            self.seeding.store(ONE_SEED, Ordering::Relaxed);
                            result
                        }
                        Err(_) => return Err(error),
                    },
                },
            };
            let wrong = || {
                PyTypeError::new_err(format!(
                    "the vector environment's reset(seed=[...]) must return (observations, \
                     infos), got {}",
                    describe_result(&result)
                ))
            };
            let tuple = result.cast::<PyTuple>().map_err(|_| wrong())?;
            if tuple.len() != 2 {
                return Err(wrong());
            }
            self.observations(&tuple.get_item(0)?, "reset")
        })
    }

    /// One observation per copy from a batch of them (an array whose first axis is the copy).
    fn observations(&self, batch: &Bound<'_, PyAny>, call: &str) -> PyResult<Vec<O>> {
        let items = to_list(batch)?;
        if items.len() != self.n_copies {
            return Err(PyValueError::new_err(format!(
                "the vector environment's {call} returned {} observations for its {} copies",
                items.len(),
                self.n_copies
            )));
        }
        let what = format!("an observation from the vector environment's {call}");
        items
            .iter()
            .map(|item| O::extract(&item, self.observation_size, &what))
            .collect()
    }

    /// `step(actions)`: every copy's observation, reward, termination and truncation.
    fn call_step(&self, actions: &[A]) -> PyResult<StepBatch<O>> {
        Python::attach(|py| {
            let result = self
                .env
                .bind(py)
                .call_method1(intern!(py, "step"), (A::batch_to_python(py, actions)?,))?;
            const SHAPE: &str = "(observations, rewards, terminations, truncations, infos)";
            let tuple = match result.cast::<PyTuple>() {
                Ok(tuple) if tuple.len() == 5 => tuple,
                _ => {
                    return Err(PyTypeError::new_err(format!(
                        "the vector environment's step(actions) must return {SHAPE}, got {}",
                        describe_result(&result)
                    )));
                }
            };
            let column = |i: usize, name: &str| -> PyResult<Bound<'_, PyList>> {
                let value = tuple.get_item(i)?;
                let list = to_list(&value)?;
                if list.len() != self.n_copies {
                    return Err(PyValueError::new_err(format!(
                        "the vector environment's step returned {SHAPE} with {} {name} for \
                         its {} copies: {}",
                        list.len(),
                        self.n_copies,
                        short_repr(&value)
                    )));
                }
                Ok(list)
            };
            let observations = self.observations(&tuple.get_item(0)?, "step")?;
            let rewards: Vec<f64> = column(1, "rewards")?.extract().map_err(|_| {
                PyTypeError::new_err(format!(
                    "the vector environment's step returned rewards that are not floats: {}",
                    short_repr(&tuple.get_item(1).unwrap_or_else(|_| result.clone()))
                ))
            })?;
            let flags = |i: usize, name: &str| -> PyResult<Vec<bool>> {
                column(i, name)?.extract().map_err(|_| {
                    PyTypeError::new_err(format!(
                        "the vector environment's step returned {name} that are not bools"
                    ))
                })
            };
            Ok(StepBatch {
                observations,
                rewards,
                terminations: flags(2, "terminations")?,
                truncations: flags(3, "truncations")?,
            })
        })
    }
}

/// What one `step` of every copy returned.
struct StepBatch<O> {
    observations: Vec<O>,
    rewards: Vec<f64>,
    terminations: Vec<bool>,
    truncations: Vec<bool>,
}

/// `value.tolist()` for a NumPy array, the value itself for a list or tuple, as a list.
fn to_list<'py>(value: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyList>> {
    let py = value.py();
    if let Ok(list) = value.cast::<PyList>() {
        return Ok(list.clone());
    }
    if let Ok(tuple) = value.cast::<PyTuple>() {
        return PyList::new(py, tuple.iter());
    }
    let list = value.call_method0(intern!(py, "tolist")).map_err(|_| {
        PyTypeError::new_err(format!(
            "the vector environment returned {} where an array with one entry per copy was \
             expected",
            short_repr(value)
        ))
    })?;
    list.cast_into::<PyList>().map_err(|e| {
        PyTypeError::new_err(format!(
            "the vector environment returned an array whose tolist() is not a list: {}",
            short_repr(e.into_inner().as_any())
        ))
    })
}

fn python_failed() -> ope_core::Error {
    ope_core::Error::InvalidAction {
        reason: "the Python environment raised an exception".to_string(),
    }
}

impl<O: PyValue, A: PyValue> Environment for PyVecEnv<O, A> {
    type Observation = O;
    type Action = A;
    type State = CopyState<O>;

    fn horizon(&self) -> usize {
        self.horizon
    }

    fn discount(&self) -> f64 {
        self.discount
    }

    /// One episode on copy 0 (the other copies idle): what a caller that steps episodes one at
    /// a time gets.
    fn reset<R: Rng + ?Sized>(&self, rng: &mut R) -> Self::State {
        let mut states = Vec::with_capacity(1);
        let seed = rng.random::<u64>() >> 1;
        self.reset_seeded(&[seed], &mut states);
        states.pop().expect("reset_seeded gives one state per seed")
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
        let mut transitions = Vec::with_capacity(1);
        self.step_copies(
            std::slice::from_mut(state),
            std::slice::from_ref(action),
            &mut transitions,
        )?;
        Ok(transitions[0])
    }

    fn episodes_per_call(&self) -> Option<usize> {
        Some(self.n_copies)
    }

    /// Episode i on copy i, reset with the first draw of `rngs[i]`, as [`Environment::reset`]
    /// draws it.
    fn reset_many<R: Rng>(&self, rngs: &mut [R], states: &mut Vec<Self::State>) {
        let seeds: Vec<u64> = rngs.iter_mut().map(|r| r.random::<u64>() >> 1).collect();
        self.reset_seeded(&seeds, states);
    }

    fn step_many<R: Rng>(
        &self,
        states: &mut [Self::State],
        actions: &[Self::Action],
        _rngs: &mut [R],
        transitions: &mut Vec<Transition>,
    ) -> ope_core::Result<()> {
        self.step_copies(states, actions, transitions)
    }
}

impl<O: PyValue, A: PyValue> PyVecEnv<O, A> {
    /// Resets every copy, copy i with `seeds[i]` (the copies past the seeds with the seeds again),
    /// and appends the states of the episodes on copies 0..seeds.len().
    fn reset_seeded(&self, seeds: &[u64], states: &mut Vec<CopyState<O>>) {
        let placeholder = |copy| CopyState {
            observation: O::placeholder(self.observation_size),
            copy,
            steps: 0,
            failed: true,
        };
        if seeds.len() > self.n_copies {
            self.keep(PyValueError::new_err(format!(
                "{} episodes were started at once on a vector environment of {} copies",
                seeds.len(),
                self.n_copies
            )));
        }
        if self.failed() || seeds.is_empty() {
            states.extend((0..seeds.len()).map(placeholder));
            return;
        }
        let all: Vec<u64> = (0..self.n_copies).map(|i| seeds[i % seeds.len()]).collect();
        match self.call_reset(&all) {
            Ok(observations) => {
                states.extend(observations.into_iter().take(seeds.len()).enumerate().map(
                    |(copy, observation)| CopyState {
                        observation,
                        copy,
                        steps: 0,
                        failed: false,
                    },
                ));
            }
            Err(error) => {
                self.keep(error);
                states.extend((0..seeds.len()).map(placeholder));
            }
        }
    }

    /// One `step` of every copy: the episodes in `states` take `actions`, the idle copies the
    /// first of them.
    fn step_copies(
        &self,
        states: &mut [CopyState<O>],
        actions: &[A],
        transitions: &mut Vec<Transition>,
    ) -> ope_core::Result<()> {
        if states.is_empty() {
            return Ok(());
        }
        if self.failed() || states.iter().any(|s| s.failed) {
            return Err(python_failed());
        }
        let mut all = vec![actions[0].clone(); self.n_copies];
        for (state, action) in states.iter().zip(actions) {
            all[state.copy] = action.clone();
        }
        let batch = match self.call_step(&all) {
            Ok(batch) => batch,
            Err(error) => {
                self.keep(error);
                return Err(python_failed());
            }
        };
        let mut observations: Vec<Option<O>> = batch.observations.into_iter().map(Some).collect();
        for state in states.iter_mut() {
            let copy = state.copy;
            let reward = batch.rewards[copy];
            if !reward.is_finite() {
                self.keep(PyValueError::new_err(format!(
                    "the vector environment's step returned a reward that is not finite for \
                     copy {copy}: {reward}"
                )));
                return Err(python_failed());
            }
            state.observation = observations[copy]
                .take()
                .expect("each copy holds one episode");
            state.steps += 1;
            // As for a single environment: a truncation before the horizon ends the episode.
            let truncated = batch.truncations[copy] && state.steps < self.horizon;
            transitions.push(Transition {
                reward,
                terminated: batch.terminations[copy] || truncated,
            });
        }
        Ok(())
    }
}
