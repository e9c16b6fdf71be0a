//! Update rules: how BPG turns the MSE-gradient estimate ĝ of a batch into the next behavior
//! policy.
//!
//! - [`Sgd`], the paper's rule: θ ← θ − α ĝ, with an optional bound on the step's KL (a step
//!   over the bound is halved until it fits, or refused).
//! - [`NaturalGradient`]: a step along the natural gradient F⁻¹ĝ (F the behavior policy's
//!   Fisher information on the batch's states, by conjugate gradient on Fisher-vector
//!   products), scaled so that its predicted KL ½ΔᵀFΔ equals a trust-region radius δ, then
//!   shrunk until the sample KL between the old and the new behavior policy is at most
//!   `kl_tolerance · δ`. The radius is fixed, or set from the batch itself
//!   ([`TrustRadius::Automatic`]).
//!
//! Why the natural rule: the MSE of IS rises steeply in KL. A step of per-state KL δ adds about
//! 2·E\[IS²\]·T̄·δ to the per-trajectory MSE (T̄ the mean trajectory length), so on a neural
//! policy a Euclidean step either barely moves or leaves the narrow valley at once. A step of
//! fixed KL follows the valley whatever the parameterisation, and the automatic radius
//! δ = κ·Var̂(OPE) / (2·mean(OPE²)·T̄) bounds each step's cost to about κ of the current
//! variance (SPEC §3). The automatic radius is also scale-free: multiplying every reward by c
//! multiplies ĝ by c² and leaves δ and the step unchanged, where plain descent's α would have to
//! follow 1/c². That is why it is the default on every policy class: a user's table with rewards
//! of 0 and 1 moves at once, without a step size tuned to its reward scale (SPEC §3.4).
//!
//! A rule is a plug-in of [`crate::Bpg`]: implement [`UpdateRule`] for a new one and pass it to
//! [`crate::Bpg::with_update_rule`]. Rules never see the estimator; [`UpdateConfig`] is the
//! serialisable description of the built-in ones.

use ope_core::DifferentiablePolicy;
use ope_core::linalg::{ConjugateGradient, dot};
use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// What an update rule sees of an iteration.
pub struct UpdateInput<'a, O> {
    /// ĝ, the estimate of ∇θ MSE at the current behavior parameters.
    pub gradient: &'a [f64],
    /// States of the batch, evenly spaced through it (every step, or at most
    /// [`UpdateRule::wanted_states`]): the Fisher matrix and the step's sample KL are
    /// averaged over them.
    pub states: &'a [O],
    /// The batch's estimates, for a radius that adapts to them.
    pub batch: BatchSummary,
}

/// The statistics of a batch's estimates OPE(H_j) that a rule may use.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BatchSummary {
    /// k, the trajectories of the batch.
    pub n_trajectories: usize,
    /// Their environment steps.
    pub n_steps: usize,
    /// (1/k) Σ_j OPE_j.
    pub mean: f64,
    /// The sample variance (1/(k−1)) Σ_j (OPE_j − mean)² (0 for k < 2).
    pub variance: f64,
    /// (1/k) Σ_j OPE_j², the estimate of E\[OPE²\].
    pub uncentered_variance: f64,
}

impl BatchSummary {
    /// The summary of a batch's estimates `values`, whose trajectories took `n_steps` steps.
    pub fn new(values: &[f64], n_steps: usize) -> Self {
        let k = values.len();
        let summary = ope_core::stats::Summary::of(values);
        let mean = summary.map_or(0.0, |s| s.mean);
        let variance = summary.and_then(|s| s.sample_variance).unwrap_or(0.0);
        Self {
            n_trajectories: k,
            n_steps,
            mean,
            variance,
            uncentered_variance: values.iter().map(|v| v * v).sum::<f64>() / k.max(1) as f64,
        }
    }

    /// T̄, the mean trajectory length.
    pub fn mean_length(&self) -> f64 {
        self.n_steps as f64 / self.n_trajectories.max(1) as f64
    }
}

/// Why a rule left the behavior policy unchanged.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Refusal {
    /// The gradient, or the step, has a non-finite entry (an overflow; the step size far too
    /// large?).
    NonFinite,
    /// The new behavior policy would give an action of the evaluation policy (numerically) zero
    /// probability.
    SupportLost,
    /// Even the smallest step tried exceeded the rule's KL bound.
    StepTooLarge,
    /// The step has no direction: a zero gradient, no positive curvature along the natural
    /// direction, or a zero radius (every estimate of the batch equal).
    NoStep,
}

