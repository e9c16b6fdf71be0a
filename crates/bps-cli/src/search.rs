//! One run of a behavior-search method on a domain: the methods as data ([`MethodKind`]),
//! their default settings per domain, and [`run_search`], which `bps bpg` and every trial of
//! the workspace's `cargo xtask reproduce` execute.

use std::sync::atomic::AtomicBool;

use anyhow::Result;
use bps::{
    AdaptiveDesign, BehaviorSearch, Bpg, BpgConfig, BpgEstimator, DesignSource, Executor, OnPolicy,
    OracleCem, OracleCemConfig, Problem, UpdateConfig,
};
use ope_core::{DifferentiablePolicy, Environment, TimeIndexed};
use ope_envs::TabularMdp;
use ope_models::{
    MaximumLikelihoodConfig, MaximumLikelihoodModel, RidgeActionValueModel, RidgeStateValueModel,
    ValueRegressionConfig,
};
use ope_policies::GaussianMlp;
use ope_policies::{SoftmaxTable, TimeDependentTable};
use serde::{Deserialize, Serialize};

use crate::domains::{Domain, Loaded};

/// SPEC §4: k = 100 trajectories per iteration on the gridworlds, 500 on the continuous tasks.
pub fn batch_size(domain: Domain) -> usize {
    if domain.is_tabular() { 100 } else { 500 }
}

/// How a method is run.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case")]
pub enum MethodKind {
    /// On-policy Monte Carlo.
    Mc,
    /// On-policy DR with the model of earlier batches ([`run_search`]).
    Dr {
        /// M, initial states drawn per trajectory for the start-state control variate
        /// ([`bps::collect::InitialStateDraws`]); 0 = off.
        #[serde(default, skip_serializing_if = "is_zero")]
        initial_state_draws: usize,
        /// The value model on a continuous domain; `None` on the gridworlds (the
        /// maximum-likelihood MDP model), and read as the state-value model on a continuous
        /// domain (what DR used before the field existed).
        #[serde(default, skip_serializing_if = "Option::is_none")]
        model: Option<ValueModelKind>,
    },
    /// BPG with IS.
    Bpg {
        /// The update rule and its settings.
        update: UpdateConfig,
    },
    /// BPG with PDIS.
    PdisBpg {
        /// The update rule and its settings.
        update: UpdateConfig,
    },
    /// BPG with DR and the model of earlier batches ([`run_search`]).
    DrBpg {
        /// The update rule and its settings.
        update: UpdateConfig,
        /// M, initial states drawn per trajectory for the start-state control variate
        /// ([`bps::collect::InitialStateDraws`]); 0 = off.
        #[serde(default, skip_serializing_if = "is_zero")]
        initial_state_draws: usize,
        /// The value model on a continuous domain; `None` on the gridworlds (the
        /// maximum-likelihood MDP model), and read as the state-value model on a continuous
        /// domain (what DR used before the field existed).
        #[serde(default, skip_serializing_if = "Option::is_none")]
        model: Option<ValueModelKind>,
    },
    /// Oracle-CEM with the default settings of `bps::OracleCemConfig`.
    OracleCem,
    /// The closed-form design on the maximum-likelihood model of earlier batches, with PDIS
    /// (`bps::AdaptiveDesign`, SPEC §3.13); tabular domains only.
    Design {
        /// ε: batches are collected with (1 − ε) μ* + ε πe.
        epsilon: f64,
    },
    /// The same with DR and the model's v̂, q̂.
    DrDesign {
        /// ε, as for `design`.
        epsilon: f64,
    },
    /// The design of the true MDP (an oracle, for reference), with PDIS.
    DesignExact {
        /// ε, as for `design`.
        epsilon: f64,
    },
}

impl MethodKind {
    /// The design settings of a design method; `None` for the others.
    pub fn design_config(&self) -> Option<bps::AdaptiveDesignConfig> {
        let with = |estimator, source, epsilon| bps::AdaptiveDesignConfig {
            estimator,
            source,
            epsilon,
            ..bps::AdaptiveDesignConfig::default()
        };
        use ope_core::Estimator::{Dr, Pdis};
        match *self {
            MethodKind::Design { epsilon } => Some(with(Pdis, DesignSource::Learned, epsilon)),
            MethodKind::DrDesign { epsilon } => Some(with(Dr, DesignSource::Learned, epsilon)),
            MethodKind::DesignExact { epsilon } => Some(with(Pdis, DesignSource::Exact, epsilon)),
            _ => None,
        }
    }
}

