//! An explicit finite MDP: transition outcomes with their rewards (fixed, or random with a given
//! mean and variance), terminal states, a start-state distribution, a horizon and a discount.
//!
//! [`TabularMdp`] is the single definition of a tabular domain's dynamics: the gridworlds build
//! one and sample from it, dynamic programming ([`TabularMdp::evaluate_policy`]) reads it, and
//! other crates (models for DR) build their own with [`TabularMdp::builder`].

use ope_core::space::Space;
use ope_core::{Environment, Transition};
use rand::{Rng, RngExt};
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// How far the probabilities of a distribution (the outcomes of one state–action pair, or the
/// start distribution) may sum away from 1.
pub const PROBABILITY_TOLERANCE: f64 = 1e-12;

/// One possible result of taking an action in a state: the next state, its probability and the
/// reward received on that transition.
///
/// The reward of an outcome is its mean E[R_t | S_t, A_t, S_{t+1}] and, for a random reward, its
/// variance (0, the default, for a fixed reward). Exact second moments of returns (an exact MSE,
/// a variance-optimal behavior) need nothing more than these two moments. Sampling a random
/// reward draws one of the two values mean ± √variance with probability ½ each (one uniform
/// draw), a distribution with exactly these moments.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Outcome {
    /// S_{t+1}, a state index.
    pub next_state: usize,
    /// P(S_{t+1} = next_state | S_t, A_t), in \[0, 1\].
    pub probability: f64,
    /// R_t received on this transition: its mean, when it is random.
    pub reward: f64,
    /// Var(R_t | S_t, A_t, S_{t+1}) ≥ 0; 0 for a fixed reward.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub reward_variance: f64,
}

// Serde's `skip_serializing_if` takes a reference.
#[allow(clippy::trivially_copy_pass_by_ref)]
fn is_zero(x: &f64) -> bool {
    *x == 0.0
}

impl Outcome {
    /// The outcome that moves to `next_state` with `probability` and pays the fixed `reward`.
    pub fn new(next_state: usize, probability: f64, reward: f64) -> Self {
        Self {
            next_state,
            probability,
            reward,
            reward_variance: 0.0,
        }
    }

    /// The same outcome with a random reward of mean `reward` and variance `variance` (≥ 0,
    /// checked by [`TabularMdpBuilder::build`]).
    pub fn with_reward_variance(self, variance: f64) -> Self {
        Self {
            reward_variance: variance,
            ..self
        }
    }

    /// E\[R²\] on this outcome: reward² + variance.
    pub fn reward_second_moment(&self) -> f64 {
        self.reward * self.reward + self.reward_variance
    }
}

/// How a sampler picks one entry of a discrete distribution.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Draw {
    /// Only this entry has positive probability: no random number is consumed.
    Fixed(usize),
    /// Draw u ~ U\[0, 1) and take the first entry whose cumulative probability exceeds u.
    Sample,
}

/// Precomputed sampling data for a distribution whose probabilities are `probabilities`:
/// clamped cumulative sums, the last positive entry's sum set to exactly 1, and whether a draw
/// is needed at all.
fn sampler(probabilities: impl Iterator<Item = f64>, thresholds: &mut Vec<f64>) -> Draw {
    let first = thresholds.len();
    let mut running = 0.0;
    let mut last_positive = None;
    let mut n_positive = 0;
    for (i, probability) in probabilities.enumerate() {
        running += probability;
        thresholds.push(running.min(1.0));
        if probability > 0.0 {
            last_positive = Some(i);
            n_positive += 1;
        }
    }
    // Validation guarantees at least one positive entry.
    let last_positive = last_positive.unwrap_or(0);
    for threshold in &mut thresholds[first + last_positive..] {
        *threshold = 1.0;
    }
    if n_positive == 1 {
        Draw::Fixed(last_positive)
    } else {
        Draw::Sample
    }
}

