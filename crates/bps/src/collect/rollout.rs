//! One chunk's roll-outs, in lock-step or one trajectory at a time, and its estimator inputs.

use ope_core::gradient::BatchCoefficients;
use ope_core::seeding::{SeedRng, rng_for};
use ope_core::{
    DifferentiablePolicy, Environment, OffPolicyData, OffPolicyStep, Policy, Step, StepValues,
    Trajectory, rollout_into,
};

use super::BatchSpec;
use crate::{Error, Result};

/// Scratch memory of one chunk, reused from batch to batch.
pub(super) struct Chunk<E: Environment, W> {
    states: Vec<E::State>,
    rngs: Vec<SeedRng>,
    /// `slots[p]` is the index, within the chunk, of the trajectory in active position p.
    slots: Vec<usize>,
    observations: Vec<E::Observation>,
    actions: Vec<E::Action>,
    log_probs: Vec<f64>,
    /// The transitions of one lock-step time step, in active positions.
    transitions: Vec<ope_core::Transition>,
    /// Every step of the chunk in the order the behavior policy sampled it (time step by time
    /// step in lock-step, trajectory by trajectory otherwise): the rows of its recorded forward
    /// passes, of πe's batched log-probabilities and of the gradient pass.
    pub(super) row_observations: Vec<E::Observation>,
    pub(super) row_actions: Vec<E::Action>,
    /// The chunk-local index of each row's trajectory.
    row_trajectories: Vec<usize>,
    /// log πe of each row.
    pub(super) row_target_log_probs: Vec<f64>,
    /// The gradient pass's weight of each row.
    pub(super) row_weights: Vec<f64>,
    /// Whether the rows are in trajectory order (`rows` is then not used).
    pub(super) rows_in_order: bool,
    /// `rows[i]` is the row of the chunk's i-th step in trajectory order.
    pub(super) rows: Vec<usize>,
    /// Where the next step of each trajectory goes in trajectory order.
    cursors: Vec<usize>,
    /// The estimator inputs of the chunk's trajectories, in order.
    pub(super) data: OffPolicyData,
    /// The model's v̂, q̂ of every step of the chunk's trajectories (and what the model kept
    /// for learning from them), when the batch had a model.
    pub(super) model_values: StepValues,
    /// The initial states drawn for the start-state control variate, M per trajectory.
    draw_observations: Vec<E::Observation>,
    /// v̂ of each of them.
    draw_values: Vec<f64>,
    /// The error of the chunk's last collection, if any.
    pub(super) error: Option<Error>,
    /// The chunk's MSE-gradient coefficients, when asked for with the batch.
    pub(super) coefficients: BatchCoefficients,
    /// The error of computing them, if any.
    pub(super) coefficient_error: Option<Error>,
    pub(super) behavior_workspace: W,
    pub(super) evaluation_workspace: W,
    /// The chunk's share of the weighted gradient.
    pub(super) gradient: Vec<f64>,
}

impl<E: Environment, W> Chunk<E, W> {
    /// Empty buffers, with workspaces of the two policies.
    pub(super) fn new<P>(behavior: &P, evaluation: &P) -> Self
    where
        P: Policy<E::Observation, E::Action, Workspace = W>,
    {
        Self {
            states: Vec::new(),
            rngs: Vec::new(),
            slots: Vec::new(),
            observations: Vec::new(),
            actions: Vec::new(),
            log_probs: Vec::new(),
            transitions: Vec::new(),
            row_observations: Vec::new(),
            row_actions: Vec::new(),
            row_trajectories: Vec::new(),
            row_target_log_probs: Vec::new(),
            row_weights: Vec::new(),
            rows_in_order: true,
            rows: Vec::new(),
            cursors: Vec::new(),
            data: OffPolicyData::new(1.0).expect("1 is a valid discount"),
            model_values: StepValues::default(),
            draw_observations: Vec::new(),
            draw_values: Vec::new(),
            error: None,
            coefficients: BatchCoefficients::default(),
            coefficient_error: None,
            behavior_workspace: behavior.workspace(),
            evaluation_workspace: evaluation.workspace(),
            gradient: Vec::new(),
        }
    }