impl MethodKind {
    /// The continuous value model of a DR method, if it names one.
    pub fn value_model(&self) -> Option<ValueModelKind> {
        match *self {
            MethodKind::Dr { model, .. } | MethodKind::DrBpg { model, .. } => model,
            _ => None,
        }
    }
}

/// DR's value model on a continuous domain (SPEC §3.12): both are ridge regressions of the
/// returns-to-go of earlier batches on the same features of the observation and the steps left.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum ValueModelKind {
    /// v̂_k(s) alone, with q̂ := v̂ (`ope_models::RidgeStateValueModel`): the state-only DR
    /// estimator, which removes the variance the importance weights add but, on-policy, none
    /// of the return's (every ratio 1: it is Monte Carlo).
    State,
    /// q̂_k(s, a) with terms in He₁, He₂ of the action standardised under πe and
    /// v̂ = E_πe q̂ exactly (`ope_models::RidgeActionValueModel`): it also removes the variance
    /// due to πe's own action noise.
    Action,
}

impl ValueModelKind {
    /// The name on the command line and in the JSON output.
    pub fn name(self) -> &'static str {
        match self {
            ValueModelKind::State => "state",
            ValueModelKind::Action => "action",
        }
    }
}

/// DR's value model on a domain by default: the action-value model on the continuous domains
/// (chosen by measurement, SPEC §3.12); `None` on the gridworlds, whose maximum-likelihood MDP
/// model already gives q̂ for every action.
pub fn default_value_model(domain: Domain) -> Option<ValueModelKind> {
    (!domain.is_tabular()).then_some(ValueModelKind::Action)
}

// Serde's `skip_serializing_if` takes a reference.
#[allow(clippy::trivially_copy_pass_by_ref)]
fn is_zero(n: &usize) -> bool {
    *n == 0
}

/// M, the initial states DR draws per trajectory for its start-state control variate by
/// default (SPEC §3.12): 0 on the gridworlds, whose episodes all start in one cell (v̂(S₀) is
/// then a constant and the control variate changes nothing), 32 on the continuous domains,
/// where it adds Var(v̂(S₀))/32, about 2% of Monte Carlo's variance on cart-pole, for one v̂
/// evaluation per draw and no environment step.
pub fn default_initial_state_draws(domain: Domain) -> usize {
    if domain.is_tabular() { 0 } else { 32 }
}

/// BPG's step size α for an evaluation policy of a domain, in the comparison experiments and
/// as `bps bpg`'s default; `per_decision` for PDIS-BPG and DR-BPG, whose coefficients
/// are smaller than IS's. Chosen with the `step-size` sweep (IS-BPG, full profile: 100 trials ×
/// 200 iterations) and the exact oracle: on the 4x4 gridworld π1 is best at 1e-4 and diverges in
/// some trials at 1e-3, while π2 (nearly deterministic, so its scores are small) is best at
/// 1e-3. On the stochastic gridworld IS-BPG at 1e-4 loses support in some trials and diverges
/// in others within 300 iterations (a few large IS² coefficients), so it runs at 1e-5, the
/// sweep's best; PDIS-BPG and DR-BPG are stable at 1e-4 there. On cart-pole 1e-8 is the largest
/// that does not collapse the behavior policy; on acrobot even 1e-9 collapses it within 100
/// iterations, so it runs at 1e-10.
pub fn default_step_size(domain: Domain, policy: &str, per_decision: bool) -> f64 {
    match (domain, policy, per_decision) {
        (Domain::Gridworld, "pi2", _) => 1e-3,
        (Domain::StochasticGridworld, _, false) => 1e-5,
        (Domain::CartPoleSwingUp, _, _) => 1e-8,
        (Domain::Acrobot, _, _) => 1e-10,
        _ => 1e-4,
    }
}