/// Picks an index from `thresholds` (see [`sampler`]) with one uniform draw, or none.
#[inline]
fn draw<R: Rng + ?Sized>(how: Draw, thresholds: &[f64], rng: &mut R) -> usize {
    match how {
        Draw::Fixed(index) => index,
        Draw::Sample => {
            let u: f64 = rng.random();
            thresholds.partition_point(|&threshold| threshold <= u)
        }
    }
}

/// A finite episodic MDP with explicit transition outcomes.
///
/// States are `0..n_states`, actions `0..n_actions`. Each non-terminal state has, for every
/// action, a list of [`Outcome`]s whose probabilities sum to 1; terminal states have none. An
/// episode starts from a state drawn from the start distribution and ends on entering a terminal
/// state or after `horizon` actions.
///
/// As an [`Environment`] (observation = action = state = `usize`):
/// - [`reset`](Environment::reset) consumes one `f64` from the generator (`rng.random::<f64>()`)
///   if two or more start states have positive probability, and none otherwise;
/// - [`step`](Environment::step) consumes one `f64` if the state–action pair has two or more
///   outcomes of positive probability, and none otherwise (a deterministic MDP consumes no
///   randomness at all). The outcome taken is the first whose cumulative probability exceeds the
///   draw, in the order the outcomes were given. An outcome with a random reward (a positive
///   [`Outcome::reward_variance`]) then consumes one more `f64` and pays mean − √variance if it
///   is below ½, mean + √variance otherwise;
/// - stepping from a terminal state (which a roll-out never does) leaves it in place with reward 0
///   and reports it terminal.
///
/// ```
/// use ope_envs::{Outcome, TabularMdp};
///
/// // A two-state chain: action 0 stays (reward 0), action 1 moves to the terminal state 1
/// // with probability 0.5 (reward 1), and otherwise stays (reward 0).
/// let mdp = TabularMdp::builder(2, 2)
///     .horizon(3)
///     .start_state(0)
///     .terminal(1)
///     .outcome(0, 0, Outcome::new(0, 1.0, 0.0))
///     .outcomes(0, 1, [Outcome::new(1, 0.5, 1.0), Outcome::new(0, 0.5, 0.0)])
///     .build()?;
/// // Always taking action 1 reaches the terminal state within 3 steps with probability 7/8.
/// let values = mdp.evaluate_table(&[0.0, 1.0, 0.0, 1.0])?;
/// assert!((values.value() - 0.875).abs() < 1e-15);
/// # Ok::<(), ope_envs::Error>(())
/// ```
///
/// With serde it is written as its parts (shape, horizon, discount, start distribution,
/// terminal states and the outcomes of every pair, row-major s·A + a) and read back through
/// [`TabularMdpBuilder::build`], so a file that does not describe a valid MDP is rejected with
/// the builder's error.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "TabularMdpParts", into = "TabularMdpParts")]
pub struct TabularMdp {
    n_states: usize,
    n_actions: usize,
    /// `outcomes[offsets[p]..offsets[p + 1]]` are the outcomes of pair p = s·n_actions + a.
    offsets: Vec<usize>,
    outcomes: Vec<Outcome>,
    /// Per outcome, the cumulative probability used for sampling (see [`sampler`]).
    thresholds: Vec<f64>,
    /// Per pair, whether a step needs a random draw.
    draws: Vec<Draw>,
    terminal: Vec<bool>,
    start: Vec<f64>,
    start_thresholds: Vec<f64>,
    start_draw: Draw,
    horizon: usize,
    discount: f64,
}

impl TabularMdp {
    /// A builder for an MDP with `n_states` states and `n_actions` actions. Set the horizon, the
    /// start state (or distribution), the terminal states and the outcomes of every non-terminal
    /// state–action pair, then call [`TabularMdpBuilder::build`]. The discount defaults to 1.
    pub fn builder(n_states: usize, n_actions: usize) -> TabularMdpBuilder {
        TabularMdpBuilder {
            n_states,
            n_actions,
            outcomes: vec![Vec::new(); n_states.saturating_mul(n_actions)],
            terminal: vec![false; n_states],
            start: None,
            horizon: None,
            discount: 1.0,
            first_error: None,
        }
    }