    /// The number of steps in the chunk's last batch.
    pub(super) fn n_rows(&self) -> usize {
        self.row_observations.len()
    }

    /// The row of the chunk's i-th step in trajectory order.
    pub(super) fn row(&self, i: usize) -> usize {
        if self.rows_in_order { i } else { self.rows[i] }
    }
}

/// A chunk-local error made global: the trajectory it names is counted from `offset`.
pub(super) fn offset_trajectory(mut error: ope_core::Error, offset: usize) -> ope_core::Error {
    match &mut error {
        ope_core::Error::NonFinite { trajectory, .. }
        | ope_core::Error::WeightOverflow { trajectory, .. } => *trajectory += offset,
        _ => {}
    }
    error
}

/// Rolls out trajectories `first_index..` of the batch `spec` into `trajectories` and builds
/// their estimator inputs: the roll-out, πe's log-probabilities of every row, and the
/// validated data.
pub(super) fn collect_chunk<E, P>(
    spec: BatchSpec<'_, E, P>,
    same_distribution: bool,
    first_index: usize,
    chunk: &mut Chunk<E, P::Workspace>,
    trajectories: &mut [Trajectory<E::Observation, E::Action>],
) -> Result<()>
where
    E: Environment,
    P: DifferentiablePolicy<E::Observation, E::Action>,
{
    roll_out(spec, first_index, chunk, trajectories)?;
    if spec.logged.is_some() {
        check_logged_behavior(spec.behavior, first_index, chunk, trajectories)?;
    }
    // The roll-out stored the behavior policy's log-probabilities; πe's replace them unless
    // they are the same.
    if !same_distribution {
        spec.evaluation.log_prob_batch(
            &chunk.row_observations,
            &chunk.row_actions,
            &mut chunk.row_target_log_probs,
            &mut chunk.evaluation_workspace,
        );
    }
    build_data(spec, first_index, chunk, trajectories)
}

/// The roll-out of a chunk, recorded by the behavior policy for the gradient pass: in
/// lock-step for a policy that prefers batches, in lock-step groups of at most n trajectories
/// for an environment that steps n episodes per call
/// ([`Environment::episodes_per_call`]), one trajectory at a time otherwise.
fn roll_out<E, P>(
    spec: BatchSpec<'_, E, P>,
    first_index: usize,
    chunk: &mut Chunk<E, P::Workspace>,
    trajectories: &mut [Trajectory<E::Observation, E::Action>],
) -> Result<()>
where
    E: Environment,
    P: DifferentiablePolicy<E::Observation, E::Action>,
{
    chunk.row_observations.clear();
    chunk.row_actions.clear();
    chunk.row_trajectories.clear();
    chunk.row_target_log_probs.clear();
    let mut path = Vec::with_capacity(spec.stream.len() + 1);
    path.extend_from_slice(spec.stream);
    path.push(0);
    let behavior = spec.behavior;
    behavior.start_recording(&mut chunk.behavior_workspace);
    let width = spec.environment.episodes_per_call();
    let lock_step = behavior.prefers_batches() || width.is_some();
    let rolled_out = if let Some(logged) = spec.logged {
        let group = lock_step.then(|| width.unwrap_or(trajectories.len()).max(1));
        replay(logged, group, first_index, chunk, trajectories);
        Ok(())
    } else if lock_step {
        let group = width.unwrap_or(trajectories.len()).max(1);
        (0..trajectories.len())
            .step_by(group)
            .try_for_each(|start| {
                let range = start..(start + group).min(trajectories.len());
                roll_out_lock_step(spec, &mut path, first_index, chunk, trajectories, range)
            })
    } else {
        roll_out_one_by_one(spec, &mut path, first_index, chunk, trajectories)
    };
    behavior.stop_recording(&mut chunk.behavior_workspace);
    rolled_out?;
    chunk.rows_in_order = !lock_step;
    if !chunk.rows_in_order {
        index_rows(chunk, trajectories);
    }
    Ok(())
}