/// BPG's update rule on a domain, in the comparison experiments and as `bps bpg`'s and
/// `bps.search`'s default, chosen by measurement (SPEC §3.4): the natural rule with the
/// automatic radius κ = [`bps::update::DEFAULT_KAPPA`] everywhere. It is scale-free, so it
/// needs no step size tuned to a domain's rewards.
///
/// - Softmax tables (the gridworlds, and a user's table): the Fisher matrix of every step of
///   the batch ([`bps::NaturalConfig::default`]). Against sgd at [`default_step_size`] it is
///   better on π1 and the stochastic grid, moves on FrozenLake where sgd's α = 1e-4 does not,
///   and never collapsed on π2 once the Fisher matrix covered every step.
/// - Gaussian MLPs (the continuous domains): 2,500 evenly spaced states of the batch
///   ([`bps::NaturalConfig::sampled`]), where every step size of plain descent either collapses
///   the behavior policy or barely moves it.
pub fn default_update(domain: Domain) -> UpdateConfig {
    UpdateConfig::Natural(default_natural(domain))
}

/// The natural rule's settings on a domain, which `--kappa` and `--kl-radius` change only in
/// the radius: every step of the batch for the Fisher matrix on the tabular domains,
/// [`bps::NaturalConfig::sampled`] on the continuous ones (SPEC §3.4).
pub fn default_natural(domain: Domain) -> bps::NaturalConfig {
    if domain.is_tabular() {
        bps::NaturalConfig::default()
    } else {
        bps::NaturalConfig::sampled()
    }
}

/// One run of a method: what `bps bpg` and every trial of `cargo xtask reproduce` execute.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RunSpec {
    /// The method and its step size.
    pub kind: MethodKind,
    /// Iterations.
    pub iterations: usize,
    /// k, trajectories per iteration.
    pub batch_size: usize,
    /// The run's seed.
    pub seed: u64,
}

/// Runs `spec` on `loaded`, showing every iteration's record to `observer`.
pub fn run_search(
    loaded: &Loaded,
    spec: &RunSpec,
    observer: &mut (dyn FnMut(&bps::IterationRecord) + Send),
) -> Result<bps::RunReport> {
    run_search_until(loaded, spec, observer, &AtomicBool::new(false))
}

/// [`run_search`], ended after the iteration during which `interrupt` is set
/// ([`Termination::Interrupted`](bps::Termination::Interrupted)).
pub fn run_search_until(
    loaded: &Loaded,
    spec: &RunSpec,
    observer: &mut (dyn FnMut(&bps::IterationRecord) + Send),
    interrupt: &AtomicBool,
) -> Result<bps::RunReport> {
    if spec.kind.design_config().is_some() {
        return match loaded {
            Loaded::Tabular { gridworld, policy } => run_design_until(
                gridworld,
                policy,
                spec,
                Some(gridworld.mdp()),
                observer,
                interrupt,
            ),
            _ => anyhow::bail!(design_needs_a_table()),
        };
    }
    match loaded {
        Loaded::Tabular { gridworld, policy } => {
            if let Some(kind) = spec.kind.value_model() {
                anyhow::bail!(
                    "the {} value model is for the continuous domains: on the gridworlds DR uses \
                     the maximum-likelihood model of the MDP, which already has an action value \
                     for every action",
                    kind.name()
                );
            }
            let model = || {
                MaximumLikelihoodModel::with_policy(
                    MaximumLikelihoodConfig::for_mdp(gridworld.mdp()),
                    policy,
                )
                .map(|m| Box::new(m) as _)
                .map_err(Into::into)
            };
            run_generic_until(gridworld, policy, spec, model, observer, interrupt)
        }
        Loaded::CartPole {
            environment,
            policy,
        } => run_generic_until(
            environment,
            policy,
            spec,
            || boxed_continuous_model(environment, policy, spec.kind.value_model()),
            observer,
            interrupt,
        ),
        Loaded::Acrobot {
            environment,
            policy,
        } => run_generic_until(
            environment,
            policy,
            spec,
            || boxed_continuous_model(environment, policy, spec.kind.value_model()),
            observer,
            interrupt,
        ),
    }
}

fn design_needs_a_table() -> String {
    "the design methods (design, dr-design, design-exact) need a tabular domain: states and \
     actions that are indices, a softmax-table evaluation policy"
        .into()
}

