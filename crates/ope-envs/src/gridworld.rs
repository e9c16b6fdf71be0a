//! The gridworlds of SPEC §4: the deterministic 4x4 gridworld and the stochastic 10x10 one.
//!
//! Both are one type, [`Gridworld`], configured by a [`GridworldConfig`]; its dynamics are a
//! [`TabularMdp`] built once from the configuration, which both samples episodes and feeds exact
//! dynamic programming, so there is a single definition of the dynamics.

use ope_core::space::Space;
use ope_core::{Environment, Transition};
use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::error::{Result, check_discount, check_finite, check_horizon, invalid};
use crate::{FiniteHorizonValues, Outcome, TabularMdp};

const CONTEXT: &str = "gridworld";

/// The constants of a gridworld. The defaults are SPEC §4's; see
/// [`GridworldConfig::deterministic`] and [`GridworldConfig::stochastic`].
///
/// Cells are (x, y) with x in `0..width`, y in `0..height`; the state index of (x, y) is
/// x + width·y. Rewards are paid on *entering* a cell; a move into a wall re-enters the cell the
/// agent is in and pays that cell's reward again.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GridworldConfig {
    /// The number of columns (x runs over `0..width`).
    pub width: usize,
    /// The number of rows (y runs over `0..height`).
    pub height: usize,
    /// The cell every episode starts in.
    pub start: (usize, usize),
    /// The terminal cell: entering it pays `terminal_reward` and ends the episode.
    pub terminal: (usize, usize),
    /// The reward for entering the terminal cell.
    pub terminal_reward: f64,
    /// Cells with their own reward for entering them (each cell at most once, not the terminal).
    pub reward_cells: Vec<((usize, usize), f64)>,
    /// The reward for entering any other cell.
    pub default_reward: f64,
    /// The probability that a move does not go the intended way. It then goes to one of the two
    /// perpendicular directions, each with probability `slip / 2` (for north and south these are
    /// west and east, and vice versa); a blocked move leaves the agent in place.
    pub slip: f64,
    /// L, the largest number of actions in an episode.
    pub horizon: usize,
    /// γ, the discount.
    pub discount: f64,
}

impl GridworldConfig {
    /// The deterministic 4x4 gridworld: start (0,0), terminal (3,3) worth +10, −10 at (1,1),
    /// +1 at (1,3), −1 elsewhere, no slip, horizon 100, γ = 1.
    pub fn deterministic() -> Self {
        Self {
            width: 4,
            height: 4,
            start: (0, 0),
            terminal: (3, 3),
            terminal_reward: 10.0,
            reward_cells: vec![((1, 1), -10.0), ((1, 3), 1.0)],
            default_reward: -1.0,
            slip: 0.0,
            horizon: 100,
            discount: 1.0,
        }
    }

    /// The stochastic 10x10 gridworld: start (0,0), terminal (9,9) worth +10, −10 at (1,1),
    /// +1 at (1,9), −1 elsewhere, moves go the intended way with probability 0.9 and to each
    /// perpendicular direction with probability 0.05, horizon 100, γ = 1.
    pub fn stochastic() -> Self {
        Self {
            width: 10,
            height: 10,
            terminal: (9, 9),
            reward_cells: vec![((1, 1), -10.0), ((1, 9), 1.0)],
            slip: 0.1,
            ..Self::deterministic()
        }
    }

    /// Checks every constant.
    ///
    /// # Errors
    /// [`crate::Error::InvalidParameter`] naming the field: an empty grid, a cell outside the
    /// grid, a start on the terminal cell, a reward cell on the terminal cell or listed twice,
    /// a non-finite reward, a slip outside \[0, 1\], a zero horizon, or a discount outside \[0, 1\].
    pub fn validate(&self) -> Result<()> {
        if self.width == 0 || self.height == 0 {
            return Err(invalid(
                CONTEXT,
                "width",
                format!(
                    "the grid must have at least one cell, got {}x{}",
                    self.width, self.height
                ),
            ));
        }
        if self.width.checked_mul(self.height).is_none() {
            return Err(invalid(
                CONTEXT,
                "width",
                format!("a {}x{} grid has too many cells", self.width, self.height),
            ));
        }
        self.check_cell("start", self.start)?;
        self.check_cell("terminal", self.terminal)?;
        if self.start == self.terminal {
            return Err(invalid(
                CONTEXT,
                "start",
                format!("{:?} is the terminal cell", self.start),
            ));
        }
        check_finite(CONTEXT, "terminal_reward", self.terminal_reward)?;
        check_finite(CONTEXT, "default_reward", self.default_reward)?;
        for (i, &(cell, reward)) in self.reward_cells.iter().enumerate() {
            self.check_cell("reward_cells", cell)?;
            if cell == self.terminal {
                return Err(invalid(
                    CONTEXT,
                    "reward_cells",
                    format!("{cell:?} is the terminal cell, whose reward is terminal_reward"),
                ));
            }
            if self.reward_cells[..i]
                .iter()
                .any(|&(other, _)| other == cell)
            {
                return Err(invalid(
                    CONTEXT,
                    "reward_cells",
                    format!("{cell:?} is listed more than once"),
                ));
            }
            check_finite(CONTEXT, "reward_cells", reward)?;
        }
        if !(0.0..=1.0).contains(&self.slip) {
            return Err(invalid(
                CONTEXT,
                "slip",
                format!("must be a probability in [0, 1], got {}", self.slip),
            ));
        }
        check_horizon(CONTEXT, self.horizon)?;
        check_discount(CONTEXT, self.discount)
    }