/// Fills `chunk.data` with the rewards, log-ratios and model values of `trajectories`. The
/// model, when there is one, evaluates all steps of the chunk in one call, and the initial
/// states of the control variate in another.
fn build_data<E, P>(
    spec: BatchSpec<'_, E, P>,
    first_index: usize,
    chunk: &mut Chunk<E, P::Workspace>,
    trajectories: &[Trajectory<E::Observation, E::Action>],
) -> Result<()>
where
    E: Environment,
    P: Policy<E::Observation, E::Action>,
{
    let discount = spec.environment.discount();
    if chunk.data.discount() != discount {
        chunk.data = OffPolicyData::new(discount)?;
    }
    chunk.data.clear();
    let horizon = spec.environment.horizon();
    chunk.model_values.v_hat.clear();
    chunk.model_values.q_hat.clear();
    chunk.draw_values.clear();
    let mut draws_per_trajectory = 0;
    if let Some(model) = spec.model {
        model.step_values(trajectories, horizon, &mut chunk.model_values);
        if let Some(draws) = spec.initial_states.filter(|draws| draws.draws > 0) {
            if let Some(c) = trajectories.iter().position(|h| h.steps.is_empty()) {
                return Err(Error::InvalidConfig {
                    name: "initial_state_draws",
                    reason: format!(
                        "trajectory {} began in a terminal state: the start-state control \
                         variate needs every episode to take a step",
                        first_index + c
                    ),
                });
            }
            draw_initial_states(spec, draws, first_index, trajectories.len(), chunk);
            model.state_values(&chunk.draw_observations, horizon, &mut chunk.draw_values);
            draws_per_trajectory = draws.draws;
        }
    }
    let mut offset = 0;
    for (c, trajectory) in trajectories.iter().enumerate() {
        // v̂ of step 0 is used only as DR's leading term, which the control variate replaces
        // by the mean of v̂ over the trajectory's initial-state draws.
        let start_value = (draws_per_trajectory > 0).then(|| {
            let values =
                &chunk.draw_values[c * draws_per_trajectory..(c + 1) * draws_per_trajectory];
            values.iter().sum::<f64>() / draws_per_trajectory as f64
        });
        let (targets, rows, in_order, values) = (
            &chunk.row_target_log_probs,
            &chunk.rows,
            chunk.rows_in_order,
            &chunk.model_values,
        );
        let has_model = spec.model.is_some();
        let steps = trajectory.steps.iter().enumerate().map(|(t, step)| {
            let row = if in_order {
                offset + t
            } else {
                rows[offset + t]
            };
            let (v_hat, q_hat) = if has_model {
                let v_hat = match start_value {
                    Some(mean) if t == 0 => mean,
                    _ => values.v_hat[offset + t],
                };
                (v_hat, values.q_hat[offset + t])
            } else {
                (0.0, 0.0)
            };
            OffPolicyStep {
                reward: step.reward,
                log_ratio: targets[row] - step.behavior_log_prob,
                v_hat,
                q_hat,
            }
        });
        chunk
            .data
            .push(steps)
            .map_err(|error| offset_trajectory(error, first_index))?;
        offset += trajectory.len();
    }
    Ok(())
}