/// Runs a design method of `spec` (`design`, `dr-design`, `design-exact`) on a tabular
/// environment whose states and actions are indices, with the softmax-table evaluation policy
/// `policy`: in the time-indexed environment, with time-dependent behaviors. `design-exact`
/// needs the true `mdp`.
///
/// # Errors
/// A method that is not a design method, `design-exact` without an MDP, a policy that does not
/// fit, and the run's errors.
pub fn run_design<E>(
    environment: &E,
    policy: &SoftmaxTable,
    spec: &RunSpec,
    mdp: Option<&TabularMdp>,
    observer: &mut (dyn FnMut(&bps::IterationRecord) + Send),
) -> Result<bps::RunReport>
where
    E: Environment<Observation = usize, Action = usize>,
{
    run_design_until(
        environment,
        policy,
        spec,
        mdp,
        observer,
        &AtomicBool::new(false),
    )
}

/// [`run_design`], ended after the iteration during which `interrupt` is set.
pub fn run_design_until<E>(
    environment: &E,
    policy: &SoftmaxTable,
    spec: &RunSpec,
    mdp: Option<&TabularMdp>,
    observer: &mut (dyn FnMut(&bps::IterationRecord) + Send),
    interrupt: &AtomicBool,
) -> Result<bps::RunReport>
where
    E: Environment<Observation = usize, Action = usize>,
{
    let Some(config) = spec.kind.design_config() else {
        anyhow::bail!("run_design runs the design methods only");
    };
    let shape = MaximumLikelihoodConfig::new(
        policy.n_states(),
        policy.n_actions(),
        environment.horizon(),
        environment.discount(),
    );
    let method = match (config.source, mdp) {
        (DesignSource::Learned, _) => AdaptiveDesign::learned(policy, shape, config)?,
        (DesignSource::Exact, Some(mdp)) => AdaptiveDesign::exact(policy, mdp, config)?,
        (DesignSource::Exact, None) => {
            anyhow::bail!("design-exact needs the true MDP: it is a reference for built-in domains")
        }
    };
    let timed = TimeIndexed::new(environment);
    let evaluation = TimeDependentTable::stationary(policy);
    let problem = Problem {
        environment: &timed,
        evaluation_policy: &evaluation,
        batch_size: spec.batch_size,
        seed: spec.seed,
    };
    Ok(Executor::new(problem, method, spec.iterations)
        .with_collapse_criteria(config.collapse_criteria())
        .with_observer(observer)
        .with_rule(bps::stopping::Interrupt { flag: interrupt })
        .run()?)
}

/// A learned model of an environment, for the DR methods.
pub type BoxedModel<O, A> = Box<dyn ope_models::LearnedModel<O, A>>;

/// The features and fit of DR's value models on a continuous domain (SPEC §3.12): the
/// defaults of `ope_models::ValueRegressionConfig` for the domain's observation size, horizon
/// and discount.
pub fn continuous_model_config<E: Environment>(
    environment: &E,
    policy: &GaussianMlp,
) -> ValueRegressionConfig {
    ValueRegressionConfig::new(
        policy.observation_dim(),
        environment.horizon(),
        environment.discount(),
    )
}

/// DR's state-value model on a continuous domain (SPEC §3.12): the time-indexed ridge
/// state-value model v̂_k of `ope_models` with [`continuous_model_config`], and q̂ := v̂, which
/// makes DR the state-only estimator.
pub fn continuous_value_model<E: Environment>(
    environment: &E,
    policy: &GaussianMlp,
) -> Result<RidgeStateValueModel> {
    Ok(RidgeStateValueModel::new(continuous_model_config(
        environment,
        policy,
    ))?)
}

/// DR's action-value model on a continuous domain (SPEC §3.12): q̂_k(s, a) of `ope_models`
/// with [`continuous_model_config`], its action terms standardised under the evaluation
/// policy `policy`, and v̂ = E_πe q̂.
pub fn continuous_action_value_model<E: Environment>(
    environment: &E,
    policy: &GaussianMlp,
) -> Result<RidgeActionValueModel> {
    Ok(RidgeActionValueModel::new(
        continuous_model_config(environment, policy),
        policy.clone(),
    )?)
}

fn boxed_continuous_model<E>(
    environment: &E,
    policy: &GaussianMlp,
    kind: Option<ValueModelKind>,
) -> Result<BoxedModel<E::Observation, E::Action>>
where
    E: Environment,
    E::Observation: AsRef<[f64]> + 'static,
    E::Action: ope_policies::ContinuousAction + 'static,
{
    Ok(match kind.unwrap_or(ValueModelKind::State) {
        ValueModelKind::State => Box::new(continuous_value_model(environment, policy)?),
        ValueModelKind::Action => Box::new(continuous_action_value_model(environment, policy)?),
    })
}

