//! The tabular maximum-likelihood model of SPEC §3 (DR-BPG's model): transition counts and mean
//! rewards from trajectories, refitted into a [`TabularMdp`] whose evaluation-policy values come
//! from ope-envs' finite-horizon dynamic programming.
//!
//! For each pair (s, a) the model keeps a short list of (s', n(s, a, s'), Σ rewards), so adding a
//! batch costs time proportional to the batch. A refit turns the counts into
//!
//! - P̂(s' | s, a) = n(s, a, s') / n(s, a),
//! - r̂(s, a, s') = (Σ of the rewards observed on s, a → s') / n(s, a, s'),
//!
//! builds the MDP with [`TabularMdp::builder`] (states that trajectories ended in with
//! `terminated == true` are terminal; the start distribution is the empirical one) and evaluates
//! the evaluation policy in it with [`TabularMdp::evaluate_table`]. Pairs without data are
//! treated as [`UnvisitedPairs`] says.
//!
//! Rewards are kept per (s, a, s') rather than per (s, a) because a [`TabularMdp`] pays its
//! rewards per outcome and the domains' rewards depend on s' (the gridworlds pay for the cell
//! entered): with rewards that are a function of (s, a, s') the fitted MDP then has the true
//! rewards exactly on every observed outcome. For v̂ and q̂ the two choices are the same:
//! Σ_{s'} P̂(s'|s,a) r̂(s,a,s') = Σ_{s'} (n_{s'}/n)(Σ_{s'} r / n_{s'}) = (Σ r)/n, the per-pair mean.

use ope_core::{Policy, Trajectory, ValueModel};
use ope_envs::{FiniteHorizonValues, Outcome, TabularMdp, TabularMdpBuilder, tabulate_policy};
use serde::{Deserialize, Serialize};

use crate::{Error, LearnedModel, Result};

/// What a tabular model assumes about a state–action pair it has no transition for.
///
/// The default, [`UnvisitedPairs::Zero`], gives q̂ = 0, the value DR falls back to without a
/// model; it is unbiased whatever is chosen, only the variance changes.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum UnvisitedPairs {
    /// q̂_k(s, a) = 0 for every k: the pair moves with probability 1 and reward 0 to an extra
    /// absorbing terminal *sink* state (index `n_states` of the fitted MDP, see
    /// [`MaximumLikelihoodModel::sink_state`]), whose value is 0.
    #[default]
    Zero,
    /// The pair stays in s with probability 1 and reward 0, so q̂_k(s, a) = γ v̂_{k−1}(s):
    /// an unknown action wastes a step.
    SelfLoop,
    /// A symmetric Dirichlet prior on every pair's next state: `pseudo_count` pseudo-transitions
    /// spread evenly over the `n_states` states (not the sink), each paying `reward`. Then
    ///
    /// P̂(s'|s,a) = (n(s,a,s') + α/S) / (n(s,a) + α),
    /// r̂(s,a,s') = (Σ rewards on s,a → s' + (α/S)·r₀) / (n(s,a,s') + α/S),
    ///
    /// with α = `pseudo_count`, S = `n_states` and r₀ = `reward`: an unvisited pair moves to a
    /// uniformly random state and pays r₀. Unlike the other two treatments the prior also
    /// shrinks *visited* pairs toward uniform (by a weight α / (n + α) that vanishes with data),
    /// and every non-terminal pair of the fitted MDP has S outcomes.
    UniformPrior {
        /// α > 0, the total number of pseudo-transitions per pair.
        pseudo_count: f64,
        /// r₀, the reward of a pseudo-transition (0 is neutral; the domain's smallest reward
        /// is a pessimistic choice).
        reward: f64,
    },
}

/// The constants of a [`MaximumLikelihoodModel`]: the shape, horizon and discount of the domain,
/// and the treatment of unvisited pairs.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MaximumLikelihoodConfig {
    /// S: states are `0..n_states`.
    pub n_states: usize,
    /// A: actions are `0..n_actions` in every state.
    pub n_actions: usize,
    /// L, the domain's horizon: values are computed for k = 0..=L steps left.
    pub horizon: usize,
    /// γ, the domain's discount, in \[0, 1\].
    pub discount: f64,
    /// What the model assumes about pairs without data.
    pub unvisited: UnvisitedPairs,
}