impl std::fmt::Display for Refusal {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Refusal::NonFinite => "the step would make a parameter non-finite",
            Refusal::SupportLost => {
                "the step would give an action of the evaluation policy (numerically) zero \
                 probability"
            }
            Refusal::StepTooLarge => "every step tried exceeded the KL bound",
            Refusal::NoStep => "there was no step to take (no gradient, curvature or radius)",
        })
    }
}

/// What a rule did in one iteration.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StepReport {
    /// `None` when the step was applied; the reason otherwise (the policy is then unchanged).
    pub refusal: Option<Refusal>,
    /// The sample mean KL(π_old ‖ π_new) over the input's states of the step applied (of the
    /// last step tried when refused); `None` when the policy class has no closed-form KL or no
    /// step was tried.
    pub kl: Option<f64>,
    /// The trust-region radius δ of the step (the natural rule).
    pub radius: Option<f64>,
    /// The multiplier of the step direction finally used: α for [`Sgd`] (after halvings), the
    /// scale s of Δ = −s·F⁻¹ĝ for [`NaturalGradient`].
    pub step_scale: f64,
    /// How many times the step was shrunk.
    pub backtracks: usize,
}

impl StepReport {
    fn refused(refusal: Refusal) -> Self {
        Self {
            refusal: Some(refusal),
            kl: None,
            radius: None,
            step_scale: 0.0,
            backtracks: 0,
        }
    }
}

/// An update rule of BPG: moves the behavior policy given the MSE-gradient estimate.
pub trait UpdateRule<O, A, P>: Send
where
    P: DifferentiablePolicy<O, A>,
{
    /// The rule's name as on the command line (`"sgd"`, `"natural"`).
    fn name(&self) -> &'static str;

    /// How many states of the batch [`UpdateInput::states`] should hold, evenly spaced through
    /// it; `usize::MAX` for every step of the batch.
    fn wanted_states(&self) -> usize;

    /// Moves `behavior` from θ_i to θ_{i+1}; leaves it exactly as it was when the step is
    /// refused. `workspace` is scratch memory of `behavior`'s class.
    ///
    /// # Errors
    /// When the rule cannot work with the policy class at all (the natural rule on a policy
    /// without a Fisher-vector product); a refused step is not an error.
    fn step(
        &mut self,
        behavior: &mut P,
        input: &UpdateInput<'_, O>,
        workspace: &mut P::Workspace,
    ) -> Result<StepReport>;
}

/// The built-in rules and their settings, as recorded with results.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "rule", rename_all = "snake_case")]
pub enum UpdateConfig {
    /// [`Sgd`].
    Sgd(SgdConfig),
    /// [`NaturalGradient`].
    Natural(NaturalConfig),
}

impl UpdateConfig {
    /// Plain gradient descent at step size α, with [`SgdConfig::default`]'s KL bound.
    pub fn sgd(step_size: f64) -> Self {
        UpdateConfig::Sgd(SgdConfig {
            step_size,
            ..SgdConfig::default()
        })
    }

    /// The natural rule with the automatic radius δ = κ·Var̂/(2·mean(OPE²)·T̄).
    pub fn natural_automatic(kappa: f64) -> Self {
        UpdateConfig::Natural(NaturalConfig {
            radius: TrustRadius::Automatic { kappa },
            ..NaturalConfig::default()
        })
    }

    /// The natural rule with a fixed radius δ.
    pub fn natural_fixed(kl: f64) -> Self {
        UpdateConfig::Natural(NaturalConfig {
            radius: TrustRadius::Fixed { kl },
            ..NaturalConfig::default()
        })
    }

