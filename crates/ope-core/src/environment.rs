//! The environment trait and a generic roll-out.
//!
//! An environment is immutable and shared: its episode state lives in a separate
//! [`Environment::State`] owned by the caller, so one environment serves any number of
//! trajectories on any number of threads.

use rand::Rng;

use crate::space::{Space, check_compatible};
use crate::{Policy, Result, Step, Trajectory};

/// What one action did: the reward received and whether the new state is terminal.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Transition {
    /// The reward R_t.
    pub reward: f64,
    /// Whether S_{t+1} is terminal (the episode ends).
    pub terminated: bool,
}

/// An episodic MDP with a finite horizon L and discount γ.
pub trait Environment: Send + Sync {
    /// What a policy sees.
    type Observation: Clone + Send + Sync;
    /// What a policy chooses. `Default` gives batched samplers a value to overwrite.
    type Action: Clone + Default + Send + Sync;
    /// The full state of one episode.
    type State: Clone + Send + Sync;

    /// L, the largest number of actions in an episode.
    fn horizon(&self) -> usize;

    /// γ, the discount applied to rewards.
    fn discount(&self) -> f64;

    /// Draws S_0 from the initial-state distribution.
    fn reset<R: Rng + ?Sized>(&self, rng: &mut R) -> Self::State;

    /// The observation of a state.
    fn observe(&self, state: &Self::State) -> Self::Observation;

    /// Applies an action to `state` in place and returns the reward and whether the new state is
    /// terminal. The horizon is the caller's business: `step` never ends an episode for it.
    ///
    /// # Errors
    /// [`crate::Error::InvalidAction`] for an action the environment cannot execute (out of
    /// range, non-finite); `state` is then unchanged.
    fn step<R: Rng + ?Sized>(
        &self,
        state: &mut Self::State,
        action: &Self::Action,
        rng: &mut R,
    ) -> Result<Transition>;

    /// The set observations live in, so that a policy of another shape is refused before a run
    /// ([`crate::space::check_compatible`]). `None` (the default) means not declared: not
    /// checked.
    fn observation_space(&self) -> Option<Space> {
        None
    }

    /// The set of actions the environment executes; `None` (the default): not declared.
    fn action_space(&self) -> Option<Space> {
        None
    }

    /// `Some(n)` for a vectorised simulator that advances up to n episodes in one call of
    /// [`Environment::step_many`] (a gymnasium vector environment of n copies): a collector then
    /// rolls trajectories out in lock-step groups of at most n. `None` (the default): episodes
    /// are stepped one at a time.
    fn episodes_per_call(&self) -> Option<usize> {
        None
    }

    /// Draws the initial states of several episodes, episode i from `rngs[i]`, appending them
    /// to `states` in order. The default calls [`Environment::reset`] for each; an override
    /// must give the same states.
    fn reset_many<R: Rng>(&self, rngs: &mut [R], states: &mut Vec<Self::State>) {
        for rng in rngs {
            states.push(self.reset(rng));
        }
    }

    /// Steps several episodes at once, `states[i]` with `actions[i]` and `rngs[i]`, appending
    /// each transition to `transitions` in order. The default calls [`Environment::step`] for
    /// each; an override must give the same transitions.
    ///
    /// # Errors
    /// The first error of [`Environment::step`].
    fn step_many<R: Rng>(
        &self,
        states: &mut [Self::State],
        actions: &[Self::Action],
        rngs: &mut [R],
        transitions: &mut Vec<Transition>,
    ) -> Result<()> {
        for ((state, action), rng) in states.iter_mut().zip(actions).zip(rngs) {
            transitions.push(self.step(state, action, rng)?);
        }
        Ok(())
    }
}

/// A shared reference to an environment is the environment: wrappers such as
/// [`crate::TimeIndexed`] can borrow the environment they wrap.
impl<E: Environment> Environment for &E {
    type Observation = E::Observation;
    type Action = E::Action;
    type State = E::State;

    fn horizon(&self) -> usize {
        (**self).horizon()
    }

    fn discount(&self) -> f64 {
        (**self).discount()
    }

    fn reset<R: Rng + ?Sized>(&self, rng: &mut R) -> Self::State {
        (**self).reset(rng)
    }

    fn observe(&self, state: &Self::State) -> Self::Observation {
        (**self).observe(state)
    }

    fn step<R: Rng + ?Sized>(
        &self,
        state: &mut Self::State,
        action: &Self::Action,
        rng: &mut R,
    ) -> Result<Transition> {
        (**self).step(state, action, rng)
    }

