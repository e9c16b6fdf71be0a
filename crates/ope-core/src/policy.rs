//! The policy traits: what an estimator, a roll-out and a behavior-policy search need from a
//! policy, and nothing more.
//!
//! Every method takes a caller-owned [`Policy::Workspace`] so that a policy that needs scratch
//! memory (a neural network's activations) allocates it once, in [`Policy::workspace`], and never
//! per call. Policies without scratch use `()`.

use rand::Rng;

use crate::Result;

/// A stochastic policy π(a | o) over observations `O` and actions `A`.
///
/// The batched methods have default implementations that loop over the single-sample ones; a
/// policy whose evaluation is cheaper in bulk (a neural network, with one matrix product for many
/// observations) overrides them. Implementations must give the same numbers from the batched and
/// the single-sample methods, so results do not depend on how a caller groups its calls.
pub trait Policy<O, A>: Send + Sync {
    /// Scratch memory for one caller (one thread). Create it with [`Policy::workspace`].
    type Workspace: Send;

    /// Scratch memory sized for this policy.
    fn workspace(&self) -> Self::Workspace;

    /// log π(a | o): a log-probability for discrete actions, a log-density for continuous ones.
    /// It is `-inf` for an action the policy never takes.
    fn log_prob(&self, observation: &O, action: &A, workspace: &mut Self::Workspace) -> f64;

    /// Draws an action from π(· | o) with the caller's random number generator, and returns it
    /// with its log-probability.
    fn sample<R: Rng + ?Sized>(
        &self,
        observation: &O,
        rng: &mut R,
        workspace: &mut Self::Workspace,
    ) -> (A, f64);

    /// Whether [`Policy::sample_batch`] and [`Policy::log_prob_batch`] are cheaper per
    /// observation than the single-sample methods (a neural network, with one matrix product for
    /// many observations). A collector then advances many trajectories in lock-step to call
    /// them on large batches; otherwise it rolls trajectories out one at a time. The default is
    /// `false`; either way the numbers are the same.
    fn prefers_batches(&self) -> bool {
        false
    }

    /// Writes log π(actions\[i\] | observations\[i\]) into `log_probs[i]` for every i.
    ///
    /// # Panics
    /// If the three slices differ in length.
    fn log_prob_batch(
        &self,
        observations: &[O],
        actions: &[A],
        log_probs: &mut [f64],
        workspace: &mut Self::Workspace,
    ) {
        assert_eq!(
            observations.len(),
            actions.len(),
            "one action per observation"
        );
        assert_eq!(
            observations.len(),
            log_probs.len(),
            "one output per observation"
        );
        for ((observation, action), out) in observations.iter().zip(actions).zip(log_probs) {
            *out = self.log_prob(observation, action, workspace);
        }
    }

    /// Samples one action for each observation, the i-th with `rngs[i]` (one generator per
    /// trajectory keeps results independent of how trajectories are grouped), writing the actions
    /// and their log-probabilities.
    ///
    /// # Panics
    /// If the slices differ in length.
    fn sample_batch<R: Rng>(
        &self,
        observations: &[O],
        rngs: &mut [R],
        actions: &mut [A],
        log_probs: &mut [f64],
        workspace: &mut Self::Workspace,
    ) {
        assert_eq!(
            observations.len(),
            rngs.len(),
            "one generator per observation"
        );
        assert_eq!(
            observations.len(),
            actions.len(),
            "one action per observation"
        );
        assert_eq!(
            observations.len(),
            log_probs.len(),
            "one output per observation"
        );
        for (i, observation) in observations.iter().enumerate() {
            let (action, log_prob) = self.sample(observation, &mut rngs[i], workspace);
            actions[i] = action;
            log_probs[i] = log_prob;
        }
    }

    /// KL(self(· | o) ‖ other(· | o)) at one observation, when the policy class has it in closed
    /// form; `None` otherwise. Used only for reporting how far a behavior policy has moved.
    fn kl_divergence(
        &self,
        _other: &Self,
        _observation: &O,
        _workspace: &mut Self::Workspace,
    ) -> Option<f64>
    where
        Self: Sized,
    {
        None
    }

    /// Σ_i KL(self(· | o_i) ‖ other(· | o_i)), summed in order, when the policy class has the KL
    /// in closed form; `None` otherwise (and 0 for no observations). The default sums
    /// [`Policy::kl_divergence`]; a policy that is cheaper in bulk overrides it, with the same
    /// numbers.
    fn kl_divergence_sum(
        &self,
        other: &Self,
        observations: &[O],
        workspace: &mut Self::Workspace,
    ) -> Option<f64>
    where
        Self: Sized,
    {
        let mut sum = 0.0;
        for observation in observations {
            sum += self.kl_divergence(other, observation, workspace)?;
        }
        Some(sum)
    }

    /// The largest log-ratio log self(a | o) − log other(a | o) over *every* observation and
    /// action that `self` can take, when the policy class can enumerate them (a table over
    /// finite spaces); `None` otherwise. `+∞` when `other` gives probability zero to an action
    /// `self` takes. A collector uses it to check that a behavior policy `other` still covers
    /// the evaluation policy `self` everywhere, not only on the states a batch visited.
    fn max_log_ratio(&self, _other: &Self) -> Option<f64>
    where
        Self: Sized,
    {
        None
    }