impl MaximumLikelihoodConfig {
    /// S states, A actions, horizon L and discount γ, with the default [`UnvisitedPairs::Zero`].
    pub fn new(n_states: usize, n_actions: usize, horizon: usize, discount: f64) -> Self {
        Self {
            n_states,
            n_actions,
            horizon,
            discount,
            unvisited: UnvisitedPairs::default(),
        }
    }

    /// The shape, horizon and discount of a tabular domain (not its dynamics, which the model
    /// learns), with the default [`UnvisitedPairs::Zero`].
    pub fn for_mdp(mdp: &TabularMdp) -> Self {
        Self::new(
            mdp.n_states(),
            mdp.n_actions(),
            mdp.horizon(),
            mdp.discount(),
        )
    }

    /// The same constants with another treatment of unvisited pairs.
    pub fn with_unvisited(self, unvisited: UnvisitedPairs) -> Self {
        Self { unvisited, ..self }
    }

    /// Checks every constant.
    ///
    /// # Errors
    /// [`Error::InvalidParameter`] naming the field: no states or actions, a zero horizon, a
    /// discount outside \[0, 1\], or a prior whose pseudo-count is not finite and positive or
    /// whose reward is not finite.
    pub fn validate(&self) -> Result<()> {
        let invalid = |name, reason: String| Err(Error::InvalidParameter { name, reason });
        if self.n_states == 0 || self.n_states == usize::MAX {
            return invalid(
                "n_states",
                format!(
                    "need at least one state (and room for the sink), got {}",
                    self.n_states
                ),
            );
        }
        if self.n_actions == 0 {
            return invalid("n_actions", "need at least one action, got 0".into());
        }
        if self.horizon == 0 {
            return invalid("horizon", "must allow at least one action, got 0".into());
        }
        // q̂ for every steps-left count 0..=L, state (and the sink) and action.
        let values = self
            .horizon
            .checked_add(1)
            .and_then(|steps| steps.checked_mul(self.n_states + 1))
            .and_then(|rows| rows.checked_mul(self.n_actions));
        if values.is_none_or(|values| values > crate::MAX_TABLE_VALUES) {
            return invalid(
                "horizon",
                format!(
                    "a horizon of {} with {} states and {} actions needs (L + 1)(S + 1)A values \
                     of q̂, more than the {} a model may hold: use a shorter horizon",
                    self.horizon,
                    self.n_states,
                    self.n_actions,
                    crate::MAX_TABLE_VALUES
                ),
            );
        }
        if !(0.0..=1.0).contains(&self.discount) {
            return invalid(
                "discount",
                format!("must lie in [0, 1], got {}", self.discount),
            );
        }
        if let UnvisitedPairs::UniformPrior {
            pseudo_count,
            reward,
        } = self.unvisited
        {
            if !(pseudo_count.is_finite() && pseudo_count > 0.0) {
                return invalid(
                    "unvisited",
                    format!(
                        "the prior's pseudo_count must be finite and positive, got {pseudo_count}"
                    ),
                );
            }
            if !reward.is_finite() {
                return invalid(
                    "unvisited",
                    format!("the prior's reward must be finite, got {reward}"),
                );
            }
        }
        Ok(())
    }
}

/// The data of one observed outcome of a pair (s, a): the next state, how often it followed
/// (s, a), and the sum of the rewards received on those transitions.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TransitionCount {
    /// s'.
    pub next_state: usize,
    /// n(s, a, s') ≥ 1.
    pub count: u64,
    /// The sum of the rewards of those n(s, a, s') transitions.
    pub reward_sum: f64,
}

impl TransitionCount {
    /// r̂(s, a, s') = reward_sum / count, the mean reward.
    pub fn mean_reward(&self) -> f64 {
        self.reward_sum / self.count as f64
    }
}

