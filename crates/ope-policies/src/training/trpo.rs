//! Trust region policy optimisation (Schulman et al. 2015) for Gaussian MLPs, with rllab's
//! settings (SPEC §6): the training of the continuous domains' evaluation policies.
//!
//! One iteration:
//! 1. sample `n_paths` paths (up to the horizon each) from π_old, in parallel, path j of
//!    iteration i with its own generator `rng_for(seed, &[1, i, j])`;
//! 2. advantages by GAE(γ, λ) on the linear feature baseline's predictions (the baseline fitted
//!    on the *previous* batch, zero before the first fit, as rllab does), standardised over the
//!    batch: A ← (A − mean) / (std + 1e-8); then refit the baseline to this batch's discounted
//!    returns-to-go;
//! 3. the surrogate L(θ) = (1/n) Σ_i π_θ(a_i|o_i)/π_old(a_i|o_i) · A_i and its gradient g at
//!    θ_old; the natural direction s ≈ (F + damping·I)⁻¹ g by conjugate gradient on the analytic
//!    Fisher-vector product; the full step β s with β = √(2 δ / (sᵀ(F + damping·I)s + 1e-8));
//! 4. a backtracking line search over θ_old + 0.8^k β s, k = 0, 1, …, 14, accepting the first
//!    candidate whose surrogate exceeds L(θ_old) and whose mean KL(π_old ‖ π_θ) is at most δ;
//!    if none does, the parameters stay θ_old.
//!
//! The roll-outs use single-observation forward passes and every reduction runs in a fixed
//! order on the portable kernels, so training is bit-identical for any number of threads.

use ope_core::{
    DifferentiablePolicy, Environment, Policy, Trajectory, rollout_into, seeding::rng_for,
};
use rayon::prelude::*;

use crate::action::ContinuousAction;
use crate::training::baseline::{LinearBaselineConfig, LinearFeatureBaseline};
use crate::training::linalg::{conjugate_gradient, dot};
use crate::{Error, GaussianMlp, MlpConfig, MlpWorkspace, Result};

/// rllab's stopping tolerance of conjugate gradient on the squared residual.
const CG_RESIDUAL_TOLERANCE: f64 = 1e-10;

/// The stream of `rng_for(seed, &[INITIALISATION_STREAM])`, which draws the initial weights.
pub const INITIALISATION_STREAM: u64 = 0;
/// The first coordinate of the roll-out generators `rng_for(seed, &[ROLLOUT_STREAM, i, j])`.
pub const ROLLOUT_STREAM: u64 = 1;

/// The settings of [`trpo`]; the defaults are rllab's as SPEC §6 fixes them.
#[derive(Debug, Clone, PartialEq)]
pub struct TrpoConfig {
    /// Iterations (SPEC §6: 10 for cart-pole swing-up, 60 for acrobot; default 10).
    pub n_iterations: usize,
    /// Paths per iteration (default 100: 5000 steps with the horizon of 50, fewer if paths end
    /// early).
    pub n_paths: usize,
    /// γ of the training returns and advantages (default 0.99).
    pub discount: f64,
    /// GAE's λ (default 1: advantages are discounted returns-to-go minus the baseline).
    pub gae_lambda: f64,
    /// δ, the bound on the mean KL(π_old ‖ π_new) (default 0.01).
    pub max_kl: f64,
    /// Conjugate-gradient iterations (default 10).
    pub cg_iterations: usize,
    /// Damping added to the Fisher-vector product, F v + damping · v (default 1e-5).
    pub cg_damping: f64,
    /// The line search's shrink factor (default 0.8).
    pub backtrack_ratio: f64,
    /// The number of step sizes the line search tries, the full step first (default 15).
    pub max_backtracks: usize,
    /// The value baseline's settings.
    pub baseline: LinearBaselineConfig,
    /// The seed of the roll-outs (and, through [`initial_policy`], of the initial weights).
    pub seed: u64,
}