/// The M initial states of each of the chunk's `n` trajectories for the control variate
/// ([`InitialStateDraws`](super::InitialStateDraws)) into `chunk.draw_observations`:
/// trajectory `first_index + c` draws its states from `rng_for(seed, &[stream.., index])`.
fn draw_initial_states<E: Environment, P, W>(
    spec: BatchSpec<'_, E, P>,
    draws: super::InitialStateDraws<'_>,
    first_index: usize,
    n: usize,
    chunk: &mut Chunk<E, W>,
) {
    let environment = spec.environment;
    let mut path = Vec::with_capacity(draws.stream.len() + 1);
    path.extend_from_slice(draws.stream);
    path.push(0);
    chunk.draw_observations.clear();
    for c in 0..n {
        let mut rng = trajectory_rng(spec.seed, &mut path, first_index + c);
        for _ in 0..draws.draws {
            let state = environment.reset(&mut rng);
            chunk.draw_observations.push(environment.observe(&state));
        }
    }
}

/// Fills `chunk.rows` from `chunk.row_trajectories`: the rows of each trajectory, in the order
/// they were sampled, are its steps in time order.
fn index_rows<E: Environment, W>(
    chunk: &mut Chunk<E, W>,
    trajectories: &[Trajectory<E::Observation, E::Action>],
) {
    chunk.cursors.clear();
    let mut start = 0;
    for trajectory in trajectories {
        chunk.cursors.push(start);
        start += trajectory.len();
    }
    chunk.rows.clear();
    chunk.rows.resize(start, 0);
    for (row, &trajectory) in chunk.row_trajectories.iter().enumerate() {
        let cursor = &mut chunk.cursors[trajectory];
        chunk.rows[*cursor] = row;
        *cursor += 1;
    }
}

/// The generator of trajectory `index` of the batch, `rng_for(seed, &[stream.., index])`, `path`
/// holding the stream and a last entry for the index.
fn trajectory_rng(seed: u64, path: &mut [u64], index: usize) -> SeedRng {
    let last = path.len() - 1;
    path[last] = index as u64;
    rng_for(seed, path)
}

/// Takes the chunk's trajectories from `logged` (from index `first_index`) and records their
/// steps as rows in the order a roll-out would have sampled them: trajectory by trajectory
/// when `group` is `None`, otherwise in lock-step groups of `group` trajectories, time step by
/// time step, a trajectory leaving the active positions after its last step exactly as a
/// terminated one does in [`step_active`] (the last active one moves into its place). A
/// roll-out that reached the horizon keeps its trajectories in place, but no row follows, so
/// the order of the rows is the same.
fn replay<E: Environment, W>(
    logged: &[Trajectory<E::Observation, E::Action>],
    group: Option<usize>,
    first_index: usize,
    chunk: &mut Chunk<E, W>,
    trajectories: &mut [Trajectory<E::Observation, E::Action>],
) {
    for (c, trajectory) in trajectories.iter_mut().enumerate() {
        trajectory.clone_from(&logged[first_index + c]);
    }
    let Some(group) = group else {
        for (c, trajectory) in trajectories.iter().enumerate() {
            for step in &trajectory.steps {
                push_row(chunk, step, c);
            }
        }
        return;
    };
    for start in (0..trajectories.len()).step_by(group) {
        let range = start..(start + group).min(trajectories.len());
        chunk.slots.clear();
        chunk.slots.extend(range.clone());
        let mut n_active = range.len();
        // An episode that began in a terminal state has no step to sample.
        remove_finished(chunk, trajectories, &mut n_active, 0);
        let mut t = 0;
        while n_active > 0 {
            for p in 0..n_active {
                let c = chunk.slots[p];
                push_row(chunk, &trajectories[c].steps[t], c);
            }
            t += 1;
            remove_finished(chunk, trajectories, &mut n_active, t);
        }
    }
}

/// Moves every active trajectory of `t` steps out of the active positions, in the order of
/// [`step_active`].
fn remove_finished<E: Environment, W>(
    chunk: &mut Chunk<E, W>,
    trajectories: &[Trajectory<E::Observation, E::Action>],
    n_active: &mut usize,
    t: usize,
) {
    let mut p = 0;
    while p < *n_active {
        if trajectories[chunk.slots[p]].len() == t {
            *n_active -= 1;
            chunk.slots.swap(p, *n_active);
        } else {
            p += 1;
        }
    }
}