    /// The number of states S.
    pub fn n_states(&self) -> usize {
        self.n_states
    }

    /// The number of actions A (every state has the same actions).
    pub fn n_actions(&self) -> usize {
        self.n_actions
    }

    /// L, the largest number of actions in an episode.
    pub fn horizon(&self) -> usize {
        self.horizon
    }

    /// γ.
    pub fn discount(&self) -> f64 {
        self.discount
    }

    /// The outcomes of taking `action` in `state`, in the order given to the builder (empty for
    /// a terminal state).
    ///
    /// # Panics
    /// If `state` or `action` is out of range.
    pub fn outcomes(&self, state: usize, action: usize) -> &[Outcome] {
        assert!(
            state < self.n_states && action < self.n_actions,
            "state {state} or action {action} out of range ({} states, {} actions)",
            self.n_states,
            self.n_actions
        );
        let pair = state * self.n_actions + action;
        &self.outcomes[self.offsets[pair]..self.offsets[pair + 1]]
    }

    /// Whether `state` is terminal (entering it ends the episode).
    ///
    /// # Panics
    /// If `state` is out of range.
    pub fn is_terminal(&self, state: usize) -> bool {
        self.terminal[state]
    }

    /// The start-state distribution, indexed by state.
    pub fn start_distribution(&self) -> &[f64] {
        &self.start
    }

    /// The same MDP with another horizon (at least 1), for example to compare dynamic programming
    /// with brute-force enumeration on a short horizon.
    pub fn with_horizon(mut self, horizon: usize) -> Result<Self> {
        if horizon == 0 {
            return Err(Error::InvalidMdp {
                reason: "the horizon must allow at least one action, got 0".to_string(),
            });
        }
        self.horizon = horizon;
        Ok(self)
    }

    /// Samples the outcome of `action` in the non-terminal `state`.
    /// The error of a step from `state` with `action`, one of which is out of range; kept out
    /// of line so that the step itself inlines into the roll-out loop.
    #[cold]
    #[inline(never)]
    fn out_of_range(&self, state: usize, action: usize) -> ope_core::Error {
        if action >= self.n_actions {
            ope_core::Error::InvalidAction {
                reason: format!(
                    "action {action} is out of range: this MDP has {} actions",
                    self.n_actions
                ),
            }
        } else {
            ope_core::Error::InvalidParameter {
                name: "state",
                reason: format!(
                    "state {state} is out of range: this MDP has {} states",
                    self.n_states
                ),
            }
        }
    }

    #[inline]
    fn sample_outcome<R: Rng + ?Sized>(&self, state: usize, action: usize, rng: &mut R) -> Outcome {
        let pair = state * self.n_actions + action;
        let range = self.offsets[pair]..self.offsets[pair + 1];
        let index = draw(self.draws[pair], &self.thresholds[range.clone()], rng);
        self.outcomes[range.start + index]
    }
}

/// The serialised form of a [`TabularMdp`]: what the builder takes, nothing derived.
#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct TabularMdpParts {
    n_states: usize,
    n_actions: usize,
    horizon: usize,
    discount: f64,
    start_distribution: Vec<f64>,
    terminal_states: Vec<usize>,
    /// The outcomes of pair s·n_actions + a (empty for terminal states).
    outcomes: Vec<Vec<Outcome>>,
}

impl From<TabularMdp> for TabularMdpParts {
    fn from(mdp: TabularMdp) -> Self {
        let n_pairs = mdp.n_states * mdp.n_actions;
        Self {
            n_states: mdp.n_states,
            n_actions: mdp.n_actions,
            horizon: mdp.horizon,
            discount: mdp.discount,
            terminal_states: (0..mdp.n_states).filter(|&s| mdp.terminal[s]).collect(),
            outcomes: (0..n_pairs)
                .map(|p| mdp.outcomes[mdp.offsets[p]..mdp.offsets[p + 1]].to_vec())
                .collect(),
            start_distribution: mdp.start,
        }
    }
}

impl TryFrom<TabularMdpParts> for TabularMdp {
    type Error = Error;