impl Default for TrpoConfig {
    fn default() -> Self {
        Self {
            n_iterations: 10,
            n_paths: 100,
            discount: 0.99,
            gae_lambda: 1.0,
            max_kl: 0.01,
            cg_iterations: 10,
            cg_damping: 1e-5,
            backtrack_ratio: 0.8,
            max_backtracks: 15,
            baseline: LinearBaselineConfig::default(),
            seed: 0,
        }
    }
}

impl TrpoConfig {
    fn validate(&self) -> Result<()> {
        let fine = self.n_paths > 0
            && (0.0..=1.0).contains(&self.discount)
            && (0.0..=1.0).contains(&self.gae_lambda)
            && self.max_kl.is_finite()
            && self.max_kl > 0.0
            && self.cg_damping.is_finite()
            && self.cg_damping >= 0.0
            && self.backtrack_ratio > 0.0
            && self.backtrack_ratio < 1.0
            && self.max_backtracks > 0;
        if fine {
            Ok(())
        } else {
            Err(Error::Training {
                algorithm: "TRPO",
                reason: format!("invalid configuration {self:?}"),
            })
        }
    }
}

/// SPEC §5's policy for TRPO to start from: two hidden layers of 32 tanh units, Glorot-uniform
/// weights drawn with `rng_for(seed, &[INITIALISATION_STREAM])`, zero biases, log σ = 0.
///
/// # Errors
/// [`Error::InvalidPolicy`] if a dimension is zero.
pub fn initial_policy(observation_dim: usize, action_dim: usize, seed: u64) -> Result<GaussianMlp> {
    GaussianMlp::new(
        MlpConfig::new(observation_dim, action_dim),
        &mut rng_for(seed, &[INITIALISATION_STREAM]),
    )
}

/// The steps of one batch, flattened path by path, with their advantages: what one TRPO update
/// reads.
#[derive(Debug, Clone, PartialEq)]
pub struct TrpoBatch<O, A> {
    /// o_i.
    pub observations: Vec<O>,
    /// a_i.
    pub actions: Vec<A>,
    /// A_i (standardised when built by [`trpo`]).
    pub advantages: Vec<f64>,
}

impl<O, A> Default for TrpoBatch<O, A> {
    fn default() -> Self {
        Self {
            observations: Vec::new(),
            actions: Vec::new(),
            advantages: Vec::new(),
        }
    }
}

impl<O, A> TrpoBatch<O, A> {
    /// The number of steps.
    pub fn len(&self) -> usize {
        self.observations.len()
    }

    /// Whether the batch has no steps.
    pub fn is_empty(&self) -> bool {
        self.observations.is_empty()
    }
}

/// What one update's line search did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrpoStep {
    /// Whether a candidate was accepted (otherwise the parameters are unchanged).
    pub accepted: bool,
    /// How many candidates were evaluated.
    pub n_tries: usize,
    /// The fraction of the full step taken (0 if rejected).
    pub step_fraction: f64,
    /// L(θ_old) = mean advantage.
    pub surrogate_before: f64,
    /// L at the parameters kept (equal to `surrogate_before` if rejected).
    pub surrogate_after: f64,
    /// The mean KL(π_old ‖ π_kept) (0 if rejected).
    pub kl: f64,
}