    /// The rule's name (`"sgd"`, `"natural"`).
    pub fn name(&self) -> &'static str {
        match self {
            UpdateConfig::Sgd(_) => "sgd",
            UpdateConfig::Natural(_) => "natural",
        }
    }

    /// Checks the settings once, before a run.
    ///
    /// # Errors
    /// [`Error::InvalidConfig`] naming the bad setting.
    pub fn validate(&self) -> Result<()> {
        match self {
            UpdateConfig::Sgd(config) => config.validate(),
            UpdateConfig::Natural(config) => config.validate(),
        }
    }

    /// The rule these settings describe, for policies of class `P`.
    ///
    /// # Errors
    /// As [`UpdateConfig::validate`].
    pub fn build<O, A, P>(&self) -> Result<Box<dyn UpdateRule<O, A, P>>>
    where
        P: DifferentiablePolicy<O, A> + Clone + 'static,
        O: 'static,
        A: 'static,
    {
        self.validate()?;
        Ok(match *self {
            UpdateConfig::Sgd(config) => Box::new(Sgd::new(config)?),
            UpdateConfig::Natural(config) => Box::new(NaturalGradient::new(config)?),
        })
    }
}

impl std::fmt::Display for UpdateConfig {
    /// `sgd(α=1e-4)`, `natural(κ=0.01)`, `natural(δ=1e-5)`.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            UpdateConfig::Sgd(config) => write!(f, "sgd(α={:e})", config.step_size),
            UpdateConfig::Natural(NaturalConfig {
                radius: TrustRadius::Automatic { kappa },
                ..
            }) => write!(f, "natural(κ={})", ope_core::stats::compact(*kappa)),
            UpdateConfig::Natural(NaturalConfig {
                radius: TrustRadius::Fixed { kl },
                ..
            }) => write!(f, "natural(δ={kl:e})"),
        }
    }
}

fn invalid(name: &'static str, reason: String) -> Error {
    Error::InvalidConfig { name, reason }
}

fn check_positive(name: &'static str, value: f64) -> Result<()> {
    if value.is_finite() && value > 0.0 {
        Ok(())
    } else {
        Err(invalid(
            name,
            format!("must be finite and positive, got {value}"),
        ))
    }
}

/// The settings of [`Sgd`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SgdConfig {
    /// α in θ_{i+1} = θ_i − α ĝ_i. The paper sweeps {1e-2, …, 1e-6}.
    pub step_size: f64,
    /// The largest sample KL(π_old ‖ π_new) a step may have, over the batch's states; a larger
    /// step is halved until it fits (at most `max_halvings` times) or refused. `None`: no bound.
    pub max_step_kl: Option<f64>,
    /// How many times a step over the bound is halved before it is refused.
    pub max_halvings: usize,
    /// How many states of the batch the KL is measured on.
    pub monitored_states: usize,
}

impl Default for SgdConfig {
    /// α = 1e-4; steps bounded at a KL of 0.1 per state (healthy BPG runs take steps of KL below
    /// 10⁻³; a step of 0.1 already multiplies E\[IS²\] several times over), halved at most 20
    /// times, on 256 states.
    fn default() -> Self {
        Self {
            step_size: 1e-4,
            max_step_kl: Some(0.1),
            max_halvings: 20,
            monitored_states: 256,
        }
    }
}

impl SgdConfig {
    fn validate(&self) -> Result<()> {
        check_positive("step_size", self.step_size)?;
        if let Some(bound) = self.max_step_kl {
            check_positive("max_step_kl", bound)?;
        }
        if self.monitored_states == 0 {
            return Err(invalid(
                "monitored_states",
                "must be at least 1 to measure a step's KL".into(),
            ));
        }
        Ok(())
    }
}

/// How the natural rule chooses its trust-region radius δ (a per-state KL).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum TrustRadius {
    /// A fixed δ.
    Fixed {
        /// δ, the mean per-state KL of every step.
        kl: f64,
    },
    /// δ = κ · Var̂(OPE) / (2 · mean(OPE²) · T̄) from the current batch: a step of KL δ costs
    /// about 2·E\[OPE²\]·T̄·δ of per-trajectory MSE, so each step costs about κ of the batch's
    /// variance.
    Automatic {
        /// κ, the share of the current variance one step may cost.
        kappa: f64,
    },
}

impl TrustRadius {
    /// δ for a batch; 0 when the batch has no variance (or no steps).
    pub fn radius(&self, batch: &BatchSummary) -> f64 {
        match *self {
            TrustRadius::Fixed { kl } => kl,
            TrustRadius::Automatic { kappa } => {
                let denominator = 2.0 * batch.uncentered_variance * batch.mean_length();
                if denominator > 0.0 && denominator.is_finite() {
                    kappa * batch.variance / denominator
                } else {
                    0.0
                }
            }
        }
    }
}

