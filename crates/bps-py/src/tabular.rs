//! A user's tabular MDP in Python: a dict of NumPy arrays (the fields of the dense MDP file,
//! SPEC §8.7), the path of an MDP file, or a built-in gridworld by name; the MDP of a gymnasium
//! toy-text environment from its `env.unwrapped.P` (`bps.mdp_from_gymnasium`); and the
//! closed-form design on any of them (`bps.optimal_behavior`).

use bps_cli::design::{DesignQuery, design};
use bps_cli::domains::Domain;
use bps_cli::exact_mse::{ExactQuery, Model};
use bps_cli::tabular::{Behavior, TabularProblem};
use ope_envs::{DENSE_MDP_FIELDS, DenseMdp, RewardTable};
use ope_policies::TimeDependentTable;
use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyBool, PyDict, PyString};

use crate::envs::{numpy_array, type_name};
use crate::policies::{PyGaussianMlp, PySoftmaxTable};
use crate::{RenameFlags, json_to_python, optional_whole, parse_choice, rust_error};

/// An invalid MDP dict, worded as the file reader words it.
fn invalid(field: &str, reason: String) -> PyErr {
    rust_error(ope_envs::Error::InvalidMdpField {
        field: field.to_owned(),
        reason,
    })
}

/// `numpy.asarray(value, dtype=float64)` with its shape.
fn float_array<'py>(
    value: &Bound<'py, PyAny>,
    field: &str,
) -> PyResult<(Bound<'py, PyAny>, Vec<usize>)> {
    let py = value.py();
    let numpy = py.import("numpy")?;
    let array = numpy
        .call_method1("asarray", (value, "float64"))
        .map_err(|e| invalid(field, format!("is not an array of numbers ({e})")))?;
    let shape: Vec<usize> = array.getattr("shape")?.extract()?;
    Ok((array, shape))
}

/// The numbers of `value`, which must have `shape` (named by `names`), flattened row-major.
fn numbers(
    value: &Bound<'_, PyAny>,
    field: &str,
    shape: &[usize],
    names: &str,
) -> PyResult<Vec<f64>> {
    let (array, got) = float_array(value, field)?;
    if got != shape {
        return Err(invalid(
            field,
            format!(
                "has shape {}, expected {names} = {}",
                tuple(&got),
                tuple(shape)
            ),
        ));
    }
    array
        .call_method0("ravel")?
        .call_method0("tolist")?
        .extract()
}

fn tuple(shape: &[usize]) -> String {
    let parts: Vec<String> = shape.iter().map(usize::to_string).collect();
    if parts.len() == 1 {
        format!("({},)", parts[0])
    } else {
        format!("({})", parts.join(", "))
    }
}

/// Rewards of shape (S, A, S) or (S, A).
fn rewards(
    value: &Bound<'_, PyAny>,
    field: &str,
    n_states: usize,
    n_actions: usize,
) -> PyResult<RewardTable> {
    let (_, shape) = float_array(value, field)?;
    if shape.len() == 2 {
        let values = numbers(
            value,
            field,
            &[n_states, n_actions],
            "(n_states, n_actions)",
        )?;
        return Ok(RewardTable::PerPair(values));
    }
    let values = numbers(
        value,
        field,
        &[n_states, n_actions, n_states],
        "(n_states, n_actions, n_states) or (n_states, n_actions)",
    )?;
    Ok(RewardTable::PerOutcome(values))
}

/// A non-negative whole number (a Python or NumPy integer; not a bool or a float).
fn dict_count(value: &Bound<'_, PyAny>, field: &str) -> PyResult<usize> {
    if value.is_instance_of::<PyBool>() {
        return Err(invalid(field, "is a bool, not a whole number ≥ 0".into()));
    }
    value.extract::<usize>().map_err(|_| {
        invalid(
            field,
            format!("is {}, not a whole number ≥ 0", brief(value)),
        )
    })
}

