//! Time as part of the observation, for policies that depend on the time step.
//!
//! The variance-optimal behavior policy of a finite-horizon problem depends on the time step t as
//! well as on the state (the backward pass of `bps::design`): μ*_t(a|s) ∝ πe(a|s)·√U_t(s, a). A
//! [`Policy`](crate::Policy) sees only its observation, so [`TimeIndexed`] wraps an environment
//! and hands policies a [`Timed`] observation, the time step beside the environment's own
//! observation. Nothing else changes: the same actions, rewards, horizon, discount and random
//! numbers, so a stationary policy that ignores the time step gives exactly the trajectories it
//! gives in the environment itself.

use rand::Rng;

use crate::space::Space;
use crate::{Environment, Result, Transition};

/// An observation with the time step at which it was made.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, PartialOrd, Ord)]
pub struct Timed<O> {
    /// t: the number of actions taken in the episode before this observation (0 at the start).
    pub step: usize,
    /// The environment's own observation.
    pub observation: O,
}

impl<O> Timed<O> {
    /// The observation `observation` at time step `step`.
    pub fn new(step: usize, observation: O) -> Self {
        Self { step, observation }
    }
}

/// An environment whose observations carry the time step ([`Timed`]): `E`'s dynamics, rewards,
/// horizon and discount unchanged, and the same random numbers drawn in the same order.
///
/// ```
/// use ope_core::{Environment, TimeIndexed, Timed, Transition, Result};
/// use rand::{Rng, SeedableRng};
///
/// /// A counter: observation = number of actions taken so far, reward 1 per step.
/// struct Counter;
/// impl Environment for Counter {
///     type Observation = usize;
///     type Action = usize;
///     type State = usize;
///     fn horizon(&self) -> usize { 3 }
///     fn discount(&self) -> f64 { 1.0 }
///     fn reset<R: Rng + ?Sized>(&self, _rng: &mut R) -> usize { 10 }
///     fn observe(&self, state: &usize) -> usize { *state }
///     fn step<R: Rng + ?Sized>(&self, s: &mut usize, _a: &usize, _rng: &mut R) -> Result<Transition> {
///         *s += 1;
///         Ok(Transition { reward: 1.0, terminated: false })
///     }
/// }
///
/// let timed = TimeIndexed::new(Counter);
/// let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
/// let mut state = timed.reset(&mut rng);
/// assert_eq!(timed.observe(&state), Timed::new(0, 10));
/// timed.step(&mut state, &0, &mut rng)?;
/// assert_eq!(timed.observe(&state), Timed::new(1, 11));
/// # Ok::<(), ope_core::Error>(())
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct TimeIndexed<E> {
    inner: E,
}

impl<E> TimeIndexed<E> {
    /// `inner` with timed observations.
    pub fn new(inner: E) -> Self {
        Self { inner }
    }

    /// The wrapped environment.
    pub fn inner(&self) -> &E {
        &self.inner
    }

    /// The wrapped environment, by value.
    pub fn into_inner(self) -> E {
        self.inner
    }
}

impl<E: Environment> Environment for TimeIndexed<E> {
    type Observation = Timed<E::Observation>;
    type Action = E::Action;
    /// The time step and the inner environment's state.
    type State = (usize, E::State);

    fn horizon(&self) -> usize {
        self.inner.horizon()
    }

    fn discount(&self) -> f64 {
        self.inner.discount()
    }

    fn reset<R: Rng + ?Sized>(&self, rng: &mut R) -> Self::State {
        (0, self.inner.reset(rng))
    }

    fn observe(&self, state: &Self::State) -> Self::Observation {
        Timed::new(state.0, self.inner.observe(&state.1))
    }

    fn step<R: Rng + ?Sized>(
        &self,
        state: &mut Self::State,
        action: &Self::Action,
        rng: &mut R,
    ) -> Result<Transition> {
        let transition = self.inner.step(&mut state.1, action, rng)?;
        state.0 += 1;
        Ok(transition)
    }

    /// The inner environment's observation space: the time step is not part of a policy's
    /// declared shape (a time-dependent table has a table per step for the same states).
    fn observation_space(&self) -> Option<Space> {
        self.inner.observation_space()
    }

    fn action_space(&self) -> Option<Space> {
        self.inner.action_space()
    }

    fn episodes_per_call(&self) -> Option<usize> {
        self.inner.episodes_per_call()
    }

    fn reset_many<R: Rng>(&self, rngs: &mut [R], states: &mut Vec<Self::State>) {
        let mut inner = Vec::with_capacity(rngs.len());
        self.inner.reset_many(rngs, &mut inner);
        states.extend(inner.into_iter().map(|state| (0, state)));
    }

    fn step_many<R: Rng>(
        &self,
        states: &mut [Self::State],
        actions: &[Self::Action],
        rngs: &mut [R],
        transitions: &mut Vec<Transition>,
    ) -> Result<()> {
        if self.inner.episodes_per_call().is_none() {
            for ((state, action), rng) in states.iter_mut().zip(actions).zip(rngs) {
                transitions.push(self.step(state, action, rng)?);
            }
            return Ok(());
        }
        // A vectorised inner environment steps a slice of its own states: the pairs' inner
        // states go through a copy.
        let mut inner: Vec<E::State> = states.iter().map(|state| state.1.clone()).collect();
        self.inner
            .step_many(&mut inner, actions, rngs, transitions)?;
        for (state, stepped) in states.iter_mut().zip(inner) {
            state.1 = stepped;
            state.0 += 1;
        }
        Ok(())
    }
}

/// The trajectory without its time steps: the inner environment's observations, for a model
/// or a file that knows nothing of time.
pub fn untimed<O: Clone, A: Clone>(
    trajectory: &crate::Trajectory<Timed<O>, A>,
) -> crate::Trajectory<O, A> {
    crate::Trajectory {
        steps: trajectory
            .steps
            .iter()
            .map(|step| crate::Step {
                observation: step.observation.observation.clone(),
                action: step.action.clone(),
                reward: step.reward,
                behavior_log_prob: step.behavior_log_prob,
            })
            .collect(),
        terminated: trajectory.terminated,
        final_observation: trajectory
            .final_observation
            .as_ref()
            .map(|o| o.observation.clone()),
    }
}