/// The tabular maximum-likelihood model of an MDP with `usize` states and actions, and the
/// time-indexed values v̂_k, q̂_k (k = steps left) of an evaluation policy in it.
///
/// The evaluation policy is fixed at construction. [`add_batch`](Self::add_batch) records
/// trajectories (cost proportional to the batch); [`refit`](Self::refit) rebuilds the fitted
/// [`TabularMdp`] from all counts and re-runs dynamic programming (cost proportional to the
/// model, S·A·(outcomes per pair)·L, independent of the amount of data). Until then the model
/// serves the values of the previous fit, so a caller decides which data each estimate depends
/// on. The fitted MDP has S + 1 states: the last one is the terminal sink used by
/// [`UnvisitedPairs::Zero`] (unreachable with the other treatments).
///
/// What the data says, and how it is used:
/// - step t of a trajectory is a transition (S_t, A_t, R_t) → S_{t+1}, where S_{t+1} is the next
///   step's observation or, after the last step, `final_observation` (required);
/// - a trajectory with `terminated == true` ends in a terminal state: its `final_observation`
///   becomes terminal in the model (no outcomes, value 0). States never seen terminal are
///   treated as non-terminal;
/// - S_0 of each trajectory counts toward the empirical start distribution (it only enters
///   [`FiniteHorizonValues::value`]; with no data the start is state 0).
///
/// Serialised with its configuration, policy, counts and the fitted MDP in use (which may be
/// older than the counts, see [`needs_refit`](Self::needs_refit)); reading it back checks every
/// part and recomputes the values from the fitted MDP.
///
/// ```
/// use ope_core::{ValueModel, rollout, seeding::rng_for};
/// use ope_envs::Gridworld;
/// use ope_models::{MaximumLikelihoodConfig, MaximumLikelihoodModel};
/// use ope_policies::SoftmaxTable;
///
/// let gridworld = Gridworld::stochastic();
/// let uniform = SoftmaxTable::uniform(gridworld.n_states(), Gridworld::N_ACTIONS)?;
/// let config = MaximumLikelihoodConfig::for_mdp(gridworld.mdp());
/// let mut model = MaximumLikelihoodModel::with_policy(config, &uniform)?;
/// let trajectories = (0..200)
///     .map(|i| rollout(&gridworld, &uniform, &mut rng_for(7, &[i]), &mut ()))
///     .collect::<Result<Vec<_>, _>>()?;
/// model.add_batch(&trajectories)?;
/// model.refit()?;
///
/// let start = gridworld.state_index(0, 0);
/// // Every trajectory starts at (0,0) and takes an action there.
/// assert!(model.n_visits(start, Gridworld::NORTH) > 0);
/// // From (0,0), north goes to (0,1) with probability 0.9 (and slips east with 0.05).
/// let north = gridworld.state_index(0, 1);
/// assert!((model.probability(start, Gridworld::NORTH, north) - 0.9).abs() < 0.2);
/// // v̂ with the full horizon at the start state, against the exact −126.04...
/// let v0 = model.state_value(&start, gridworld.mdp().horizon());
/// assert!((v0 - -126.04).abs() < 20.0);
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "MaximumLikelihoodParts", into = "MaximumLikelihoodParts")]
pub struct MaximumLikelihoodModel {
    config: MaximumLikelihoodConfig,
    /// πe, row-major, with a row for the sink appended: (S + 1)·A entries.
    policy_table: Vec<f64>,
    /// Pair s·A + a: its observed outcomes, in the order first seen.
    counts: Vec<Vec<TransitionCount>>,
    /// Whether each state has been observed terminal.
    terminal: Vec<bool>,
    /// How many trajectories started in each state.
    start_counts: Vec<u64>,
    n_trajectories: u64,
    n_transitions: u64,
    needs_refit: bool,
    fitted_mdp: TabularMdp,
    values: FiniteHorizonValues,
}