fn brief(value: &Bound<'_, PyAny>) -> String {
    value
        .repr()
        .map_or_else(|_| type_name(value), |r| r.to_string())
}

/// The terminal states: state indices, or a boolean mask of length S.
fn terminal_states(value: &Bound<'_, PyAny>, n_states: usize) -> PyResult<Vec<usize>> {
    let field = "terminal_states";
    let numpy = value.py().import("numpy")?;
    let array = numpy.call_method1("asarray", (value,))?;
    let kind: String = array.getattr("dtype")?.getattr("kind")?.extract()?;
    let shape: Vec<usize> = array.getattr("shape")?.extract()?;
    if shape.len() != 1 {
        return Err(invalid(
            field,
            format!("has shape {}, expected a list of states", tuple(&shape)),
        ));
    }
    let list = array.call_method0("tolist")?;
    match kind.as_str() {
        "b" => {
            let mask: Vec<bool> = list.extract()?;
            if mask.len() != n_states {
                return Err(invalid(
                    field,
                    format!(
                        "is a mask of {} entries, expected one per state ({n_states})",
                        mask.len()
                    ),
                ));
            }
            Ok((0..n_states).filter(|&s| mask[s]).collect())
        }
        // An empty list is float64 in NumPy.
        "f" if shape == [0] => Ok(Vec::new()),
        "i" | "u" => {
            let states: Vec<i64> = list.extract()?;
            states
                .iter()
                .enumerate()
                .map(|(i, &s)| {
                    usize::try_from(s).map_err(|_| {
                        invalid(
                            &format!("terminal_states[{i}]"),
                            format!("is {s}, not a state index"),
                        )
                    })
                })
                .collect()
        }
        _ => Err(invalid(
            field,
            format!("holds {kind:?} values, not state indices (integers) or a boolean mask"),
        )),
    }
}

/// An MDP dict (the dense file's fields, NumPy arrays or nested lists) as a [`DenseMdp`].
fn dense_from_dict(dict: &Bound<'_, PyDict>) -> PyResult<DenseMdp> {
    for key in dict.keys() {
        let name: String = key
            .extract()
            .map_err(|_| PyTypeError::new_err("the keys of an MDP dict are strings"))?;
        if !DENSE_MDP_FIELDS.contains(&name.as_str()) {
            return Err(invalid(
                &name,
                format!(
                    "is not a key of an MDP dict; expected {}",
                    DENSE_MDP_FIELDS.join(", ")
                ),
            ));
        }
    }
    let required = |name: &str| -> PyResult<Bound<'_, PyAny>> {
        dict.get_item(name)?
            .ok_or_else(|| invalid(name, "is missing (a required key of an MDP dict)".into()))
    };
    let transitions = required("transitions")?;
    let (_, shape) = float_array(&transitions, "transitions")?;
    let [n_states, n_actions, next] = shape[..] else {
        return Err(invalid(
            "transitions",
            format!(
                "has shape {}, expected (n_states, n_actions, n_states)",
                tuple(&shape)
            ),
        ));
    };
    if next != n_states {
        return Err(invalid(
            "transitions",
            format!(
                "has shape {}, expected (n_states, n_actions, n_states)",
                tuple(&shape)
            ),
        ));
    }
    for (name, size) in [("n_states", n_states), ("n_actions", n_actions)] {
        if let Some(value) = dict.get_item(name)? {
            let given = dict_count(&value, name)?;
            if given != size {
                return Err(invalid(
                    name,
                    format!("is {given}, but transitions has shape {}", tuple(&shape)),
                ));
            }
        }
    }
    if let Some(kind) = dict.get_item("kind")? {
        if kind.extract::<String>().ok().as_deref() != Some(ope_envs::TABULAR_MDP_KIND) {
            return Err(invalid(
                "kind",
                format!(
                    "is {}, not \"{}\"",
                    brief(&kind),
                    ope_envs::TABULAR_MDP_KIND
                ),
            ));
        }
    }
    let horizon = dict_count(&required("horizon")?, "horizon")?;
    let discount = match dict.get_item("discount")? {
        None => 1.0,
        Some(value) => value
            .extract::<f64>()
            .map_err(|_| invalid("discount", format!("is {}, not a number", brief(&value))))?,
    };
    let per_outcome = [n_states, n_actions, n_states];
    Ok(DenseMdp {
        n_states,
        n_actions,
        horizon,
        discount,
        start_distribution: numbers(
            &required("start_distribution")?,
            "start_distribution",
            &[n_states],
            "(n_states,)",
        )?,
        terminal_states: match dict.get_item("terminal_states")? {
            None => Vec::new(),
            Some(value) => terminal_states(&value, n_states)?,
        },
        transitions: numbers(
            &transitions,
            "transitions",
            &per_outcome,
            "(n_states, n_actions, n_states)",
        )?,
        reward_mean: rewards(
            &required("reward_mean")?,
            "reward_mean",
            n_states,
            n_actions,
        )?,
        reward_second_moment: dict
            .get_item("reward_second_moment")?
            .map(|v| rewards(&v, "reward_second_moment", n_states, n_actions))
            .transpose()?,
    })
}