    fn try_from(parts: TabularMdpParts) -> Result<Self> {
        let n_pairs = parts.n_states.saturating_mul(parts.n_actions);
        if parts.outcomes.len() != n_pairs {
            return Err(Error::InvalidMdp {
                reason: format!(
                    "{} outcome lists given, one per state-action pair ({} states × {} actions \
                     = {n_pairs}) expected",
                    parts.outcomes.len(),
                    parts.n_states,
                    parts.n_actions
                ),
            });
        }
        // Checked before the builder allocates per-state buffers, so a hostile file cannot
        // make it allocate more than the file's own size.
        if parts.start_distribution.len() != parts.n_states {
            return Err(Error::InvalidMdp {
                reason: format!(
                    "the start distribution has {} entries, one per state ({}) expected",
                    parts.start_distribution.len(),
                    parts.n_states
                ),
            });
        }
        let mut builder = TabularMdp::builder(parts.n_states, parts.n_actions);
        builder
            .horizon(parts.horizon)
            .discount(parts.discount)
            .start_distribution(parts.start_distribution);
        for state in parts.terminal_states {
            builder.terminal(state);
        }
        for (pair, outcomes) in parts.outcomes.into_iter().enumerate() {
            if !outcomes.is_empty() {
                builder.outcomes(pair / parts.n_actions, pair % parts.n_actions, outcomes);
            }
        }
        builder.build()
    }
}

impl Environment for TabularMdp {
    type Observation = usize;
    type Action = usize;
    type State = usize;

    fn observation_space(&self) -> Option<Space> {
        Some(Space::Discrete(self.n_states))
    }

    fn action_space(&self) -> Option<Space> {
        Some(Space::Discrete(self.n_actions))
    }

    fn horizon(&self) -> usize {
        self.horizon
    }

    fn discount(&self) -> f64 {
        self.discount
    }

    fn reset<R: Rng + ?Sized>(&self, rng: &mut R) -> usize {
        draw(self.start_draw, &self.start_thresholds, rng)
    }

    fn observe(&self, state: &usize) -> usize {
        *state
    }

    #[inline]
    fn step<R: Rng + ?Sized>(
        &self,
        state: &mut usize,
        action: &usize,
        rng: &mut R,
    ) -> ope_core::Result<Transition> {
        if *action >= self.n_actions || *state >= self.n_states {
            return Err(self.out_of_range(*state, *action));
        }
        if self.terminal[*state] {
            return Ok(Transition {
                reward: 0.0,
                terminated: true,
            });
        }
        let outcome = self.sample_outcome(*state, *action, rng);
        *state = outcome.next_state;
        let reward = if outcome.reward_variance > 0.0 {
            // Two values with the outcome's mean and variance; only random rewards draw.
            let spread = outcome.reward_variance.sqrt();
            if rng.random::<f64>() < 0.5 {
                outcome.reward - spread
            } else {
                outcome.reward + spread
            }
        } else {
            outcome.reward
        };
        Ok(Transition {
            reward,
            terminated: self.terminal[outcome.next_state],
        })
    }
}

/// Collects the parts of a [`TabularMdp`]; [`build`](TabularMdpBuilder::build) checks them.
///
/// The setters take and return `&mut Self`, so a builder can be chained in one expression or
/// filled in a loop. An index out of range given to a setter is reported by `build`.
#[derive(Debug, Clone)]
pub struct TabularMdpBuilder {
    n_states: usize,
    n_actions: usize,
    outcomes: Vec<Vec<Outcome>>,
    terminal: Vec<bool>,
    start: Option<Vec<f64>>,
    horizon: Option<usize>,
    discount: f64,
    first_error: Option<String>,
}

impl TabularMdpBuilder {
    fn record(&mut self, error: String) {
        self.first_error.get_or_insert(error);
    }

    fn state_in_range(&mut self, what: &str, state: usize) -> bool {
        if state < self.n_states {
            true
        } else {
            let n_states = self.n_states;
            self.record(format!(
                "{what} {state} is out of range: the MDP has {n_states} states"
            ));
            false
        }
    }