/// κ of the default automatic radius: chosen by measurement on the 2×32 Gaussian MLPs of
/// cart-pole swing-up and acrobot (SPEC §3.4). Per-trajectory MSE / MC over 20 trials × 30
/// iterations × 500 trajectories: cart-pole 0.878, 0.874, 0.871 at κ = 0.003, 0.005, 0.01;
/// acrobot 0.972, 0.974, 0.979 — and 1.013 at κ = 0.03. It is kept on the softmax tables (the
/// gridworlds, FrozenLake): of κ = 0.005, 0.01, 0.02, 0.05, the larger ones help only the nearly
/// deterministic π2, and from 0.02 on make FrozenLake, whose rewards are 0 and 1, worse than MC.
pub const DEFAULT_KAPPA: f64 = 0.005;

/// How many states of a batch define the Fisher matrix and the step's KL in
/// [`NaturalConfig::sampled`], the continuous domains' natural rule: 2,500, evenly spaced.
pub const SAMPLED_FISHER_STATES: usize = 2500;

/// The settings of [`NaturalGradient`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct NaturalConfig {
    /// The trust-region radius δ.
    pub radius: TrustRadius,
    /// Conjugate-gradient iterations for F x = ĝ.
    pub cg_iterations: usize,
    /// λ in (F + λI) x = ĝ: keeps the solve well posed where the batch says nothing about a
    /// direction (unvisited states, flat directions of the softmax).
    pub damping: f64,
    /// The states of the batch that define F and the step's KL: `None`, the default, takes
    /// every step of the batch; `Some(n)` at most n of them, evenly spaced
    /// ([`crate::collect::Collector::monitored_observations`]).
    ///
    /// A subsample saves time where each Fisher-vector product costs a forward and a backward
    /// pass per state (the continuous domains take [`SAMPLED_FISHER_STATES`]), but an evenly
    /// spaced one can alias with the batch: when every trajectory has the same length and the
    /// stride divides it, whole time steps are never sampled. A state visited only at such a
    /// time step then has no curvature in F, its step is ĝ/λ, and the KL check never sees it
    /// (SPEC §3.4: this collapsed BPG on the 4x4 gridworld's π2). A softmax table's products
    /// cost O(A) per step, so tables use every step.
    pub max_fisher_states: Option<usize>,
    /// A step is accepted when its sample KL is at most `kl_tolerance · δ`.
    pub kl_tolerance: f64,
    /// Each refused try multiplies the step by this.
    pub backtrack_ratio: f64,
    /// Tries after the first before the step is refused.
    pub max_backtracks: usize,
}

impl Default for NaturalConfig {
    /// κ = [`DEFAULT_KAPPA`] (automatic radius), 10 conjugate-gradient iterations, damping
    /// 1e-3, every step of the batch for F and the KL, KL tolerance 1.5, backtracking by halves
    /// at most 10 times (SPEC §3.2). For a neural policy on long batches,
    /// [`NaturalConfig::sampled`] is the faster choice of the continuous domains.
    fn default() -> Self {
        Self {
            radius: TrustRadius::Automatic {
                kappa: DEFAULT_KAPPA,
            },
            cg_iterations: 10,
            damping: 1e-3,
            max_fisher_states: None,
            kl_tolerance: 1.5,
            backtrack_ratio: 0.5,
            max_backtracks: 10,
        }
    }
}

impl NaturalConfig {
    /// The defaults with F and the KL on at most [`SAMPLED_FISHER_STATES`] states of the batch,
    /// evenly spaced: the natural rule of the continuous domains' Gaussian MLPs, whose
    /// Fisher-vector products cost a forward and a backward pass per state (SPEC §3.4).
    pub fn sampled() -> Self {
        Self {
            max_fisher_states: Some(SAMPLED_FISHER_STATES),
            ..Self::default()
        }
    }