impl MaximumLikelihoodModel {
    /// An empty model (no data, already fitted: every pair is unvisited) for the evaluation
    /// policy given as a row-major S×A table of probabilities πe(a | s).
    ///
    /// # Errors
    /// [`Error::InvalidParameter`] for a bad configuration
    /// ([`MaximumLikelihoodConfig::validate`]); [`ope_core::Error::LengthMismatch`] (wrapped) if
    /// the table does not have S·A entries; [`ope_envs::Error::InvalidPolicy`] (wrapped) if a row
    /// is not a probability distribution.
    pub fn new(config: MaximumLikelihoodConfig, evaluation_policy: Vec<f64>) -> Result<Self> {
        config.validate()?;
        let (n_states, n_actions) = (config.n_states, config.n_actions);
        check_table_length(&evaluation_policy, n_states, n_actions)?;
        let mut policy_table = evaluation_policy;
        // The sink is terminal, so its row is never used; any distribution will do.
        policy_table.push(1.0);
        policy_table.resize((n_states + 1) * n_actions, 0.0);
        let fitted_mdp = build_mdp(
            &config,
            &vec![Vec::new(); n_states * n_actions],
            &vec![false; n_states],
            &vec![0; n_states],
            0,
        )?;
        let values = fitted_mdp.evaluate_table(&policy_table)?;
        Ok(Self {
            config,
            policy_table,
            counts: vec![Vec::new(); n_states * n_actions],
            terminal: vec![false; n_states],
            start_counts: vec![0; n_states],
            n_trajectories: 0,
            n_transitions: 0,
            needs_refit: false,
            fitted_mdp,
            values,
        })
    }

    /// An empty model for any tabular evaluation policy, whose table πe(a|s) = exp(log πe(a|s))
    /// is read once here.
    ///
    /// # Errors
    /// As [`MaximumLikelihoodModel::new`].
    pub fn with_policy<P>(config: MaximumLikelihoodConfig, evaluation_policy: &P) -> Result<Self>
    where
        P: Policy<usize, usize> + ?Sized,
    {
        config.validate()?;
        let table = tabulate_policy(evaluation_policy, config.n_states, config.n_actions);
        Self::new(config, table)
    }

    /// The constants the model was built with.
    pub fn config(&self) -> &MaximumLikelihoodConfig {
        &self.config
    }

    /// πe as a row-major S×A table.
    pub fn evaluation_policy(&self) -> &[f64] {
        &self.policy_table[..self.config.n_states * self.config.n_actions]
    }

    /// The observed outcomes of (`state`, `action`), in the order first seen (empty if the pair
    /// was never visited).
    ///
    /// # Panics
    /// If `state` or `action` is out of range.
    pub fn counts(&self, state: usize, action: usize) -> &[TransitionCount] {
        &self.counts[self.pair(state, action)]
    }

    /// n(s, a), the number of transitions observed from (`state`, `action`).
    ///
    /// # Panics
    /// If `state` or `action` is out of range.
    pub fn n_visits(&self, state: usize, action: usize) -> u64 {
        self.counts(state, action).iter().map(|c| c.count).sum()
    }

    /// Whether some trajectory ended in `state` with `terminated == true`.
    ///
    /// # Panics
    /// If `state` is out of range.
    pub fn is_terminal(&self, state: usize) -> bool {
        self.terminal[state]
    }

    /// How many trajectories started in each state.
    pub fn start_counts(&self) -> &[u64] {
        &self.start_counts
    }

    /// The number of trajectories recorded.
    pub fn n_trajectories(&self) -> u64 {
        self.n_trajectories
    }

    /// The number of transitions (steps) recorded.
    pub fn n_transitions(&self) -> u64 {
        self.n_transitions
    }

    /// Whether data was recorded since the last fit, so that [`refit`](Self::refit) would
    /// change the model.
    pub fn needs_refit(&self) -> bool {
        self.needs_refit
    }

    /// The index of the absorbing terminal sink in the fitted MDP: `n_states`.
    pub fn sink_state(&self) -> usize {
        self.config.n_states
    }

    /// The MDP of the last fit, with S + 1 states (the last is the sink).
    pub fn fitted_mdp(&self) -> &TabularMdp {
        &self.fitted_mdp
    }

    /// v̂_k, q̂_k of the evaluation policy in the fitted MDP, k = 0..=L, and its value from the
    /// empirical start distribution.
    pub fn values(&self) -> &FiniteHorizonValues {
        &self.values
    }