/// The `mdp` argument: a built-in gridworld by name, the path of an MDP file, or an MDP dict.
pub(crate) fn tabular_problem(mdp: &Bound<'_, PyAny>) -> PyResult<TabularProblem> {
    let py = mdp.py();
    if let Ok(dict) = mdp.cast::<PyDict>() {
        let dense = dense_from_dict(dict)?;
        let built = py.detach(|| dense.build()).map_err(rust_error)?;
        return Ok(TabularProblem::user(built, "the MDP"));
    }
    let os = py.import("os")?;
    let is_path = mdp.is_instance(&os.getattr("PathLike")?)?;
    if !(is_path || mdp.is_instance_of::<PyString>()) {
        return Err(PyTypeError::new_err(format!(
            "mdp must be a built-in domain's name, the path of an MDP file or a dict of arrays \
             (transitions, reward_mean, start_distribution, horizon, ...), got {}",
            type_name(mdp)
        )));
    }
    let text: String = os.call_method1("fspath", (mdp,))?.extract()?;
    if !is_path {
        if let Ok(domain) = Domain::from_name(&text) {
            return TabularProblem::domain(domain).map_err(|e| rust_error(e).rename_flags());
        }
        let path = std::path::Path::new(&text);
        if !path.exists() && !text.contains(['/', '\\', '.']) {
            let names: Vec<_> = Domain::ALL.iter().map(|d| d.name()).collect();
            return Err(rust_error(anyhow::anyhow!(
                "unknown domain {text:?}: expected one of {}, the path of an MDP file or a dict \
                 of arrays",
                names.join(", ")
            )));
        }
    }
    TabularProblem::load(std::path::Path::new(&text)).map_err(rust_error)
}

/// The evaluation policy: a SoftmaxTable of the MDP's shape, or a name (uniform, pi1, pi2, a
/// softmax-table file).
pub(crate) fn evaluation_policy(
    problem: &TabularProblem,
    policy: &Bound<'_, PyAny>,
) -> PyResult<ope_policies::SoftmaxTable> {
    if let Ok(table) = policy.extract::<PySoftmaxTable>() {
        problem
            .check_table(&table.inner, "evaluation")
            .map_err(rust_error)?;
        return Ok(table.inner);
    }
    if let Ok(name) = policy.extract::<String>() {
        return problem
            .evaluation_policy(&name)
            .map_err(|e| rust_error(e).rename_flags());
    }
    let class = if policy.extract::<PyGaussianMlp>().is_ok() {
        "a GaussianMlp".to_owned()
    } else {
        type_name(policy)
    };
    Err(PyTypeError::new_err(format!(
        "the evaluation policy of a tabular MDP must be a SoftmaxTable or a policy name, got \
         {class}"
    )))
}