    fn observation_space(&self) -> Option<Space> {
        (**self).observation_space()
    }

    fn action_space(&self) -> Option<Space> {
        (**self).action_space()
    }

    fn episodes_per_call(&self) -> Option<usize> {
        (**self).episodes_per_call()
    }

    fn reset_many<R: Rng>(&self, rngs: &mut [R], states: &mut Vec<Self::State>) {
        (**self).reset_many(rngs, states)
    }

    fn step_many<R: Rng>(
        &self,
        states: &mut [Self::State],
        actions: &[Self::Action],
        rngs: &mut [R],
        transitions: &mut Vec<Transition>,
    ) -> Result<()> {
        (**self).step_many(states, actions, rngs, transitions)
    }
}

/// Runs one episode of `policy` in `environment`, replacing the contents of `trajectory` (its
/// allocation is reused). The episode ends at a terminal state or after `horizon()` actions.
///
/// ```
/// use ope_core::{rollout_into, Environment, Policy, Trajectory, Transition, Result};
/// use rand::{Rng, SeedableRng};
///
/// /// A coin-flip bandit: one action, reward 1 for action 1.
/// struct Bandit;
/// impl Environment for Bandit {
///     type Observation = usize;
///     type Action = usize;
///     type State = ();
///     fn horizon(&self) -> usize { 1 }
///     fn discount(&self) -> f64 { 1.0 }
///     fn reset<R: Rng + ?Sized>(&self, _rng: &mut R) {}
///     fn observe(&self, _state: &()) -> usize { 0 }
///     fn step<R: Rng + ?Sized>(&self, _s: &mut (), action: &usize, _rng: &mut R) -> Result<Transition> {
///         Ok(Transition { reward: *action as f64, terminated: true })
///     }
/// }
///
/// /// Always takes action 1.
/// struct AlwaysOne;
/// impl Policy<usize, usize> for AlwaysOne {
///     type Workspace = ();
///     fn workspace(&self) {}
///     fn log_prob(&self, _o: &usize, a: &usize, _ws: &mut ()) -> f64 {
///         if *a == 1 { 0.0 } else { f64::NEG_INFINITY }
///     }
///     fn sample<R: Rng + ?Sized>(&self, _o: &usize, _rng: &mut R, _ws: &mut ()) -> (usize, f64) {
///         (1, 0.0)
///     }
/// }
///
/// let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
/// let mut h = Trajectory::new();
/// rollout_into(&Bandit, &AlwaysOne, &mut rng, &mut (), &mut h).unwrap();
/// assert_eq!(h.discounted_return(1.0), 1.0);
/// assert!(h.terminated);
/// ```
///
/// # Errors
/// [`crate::Error::ShapeMismatch`] if the policy does not fit the environment (checked before
/// the episode starts), and the environment's errors.
pub fn rollout_into<E, P, R>(
    environment: &E,
    policy: &P,
    rng: &mut R,
    workspace: &mut P::Workspace,
    trajectory: &mut Trajectory<E::Observation, E::Action>,
) -> Result<()>
where
    E: Environment,
    P: Policy<E::Observation, E::Action>,
    R: Rng + ?Sized,
{
    trajectory.clear();
    check_compatible(environment, policy, "policy")?;
    let mut state = environment.reset(rng);
    for _ in 0..environment.horizon() {
        let observation = environment.observe(&state);
        let (action, behavior_log_prob) = policy.sample(&observation, rng, workspace);
        let transition = environment.step(&mut state, &action, rng)?;
        trajectory.steps.push(Step {
            observation,
            action,
            reward: transition.reward,
            behavior_log_prob,
        });
        if transition.terminated {
            trajectory.terminated = true;
            break;
        }
    }
    trajectory.final_observation = Some(environment.observe(&state));
    Ok(())
}

/// Runs one episode into a new trajectory; see [`rollout_into`].
pub fn rollout<E, P, R>(
    environment: &E,
    policy: &P,
    rng: &mut R,
    workspace: &mut P::Workspace,
) -> Result<Trajectory<E::Observation, E::Action>>
where
    E: Environment,
    P: Policy<E::Observation, E::Action>,
    R: Rng + ?Sized,
{
    let mut trajectory = Trajectory::new();
    rollout_into(environment, policy, rng, workspace, &mut trajectory)?;
    Ok(trajectory)
}