    /// P̂(`next_state` | `state`, `action`) in the fitted MDP (0 for a terminal `state`).
    /// `next_state` may be the sink.
    ///
    /// # Panics
    /// If an index is out of range.
    pub fn probability(&self, state: usize, action: usize, next_state: usize) -> f64 {
        self.fitted_mdp
            .outcomes(state, action)
            .iter()
            .filter(|o| o.next_state == next_state)
            .map(|o| o.probability)
            .sum()
    }

    /// r̂(`state`, `action`, `next_state`) in the fitted MDP, or `None` if that outcome is not
    /// in it.
    ///
    /// # Panics
    /// If `state` or `action` is out of range.
    pub fn reward(&self, state: usize, action: usize, next_state: usize) -> Option<f64> {
        self.fitted_mdp
            .outcomes(state, action)
            .iter()
            .find(|o| o.next_state == next_state)
            .map(|o| o.reward)
    }

    /// Records a batch of trajectories, without refitting, in time proportional to the batch.
    /// Atomic: on error nothing of the batch is recorded.
    ///
    /// # Errors
    /// [`Error::InvalidTrajectory`], naming the trajectory (its index in the batch) and step,
    /// when a trajectory has no `final_observation`, a state or action is out of range, a
    /// reward is not finite, an action is taken in a state the data shows is terminal, or a
    /// trajectory ends as terminal in a state that earlier data took actions in.
    pub fn add_batch(&mut self, trajectories: &[Trajectory<usize, usize>]) -> Result<()> {
        let mut newly_terminal = Vec::new();
        if let Err(error) = self.check_batch(trajectories, &mut newly_terminal) {
            for state in newly_terminal {
                self.terminal[state] = false;
            }
            return Err(error);
        }
        for trajectory in trajectories {
            self.record(trajectory);
        }
        if !trajectories.is_empty() {
            self.needs_refit = true;
        }
        Ok(())
    }

    /// Records one trajectory, without refitting.
    ///
    /// # Errors
    /// As [`MaximumLikelihoodModel::add_batch`].
    pub fn observe(&mut self, trajectory: &Trajectory<usize, usize>) -> Result<()> {
        self.add_batch(std::slice::from_ref(trajectory))
    }

    /// Rebuilds the fitted MDP from all counts and re-evaluates the evaluation policy in it (a
    /// no-op if nothing was recorded since the last fit).
    ///
    /// # Errors
    /// An error of [`TabularMdp::builder`] or [`TabularMdp::evaluate_table`]; neither happens
    /// for counts recorded through [`add_batch`](Self::add_batch). The model is unchanged on
    /// error.
    pub fn refit(&mut self) -> Result<()> {
        if !self.needs_refit {
            return Ok(());
        }
        let mdp = build_mdp(
            &self.config,
            &self.counts,
            &self.terminal,
            &self.start_counts,
            self.n_trajectories,
        )?;
        self.values = mdp.evaluate_table(&self.policy_table)?;
        self.fitted_mdp = mdp;
        self.needs_refit = false;
        Ok(())
    }

    fn pair(&self, state: usize, action: usize) -> usize {
        let (n_states, n_actions) = (self.config.n_states, self.config.n_actions);
        assert!(
            state < n_states && action < n_actions,
            "state {state} or action {action} out of range ({n_states} states, {n_actions} actions)"
        );
        state * n_actions + action
    }

    /// Whether earlier data took an action in `state`.
    fn has_decisions(&self, state: usize) -> bool {
        let n_actions = self.config.n_actions;
        self.counts[state * n_actions..(state + 1) * n_actions]
            .iter()
            .any(|list| !list.is_empty())
    }

    /// Checks a batch against the data so far, marking the terminal states it reveals (listed in
    /// `newly_terminal`, for the caller to undo on error).
    fn check_batch(
        &mut self,
        trajectories: &[Trajectory<usize, usize>],
        newly_terminal: &mut Vec<usize>,
    ) -> Result<()> {
        // Final states first, so that a terminal state revealed anywhere in the batch is known
        // when the steps are checked.
        for (j, trajectory) in trajectories.iter().enumerate() {
            self.check_final_state(j, trajectory, newly_terminal)?;
        }
        for (j, trajectory) in trajectories.iter().enumerate() {
            self.check_steps(j, trajectory)?;
        }
        Ok(())
    }