    fn validate(&self) -> Result<()> {
        match self.radius {
            TrustRadius::Fixed { kl } => check_positive("kl_radius", kl)?,
            TrustRadius::Automatic { kappa } => check_positive("kappa", kappa)?,
        }
        if self.cg_iterations == 0 {
            return Err(invalid("cg_iterations", "must be at least 1".into()));
        }
        if !(self.damping.is_finite() && self.damping >= 0.0) {
            return Err(invalid(
                "damping",
                format!("must be finite and non-negative, got {}", self.damping),
            ));
        }
        if self.max_fisher_states == Some(0) {
            return Err(invalid(
                "max_fisher_states",
                "must be at least 1 (or none: every step of the batch)".into(),
            ));
        }
        if !(self.kl_tolerance.is_finite() && self.kl_tolerance >= 1.0) {
            return Err(invalid(
                "kl_tolerance",
                format!("must be finite and at least 1, got {}", self.kl_tolerance),
            ));
        }
        if !(self.backtrack_ratio > 0.0 && self.backtrack_ratio < 1.0) {
            return Err(invalid(
                "backtrack_ratio",
                format!("must lie in (0, 1), got {}", self.backtrack_ratio),
            ));
        }
        Ok(())
    }
}

/// Tries θ − s·direction for s = `scale`, `scale`·ratio, … (`max_shrinks` shrinks at most) until
/// the sample KL(π_old ‖ π_new) over `states` is at most `bound` (any step is accepted when
/// `bound` is `None`); leaves `behavior` at the accepted step, or as it was when none is.
#[allow(clippy::too_many_arguments)]
fn shrink_until_within<O, A, P>(
    behavior: &mut P,
    old: &P,
    direction: &[f64],
    mut scale: f64,
    ratio: f64,
    max_shrinks: usize,
    bound: Option<f64>,
    states: &[O],
    proposal: &mut Vec<f64>,
    workspace: &mut P::Workspace,
) -> Result<StepReport>
where
    P: DifferentiablePolicy<O, A>,
{
    let mut last_kl = None;
    for shrinks in 0..=max_shrinks {
        proposal.clear();
        proposal.extend(
            old.parameters()
                .iter()
                .zip(direction)
                .map(|(theta, d)| theta - scale * d),
        );
        if proposal.iter().any(|p| !p.is_finite()) {
            return Ok(StepReport::refused(Refusal::NonFinite));
        }
        if behavior.set_parameters(proposal).is_err() {
            // A parameterisation that refuses the values (e.g. a log σ out of range) is a step
            // too large.
            last_kl = Some(f64::INFINITY);
            scale *= ratio;
            continue;
        }
        let kl = (!states.is_empty())
            .then(|| old.kl_divergence_sum(behavior, states, workspace))
            .flatten()
            .map(|sum| sum / states.len() as f64);
        let within = match (bound, kl) {
            (None, _) => true,
            (Some(bound), Some(kl)) => kl <= bound,
            // Without a closed-form KL a bound cannot be checked: the step is taken.
            (Some(_), None) => true,
        };
        if within {
            return Ok(StepReport {
                refusal: None,
                kl,
                radius: None,
                step_scale: scale,
                backtracks: shrinks,
            });
        }
        last_kl = kl;
        scale *= ratio;
    }
    behavior.set_parameters(old.parameters())?;
    Ok(StepReport {
        refusal: Some(Refusal::StepTooLarge),
        kl: last_kl,
        radius: None,
        step_scale: 0.0,
        backtracks: max_shrinks,
    })
}

/// Plain gradient descent, θ ← θ − α ĝ, with an optional bound on the step's KL.
#[derive(Debug, Clone)]
pub struct Sgd<P> {
    config: SgdConfig,
    old: Option<P>,
    proposal: Vec<f64>,
}

impl<P> Sgd<P> {
    /// The rule with `config`.
    ///
    /// # Errors
    /// [`Error::InvalidConfig`] for a non-positive step size or bound.
    pub fn new(config: SgdConfig) -> Result<Self> {
        config.validate()?;
        Ok(Self {
            config,
            old: None,
            proposal: Vec::new(),
        })
    }
}

impl<O, A, P> UpdateRule<O, A, P> for Sgd<P>
where
    P: DifferentiablePolicy<O, A> + Clone,
{
    fn name(&self) -> &'static str {
        "sgd"
    }

    fn wanted_states(&self) -> usize {
        self.config.monitored_states
    }

    fn step(
        &mut self,
        behavior: &mut P,
        input: &UpdateInput<'_, O>,
        workspace: &mut P::Workspace,
    ) -> Result<StepReport> {
        if input.gradient.iter().any(|g| !g.is_finite()) {
            return Ok(StepReport::refused(Refusal::NonFinite));
        }
        let old = keep_old(&mut self.old, behavior);
        shrink_until_within(
            behavior,
            old,
            input.gradient,
            self.config.step_size,
            0.5,
            if self.config.max_step_kl.is_some() {
                self.config.max_halvings
            } else {
                0
            },
            self.config.max_step_kl,
            input.states,
            &mut self.proposal,
            workspace,
        )
    }
}