    /// Sets L, the largest number of actions in an episode (required, at least 1).
    pub fn horizon(&mut self, horizon: usize) -> &mut Self {
        self.horizon = Some(horizon);
        self
    }

    /// Sets γ, in \[0, 1\] (default 1).
    pub fn discount(&mut self, discount: f64) -> &mut Self {
        self.discount = discount;
        self
    }

    /// Makes every episode start in `state`.
    pub fn start_state(&mut self, state: usize) -> &mut Self {
        if self.state_in_range("start state", state) {
            let mut start = vec![0.0; self.n_states];
            start[state] = 1.0;
            self.start = Some(start);
        }
        self
    }

    /// Sets the start-state distribution: one probability per state, summing to 1.
    pub fn start_distribution(&mut self, probabilities: Vec<f64>) -> &mut Self {
        self.start = Some(probabilities);
        self
    }

    /// Marks `state` as terminal: entering it ends the episode, and it has no outcomes.
    pub fn terminal(&mut self, state: usize) -> &mut Self {
        if self.state_in_range("terminal state", state) {
            self.terminal[state] = true;
        }
        self
    }

    /// Appends one outcome to the pair (`state`, `action`).
    pub fn outcome(&mut self, state: usize, action: usize, outcome: Outcome) -> &mut Self {
        self.outcomes(state, action, [outcome])
    }

    /// Appends outcomes to the pair (`state`, `action`), in order.
    pub fn outcomes(
        &mut self,
        state: usize,
        action: usize,
        outcomes: impl IntoIterator<Item = Outcome>,
    ) -> &mut Self {
        if !self.state_in_range("state", state) {
            return self;
        }
        if action >= self.n_actions {
            let n_actions = self.n_actions;
            self.record(format!(
                "action {action} of state {state} is out of range: the MDP has {n_actions} actions"
            ));
            return self;
        }
        self.outcomes[state * self.n_actions + action].extend(outcomes);
        self
    }

    /// Checks the parts and builds the MDP.
    ///
    /// # Errors
    /// [`Error::InvalidMdp`], naming the problem, when there are no states or actions, an index
    /// is out of range, the horizon is missing or 0, the discount is outside \[0, 1\], the start
    /// distribution is missing or is not a distribution over the states, a terminal state has
    /// outcomes, a non-terminal pair has none, or an outcome's probability is outside \[0, 1\] or
    /// its reward is not finite, or a pair's probabilities do not sum to 1 within
    /// [`PROBABILITY_TOLERANCE`].
    pub fn build(&self) -> Result<TabularMdp> {
        let (horizon, start) = self.checked_header()?;
        let n_pairs = self.n_states * self.n_actions;
        let mut offsets = Vec::with_capacity(n_pairs + 1);
        offsets.push(0);
        let n_outcomes = self.outcomes.iter().map(Vec::len).sum();
        let mut outcomes = Vec::with_capacity(n_outcomes);
        let mut thresholds = Vec::with_capacity(n_outcomes);
        let mut draws = Vec::with_capacity(n_pairs);
        for state in 0..self.n_states {
            for action in 0..self.n_actions {
                let pair_outcomes = &self.outcomes[state * self.n_actions + action];
                self.check_pair(state, action, pair_outcomes)?;
                if self.terminal[state] {
                    draws.push(Draw::Fixed(0));
                } else {
                    draws.push(sampler(
                        pair_outcomes.iter().map(|o| o.probability),
                        &mut thresholds,
                    ));
                    outcomes.extend_from_slice(pair_outcomes);
                }
                offsets.push(outcomes.len());
            }
        }
        let mut start_thresholds = Vec::with_capacity(self.n_states);
        let start_draw = sampler(start.iter().copied(), &mut start_thresholds);
        Ok(TabularMdp {
            n_states: self.n_states,
            n_actions: self.n_actions,
            offsets,
            outcomes,
            thresholds,
            draws,
            terminal: self.terminal.clone(),
            start: start.to_vec(),
            start_thresholds,
            start_draw,
            horizon,
            discount: self.discount,
        })
    }