    /// Checks that trajectory `j` records a final state in range and, if it ended there, that
    /// the state may be terminal; marks it terminal.
    fn check_final_state(
        &mut self,
        j: usize,
        trajectory: &Trajectory<usize, usize>,
        newly_terminal: &mut Vec<usize>,
    ) -> Result<()> {
        let n_states = self.config.n_states;
        let invalid = |reason| Error::InvalidTrajectory {
            trajectory: j,
            step: None,
            reason,
        };
        let Some(final_state) = trajectory.final_observation else {
            return Err(invalid(
                "has no final observation S_T; a tabular model needs the state the last \
                 step led to (roll-outs always record it; in logged data it is the \
                 trajectory's `final_state`)"
                    .into(),
            ));
        };
        if final_state >= n_states {
            return Err(invalid(format!(
                "final state {final_state} is out of range ({n_states} states)"
            )));
        }
        if trajectory.terminated && !self.terminal[final_state] {
            if self.has_decisions(final_state) {
                return Err(invalid(format!(
                    "ends in state {final_state} as terminal, but earlier data took actions in \
                     that state"
                )));
            }
            self.terminal[final_state] = true;
            newly_terminal.push(final_state);
        }
        Ok(())
    }

    /// Checks that every step of trajectory `j` has a state and action in range, a finite
    /// reward, and a state not known to be terminal.
    fn check_steps(&self, j: usize, trajectory: &Trajectory<usize, usize>) -> Result<()> {
        let (n_states, n_actions) = (self.config.n_states, self.config.n_actions);
        for (t, step) in trajectory.steps.iter().enumerate() {
            let invalid = |reason| Error::InvalidTrajectory {
                trajectory: j,
                step: Some(t),
                reason,
            };
            let (state, action) = (step.observation, step.action);
            if state >= n_states {
                return Err(invalid(format!(
                    "state {state} is out of range ({n_states} states)"
                )));
            }
            if action >= n_actions {
                return Err(invalid(format!(
                    "action {action} is out of range ({n_actions} actions)"
                )));
            }
            if !step.reward.is_finite() {
                return Err(invalid(format!(
                    "the reward is not finite ({})",
                    step.reward
                )));
            }
            if self.terminal[state] {
                return Err(invalid(format!(
                    "takes an action in state {state}, which the data shows is terminal (an \
                     episode ends on entering a terminal state)"
                )));
            }
        }
        Ok(())
    }

    /// Adds a checked trajectory's counts.
    fn record(&mut self, trajectory: &Trajectory<usize, usize>) {
        let final_state = trajectory
            .final_observation
            .expect("checked by check_batch");
        let start = trajectory
            .steps
            .first()
            .map_or(final_state, |step| step.observation);
        self.start_counts[start] += 1;
        self.n_trajectories += 1;
        let n_actions = self.config.n_actions;
        for (t, step) in trajectory.steps.iter().enumerate() {
            let next_state = trajectory
                .steps
                .get(t + 1)
                .map_or(final_state, |next| next.observation);
            let list = &mut self.counts[step.observation * n_actions + step.action];
            match list.iter_mut().find(|c| c.next_state == next_state) {
                Some(entry) => {
                    entry.count += 1;
                    entry.reward_sum += step.reward;
                }
                None => list.push(TransitionCount {
                    next_state,
                    count: 1,
                    reward_sum: step.reward,
                }),
            }
        }
        self.n_transitions += trajectory.len() as u64;
    }
}

fn check_table_length(table: &[f64], n_states: usize, n_actions: usize) -> Result<()> {
    if table.len() != n_states * n_actions {
        return Err(ope_core::Error::LengthMismatch {
            what: "evaluation policy table (states × actions, row-major)",
            expected: n_states * n_actions,
            found: table.len(),
        }
        .into());
    }
    Ok(())
}