/// A behavior policy: a SoftmaxTable, a name (uniform, pi1, pi2, a softmax-table or
/// time-dependent-table file), or probabilities of shape (S, A) or (n_steps, S, A).
pub(crate) fn behavior_policy(
    problem: &TabularProblem,
    policy: &Bound<'_, PyAny>,
) -> PyResult<Behavior> {
    if let Ok(table) = policy.extract::<PySoftmaxTable>() {
        return Ok(Behavior::Stationary(table.inner));
    }
    if policy.is_instance_of::<PyString>() {
        let name: String = policy.extract()?;
        return problem
            .behavior_policy(&name)
            .map_err(|e| rust_error(e).rename_flags());
    }
    let (n_states, n_actions) = problem.shape();
    let (_, shape) = float_array(policy, "behavior").map_err(|_| {
        PyTypeError::new_err(format!(
            "behavior must be a SoftmaxTable, a policy name or an array of probabilities of \
             shape (n_states, n_actions) or (n_steps, n_states, n_actions), got {}",
            type_name(policy)
        ))
    })?;
    let n_steps = match shape[..] {
        [s, a] if (s, a) == (n_states, n_actions) => 1,
        [t, s, a] if (s, a) == (n_states, n_actions) && t > 0 => t,
        _ => {
            return Err(rust_error(anyhow::anyhow!(
                "the behavior probabilities have shape {}, but {} needs ({n_states}, \
                 {n_actions}) or (n_steps, {n_states}, {n_actions})",
                tuple(&shape),
                problem.name
            )));
        }
    };
    let values = numbers(policy, "behavior", &shape, "its own shape")?;
    let table = TimeDependentTable::from_probabilities(n_steps, n_states, n_actions, &values)
        .map_err(rust_error)?;
    Ok(Behavior::TimeDependent(table))
}

/// The variance-optimal time-dependent behavior policy for PDIS or DR, in closed form: the
/// `bps design --json` record (without `out`) with the behavior's probabilities under
/// "behavior", a NumPy array of shape (horizon, n_states, n_actions).
#[pyfunction]
#[pyo3(signature = (mdp, policy, estimator = "pdis", model = None, epsilon = bps::design::DEFAULT_DESIGN_EPSILON, max_iterations = None))]
pub(crate) fn optimal_behavior<'py>(
    py: Python<'py>,
    mdp: &Bound<'py, PyAny>,
    policy: &Bound<'py, PyAny>,
    estimator: &str,
    model: Option<&str>,
    epsilon: f64,
    max_iterations: Option<&Bound<'py, PyAny>>,
) -> PyResult<Bound<'py, PyAny>> {
    let max_iterations: Option<usize> = optional_whole(max_iterations, "max_iterations")?;
    let estimator = parse_choice::<bps_cli::design::DesignEstimatorArg>(estimator, "estimator")?;
    let model = model
        .map(|m| parse_choice::<Model>(m, "model"))
        .transpose()?;
    bps_cli::design::check_epsilon(epsilon).map_err(|e| rust_error(e).rename_flags())?;
    let problem = tabular_problem(mdp)?;
    let evaluation = evaluation_policy(&problem, policy)?;
    let (n_states, n_actions) = problem.shape();
    let query = DesignQuery {
        exact: ExactQuery {
            problem,
            evaluation,
            estimator: estimator.into(),
            model,
        },
        epsilon,
        max_iterations: max_iterations
            .unwrap_or(bps::exact::DescentConfig::default().max_iterations),
    };
    let (table, output) = py
        .detach(|| design(&query))
        .map_err(|e| rust_error(e).rename_flags())?;
    let result = json_to_python(py, &serde_json::to_string(&output).map_err(rust_error)?)?;
    let behavior = numpy_array(py, table.probability_layers())?
        .call_method1("reshape", ((table.n_steps(), n_states, n_actions),))?;
    result.set_item("behavior", behavior)?;
    Ok(result)
}