/// The surrogate L(θ) = (1/n) Σ_i exp(log π_θ(a_i|o_i) − old_log_probs\[i\]) · A_i; 0 for an
/// empty batch. `log_probs` is scratch of length n. exp is the pure-Rust libm's, the same bits
/// on every CPU.
///
/// # Panics
/// If the lengths disagree.
pub(crate) fn surrogate<O, A>(
    policy: &GaussianMlp,
    batch: &TrpoBatch<O, A>,
    old_log_probs: &[f64],
    log_probs: &mut [f64],
    workspace: &mut MlpWorkspace,
) -> f64
where
    O: AsRef<[f64]>,
    A: ContinuousAction,
{
    let n = batch.len();
    if n == 0 {
        return 0.0;
    }
    assert_eq!(old_log_probs.len(), n, "one old log-probability per step");
    policy.log_prob_batch(&batch.observations, &batch.actions, log_probs, workspace);
    let total: f64 = log_probs
        .iter()
        .zip(old_log_probs)
        .zip(&batch.advantages)
        .map(|((&lp, &old), &advantage)| libm::exp(lp - old) * advantage)
        .sum();
    total / n as f64
}

/// The full natural-gradient step β s at `policy` for `batch`: s from `cg_iterations` of
/// conjugate gradient on (F + damping·I) s = g, g = ∇L(θ_old) = (1/n) Σ_i A_i ∇ log π(a_i|o_i),
/// and β = √(2 δ / (sᵀ(F + damping·I)s + 1e-8)) so that the quadratic model of the KL at the
/// full step is δ. (rllab falls back to β = 1 if that is not finite; so does this.)
///
/// # Panics
/// If the batch's lengths disagree.
pub(crate) fn natural_gradient_step<O, A>(
    policy: &GaussianMlp,
    batch: &TrpoBatch<O, A>,
    config: &TrpoConfig,
    workspace: &mut MlpWorkspace,
) -> Vec<f64>
where
    O: AsRef<[f64]>,
    A: ContinuousAction,
{
    let n = batch.len();
    let n_parameters = policy.n_parameters();
    let mut grad = vec![0.0; n_parameters];
    if n == 0 {
        return grad;
    }
    let weights: Vec<f64> = batch.advantages.iter().map(|a| a / n as f64).collect();
    policy.add_weighted_grad_log_probs(
        &batch.observations,
        &batch.actions,
        &weights,
        &mut grad,
        workspace,
    );
    let mut fvp = |v: &[f64], out: &mut [f64]| {
        policy.fisher_vector_product(&batch.observations, v, out, workspace);
        for (o, &x) in out.iter_mut().zip(v) {
            *o += config.cg_damping * x;
        }
    };
    let direction =
        conjugate_gradient(&mut fvp, &grad, config.cg_iterations, CG_RESIDUAL_TOLERANCE);
    let mut curvature = vec![0.0; n_parameters];
    fvp(&direction, &mut curvature);
    let mut beta = (2.0 * config.max_kl / (dot(&direction, &curvature) + 1e-8)).sqrt();
    if !beta.is_finite() {
        beta = 1.0;
    }
    direction.iter().map(|s| beta * s).collect()
}

/// The backtracking line search from θ_old = `old`'s parameters along `full_step`: tries
/// θ_old + r^k · full_step for k = 0 .. max_backtracks − 1 (r the backtrack ratio) and keeps
/// the first whose surrogate exceeds L(θ_old) and whose mean KL(π_old ‖ π) is at most
/// `max_kl`. `policy` ends at the accepted parameters, or at exactly θ_old if none is accepted.
/// A candidate that is not a valid policy (a non-finite parameter) counts as a failed try.
///
/// # Panics
/// If the lengths disagree or `policy` and `old` differ in shape.
pub(crate) fn line_search<O, A>(
    policy: &mut GaussianMlp,
    old: &GaussianMlp,
    batch: &TrpoBatch<O, A>,
    full_step: &[f64],
    config: &TrpoConfig,
    workspace: &mut MlpWorkspace,
) -> TrpoStep
where
    O: AsRef<[f64]>,
    A: ContinuousAction,
{
    let n = batch.len();
    let mut old_log_probs = vec![0.0; n];
    old.log_prob_batch(
        &batch.observations,
        &batch.actions,
        &mut old_log_probs,
        workspace,
    );
    let mut log_probs = vec![0.0; n];
    let surrogate_before = surrogate(old, batch, &old_log_probs, &mut log_probs, workspace);
    let theta_old = old.parameters();
    let mut candidate = vec![0.0; theta_old.len()];
    let mut fraction = 1.0;
    for k in 0..config.max_backtracks {
        for ((c, &t), &s) in candidate.iter_mut().zip(theta_old).zip(full_step) {
            *c = t + fraction * s;
        }
        if policy.set_parameters(&candidate).is_ok() {
            let surrogate_after =
                surrogate(policy, batch, &old_log_probs, &mut log_probs, workspace);
            let kl = old.mean_kl_divergence(policy, &batch.observations, workspace);
            if surrogate_after > surrogate_before && kl <= config.max_kl {
                return TrpoStep {
                    accepted: true,
                    n_tries: k + 1,
                    step_fraction: fraction,
                    surrogate_before,
                    surrogate_after,
                    kl,
                };
            }
        }
        fraction *= config.backtrack_ratio;
    }
    policy
        .set_parameters(theta_old)
        .expect("the old parameters are valid");
    TrpoStep {
        accepted: false,
        n_tries: config.max_backtracks,
        step_fraction: 0.0,
        surrogate_before,
        surrogate_after: surrogate_before,
        kl: 0.0,
    }
}