    /// Whether `other` is known to give the same action distribution as `self` at every
    /// observation, so that every log-ratio between them is exactly 0 (for example a clone that
    /// has not been changed). The default, `false`, is always correct; a collector that gets
    /// `true` may skip computing πe's log-probabilities and use the behavior policy's.
    fn same_distribution(&self, _other: &Self) -> bool
    where
        Self: Sized,
    {
        false
    }

    /// The observations this policy is defined on (a table's states, a network's input size),
    /// so that a mismatch with an environment is an error before a run
    /// ([`crate::space::check_compatible`]). `None` (the default): not declared, not checked.
    fn observation_space(&self) -> Option<crate::space::Space> {
        None
    }

    /// The actions this policy gives; `None` (the default): not declared.
    fn action_space(&self) -> Option<crate::space::Space> {
        None
    }
}

/// A policy πθ with a flat real parameter vector θ and the gradient of its log-probability.
///
/// The gradient methods *add* into a caller-owned buffer of length [`n_parameters`], so a caller
/// can accumulate Σ_i c_i ∇θ log πθ(a_i | o_i) over many samples without allocating.
///
/// [`n_parameters`]: DifferentiablePolicy::n_parameters
pub trait DifferentiablePolicy<O, A>: Policy<O, A> {
    /// θ, as one flat vector. Its layout is documented by each implementation.
    fn parameters(&self) -> &[f64];

    /// Replaces θ. Fails if the length is wrong or a value is not finite, leaving the policy as
    /// it was.
    fn set_parameters(&mut self, parameters: &[f64]) -> Result<()>;

    /// The length of θ.
    fn n_parameters(&self) -> usize {
        self.parameters().len()
    }

    /// grad += weight · ∇θ log πθ(action | observation).
    ///
    /// # Panics
    /// If `grad.len() != self.n_parameters()`.
    fn add_grad_log_prob(
        &self,
        observation: &O,
        action: &A,
        weight: f64,
        grad: &mut [f64],
        workspace: &mut Self::Workspace,
    );

    /// Asks the policy to keep, in `workspace`, what the following [`Policy::sample_batch`]
    /// calls compute in their forward pass (rows appended in call order), until
    /// [`DifferentiablePolicy::stop_recording`] or the next `start_recording`. A later
    /// [`DifferentiablePolicy::add_weighted_grad_log_probs`] on this workspace over exactly the
    /// recorded rows, in the recorded order, with unchanged parameters, may then reuse those
    /// values instead of recomputing them, with the same result. A policy whose gradient needs no
    /// forward pass ignores this (the default does nothing).
    fn start_recording(&self, _workspace: &mut Self::Workspace) {}

    /// Stops adding rows to the recording begun by [`DifferentiablePolicy::start_recording`],
    /// keeping what was recorded.
    fn stop_recording(&self, _workspace: &mut Self::Workspace) {}

    /// out = F·v, the product of the policy's mean Fisher information over `observations`,
    ///
    /// F = (1/n) Σ_i E_{a∼πθ(·|o_i)} \[∇θ log πθ(a|o_i) ∇θ log πθ(a|o_i)ᵀ\],
    ///
    /// with a vector v of length [`n_parameters`](DifferentiablePolicy::n_parameters). F is the
    /// Hessian at θ' = θ of the mean KL(πθ(·|o_i) ‖ πθ'(·|o_i)) over the observations, so a step
    /// Δ changes that KL by ½ ΔᵀFΔ to second order: a natural-gradient step solves F x = g with
    /// these products (conjugate gradient). `out` is overwritten; all zeros for no observations.
    ///
    /// Returns `None` when the policy class does not provide the product (the default); `out`
    /// is then unspecified.
    ///
    /// # Panics
    /// If `vector` or `out` is not of length `n_parameters`.
    fn fisher_vector_product(
        &self,
        _observations: &[O],
        _vector: &[f64],
        _out: &mut [f64],
        _workspace: &mut Self::Workspace,
    ) -> Option<()> {
        None
    }

    /// grad += Σ_i weights\[i\] · ∇θ log πθ(actions\[i\] | observations\[i\]), in one pass.
    ///
    /// This is how a behavior-policy search applies the per-step coefficients of
    /// [`crate::gradient`] and how a policy-gradient method forms its gradient.
    ///
    /// # Panics
    /// If the slices differ in length or `grad.len() != self.n_parameters()`.
    fn add_weighted_grad_log_probs(
        &self,
        observations: &[O],
        actions: &[A],
        weights: &[f64],
        grad: &mut [f64],
        workspace: &mut Self::Workspace,
    ) {
        assert_eq!(
            observations.len(),
            actions.len(),
            "one action per observation"
        );
        assert_eq!(
            observations.len(),
            weights.len(),
            "one weight per observation"
        );
        for ((observation, action), &weight) in observations.iter().zip(actions).zip(weights) {
            self.add_grad_log_prob(observation, action, weight, grad, workspace);
        }
    }
}