/// Records one logged step as the next row of the chunk.
fn push_row<E: Environment, W>(
    chunk: &mut Chunk<E, W>,
    step: &Step<E::Observation, E::Action>,
    c: usize,
) {
    chunk.row_observations.push(step.observation.clone());
    chunk.row_actions.push(step.action.clone());
    chunk.row_trajectories.push(c);
    chunk.row_target_log_probs.push(step.behavior_log_prob);
}

/// Whether a logged log-probability is the behavior's: within [`LOG_PROB_TOLERANCE`] of it,
/// relative to its size (absolute below 1).
///
/// [`LOG_PROB_TOLERANCE`]: crate::ask_tell::LOG_PROB_TOLERANCE
pub(crate) fn log_probs_agree(logged: f64, expected: f64) -> bool {
    logged.is_finite()
        && expected.is_finite()
        && (logged - expected).abs()
            <= crate::ask_tell::LOG_PROB_TOLERANCE * expected.abs().max(1.0)
}

/// Checks every logged step's `behavior_log_prob` against the behavior policy's, in one
/// batched call over the chunk's rows; the first disagreement in trajectory order is the error.
fn check_logged_behavior<E, P>(
    behavior: &P,
    first_index: usize,
    chunk: &mut Chunk<E, P::Workspace>,
    trajectories: &[Trajectory<E::Observation, E::Action>],
) -> Result<()>
where
    E: Environment,
    P: Policy<E::Observation, E::Action>,
{
    chunk.log_probs.resize(chunk.n_rows(), 0.0);
    behavior.log_prob_batch(
        &chunk.row_observations,
        &chunk.row_actions,
        &mut chunk.log_probs,
        &mut chunk.behavior_workspace,
    );
    let mut offset = 0;
    for (c, trajectory) in trajectories.iter().enumerate() {
        for (t, step) in trajectory.steps.iter().enumerate() {
            let expected = chunk.log_probs[chunk.row(offset + t)];
            if !log_probs_agree(step.behavior_log_prob, expected) {
                return Err(Error::BehaviorMismatch {
                    trajectory: first_index + c,
                    step: t,
                    logged: step.behavior_log_prob,
                    expected,
                });
            }
        }
        offset += trajectory.len();
    }
    Ok(())
}

/// Rolls out the trajectories of one chunk one after the other, for policies that gain nothing
/// from batches: each trajectory draws from its own generator in the same order as in
/// lock-step, so the trajectories are the same.
fn roll_out_one_by_one<E, P>(
    spec: BatchSpec<'_, E, P>,
    path: &mut [u64],
    first_index: usize,
    chunk: &mut Chunk<E, P::Workspace>,
    trajectories: &mut [Trajectory<E::Observation, E::Action>],
) -> Result<()>
where
    E: Environment,
    P: Policy<E::Observation, E::Action>,
{
    for (c, trajectory) in trajectories.iter_mut().enumerate() {
        let mut rng = trajectory_rng(spec.seed, path, first_index + c);
        rollout_into(
            spec.environment,
            spec.behavior,
            &mut rng,
            &mut chunk.behavior_workspace,
            trajectory,
        )?;
        for step in &trajectory.steps {
            chunk.row_observations.push(step.observation.clone());
            chunk.row_actions.push(step.action.clone());
            chunk.row_trajectories.push(c);
            chunk.row_target_log_probs.push(step.behavior_log_prob);
        }
    }
    Ok(())
}