/// One TRPO update of `policy` on a batch of steps with their advantages (what [`trpo`] does
/// after each batch of roll-outs, for a batch collected some other way): the full step
/// β s along the natural gradient, s ≈ (F + damping·I)⁻¹ g by conjugate gradient on the
/// analytic Fisher-vector product with β = √(2 δ / (sᵀ(F + damping·I)s + 1e-8)), then the
/// backtracking line search of the module documentation. `policy` ends at the accepted
/// parameters, or unchanged if no candidate passes.
///
/// # Panics
/// If the batch's lengths disagree.
pub fn trpo_update<O, A>(
    policy: &mut GaussianMlp,
    batch: &TrpoBatch<O, A>,
    config: &TrpoConfig,
    workspace: &mut MlpWorkspace,
) -> TrpoStep
where
    O: AsRef<[f64]>,
    A: ContinuousAction,
{
    let full_step = natural_gradient_step(policy, batch, config, workspace);
    let old = policy.clone();
    line_search(policy, &old, batch, &full_step, config, workspace)
}

/// One iteration of a TRPO run, for the learning curve.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrpoIteration {
    /// i, counting from 0.
    pub iteration: usize,
    /// The mean return (with the environment's own discount) of the batch's paths, sampled from
    /// the policy before this iteration's update.
    pub mean_return: f64,
    /// The number of steps in the batch.
    pub n_steps: usize,
    /// The update.
    pub step: TrpoStep,
}

/// Trains `policy` on `environment` by `config.n_iterations` TRPO iterations (see the module
/// documentation), calling `on_iteration` after each, and returns the learning curve.
///
/// # Errors
/// [`Error::Training`] for a bad configuration or a baseline that cannot be fitted;
/// [`Error::Core`] if the environment rejects an action.
pub fn trpo<E>(
    environment: &E,
    policy: &mut GaussianMlp,
    config: &TrpoConfig,
    mut on_iteration: impl FnMut(&TrpoIteration),
) -> Result<Vec<TrpoIteration>>
where
    E: Environment,
    E::Observation: AsRef<[f64]>,
    E::Action: ContinuousAction,
{
    config.validate()?;
    let mut baseline =
        LinearFeatureBaseline::new(policy.observation_dim(), config.baseline.clone());
    let mut paths = Paths::new(config.n_paths);
    let mut batch = TrpoBatch::default();
    let mut workspace = MlpWorkspace::default();
    let mut curve = Vec::with_capacity(config.n_iterations);
    for iteration in 0..config.n_iterations {
        paths.sample(environment, policy, config.seed, iteration)?;
        let mean_return = paths.mean_return(environment.discount());
        paths.fill_batch(&baseline, config, &mut batch);
        standardise(&mut batch.advantages);
        paths.refit(&mut baseline)?;
        let step = trpo_update(policy, &batch, config, &mut workspace);
        let record = TrpoIteration {
            iteration,
            mean_return,
            n_steps: batch.len(),
            step,
        };
        on_iteration(&record);
        curve.push(record);
    }
    Ok(curve)
}

