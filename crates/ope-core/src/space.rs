//! Shapes of observations and actions, so that an environment and a policy that do not fit
//! together are refused with an error before a run instead of panicking inside it.

use std::fmt;

use crate::{Environment, Error, Policy, Result};

/// The set an observation or an action lives in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Space {
    /// The integers 0, 1, …, n − 1 (the states or actions of a table).
    Discrete(usize),
    /// Real vectors of this dimension.
    Continuous(usize),
}

impl fmt::Display for Space {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Space::Discrete(n) => write!(f, "{n} discrete values (0 to {})", n.saturating_sub(1)),
            Space::Continuous(d) => write!(f, "real vectors of dimension {d}"),
        }
    }
}

impl Space {
    /// Whether a policy defined on `self` can take every value of `given`: the same kind, and
    /// for tables at least as many entries (a table larger than the environment is harmless).
    pub fn accepts(&self, given: &Space) -> bool {
        match (self, given) {
            (Space::Discrete(own), Space::Discrete(given)) => own >= given,
            (Space::Continuous(own), Space::Continuous(given)) => own == given,
            _ => false,
        }
    }
}

/// Checks that `policy` can act in `environment`: it reads the environment's observations and
/// the environment accepts the policy's actions. `role` names the policy in the message
/// (`"behavior policy"`, `"evaluation policy"`). A side that does not declare its space is not
/// checked.
///
/// ```
/// use ope_core::space::{check_compatible, Space};
/// # use ope_core::{Environment, Policy, Result, Transition};
/// # use rand::{Rng, RngExt};
/// # /// A uniform table policy over `n_states` states and two actions.
/// # struct Table { n_states: usize }
/// # impl Policy<usize, usize> for Table {
/// #     type Workspace = ();
/// #     fn workspace(&self) {}
/// #     fn log_prob(&self, _o: &usize, _a: &usize, _ws: &mut ()) -> f64 { 0.5f64.ln() }
/// #     fn sample<R: Rng + ?Sized>(&self, _o: &usize, rng: &mut R, _ws: &mut ()) -> (usize, f64) {
/// #         (usize::from(rng.random::<bool>()), 0.5f64.ln())
/// #     }
/// #     fn observation_space(&self) -> Option<Space> { Some(Space::Discrete(self.n_states)) }
/// #     fn action_space(&self) -> Option<Space> { Some(Space::Discrete(2)) }
/// # }
/// # struct Chain;
/// # impl Environment for Chain {
/// #     type Observation = usize;
/// #     type Action = usize;
/// #     type State = usize;
/// #     fn horizon(&self) -> usize { 3 }
/// #     fn discount(&self) -> f64 { 1.0 }
/// #     fn reset<R: Rng + ?Sized>(&self, _rng: &mut R) -> usize { 0 }
/// #     fn observe(&self, s: &usize) -> usize { *s }
/// #     fn step<R: Rng + ?Sized>(&self, s: &mut usize, _a: &usize, _rng: &mut R) -> Result<Transition> {
/// #         *s += 1;
/// #         Ok(Transition { reward: 1.0, terminated: false })
/// #     }
/// #     fn observation_space(&self) -> Option<Space> { Some(Space::Discrete(4)) }
/// #     fn action_space(&self) -> Option<Space> { Some(Space::Discrete(2)) }
/// # }
/// // A chain of 4 states with 2 actions; a table policy over 3 states cannot serve it.
/// let error = check_compatible(&Chain, &Table { n_states: 3 }, "behavior policy").unwrap_err();
/// assert_eq!(
///     error.to_string(),
///     "the behavior policy's observations are 3 discrete values (0 to 2), but the \
///      environment's are 4 discrete values (0 to 3)"
/// );
/// assert!(check_compatible(&Chain, &Table { n_states: 4 }, "behavior policy").is_ok());
/// ```
///
/// # Errors
/// [`Error::ShapeMismatch`] naming both shapes.
pub fn check_compatible<E, P>(environment: &E, policy: &P, role: &'static str) -> Result<()>
where
    E: Environment,
    P: Policy<E::Observation, E::Action>,
{
    if let (Some(environment_space), Some(policy_space)) =
        (environment.observation_space(), policy.observation_space())
        && !policy_space.accepts(&environment_space)
    {
        return Err(Error::ShapeMismatch {
            role,
            what: "observations",
            policy: policy_space,
            environment: environment_space,
        });
    }
    if let (Some(environment_space), Some(policy_space)) =
        (environment.action_space(), policy.action_space())
        && !environment_space.accepts(&policy_space)
    {
        return Err(Error::ShapeMismatch {
            role,
            what: "actions",
            policy: policy_space,
            environment: environment_space,
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tables_may_be_larger_than_the_environment_but_vectors_must_match() {
        assert!(Space::Discrete(16).accepts(&Space::Discrete(16)));
        assert!(Space::Discrete(16).accepts(&Space::Discrete(10)));
        assert!(!Space::Discrete(10).accepts(&Space::Discrete(16)));
        assert!(Space::Continuous(4).accepts(&Space::Continuous(4)));
        assert!(!Space::Continuous(4).accepts(&Space::Continuous(6)));
        assert!(!Space::Continuous(1).accepts(&Space::Discrete(1)));
        assert!(!Space::Discrete(1).accepts(&Space::Continuous(1)));
    }
}