/// A copy of `behavior` in `slot`, reusing its buffers when the class allows.
fn keep_old<'s, P: Clone>(slot: &'s mut Option<P>, behavior: &P) -> &'s P {
    match slot {
        Some(old) => old.clone_from(behavior),
        None => *slot = Some(behavior.clone()),
    }
    slot.as_ref().expect("just set")
}

/// The natural-gradient trust-region step described in the [module documentation](self).
#[derive(Debug, Clone)]
pub struct NaturalGradient<P> {
    config: NaturalConfig,
    old: Option<P>,
    solver: ConjugateGradient,
    fisher_direction: Vec<f64>,
    direction: Vec<f64>,
    proposal: Vec<f64>,
}

impl<P> NaturalGradient<P> {
    /// The rule with `config`.
    ///
    /// # Errors
    /// [`Error::InvalidConfig`] naming a bad setting.
    pub fn new(config: NaturalConfig) -> Result<Self> {
        config.validate()?;
        Ok(Self {
            config,
            old: None,
            solver: ConjugateGradient::default(),
            fisher_direction: Vec::new(),
            direction: Vec::new(),
            proposal: Vec::new(),
        })
    }
}

impl<O, A, P> UpdateRule<O, A, P> for NaturalGradient<P>
where
    P: DifferentiablePolicy<O, A> + Clone,
{
    fn name(&self) -> &'static str {
        "natural"
    }

    fn wanted_states(&self) -> usize {
        // usize::MAX: every step of the batch.
        self.config.max_fisher_states.unwrap_or(usize::MAX)
    }

    fn step(
        &mut self,
        behavior: &mut P,
        input: &UpdateInput<'_, O>,
        workspace: &mut P::Workspace,
    ) -> Result<StepReport> {
        let gradient = input.gradient;
        if gradient.iter().any(|g| !g.is_finite()) {
            return Ok(StepReport::refused(Refusal::NonFinite));
        }
        let radius = self.config.radius.radius(&input.batch);
        if !(radius > 0.0 && radius.is_finite())
            || input.states.is_empty()
            || gradient.iter().all(|&g| g == 0.0)
        {
            return Ok(StepReport::refused(Refusal::NoStep));
        }
        let n = gradient.len();
        self.fisher_direction.resize(n, 0.0);
        // x ≈ (F + λI)⁻¹ ĝ by conjugate gradient on Fisher-vector products.
        let damping = self.config.damping;
        let mut supported = true;
        let direction = self.solver.solve(
            |v, out| {
                supported &= behavior
                    .fisher_vector_product(input.states, v, out, workspace)
                    .is_some();
                for (o, x) in out.iter_mut().zip(v) {
                    *o += damping * x;
                }
            },
            gradient,
            self.config.cg_iterations,
            0.0,
        );
        if !supported {
            return Err(invalid(
                "update",
                "the natural rule needs a policy class with a Fisher-vector product \
                 (DifferentiablePolicy::fisher_vector_product); use sgd"
                    .into(),
            ));
        }
        self.direction.clear();
        self.direction.extend_from_slice(direction);
        // The predicted KL of Δ = −s x is ½ s² xᵀF x; s makes it δ.
        behavior.fisher_vector_product(
            input.states,
            &self.direction,
            &mut self.fisher_direction,
            workspace,
        );
        let curvature = dot(&self.direction, &self.fisher_direction);
        if !(curvature > 0.0 && curvature.is_finite()) {
            return Ok(StepReport::refused(Refusal::NoStep));
        }
        let scale = (2.0 * radius / curvature).sqrt();
        let old = keep_old(&mut self.old, behavior);
        let mut report = shrink_until_within(
            behavior,
            old,
            &self.direction,
            scale,
            self.config.backtrack_ratio,
            self.config.max_backtracks,
            Some(self.config.kl_tolerance * radius),
            input.states,
            &mut self.proposal,
            workspace,
        )?;
        report.radius = Some(radius);
        Ok(report)
    }
}