/// The model factory of an environment without one: DR methods are refused.
pub fn no_model<O, A>() -> Result<BoxedModel<O, A>> {
    anyhow::bail!("DR methods need a tabular domain (a model of the MDP)")
}

/// Runs `spec` on any environment and evaluation policy (the Python module's environments);
/// `model` makes the DR methods' model when one is asked for.
pub fn run_generic<E, P>(
    environment: &E,
    policy: &P,
    spec: &RunSpec,
    model: impl Fn() -> Result<BoxedModel<E::Observation, E::Action>>,
    observer: &mut (dyn FnMut(&bps::IterationRecord) + Send),
) -> Result<bps::RunReport>
where
    E: Environment,
    E::Observation: 'static,
    E::Action: 'static,
    P: DifferentiablePolicy<E::Observation, E::Action> + Clone + 'static,
{
    run_generic_until(
        environment,
        policy,
        spec,
        model,
        observer,
        &AtomicBool::new(false),
    )
}

/// [`run_generic`], ended after the iteration during which `interrupt` is set.
pub fn run_generic_until<E, P>(
    environment: &E,
    policy: &P,
    spec: &RunSpec,
    model: impl Fn() -> Result<BoxedModel<E::Observation, E::Action>>,
    observer: &mut (dyn FnMut(&bps::IterationRecord) + Send),
    interrupt: &AtomicBool,
) -> Result<bps::RunReport>
where
    E: Environment,
    E::Observation: 'static,
    E::Action: 'static,
    P: DifferentiablePolicy<E::Observation, E::Action> + Clone + 'static,
{
    let bpg = |estimator, update| BpgConfig {
        estimator,
        update,
        ..BpgConfig::default()
    };
    let search: Box<dyn BehaviorSearch<E, P>> = match spec.kind {
        MethodKind::Mc => Box::new(OnPolicy::monte_carlo(policy)),
        MethodKind::Dr {
            initial_state_draws,
            ..
        } => Box::new(
            OnPolicy::doubly_robust(policy, model()?).with_initial_state_draws(initial_state_draws),
        ),
        MethodKind::Bpg { update } => Box::new(Bpg::new(policy, bpg(BpgEstimator::Is, update))?),
        MethodKind::PdisBpg { update } => {
            Box::new(Bpg::new(policy, bpg(BpgEstimator::Pdis, update))?)
        }
        MethodKind::DrBpg {
            update,
            initial_state_draws,
            ..
        } => Box::new(Bpg::with_model(
            policy,
            BpgConfig {
                initial_state_draws,
                ..bpg(BpgEstimator::Dr, update)
            },
            model()?,
        )?),
        MethodKind::OracleCem => Box::new(OracleCem::new(policy, OracleCemConfig::default())?),
        MethodKind::Design { .. }
        | MethodKind::DrDesign { .. }
        | MethodKind::DesignExact { .. } => {
            anyhow::bail!(design_needs_a_table())
        }
    };
    let problem = Problem {
        environment,
        evaluation_policy: policy,
        batch_size: spec.batch_size,
        seed: spec.seed,
    };
    Executor::new(problem, search, spec.iterations)
        .with_observer(observer)
        .with_rule(bps::stopping::Interrupt { flag: interrupt })
        .run()
        .map_err(with_rescale_hint)
}

/// An overflow of the estimates' squares or of the MSE gradient (returns near 10¹⁵⁴ and
/// beyond) with what to do about it: the methods need OPE², so rewards must be rescaled.
fn with_rescale_hint(error: bps::Error) -> anyhow::Error {
    let overflow = matches!(
        &error,
        bps::Error::Core(ope_core::Error::NonFinite { what, .. })
            if what.contains("squared") || what.contains("coefficient")
    );
    let error = anyhow::Error::new(error);
    if overflow {
        error.context(
            "the estimates are too large to square in 64-bit floats (the methods need OPE²): \
             rescale the rewards, for example divide them by 1e100, and multiply the estimate \
             back",
        )
    } else {
        error
    }
}