    fn check_cell(&self, name: &'static str, (x, y): (usize, usize)) -> Result<()> {
        if x < self.width && y < self.height {
            Ok(())
        } else {
            Err(invalid(
                CONTEXT,
                name,
                format!(
                    "cell ({x}, {y}) is outside the {}x{} grid",
                    self.width, self.height
                ),
            ))
        }
    }

    /// The reward for entering (x, y).
    fn reward_of_entering(&self, cell: (usize, usize)) -> f64 {
        if cell == self.terminal {
            return self.terminal_reward;
        }
        self.reward_cells
            .iter()
            .find(|&&(c, _)| c == cell)
            .map_or(self.default_reward, |&(_, reward)| reward)
    }

    /// The cell reached by moving from `cell` in `direction` (a wall leaves it in place).
    fn moved(&self, (x, y): (usize, usize), direction: usize) -> (usize, usize) {
        match direction {
            Gridworld::NORTH if y + 1 < self.height => (x, y + 1),
            Gridworld::SOUTH if y > 0 => (x, y - 1),
            Gridworld::WEST if x > 0 => (x - 1, y),
            Gridworld::EAST if x + 1 < self.width => (x + 1, y),
            _ => (x, y),
        }
    }
}

impl Default for GridworldConfig {
    /// The deterministic 4x4 gridworld.
    fn default() -> Self {
        Self::deterministic()
    }
}

/// A gridworld domain (SPEC §4), an [`Environment`] whose observations, actions and states are
/// state indices `usize`.
///
/// Actions are [`Gridworld::NORTH`] (y + 1), [`Gridworld::SOUTH`] (y − 1), [`Gridworld::WEST`]
/// (x − 1) and [`Gridworld::EAST`] (x + 1). Episodes are sampled from [`Gridworld::mdp`]: the
/// deterministic gridworld consumes no random numbers, the stochastic one one `f64` per step
/// (see [`TabularMdp`]).
///
/// ```
/// use ope_core::{Environment, seeding::rng_for};
/// use ope_envs::Gridworld;
///
/// let gridworld = Gridworld::deterministic();
/// let mut rng = rng_for(0, &[0]);
/// let mut state = gridworld.reset(&mut rng);
/// assert_eq!(state, gridworld.state_index(0, 0));
/// let transition = gridworld.step(&mut state, &Gridworld::NORTH, &mut rng)?;
/// assert_eq!(state, gridworld.state_index(0, 1));
/// assert_eq!(transition.reward, -1.0);
/// // Moving west from (0, 1) bumps the wall: the agent re-enters (0, 1), for −1 again.
/// let transition = gridworld.step(&mut state, &Gridworld::WEST, &mut rng)?;
/// assert_eq!((state, transition.reward), (gridworld.state_index(0, 1), -1.0));
/// # Ok::<(), ope_core::Error>(())
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct Gridworld {
    config: GridworldConfig,
    mdp: TabularMdp,
}

impl Gridworld {
    /// Move to y + 1.
    pub const NORTH: usize = 0;
    /// Move to y − 1.
    pub const SOUTH: usize = 1;
    /// Move to x − 1.
    pub const WEST: usize = 2;
    /// Move to x + 1.
    pub const EAST: usize = 3;
    /// The number of actions.
    pub const N_ACTIONS: usize = 4;

    /// A gridworld with the given constants.
    ///
    /// # Errors
    /// As [`GridworldConfig::validate`].
    pub fn new(config: GridworldConfig) -> Result<Self> {
        config.validate()?;
        let mdp = build_mdp(&config)?;
        Ok(Self { config, mdp })
    }