/// One merged (s, a, s') entry of a gymnasium `P`.
#[derive(Clone, Copy, Default)]
struct Entry {
    probability: f64,
    /// Σ p r and Σ p r² over the merged outcomes.
    weighted: f64,
    weighted_square: f64,
    /// The reward of the first outcome, and whether every merged one paid the same.
    first: Option<f64>,
    differs: bool,
}

/// The MDP of a gymnasium toy-text environment from `env.unwrapped.P` (SPEC §8.7's dict).
#[pyfunction]
#[pyo3(signature = (env, horizon = None, discount = 1.0, start = None))]
pub(crate) fn mdp_from_gymnasium<'py>(
    py: Python<'py>,
    env: &Bound<'py, PyAny>,
    horizon: Option<&Bound<'py, PyAny>>,
    discount: f64,
    start: Option<&Bound<'py, PyAny>>,
) -> PyResult<Bound<'py, PyAny>> {
    let horizon: Option<usize> = optional_whole(horizon, "horizon")?;
    let horizon = match horizon {
        Some(0) => {
            return Err(PyValueError::new_err(
                "horizon= must allow at least one action, got 0",
            ));
        }
        Some(h) => h,
        None => crate::search::spec_horizon(env, false)?,
    };
    let unwrapped = env.getattr("unwrapped").unwrap_or_else(|_| env.clone());
    let table = unwrapped.getattr("P").map_err(|_| {
        PyTypeError::new_err(format!(
            "{} has no P: mdp_from_gymnasium needs a toy-text environment (FrozenLake, \
             CliffWalking, Taxi) whose env.unwrapped.P[s][a] lists (probability, next_state, \
             reward, terminated)",
            type_name(&unwrapped)
        ))
    })?;
    let discrete = |space: &str| -> PyResult<usize> {
        unwrapped
            .getattr(space)
            .and_then(|s| s.getattr("n"))
            .and_then(|n| n.extract::<usize>())
            .map_err(|_| {
                PyTypeError::new_err(format!(
                    "env.unwrapped.{space} must be gymnasium's Discrete(n) for a tabular MDP"
                ))
            })
    };
    let (n_states, n_actions) = (discrete("observation_space")?, discrete("action_space")?);
    let mut entries = vec![Entry::default(); n_states * n_actions * n_states];
    // Per (s, a, s'): whether an outcome entering s' terminates, and whether one does not.
    let mut terminates = vec![false; n_states];
    let mut continues = Vec::new();
    for s in 0..n_states {
        let row = table.get_item(s)?;
        for a in 0..n_actions {
            let outcomes = row.get_item(a)?;
            for (i, outcome) in outcomes.try_iter()?.enumerate() {
                let place = format!("env.unwrapped.P[{s}][{a}][{i}]");
                let (p, next, reward, done): (f64, i64, f64, bool) =
                    outcome?.extract().map_err(|_| {
                        PyTypeError::new_err(format!(
                            "{place} is not a (probability, next_state, reward, terminated) tuple"
                        ))
                    })?;
                let next = usize::try_from(next)
                    .ok()
                    .filter(|&n| n < n_states)
                    .ok_or_else(|| {
                        PyValueError::new_err(format!(
                            "{place} leads to state {next}, outside the {n_states} states"
                        ))
                    })?;
                if !(0.0..=1.0).contains(&p) {
                    return Err(PyValueError::new_err(format!(
                        "{place} has probability {p}, not a probability in [0, 1]"
                    )));
                }
                if p == 0.0 {
                    continue;
                }
                if done {
                    terminates[next] = true;
                } else {
                    continues.push((s, a, i, next));
                }
                let entry = &mut entries[(s * n_actions + a) * n_states + next];
                entry.probability += p;
                entry.weighted += p * reward;
                entry.weighted_square += p * reward * reward;
                match entry.first {
                    None => entry.first = Some(reward),
                    Some(first) => entry.differs |= first != reward,
                }
            }
        }
    }
    let start = match start {
        Some(start) => start.clone(),
        None => unwrapped.getattr("initial_state_distrib").map_err(|_| {
            PyTypeError::new_err(
                "env.unwrapped has no initial_state_distrib: give start= (a distribution over \
                 the states)",
            )
        })?,
    };
    let start = numbers(&start, "start_distribution", &[n_states], "(n_states,)")?;
    check_terminal_flags(
        &entries,
        &terminates,
        &continues,
        &start,
        n_states,
        n_actions,
    )?;
    let mut transitions = vec![0.0; entries.len()];
    let mut means = vec![0.0; entries.len()];
    let mut seconds = vec![0.0; entries.len()];
    let random = entries.iter().any(|e| e.differs);
    for (i, entry) in entries.iter().enumerate() {
        let s = i / (n_actions * n_states);
        if terminates[s] || entry.probability == 0.0 {
            continue;
        }
        transitions[i] = entry.probability;
        let (mean, second) = match (entry.first, entry.differs) {
            // One reward: exactly it, whatever the rounding of the merged sums.
            (Some(r), false) => (r, r * r),
            _ => (
                entry.weighted / entry.probability,
                entry.weighted_square / entry.probability,
            ),
        };
        means[i] = mean;
        seconds[i] = second.max(mean * mean);
    }
    let dict = PyDict::new(py);
    let shape = (n_states, n_actions, n_states);
    dict.set_item("n_states", n_states)?;
    dict.set_item("n_actions", n_actions)?;
    dict.set_item("horizon", horizon)?;
    dict.set_item("discount", discount)?;
    dict.set_item("start_distribution", numpy_array(py, &start)?)?;
    let terminal: Vec<usize> = (0..n_states).filter(|&s| terminates[s]).collect();
    dict.set_item("terminal_states", terminal)?;
    dict.set_item(
        "transitions",
        numpy_array(py, &transitions)?.call_method1("reshape", (shape,))?,
    )?;
    dict.set_item(
        "reward_mean",
        numpy_array(py, &means)?.call_method1("reshape", (shape,))?,
    )?;
    if random {
        dict.set_item(
            "reward_second_moment",
            numpy_array(py, &seconds)?.call_method1("reshape", (shape,))?,
        )?;
    }
    // Checked now, so that a bad P is reported here and not at first use.
    let dense = dense_from_dict(&dict)?;
    py.detach(|| dense.build()).map_err(rust_error)?;
    Ok(dict.into_any())
}

