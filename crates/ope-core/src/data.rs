//! Logged data: steps, trajectories and datasets.
//!
//! The types are generic over the observation `O` and action `A`, so a tabular domain uses
//! `usize` for both and a continuous one uses fixed-size arrays such as `[f64; 4]`: steps are then
//! stored inline, without a heap allocation per step. `Vec<f64>` works too, at the cost of one
//! allocation per stored vector.

use serde::{Deserialize, Serialize};

/// One decision: what the agent saw, what it did, what it got, and how likely the behavior
/// policy was to do it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Step<O, A> {
    /// The observation S_t the action was chosen from.
    pub observation: O,
    /// The action A_t taken.
    pub action: A,
    /// The reward R_t received after the action.
    pub reward: f64,
    /// log πb(A_t | S_t) under the behavior policy that chose the action (a log-density for
    /// continuous actions).
    pub behavior_log_prob: f64,
}

/// One episode H = (S_0, A_0, R_0, ..., S_{T-1}, A_{T-1}, R_{T-1}, S_T).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Trajectory<O, A> {
    /// The T decisions of the episode, in order.
    pub steps: Vec<Step<O, A>>,
    /// S_T, the observation after the last action, when it was recorded.
    pub final_observation: Option<O>,
    /// Whether S_T is a terminal state (`false` when the episode was cut by the horizon).
    pub terminated: bool,
}

impl<O, A> Default for Trajectory<O, A> {
    fn default() -> Self {
        Self {
            steps: Vec::new(),
            final_observation: None,
            terminated: false,
        }
    }
}

impl<O, A> Trajectory<O, A> {
    /// An empty trajectory, to be filled by a roll-out.
    pub fn new() -> Self {
        Self::default()
    }

    /// The number of actions T.
    pub fn len(&self) -> usize {
        self.steps.len()
    }

    /// Whether the trajectory has no steps.
    pub fn is_empty(&self) -> bool {
        self.steps.is_empty()
    }

    /// Empties the trajectory but keeps its allocation, so a buffer can be reused.
    pub fn clear(&mut self) {
        self.steps.clear();
        self.final_observation = None;
        self.terminated = false;
    }

    /// The return g(H) = Σ_t γ^t R_t.
    ///
    /// ```
    /// use ope_core::{Step, Trajectory};
    /// let step = |reward| Step { observation: 0usize, action: 0usize, reward, behavior_log_prob: 0.0 };
    /// let h = Trajectory { steps: vec![step(1.0), step(2.0)], final_observation: None, terminated: true };
    /// assert_eq!(h.discounted_return(0.5), 1.0 + 0.5 * 2.0);
    /// ```
    pub fn discounted_return(&self, discount: f64) -> f64 {
        discounted_sum(self.steps.iter().map(|step| step.reward), discount)
    }

    /// The return-to-go of every step, G_t = Σ_{j≥t} γ^{j−t} R_j, so G_0 = g(H).
    ///
    /// ```
    /// use ope_core::{Step, Trajectory};
    /// let step = |reward| Step { observation: 0usize, action: 0usize, reward, behavior_log_prob: 0.0 };
    /// let h = Trajectory { steps: vec![step(1.0), step(2.0), step(4.0)], final_observation: None, terminated: true };
    /// assert_eq!(h.returns_to_go(0.5), [1.0 + 0.5 * (2.0 + 0.5 * 4.0), 2.0 + 0.5 * 4.0, 4.0]);
    /// ```
    pub fn returns_to_go(&self, discount: f64) -> Vec<f64> {
        let mut to_go = Vec::new();
        self.returns_to_go_into(discount, &mut to_go);
        to_go
    }

    /// [`Trajectory::returns_to_go`] into a reused buffer (cleared first), computed backwards
    /// as G_t = R_t + γ G_{t+1} with G_T = 0.
    pub fn returns_to_go_into(&self, discount: f64, to_go: &mut Vec<f64>) {
        returns_to_go_of(self.steps.iter().map(|step| step.reward), discount, to_go);
    }
}

/// The returns-to-go G_t = R_t + γ G_{t+1} (G_T = 0) of a sequence of rewards, into a reused
/// buffer (cleared first): [`Trajectory::returns_to_go_into`] and the estimators' data share it.
pub(crate) fn returns_to_go_of<I>(rewards: I, discount: f64, to_go: &mut Vec<f64>)
where
    I: DoubleEndedIterator<Item = f64> + ExactSizeIterator,
{
    to_go.clear();
    to_go.resize(rewards.len(), 0.0);
    let mut running = 0.0;
    for (g, reward) in to_go.iter_mut().zip(rewards).rev() {
        running = reward + discount * running;
        *g = running;
    }
}

/// Σ_t γ^t x_t for a sequence x_0, x_1, ...
pub(crate) fn discounted_sum(values: impl IntoIterator<Item = f64>, discount: f64) -> f64 {
    let mut total = 0.0;
    let mut factor = 1.0;
    for value in values {
        total += factor * value;
        factor *= discount;
    }
    total
}

/// A collection of trajectories, usually all collected by one method.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Dataset<O, A> {
    /// The trajectories, in collection order.
    pub trajectories: Vec<Trajectory<O, A>>,
}

impl<O, A> Default for Dataset<O, A> {
    fn default() -> Self {
        Self {
            trajectories: Vec::new(),
        }
    }
}

impl<O, A> Dataset<O, A> {
    /// An empty dataset.
    pub fn new() -> Self {
        Self::default()
    }

    /// The number of trajectories.
    pub fn len(&self) -> usize {
        self.trajectories.len()
    }

    /// Whether the dataset holds no trajectories.
    pub fn is_empty(&self) -> bool {
        self.trajectories.is_empty()
    }

    /// The total number of steps over all trajectories.
    pub fn n_steps(&self) -> usize {
        self.trajectories.iter().map(Trajectory::len).sum()
    }
}

impl<O, A> FromIterator<Trajectory<O, A>> for Dataset<O, A> {
    fn from_iter<I: IntoIterator<Item = Trajectory<O, A>>>(iter: I) -> Self {
        Self {
            trajectories: iter.into_iter().collect(),
        }
    }
}