/// The fitted MDP of a set of counts: S + 1 states, the last the sink.
fn build_mdp(
    config: &MaximumLikelihoodConfig,
    counts: &[Vec<TransitionCount>],
    terminal: &[bool],
    start_counts: &[u64],
    n_trajectories: u64,
) -> Result<TabularMdp> {
    let (n_states, n_actions) = (config.n_states, config.n_actions);
    let sink = n_states;
    let mut builder = TabularMdp::builder(n_states + 1, n_actions);
    builder
        .horizon(config.horizon)
        .discount(config.discount)
        .terminal(sink);
    if n_trajectories == 0 {
        builder.start_state(0);
    } else {
        let mut start: Vec<f64> = start_counts
            .iter()
            .map(|&c| c as f64 / n_trajectories as f64)
            .collect();
        start.push(0.0);
        builder.start_distribution(start);
    }
    // Per next state: (count, reward sum) of the current pair, for the dense prior rows.
    let mut dense: Vec<(u64, f64)> = match config.unvisited {
        UnvisitedPairs::UniformPrior { .. } => vec![(0, 0.0); n_states],
        _ => Vec::new(),
    };
    for state in 0..n_states {
        if terminal[state] {
            builder.terminal(state);
            continue;
        }
        for action in 0..n_actions {
            let list = &counts[state * n_actions + action];
            add_fitted_outcomes(&mut builder, config, (state, action), list, &mut dense);
        }
    }
    Ok(builder.build()?)
}

/// The fitted outcomes of the pair (s, a) observed with the outcomes `list`: the maximum
/// likelihood estimates, blended with the uniform prior or replaced for an unvisited pair as
/// `config.unvisited` says. `dense` is an all-zero buffer of one entry per state for the
/// prior, left all zero.
fn add_fitted_outcomes(
    builder: &mut TabularMdpBuilder,
    config: &MaximumLikelihoodConfig,
    (state, action): (usize, usize),
    list: &[TransitionCount],
    dense: &mut [(u64, f64)],
) {
    let (n_states, sink) = (config.n_states, config.n_states);
    let n: u64 = list.iter().map(|c| c.count).sum();
    match config.unvisited {
        UnvisitedPairs::UniformPrior {
            pseudo_count,
            reward,
        } => {
            for c in list {
                dense[c.next_state] = (c.count, c.reward_sum);
            }
            let pseudo = pseudo_count / n_states as f64;
            let total = n as f64 + pseudo_count;
            builder.outcomes(
                state,
                action,
                dense.iter().enumerate().map(|(next_state, &(count, sum))| {
                    let weight = count as f64 + pseudo;
                    Outcome::new(next_state, weight / total, (sum + pseudo * reward) / weight)
                }),
            );
            for c in list {
                dense[c.next_state] = (0, 0.0);
            }
        }
        _ if n > 0 => {
            builder.outcomes(
                state,
                action,
                list.iter().map(|c| {
                    Outcome::new(c.next_state, c.count as f64 / n as f64, c.mean_reward())
                }),
            );
        }
        UnvisitedPairs::Zero => {
            builder.outcome(state, action, Outcome::new(sink, 1.0, 0.0));
        }
        UnvisitedPairs::SelfLoop => {
            builder.outcome(state, action, Outcome::new(state, 1.0, 0.0));
        }
    }
}

impl ValueModel<usize, usize> for MaximumLikelihoodModel {
    /// v̂_k(s) of the last fit, k = `steps_left`.
    ///
    /// # Panics
    /// If the state (beyond the sink) or `steps_left` is out of range.
    fn state_value(&self, state: &usize, steps_left: usize) -> f64 {
        self.values.state_value(state, steps_left)
    }

    /// q̂_k(s, a) of the last fit, k = `steps_left`.
    ///
    /// # Panics
    /// If the state (beyond the sink), the action or `steps_left` is out of range.
    fn action_value(&self, state: &usize, action: &usize, steps_left: usize) -> f64 {
        self.values.action_value(state, action, steps_left)
    }
}

impl LearnedModel<usize, usize> for MaximumLikelihoodModel {
    fn add_batch(&mut self, trajectories: &[Trajectory<usize, usize>]) -> Result<()> {
        MaximumLikelihoodModel::add_batch(self, trajectories)
    }

    fn refit(&mut self) -> Result<()> {
        MaximumLikelihoodModel::refit(self)
    }

    fn value_model(&self) -> &dyn ValueModel<usize, usize> {
        &self.values
    }
}