/// Terminal states are per state: entering a state ends the episode or never does. That holds
/// for every transition from a state an episode can reach unless some outcome enters a
/// terminal state without terminating; such a P is refused.
fn check_terminal_flags(
    entries: &[Entry],
    terminates: &[bool],
    continues: &[(usize, usize, usize, usize)],
    start: &[f64],
    n_states: usize,
    n_actions: usize,
) -> PyResult<()> {
    // The states an episode can be in (reached from the start through non-terminal states).
    let mut reached = vec![false; n_states];
    let mut stack: Vec<usize> = (0..n_states).filter(|&s| start[s] > 0.0).collect();
    for &s in &stack {
        reached[s] = true;
    }
    while let Some(s) = stack.pop() {
        if terminates[s] {
            continue;
        }
        for a in 0..n_actions {
            for next in 0..n_states {
                let entry = &entries[(s * n_actions + a) * n_states + next];
                if entry.probability > 0.0 && !reached[next] {
                    reached[next] = true;
                    stack.push(next);
                }
            }
        }
    }
    for &(s, a, i, next) in continues {
        if reached[s] && !terminates[s] && terminates[next] {
            return Err(PyValueError::new_err(format!(
                "env.unwrapped.P[{s}][{a}][{i}] enters state {next} without terminating, but \
                 other transitions terminate on entering it: a tabular MDP's terminal states \
                 are per state"
            )));
        }
    }
    Ok(())
}