    /// SPEC §4's deterministic 4x4 gridworld ([`GridworldConfig::deterministic`]).
    pub fn deterministic() -> Self {
        Self::new(GridworldConfig::deterministic()).expect("the spec's 4x4 gridworld is valid")
    }

    /// SPEC §4's stochastic 10x10 gridworld ([`GridworldConfig::stochastic`]).
    pub fn stochastic() -> Self {
        Self::new(GridworldConfig::stochastic()).expect("the spec's 10x10 gridworld is valid")
    }

    /// The constants this gridworld was built from.
    pub fn config(&self) -> &GridworldConfig {
        &self.config
    }

    /// The gridworld as an explicit tabular MDP (the dynamics episodes are sampled from).
    pub fn mdp(&self) -> &TabularMdp {
        &self.mdp
    }

    /// The number of states, width · height.
    pub fn n_states(&self) -> usize {
        self.config.width * self.config.height
    }

    /// The state index x + width·y of cell (x, y).
    ///
    /// # Panics
    /// If the cell is outside the grid.
    pub fn state_index(&self, x: usize, y: usize) -> usize {
        assert!(
            x < self.config.width && y < self.config.height,
            "cell ({x}, {y}) is outside the {}x{} grid",
            self.config.width,
            self.config.height
        );
        x + self.config.width * y
    }

    /// The cell (x, y) of a state index.
    ///
    /// # Panics
    /// If the index is out of range.
    pub fn cell(&self, state: usize) -> (usize, usize) {
        assert!(
            state < self.n_states(),
            "state {state} out of range ({} states)",
            self.n_states()
        );
        (state % self.config.width, state / self.config.width)
    }

    /// Evaluates a tabular policy exactly by dynamic programming
    /// ([`TabularMdp::evaluate_policy`] on [`Gridworld::mdp`]).
    ///
    /// # Errors
    /// As [`TabularMdp::evaluate_policy`].
    pub fn evaluate_policy<P>(&self, policy: &P) -> Result<FiniteHorizonValues>
    where
        P: ope_core::Policy<usize, usize> + ?Sized,
    {
        self.mdp.evaluate_policy(policy)
    }
}

/// The tabular MDP of a valid configuration. Each action's outcomes are the intended move, then
/// the two perpendicular slips, with outcomes reaching the same cell merged (in that order) and
/// zero-probability outcomes dropped.
fn build_mdp(config: &GridworldConfig) -> Result<TabularMdp> {
    let width = config.width;
    let index = |(x, y): (usize, usize)| x + width * y;
    let n_states = width * config.height;
    let mut builder = TabularMdp::builder(n_states, Gridworld::N_ACTIONS);
    builder
        .horizon(config.horizon)
        .discount(config.discount)
        .start_state(index(config.start))
        .terminal(index(config.terminal));
    let mut outcomes: Vec<Outcome> = Vec::with_capacity(3);
    for state in 0..n_states {
        let cell = (state % width, state / width);
        if cell == config.terminal {
            continue;
        }
        for action in 0..Gridworld::N_ACTIONS {
            let [side_a, side_b] = match action {
                Gridworld::NORTH | Gridworld::SOUTH => [Gridworld::WEST, Gridworld::EAST],
                _ => [Gridworld::NORTH, Gridworld::SOUTH],
            };
            outcomes.clear();
            let moves = [
                (action, 1.0 - config.slip),
                (side_a, config.slip / 2.0),
                (side_b, config.slip / 2.0),
            ];
            for (direction, probability) in moves {
                if probability == 0.0 {
                    continue;
                }
                let next = config.moved(cell, direction);
                let next_state = index(next);
                match outcomes.iter_mut().find(|o| o.next_state == next_state) {
                    Some(existing) => existing.probability += probability,
                    None => outcomes.push(Outcome::new(
                        next_state,
                        probability,
                        config.reward_of_entering(next),
                    )),
                }
            }
            builder.outcomes(state, action, outcomes.iter().copied());
        }
    }
    builder.build()
}

impl Environment for Gridworld {
    type Observation = usize;
    type Action = usize;
    type State = usize;

    fn observation_space(&self) -> Option<Space> {
        Some(Space::Discrete(self.n_states()))
    }

    fn action_space(&self) -> Option<Space> {
        Some(Space::Discrete(self.mdp.n_actions()))
    }

    fn horizon(&self) -> usize {
        self.mdp.horizon()
    }

    fn discount(&self) -> f64 {
        self.mdp.discount()
    }

    fn reset<R: Rng + ?Sized>(&self, rng: &mut R) -> usize {
        self.mdp.reset(rng)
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
        self.mdp.step(state, action, rng)
    }
}