/// Runs the chunk's trajectories `range` in lock-step until each terminates or reaches the
/// horizon. Active trajectories are kept in positions 0..n_active so that the policy sees one
/// contiguous batch per time step.
fn roll_out_lock_step<E, P>(
    spec: BatchSpec<'_, E, P>,
    path: &mut [u64],
    first_index: usize,
    chunk: &mut Chunk<E, P::Workspace>,
    trajectories: &mut [Trajectory<E::Observation, E::Action>],
    range: std::ops::Range<usize>,
) -> Result<()>
where
    E: Environment,
    P: Policy<E::Observation, E::Action>,
{
    let environment = spec.environment;
    chunk.states.clear();
    chunk.rngs.clear();
    chunk.slots.clear();
    for c in range.clone() {
        trajectories[c].clear();
        chunk
            .rngs
            .push(trajectory_rng(spec.seed, path, first_index + c));
        chunk.slots.push(c);
    }
    environment.reset_many(&mut chunk.rngs, &mut chunk.states);
    let mut n_active = range.len();
    for _ in 0..environment.horizon() {
        if n_active == 0 {
            break;
        }
        sample_active(environment, spec.behavior, chunk, n_active);
        n_active = step_active(environment, chunk, trajectories, n_active)?;
    }
    for p in 0..n_active {
        trajectories[chunk.slots[p]].final_observation =
            Some(environment.observe(&chunk.states[p]));
    }
    Ok(())
}

/// One batched call of the behavior policy for the `n_active` active trajectories, recorded as
/// rows.
fn sample_active<E, P>(
    environment: &E,
    behavior: &P,
    chunk: &mut Chunk<E, P::Workspace>,
    n_active: usize,
) where
    E: Environment,
    P: Policy<E::Observation, E::Action>,
{
    chunk.observations.clear();
    chunk.observations.extend(
        chunk.states[..n_active]
            .iter()
            .map(|s| environment.observe(s)),
    );
    chunk.actions.resize(n_active, E::Action::default());
    chunk.log_probs.resize(n_active, 0.0);
    behavior.sample_batch(
        &chunk.observations,
        &mut chunk.rngs[..n_active],
        &mut chunk.actions[..n_active],
        &mut chunk.log_probs[..n_active],
        &mut chunk.behavior_workspace,
    );
    chunk
        .row_observations
        .extend_from_slice(&chunk.observations);
    chunk
        .row_actions
        .extend_from_slice(&chunk.actions[..n_active]);
    chunk
        .row_trajectories
        .extend_from_slice(&chunk.slots[..n_active]);
    chunk
        .row_target_log_probs
        .extend_from_slice(&chunk.log_probs[..n_active]);
}

/// Steps every active trajectory with its sampled action; a trajectory that terminates leaves
/// the active positions. Returns the new number of active trajectories.
fn step_active<E: Environment, W>(
    environment: &E,
    chunk: &mut Chunk<E, W>,
    trajectories: &mut [Trajectory<E::Observation, E::Action>],
    mut n_active: usize,
) -> Result<usize> {
    chunk.transitions.clear();
    environment.step_many(
        &mut chunk.states[..n_active],
        &chunk.actions[..n_active],
        &mut chunk.rngs[..n_active],
        &mut chunk.transitions,
    )?;
    let mut p = 0;
    while p < n_active {
        let transition = chunk.transitions[p];
        let trajectory = &mut trajectories[chunk.slots[p]];
        trajectory.steps.push(Step {
            observation: chunk.observations[p].clone(),
            action: chunk.actions[p].clone(),
            reward: transition.reward,
            behavior_log_prob: chunk.log_probs[p],
        });
        if transition.terminated {
            trajectory.terminated = true;
            trajectory.final_observation = Some(environment.observe(&chunk.states[p]));
            // Move the last active trajectory into this position; its step is next to record.
            n_active -= 1;
            chunk.states.swap(p, n_active);
            chunk.rngs.swap(p, n_active);
            chunk.slots.swap(p, n_active);
            chunk.observations.swap(p, n_active);
            chunk.actions.swap(p, n_active);
            chunk.log_probs.swap(p, n_active);
            chunk.transitions.swap(p, n_active);
        } else {
            p += 1;
        }
    }
    Ok(n_active)
}