/// The serialised form of a [`MaximumLikelihoodModel`]: everything but the derived values.
#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct MaximumLikelihoodParts {
    config: MaximumLikelihoodConfig,
    /// Row-major S×A.
    evaluation_policy: Vec<f64>,
    /// Pair s·A + a.
    counts: Vec<Vec<TransitionCount>>,
    terminal_states: Vec<usize>,
    start_counts: Vec<u64>,
    needs_refit: bool,
    fitted_mdp: TabularMdp,
}

impl From<MaximumLikelihoodModel> for MaximumLikelihoodParts {
    fn from(model: MaximumLikelihoodModel) -> Self {
        let mut evaluation_policy = model.policy_table;
        evaluation_policy.truncate(model.config.n_states * model.config.n_actions);
        Self {
            config: model.config,
            evaluation_policy,
            counts: model.counts,
            terminal_states: (0..model.config.n_states)
                .filter(|&s| model.terminal[s])
                .collect(),
            start_counts: model.start_counts,
            needs_refit: model.needs_refit,
            fitted_mdp: model.fitted_mdp,
        }
    }
}

impl TryFrom<MaximumLikelihoodParts> for MaximumLikelihoodModel {
    type Error = Error;

    fn try_from(parts: MaximumLikelihoodParts) -> Result<Self> {
        let invalid = |reason: String| Err(Error::InvalidModel { reason });
        // Builds and checks the configuration and the policy, and sizes every buffer.
        let mut model = Self::new(parts.config, parts.evaluation_policy)?;
        let (n_states, n_actions) = (model.config.n_states, model.config.n_actions);
        if parts.counts.len() != n_states * n_actions {
            return invalid(format!(
                "`counts` has {} lists, one per state-action pair ({n_states} × {n_actions}) \
                 expected",
                parts.counts.len()
            ));
        }
        if parts.start_counts.len() != n_states {
            return invalid(format!(
                "`start_counts` has {} entries, one per state ({n_states}) expected",
                parts.start_counts.len()
            ));
        }
        for state in parts.terminal_states {
            if state >= n_states {
                return invalid(format!(
                    "terminal state {state} is out of range ({n_states} states)"
                ));
            }
            model.terminal[state] = true;
        }
        for (pair, list) in parts.counts.iter().enumerate() {
            let (state, action) = (pair / n_actions, pair % n_actions);
            if model.terminal[state] && !list.is_empty() {
                return invalid(format!(
                    "state {state} is terminal but action {action} has counts"
                ));
            }
            for (i, c) in list.iter().enumerate() {
                if c.next_state >= n_states || c.count == 0 || !c.reward_sum.is_finite() {
                    return invalid(format!(
                        "count {i} of state {state}, action {action} is invalid (next state \
                         {} of {n_states}, count {}, reward sum {})",
                        c.next_state, c.count, c.reward_sum
                    ));
                }
                if list[..i].iter().any(|d| d.next_state == c.next_state) {
                    return invalid(format!(
                        "state {state}, action {action} lists next state {} twice",
                        c.next_state
                    ));
                }
                model.n_transitions += c.count;
            }
        }
        model.counts = parts.counts;
        model.n_trajectories = parts.start_counts.iter().sum();
        model.start_counts = parts.start_counts;
        let mdp = parts.fitted_mdp;
        if mdp.n_states() != n_states + 1
            || mdp.n_actions() != n_actions
            || mdp.horizon() != model.config.horizon
            || mdp.discount() != model.config.discount
            || !mdp.is_terminal(n_states)
        {
            return invalid(format!(
                "`fitted_mdp` ({} states, {} actions, horizon {}, discount {}) does not match \
                 the configuration ({n_states} states plus a terminal sink, {n_actions} actions, \
                 horizon {}, discount {})",
                mdp.n_states(),
                mdp.n_actions(),
                mdp.horizon(),
                mdp.discount(),
                model.config.horizon,
                model.config.discount
            ));
        }
        model.values = mdp.evaluate_table(&model.policy_table)?;
        model.fitted_mdp = mdp;
        model.needs_refit = parts.needs_refit;
        Ok(model)
    }
}