/// One iteration's paths and what the baseline reads from them, reused from one iteration to
/// the next.
struct Paths<O, A> {
    paths: Vec<Trajectory<O, A>>,
    /// Per path, the discounted returns-to-go (with the training γ): the baseline's targets.
    returns: Vec<Vec<f64>>,
    /// Per path, its observations: the baseline's inputs.
    observations: Vec<Vec<O>>,
    /// One path's baseline predictions.
    predictions: Vec<f64>,
}

impl<O, A> Paths<O, A>
where
    O: AsRef<[f64]> + Clone + Send,
    A: ContinuousAction,
{
    fn new(n_paths: usize) -> Self {
        Self {
            paths: vec![Trajectory::new(); n_paths],
            returns: vec![Vec::new(); n_paths],
            observations: vec![Vec::new(); n_paths],
            predictions: Vec::new(),
        }
    }

    /// Samples the paths from `policy` in parallel, path j of `iteration` with its own
    /// generator `rng_for(seed, &[ROLLOUT_STREAM, iteration, j])`.
    fn sample<E>(
        &mut self,
        environment: &E,
        policy: &GaussianMlp,
        seed: u64,
        iteration: usize,
    ) -> Result<()>
    where
        E: Environment<Observation = O, Action = A>,
    {
        self.paths.par_iter_mut().enumerate().try_for_each_init(
            MlpWorkspace::default,
            |workspace, (j, path)| {
                let mut rng = rng_for(seed, &[ROLLOUT_STREAM, iteration as u64, j as u64]);
                rollout_into(environment, policy, &mut rng, workspace, path)
            },
        )?;
        Ok(())
    }

    /// The mean return of the paths with the environment's own discount.
    fn mean_return(&self, discount: f64) -> f64 {
        let mut total = 0.0;
        for path in &self.paths {
            total += path.discounted_return(discount);
        }
        total / self.paths.len() as f64
    }

    /// Flattens the paths into `batch` path by path, with their GAE advantages on the
    /// baseline's predictions (not yet standardised), and keeps each path's observations and
    /// returns-to-go for the baseline's refit.
    fn fill_batch(
        &mut self,
        baseline: &LinearFeatureBaseline,
        config: &TrpoConfig,
        batch: &mut TrpoBatch<O, A>,
    ) {
        batch.observations.clear();
        batch.actions.clear();
        batch.advantages.clear();
        for ((path, to_go), observations) in self
            .paths
            .iter()
            .zip(&mut self.returns)
            .zip(&mut self.observations)
        {
            observations.clear();
            observations.extend(path.steps.iter().map(|s| s.observation.clone()));
            path.returns_to_go_into(config.discount, to_go);
            self.predictions.clear();
            self.predictions.resize(path.len(), 0.0);
            baseline.predict(observations, &mut self.predictions);
            let start = batch.advantages.len();
            batch.advantages.resize(start + path.len(), 0.0);
            gae_advantages(
                path,
                &self.predictions,
                config.discount,
                config.gae_lambda,
                &mut batch.advantages[start..],
            );
            batch.observations.extend_from_slice(observations);
            batch
                .actions
                .extend(path.steps.iter().map(|s| s.action.clone()));
        }
    }

    /// Refits the baseline to the paths' returns-to-go.
    fn refit(&self, baseline: &mut LinearFeatureBaseline) -> Result<()> {
        baseline.fit(
            self.observations
                .iter()
                .zip(&self.returns)
                .map(|(o, r)| (o.as_slice(), r.as_slice())),
        )
    }
}