    /// The sizes, the first recorded error, the horizon, the discount and the start
    /// distribution checked; the horizon and the start distribution.
    fn checked_header(&self) -> Result<(usize, &[f64])> {
        let fail = |reason: String| Err(Error::InvalidMdp { reason });
        if self.n_states == 0 || self.n_actions == 0 {
            return fail(format!(
                "needs at least one state and one action, got {} states and {} actions",
                self.n_states, self.n_actions
            ));
        }
        if let Some(error) = &self.first_error {
            return fail(error.clone());
        }
        let horizon = match self.horizon {
            None => return fail("the horizon was not set".to_string()),
            Some(0) => return fail("the horizon must allow at least one action, got 0".into()),
            Some(horizon) => horizon,
        };
        if !(0.0..=1.0).contains(&self.discount) {
            return fail(format!(
                "the discount must lie in [0, 1], got {}",
                self.discount
            ));
        }
        let Some(start) = &self.start else {
            return fail("the start state or distribution was not set".to_string());
        };
        if start.len() != self.n_states {
            return fail(format!(
                "the start distribution has {} entries, one per state ({}) expected",
                start.len(),
                self.n_states
            ));
        }
        check_distribution("the start distribution", start.iter().copied())
            .map_err(|reason| Error::InvalidMdp { reason })?;
        Ok((horizon, start))
    }

    /// Checks the outcomes of one pair: none for a terminal state; otherwise at least one,
    /// each to a state in range with a finite reward, their probabilities a distribution.
    fn check_pair(&self, state: usize, action: usize, pair_outcomes: &[Outcome]) -> Result<()> {
        let fail = |reason: String| Err(Error::InvalidMdp { reason });
        if self.terminal[state] {
            if !pair_outcomes.is_empty() {
                return fail(format!(
                    "state {state} is terminal but action {action} has outcomes; a terminal \
                     state ends the episode and has none"
                ));
            }
            return Ok(());
        }
        if pair_outcomes.is_empty() {
            return fail(format!(
                "state {state}, action {action} has no outcomes (every action of a \
                 non-terminal state needs at least one)"
            ));
        }
        for (i, outcome) in pair_outcomes.iter().enumerate() {
            if outcome.next_state >= self.n_states {
                return fail(format!(
                    "outcome {i} of state {state}, action {action} leads to state {}, out of \
                     range ({} states)",
                    outcome.next_state, self.n_states
                ));
            }
            if !outcome.reward.is_finite() {
                return fail(format!(
                    "outcome {i} of state {state}, action {action} has a non-finite reward ({})",
                    outcome.reward
                ));
            }
            if !(outcome.reward_variance.is_finite()
                && outcome.reward_variance >= 0.0
                && outcome.reward_second_moment().is_finite())
            {
                return fail(format!(
                    "outcome {i} of state {state}, action {action} has a reward variance of {}: \
                     it must be finite and non-negative (and reward² + variance finite)",
                    outcome.reward_variance
                ));
            }
        }
        let pair = format!("the outcomes of state {state}, action {action}");
        check_distribution(&pair, pair_outcomes.iter().map(|o| o.probability))
            .map_err(|reason| Error::InvalidMdp { reason })
    }
}

/// Checks that `probabilities` are each in \[0, 1\] and sum to 1 within
/// [`PROBABILITY_TOLERANCE`]; the error names `what`.
fn check_distribution(
    what: &str,
    probabilities: impl Iterator<Item = f64>,
) -> std::result::Result<(), String> {
    let mut total = 0.0;
    for (i, probability) in probabilities.enumerate() {
        if !(0.0..=1.0).contains(&probability) {
            return Err(format!(
                "{what}: probability {i} is {probability}, outside [0, 1]"
            ));
        }
        total += probability;
    }
    if (total - 1.0).abs() > PROBABILITY_TOLERANCE {
        return Err(format!(
            "{what}: the probabilities sum to {total}, not 1 (tolerance {PROBABILITY_TOLERANCE:e})"
        ));
    }
    Ok(())
}