/// GAE: δ_t = r_t + γ b_{t+1} − b_t with b_T = 0, and A_t = Σ_k (γλ)^k δ_{t+k}, computed
/// backwards into `advantages` (one per step).
fn gae_advantages<O, A>(
    path: &Trajectory<O, A>,
    predictions: &[f64],
    discount: f64,
    lambda: f64,
    advantages: &mut [f64],
) {
    let len = path.len();
    let mut running = 0.0;
    for t in (0..len).rev() {
        let next = if t + 1 < len { predictions[t + 1] } else { 0.0 };
        let delta = path.steps[t].reward + discount * next - predictions[t];
        running = delta + discount * lambda * running;
        advantages[t] = running;
    }
}

/// x ← (x − mean) / (std + 1e-8), std the population standard deviation (rllab's
/// `center_advantages`).
fn standardise(values: &mut [f64]) {
    if values.is_empty() {
        return;
    }
    let n = values.len() as f64;
    let mean = values.iter().sum::<f64>() / n;
    let variance = values.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / n;
    let scale = 1.0 / (variance.sqrt() + 1e-8);
    for v in values {
        *v = (*v - mean) * scale;
    }
}

#[cfg(test)]
mod tests {
    //! One TRPO update on a fixed batch: the accepted step's KL and surrogate recomputed here
    //! from log-densities, and forced bad steps rejected with the parameters unchanged.

    use ope_core::seeding::rng_for;
    use rand::RngExt;
    use rand_distr::StandardNormal;

    use super::*;

    /// A fixed batch of 400 steps: observations and actions drawn from the policy itself with a
    /// fixed seed, and advantages that reward actions above the mean (a − μ(o) > 0), so the
    /// surrogate can be improved by moving the mean up.
    fn fixed_batch(policy: &GaussianMlp) -> TrpoBatch<[f64; 3], [f64; 1]> {
        let mut rng = rng_for(11, &[0]);
        let mut workspace = MlpWorkspace::default();
        let mut batch = TrpoBatch::default();
        for _ in 0..400 {
            let observation: [f64; 3] = std::array::from_fn(|_| rng.sample(StandardNormal));
            let (action, _): ([f64; 1], f64) =
                policy.sample(&observation, &mut rng, &mut workspace);
            let mut mean = [0.0];
            policy.mean_batch(&[observation], &mut mean, &mut workspace);
            batch.observations.push(observation);
            batch.actions.push(action);
            batch.advantages.push(action[0] - mean[0]);
        }
        batch
    }

    /// L(θ) recomputed from single-sample log-densities and the standard library's exp.
    fn surrogate_by_hand(
        policy: &GaussianMlp,
        old: &GaussianMlp,
        batch: &TrpoBatch<[f64; 3], [f64; 1]>,
    ) -> f64 {
        let (mut ws_new, mut ws_old) = (MlpWorkspace::default(), MlpWorkspace::default());
        let total: f64 = (0..batch.len())
            .map(|i| {
                let (o, a) = (&batch.observations[i], &batch.actions[i]);
                let ratio =
                    (policy.log_prob(o, a, &mut ws_new) - old.log_prob(o, a, &mut ws_old)).exp();
                ratio * batch.advantages[i]
            })
            .sum();
        total / batch.len() as f64
    }

    /// The mean KL(old ‖ new) recomputed observation by observation from the closed form for
    /// one-dimensional Gaussians, KL = ln(σ'/σ) + (σ² + (μ − μ')²) / (2σ'²) − ½.
    fn kl_by_hand(
        old: &GaussianMlp,
        new: &GaussianMlp,
        batch: &TrpoBatch<[f64; 3], [f64; 1]>,
    ) -> f64 {
        let (mut ws_old, mut ws_new) = (MlpWorkspace::default(), MlpWorkspace::default());
        let (s, s_new) = (old.std()[0], new.std()[0]);
        let total: f64 = batch
            .observations
            .iter()
            .map(|o| {
                let (mut m, mut m_new) = ([0.0], [0.0]);
                old.mean_batch(std::slice::from_ref(o), &mut m, &mut ws_old);
                new.mean_batch(std::slice::from_ref(o), &mut m_new, &mut ws_new);
                (s_new / s).ln() + (s * s + (m[0] - m_new[0]).powi(2)) / (2.0 * s_new * s_new) - 0.5
            })
            .sum();
        total / batch.len() as f64
    }

    #[test]
    fn one_trpo_update_respects_the_trust_region_and_improves_the_surrogate() {
        let mut policy = initial_policy(3, 1, 5).unwrap();
        let old = policy.clone();
        let batch = fixed_batch(&policy);
        let config = TrpoConfig::default();
        let mut workspace = MlpWorkspace::default();
        let step = trpo_update(&mut policy, &batch, &config, &mut workspace);
        assert!(step.accepted, "{step:?}");
        assert_ne!(policy.parameters(), old.parameters());
        // The reported numbers are the ones recomputed here, and satisfy the acceptance test.
        let kl = kl_by_hand(&old, &policy, &batch);
        assert!((kl - step.kl).abs() < 1e-12, "{kl} vs {}", step.kl);
        assert!(kl <= config.max_kl && kl > 0.0, "KL {kl}");
        let before = surrogate_by_hand(&old, &old, &batch);
        let after = surrogate_by_hand(&policy, &old, &batch);
        assert!((before - step.surrogate_before).abs() < 1e-12);
        assert!((after - step.surrogate_after).abs() < 1e-12);
        assert!(after > before, "surrogate {before} → {after}");
        // The step is a scaled natural-gradient step: θ_new − θ_old = fraction · full step.
        let full_step = natural_gradient_step(&old, &batch, &config, &mut MlpWorkspace::default());
        for ((new, old), s) in policy
            .parameters()
            .iter()
            .zip(old.parameters())
            .zip(&full_step)
        {
            assert!((new - old - step.step_fraction * s).abs() <= 1e-12 * (1.0 + s.abs()));
        }
    }

    #[test]
    fn a_bad_step_is_rejected_and_the_parameters_are_unchanged() {
        let old = initial_policy(3, 1, 5).unwrap();
        let batch = fixed_batch(&old);
        let config = TrpoConfig::default();
        let mut workspace = MlpWorkspace::default();
        // Against the natural gradient: the surrogate falls for every step size along it, since
        // even the smallest try (0.8^14 ≈ 4% of the full step) is a first-order descent.
        let bad_step: Vec<f64> = natural_gradient_step(&old, &batch, &config, &mut workspace)
            .iter()
            .map(|s| -s)
            .collect();
        let mut policy = old.clone();
        let step = line_search(
            &mut policy,
            &old,
            &batch,
            &bad_step,
            &config,
            &mut workspace,
        );
        assert!(!step.accepted);
        assert_eq!(step.n_tries, config.max_backtracks);
        let bits = |p: &GaussianMlp| {
            p.parameters()
                .iter()
                .map(|x| x.to_bits())
                .collect::<Vec<_>>()
        };
        assert_eq!(bits(&policy), bits(&old));

        // A step far outside the trust region: the surrogate may improve, but the KL bound fails
        // at every try (the smallest try is 0.8^14 · 1000 ≈ 44 times the natural step).
        let huge_step: Vec<f64> = natural_gradient_step(&old, &batch, &config, &mut workspace)
            .iter()
            .map(|s| 1000.0 * s)
            .collect();
        let step = line_search(
            &mut policy,
            &old,
            &batch,
            &huge_step,
            &config,
            &mut workspace,
        );
        assert!(!step.accepted);
        assert_eq!(bits(&policy), bits(&old));
    }
}
