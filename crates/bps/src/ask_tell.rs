//! Ask/tell: a behavior search whose batches are run by the user, in their own system.
//!
//! [`AskTell`] holds πe, the method ([`SearchMethod`]: Monte Carlo, on-policy DR, or BPG with
//! IS, PDIS or DR), the batch size k and the seed. [`AskTell::behavior`] is the policy to run
//! next;
//! [`AskTell::tell`] takes the batch as it was run (observations, actions, rewards and the
//! behavior's log-probabilities at the time) and runs the method's iteration on it;
//! [`AskTell::report`] and [`AskTell::estimate`] give the estimate, its interval, the
//! diagnostics and the records, the same as [`Executor`](crate::Executor) gives.
//!
//! **One code path.** A told batch is the method's own iteration with a logged source
//! ([`crate::collect::BatchSpec::logged`]): the collector takes the trajectories instead of
//! rolling them out, in the same chunks and the same lock-step row order, and the method
//! estimates and updates exactly as in process. A told batch and an in-process one are the same
//! step of the same state: the [`Executor`](crate::Executor)'s run is a loop of that step on
//! batches it rolls out, `tell` is that step on the batch it is given. Trajectories that an
//! in-process run would have collected, told here, give the same estimates and the same next
//! behavior to the bit.
//!
//! **Checks.** `tell` refuses, naming the trajectory and step:
//! - a logged `behavior_log_prob` that is not the handed-out behavior's, to within
//!   [`LOG_PROB_TOLERANCE`] (relative, absolute below 1): data from another policy;
//! - a non-finite reward or log-probability, a state or action outside the policy's spaces, a
//!   trajectory longer than the environment's horizon;
//!
//! and as a whole: an empty batch, a batch told before (a 64-bit hash of its contents), and a
//! batch of another size than k where the method needs k ([`SearchMethod::accepts_size`]).
//! `tell` is transactional: on any error the search is as it was.
//!
//! **DR.** On-policy DR and DR-BPG run with a learned model made by the caller's
//! [`ModelFactory`] ([`AskTell::new_with_model`], [`AskTell::load_with_model`]). The model is
//! not saved: it is refitted as the batches are re-told, so a loaded search has the same model
//! to the bit.
//!
//! **Not here:** methods that need a simulator or the MDP — Oracle-CEM (extra scoring
//! roll-outs), DR's start-state control variate (draws from the reset), the closed-form
//! designs (the tabular model). Stopping rules are the user's: they stop telling.
//!
//! **State.** [`AskTell::save`] writes JSON: a format name, [`STATE_VERSION`], a CRC-32 of the
//! payload and the payload (the method, k, the seed, πe, a user's metadata and every batch
//! told). [`AskTell::load`] checks all of it and re-tells the batches, so a loaded search is
//! the saved one to the bit; it costs one pass over the data.
//!
//! ## Example: Monte Carlo and BPG driven from outside
//!
//! ```
//! use bps::ask_tell::{AskTell, SearchMethod};
//! use bps::BpgConfig;
//! use ope_core::{DifferentiablePolicy, Policy, rollout};
//! use ope_envs::Gridworld;
//! use ope_policies::SoftmaxTable;
//!
//! let evaluation = SoftmaxTable::uniform(16, 4)?;
//! let mut search = AskTell::new(
//!     Gridworld::deterministic(),
//!     evaluation,
//!     SearchMethod::Bpg(BpgConfig::default()),
//!     20,
//!     7,
//! )?;
//! // The "real system": here the gridworld itself, rolled out by the caller.
//! let system = Gridworld::deterministic();
//! let mut rng = ope_core::seeding::rng_for(99, &[]);
//! for _ in 0..3 {
//!     let behavior = search.behavior().clone();
//!     let mut workspace = behavior.workspace();
//!     let batch = (0..20)
//!         .map(|_| rollout(&system, &behavior, &mut rng, &mut workspace))
//!         .collect::<Result<Vec<_>, _>>()?;
//!     search.tell(batch)?;
//! }
//! let estimate = search.estimate()?;
//! assert_eq!(estimate.n_trajectories, 60);
//! assert!(estimate.ci95[0] <= estimate.estimate && estimate.estimate <= estimate.ci95[1]);
//!
//! // Saved and loaded, it is the same search.
//! let mut file = Vec::new();
//! search.save(&mut file)?;
//! let loaded = AskTell::<_, SoftmaxTable>::load(&file[..], Gridworld::deterministic())?;
//! assert_eq!(loaded.behavior().parameters(), search.behavior().parameters());
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

use std::hash::{Hash, Hasher};
use std::io::{Read, Write};
use std::marker::PhantomData;

use ope_core::intervals::IntervalMethod;
use ope_core::seeding::{SeedRng, rng_for};
use ope_core::space::{Space, check_compatible};
use ope_core::{DifferentiablePolicy, Environment, Trajectory, Transition};
use ope_data::{Loggable, LoggedValue};
use ope_models::LearnedModel;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use crate::Termination;
use crate::diagnostics::{CollapseCriteria, Diagnostics};
use crate::executor::SearchState;
use crate::method::{BehaviorSearch, stream};
use crate::{Bpg, BpgConfig, BpgEstimator, Error, IterationRecord, OnPolicy, Result, RunReport};

/// How far a logged log-probability may be from the handed-out behavior's:
/// |logged − expected| ≤ 1e-9 · max(1, |expected|). Loose enough for a client that recomputes
/// log π in another language or library (float32 would not pass), tight enough that a policy
/// whose parameters moved by one step does not.
pub const LOG_PROB_TOLERANCE: f64 = 1e-9;

/// The version of [`AskTell::save`]'s format; [`AskTell::load`] refuses any other.
pub const STATE_VERSION: u32 = 1;

/// The `format` field of a saved state.
const STATE_FORMAT: &str = "bps-ask-tell";

/// The methods an ask/tell search can run: those that need nothing but the batches (and, for
/// DR, a learned model of them: [`AskTell::new_with_model`]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "method", rename_all = "snake_case")]
pub enum SearchMethod {
    /// On-policy Monte Carlo: the behavior is πe throughout.
    Mc,
    /// On-policy DR: the behavior is πe throughout, each batch estimated with the model fitted
    /// on the batches before it. Needs a model.
    Dr,
    /// BPG on IS, PDIS or DR ([`BpgConfig::estimator`]); DR-BPG needs a model. DR's start-state
    /// control variate is refused (it draws initial states from a simulator).
    Bpg(BpgConfig),
}

/// Makes a fresh, unfitted learned model of the evaluation policy `P`'s values for the DR
/// methods, given πe: an ask/tell search makes one when it starts, and again whenever it
/// rebuilds itself by re-telling its batches (on load, and after a refused `tell`), so the
/// model is never part of the saved state.
pub type ModelFactory<O, A, P> = std::sync::Arc<
    dyn Fn(&P) -> std::result::Result<Box<dyn LearnedModel<O, A>>, ope_models::Error> + Send + Sync,
>;

impl SearchMethod {
    /// The method's name as on the command line (`mc`, `dr`, `bpg`, `pdis-bpg`, `dr-bpg`).
    pub fn name(&self) -> &'static str {
        match self {
            SearchMethod::Mc => "mc",
            SearchMethod::Dr => "dr",
            SearchMethod::Bpg(config) => match config.estimator {
                BpgEstimator::Is => "bpg",
                BpgEstimator::Pdis => "pdis-bpg",
                BpgEstimator::Dr => "dr-bpg",
            },
        }
    }

    /// Whether a batch of `size` trajectories may be told to a search of batch size `k`.
    /// Monte Carlo and on-policy DR take any batch of at least 2 (the behavior never changes,
    /// and each value is an unbiased draw whatever the batch); BPG takes exactly k, since its
    /// gradient estimate, its baseline and its update rule's step were set for k.
    pub fn accepts_size(&self, size: usize, k: usize) -> bool {
        match self {
            SearchMethod::Mc | SearchMethod::Dr => size >= 2,
            SearchMethod::Bpg(_) => size == k,
        }
    }

    /// Whether the method needs a learned model ([`AskTell::new_with_model`]): `dr` and
    /// `dr-bpg`.
    pub fn needs_model(&self) -> bool {
        match self {
            SearchMethod::Mc => false,
            SearchMethod::Dr => true,
            SearchMethod::Bpg(config) => config.estimator == BpgEstimator::Dr,
        }
    }

    fn validate(&self, has_model: bool) -> Result<()> {
        if self.needs_model() && !has_model {
            return Err(Error::InvalidConfig {
                name: "method",
                reason: format!(
                    "{} needs a learned model of v̂ and q̂: build the search with \
                     AskTell::new_with_model (and load it with AskTell::load_with_model)",
                    self.name()
                ),
            });
        }
        if let SearchMethod::Bpg(config) = self {
            if config.initial_state_draws > 0 {
                return Err(Error::InvalidConfig {
                    name: "initial_state_draws",
                    reason: "the start-state control variate draws initial states from a \
                             simulator, which ask/tell does not have"
                        .into(),
                });
            }
            config.validate()?;
        }
        Ok(())
    }

    fn build<E, P>(
        &self,
        evaluation: &P,
        model: Option<&ModelFactory<E::Observation, E::Action, P>>,
    ) -> Result<Box<dyn BehaviorSearch<E, P>>>
    where
        E: Environment + 'static,
        P: DifferentiablePolicy<E::Observation, E::Action> + Clone + 'static,
        E::Observation: 'static,
        E::Action: 'static,
    {
        self.validate(model.is_some())?;
        let fresh = || -> Result<Box<dyn LearnedModel<E::Observation, E::Action>>> {
            Ok(model.expect("validated: the method has a model")(
                evaluation,
            )?)
        };
        Ok(match self {
            SearchMethod::Mc => Box::new(OnPolicy::monte_carlo(evaluation)),
            SearchMethod::Dr => Box::new(OnPolicy::doubly_robust(evaluation, fresh()?)),
            SearchMethod::Bpg(config) if config.estimator == BpgEstimator::Dr => {
                Box::new(Bpg::with_model(evaluation, *config, fresh()?)?)
            }
            SearchMethod::Bpg(config) => Box::new(Bpg::new(evaluation, *config)?),
        })
    }
}

/// An environment that only declares a problem's shape — horizon, discount, spaces — for an
/// ask/tell search whose batches come from a system bps cannot step. It is never rolled out:
/// `reset` and `observe` give placeholders and `step` is an error.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LoggedSystem<O, A> {
    /// L, the most actions in an episode: a told trajectory may not be longer.
    pub horizon: usize,
    /// γ.
    pub discount: f64,
    /// The observations' space, if declared.
    pub observation_space: Option<Space>,
    /// The actions' space, if declared.
    pub action_space: Option<Space>,
    _types: PhantomData<fn() -> (O, A)>,
}

impl<O, A> LoggedSystem<O, A> {
    /// A system of horizon `horizon` and discount `discount` with the given spaces.
    ///
    /// # Errors
    /// [`Error::InvalidConfig`] for a horizon of 0 or a discount outside \[0, 1\].
    pub fn new(
        horizon: usize,
        discount: f64,
        observation_space: Option<Space>,
        action_space: Option<Space>,
    ) -> Result<Self> {
        if horizon == 0 {
            return Err(Error::InvalidConfig {
                name: "horizon",
                reason: "need at least one step".into(),
            });
        }
        if !(0.0..=1.0).contains(&discount) {
            return Err(Error::InvalidConfig {
                name: "discount",
                reason: format!("must lie in [0, 1], got {discount}"),
            });
        }
        Ok(Self {
            horizon,
            discount,
            observation_space,
            action_space,
            _types: PhantomData,
        })
    }
}

impl<O, A> Environment for LoggedSystem<O, A>
where
    O: Clone + Default + Send + Sync,
    A: Clone + Default + Send + Sync,
{
    type Observation = O;
    type Action = A;
    type State = ();

    fn horizon(&self) -> usize {
        self.horizon
    }

    fn discount(&self) -> f64 {
        self.discount
    }

    fn reset<R: rand::Rng + ?Sized>(&self, _rng: &mut R) {}

    fn observe(&self, _state: &()) -> O {
        O::default()
    }

    fn step<R: rand::Rng + ?Sized>(
        &self,
        _state: &mut (),
        _action: &A,
        _rng: &mut R,
    ) -> ope_core::Result<Transition> {
        Err(ope_core::Error::InvalidAction {
            reason: "a LoggedSystem cannot be stepped: its episodes are run by the user".into(),
        })
    }

    fn observation_space(&self) -> Option<Space> {
        self.observation_space
    }

    fn action_space(&self) -> Option<Space> {
        self.action_space
    }
}

/// The estimate of an ask/tell search so far, as `bps bpg` reports it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SearchEstimate {
    /// The running estimate over every trajectory told.
    pub estimate: f64,
    /// Its naive standard error.
    pub std_error: f64,
    /// The 95% interval by the default method ([`IntervalMethod::DEFAULT`], the bootstrap
    /// within batches), or by the t interval where the bootstrap's is unbounded.
    pub ci95: [f64; 2],
    /// The method `ci95` was computed by.
    pub ci_method: IntervalMethod,
    /// Trajectories told.
    pub n_trajectories: usize,
    /// Whether to trust the estimate, and why not.
    pub diagnostics: Diagnostics,
    /// One record per batch told.
    pub records: Vec<IterationRecord>,
}

/// The part of a search that is rebuilt by re-telling its batches: the state every run
/// advances ([`SearchState`]), with the method chosen at run time.
type Progress<E, P> = SearchState<E, P, Box<dyn BehaviorSearch<E, P>>>;

/// A behavior search driven from outside: [`AskTell::behavior`] hands out the policy to run,
/// [`AskTell::tell`] takes what happened. See the [module documentation](self).
pub struct AskTell<E, P>
where
    E: Environment,
    P: DifferentiablePolicy<E::Observation, E::Action>,
{
    environment: E,
    evaluation: P,
    method: SearchMethod,
    batch_size: usize,
    seed: u64,
    model: Option<ModelFactory<E::Observation, E::Action, P>>,
    metadata: serde_json::Value,
    batches: Vec<Vec<Trajectory<E::Observation, E::Action>>>,
    hashes: Vec<u64>,
    progress: Progress<E, P>,
}

impl<E, P> AskTell<E, P>
where
    E: Environment + 'static,
    E::Observation: Loggable + 'static,
    E::Action: Loggable + 'static,
    P: DifferentiablePolicy<E::Observation, E::Action> + Clone + 'static,
{
    /// A search for ρ(πe) = `evaluation`'s value in `environment` (whose horizon, discount and
    /// spaces are all that is used: it is never stepped), by `method`, k = `batch_size`
    /// trajectories per batch, every random number of the method from `seed`.
    ///
    /// # Errors
    /// [`Error::InvalidConfig`] for k < 2, a method ask/tell cannot run or one that needs a
    /// model ([`AskTell::new_with_model`]); [`ope_core::Error::ShapeMismatch`] for a policy
    /// that does not fit the environment.
    pub fn new(
        environment: E,
        evaluation: P,
        method: SearchMethod,
        batch_size: usize,
        seed: u64,
    ) -> Result<Self> {
        Self::start_search(environment, evaluation, method, batch_size, seed, None)
    }

    /// [`AskTell::new`] for any method, the DR ones included: `model` makes the fresh model
    /// that `dr` and `dr-bpg` fit after each batch (each batch is estimated with the model of
    /// the batches before it; SPEC §3.14). The other methods never call it.
    ///
    /// # Errors
    /// As [`AskTell::new`], or a model that cannot be made.
    pub fn new_with_model(
        environment: E,
        evaluation: P,
        method: SearchMethod,
        batch_size: usize,
        seed: u64,
        model: ModelFactory<E::Observation, E::Action, P>,
    ) -> Result<Self> {
        Self::start_search(
            environment,
            evaluation,
            method,
            batch_size,
            seed,
            Some(model),
        )
    }

    fn start_search(
        environment: E,
        evaluation: P,
        method: SearchMethod,
        batch_size: usize,
        seed: u64,
        model: Option<ModelFactory<E::Observation, E::Action, P>>,
    ) -> Result<Self> {
        if batch_size < 2 {
            return Err(Error::InvalidConfig {
                name: "batch_size",
                reason: format!("need at least 2 trajectories per batch, got {batch_size}"),
            });
        }
        check_compatible(&environment, &evaluation, "evaluation policy")?;
        let progress = start(&method, &evaluation, model.as_ref())?;
        Ok(Self {
            environment,
            evaluation,
            method,
            batch_size,
            seed,
            model,
            metadata: serde_json::Value::Null,
            batches: Vec::new(),
            hashes: Vec::new(),
            progress,
        })
    }

    /// The same search with `metadata` (any JSON: where the data come from, a domain's name)
    /// kept in its saved state.
    pub fn with_metadata(mut self, metadata: serde_json::Value) -> Self {
        self.metadata = metadata;
        self
    }

    /// The metadata given with [`AskTell::with_metadata`].
    pub fn metadata(&self) -> &serde_json::Value {
        &self.metadata
    }

    /// The policy to run for the next batch; after the last batch told, the behavior the
    /// search ended with.
    pub fn behavior(&self) -> &P {
        self.progress.method.behavior_policy()
    }

    /// πe.
    pub fn evaluation_policy(&self) -> &P {
        &self.evaluation
    }

    /// The method.
    pub fn method(&self) -> &SearchMethod {
        &self.method
    }

    /// k.
    pub fn batch_size(&self) -> usize {
        self.batch_size
    }

    /// The seed.
    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// The environment whose shape the search uses.
    pub fn environment(&self) -> &E {
        &self.environment
    }

    /// The number of batches told: the index of the next one.
    pub fn n_batches(&self) -> usize {
        self.batches.len()
    }

    /// The batches told, in order.
    pub fn batches(&self) -> &[Vec<Trajectory<E::Observation, E::Action>>] {
        &self.batches
    }

    /// One record per batch told, as `bpg --json` gives them.
    pub fn records(&self) -> &[IterationRecord] {
        &self.progress.records
    }

    /// The generator an in-process run gives trajectory `j` of the next batch,
    /// `rng_for(seed, [BATCH, n_batches, j])`: a client that draws its episode's randomness
    /// from it in the same order as the environment and policy would (the reset, then each
    /// action and transition) runs the trajectory an in-process run would, so its estimate is
    /// the in-process one to the bit. Any other generator gives an equally valid search.
    pub fn trajectory_rng(&self, j: usize) -> SeedRng {
        rng_for(
            self.seed,
            &[stream::BATCH, self.batches.len() as u64, j as u64],
        )
    }

    /// Runs the method's next iteration on `trajectories`, the batch as it was run with
    /// [`AskTell::behavior`], and returns its record. See the [module documentation](self)
    /// for what is checked; on any error the search is unchanged.
    ///
    /// # Errors
    /// [`Error::BatchRefused`] (empty, told before, a size the method does not accept),
    /// [`Error::InvalidBatch`] and [`Error::BehaviorMismatch`] naming the trajectory and step,
    /// or an error of the estimators (an importance weight that overflows).
    pub fn tell(
        &mut self,
        trajectories: Vec<Trajectory<E::Observation, E::Action>>,
    ) -> Result<&IterationRecord> {
        self.check_batch(&trajectories)?;
        let hash = batch_hash(&trajectories);
        if let Some(earlier) = self.hashes.iter().position(|&h| h == hash) {
            return Err(Error::BatchRefused(format!(
                "it is batch {earlier} again (the same trajectories were told before)"
            )));
        }
        let told = self.progress.advance(
            &self.environment,
            &self.evaluation,
            self.batch_size,
            self.seed,
            Some(&trajectories),
        );
        if let Err(error) = told {
            // The method may have changed before failing: rebuild it from the batches so far.
            self.progress = self.replay()?;
            return Err(error);
        }
        self.batches.push(trajectories);
        self.hashes.push(hash);
        Ok(self.progress.records.last().expect("just recorded"))
    }

    /// Everything up to [`AskTell::tell`]'s log-probability check, before anything changes.
    fn check_batch(&self, trajectories: &[Trajectory<E::Observation, E::Action>]) -> Result<()> {
        if trajectories.is_empty() {
            return Err(Error::BatchRefused("it holds no trajectories".into()));
        }
        if !self
            .method
            .accepts_size(trajectories.len(), self.batch_size)
        {
            return Err(Error::BatchRefused(format!(
                "it holds {} trajectories; {} takes {}",
                trajectories.len(),
                self.method.name(),
                match self.method {
                    SearchMethod::Mc | SearchMethod::Dr => "batches of at least 2".to_string(),
                    SearchMethod::Bpg(_) => format!("exactly the batch size, {}", self.batch_size),
                }
            )));
        }
        let horizon = self.environment.horizon();
        let observation_space = self
            .evaluation
            .observation_space()
            .or(self.environment.observation_space());
        let action_space = self
            .evaluation
            .action_space()
            .or(self.environment.action_space());
        for (j, trajectory) in trajectories.iter().enumerate() {
            if trajectory.len() > horizon {
                return Err(Error::InvalidBatch {
                    trajectory: j,
                    step: horizon,
                    reason: format!(
                        "it has {} steps, more than the horizon of {horizon}",
                        trajectory.len()
                    ),
                });
            }
            for (t, step) in trajectory.steps.iter().enumerate() {
                let bad = |reason: String| Error::InvalidBatch {
                    trajectory: j,
                    step: t,
                    reason,
                };
                if !step.reward.is_finite() {
                    return Err(bad(format!("the reward {} is not finite", step.reward)));
                }
                if !step.behavior_log_prob.is_finite() {
                    return Err(bad(format!(
                        "the behavior log-probability {} is not finite",
                        step.behavior_log_prob
                    )));
                }
                if let Some(reason) = outside(&step.observation.to_logged(), observation_space) {
                    return Err(bad(format!("the state {reason}")));
                }
                if let Some(reason) = outside(&step.action.to_logged(), action_space) {
                    return Err(bad(format!("the action {reason}")));
                }
            }
        }
        Ok(())
    }

    /// A fresh start re-told every batch so far.
    fn replay(&self) -> Result<Progress<E, P>> {
        let mut progress = start(&self.method, &self.evaluation, self.model.as_ref())?;
        for batch in &self.batches {
            progress.advance(
                &self.environment,
                &self.evaluation,
                self.batch_size,
                self.seed,
                Some(batch),
            )?;
        }
        Ok(progress)
    }

    /// The search so far as a [`RunReport`] (termination [`Termination::Open`]), the same as
    /// the executor's for the same batches.
    ///
    /// # Errors
    /// [`Error::BatchRefused`] before the first batch: there is no estimate yet.
    pub fn report(&self) -> Result<RunReport> {
        if self.progress.records.is_empty() {
            return Err(Error::BatchRefused(
                "no batch has been told yet: there is no estimate".into(),
            ));
        }
        Ok(self.progress.report(
            Termination::Open,
            None,
            self.seed,
            &CollapseCriteria::default(),
        ))
    }

    /// The estimate so far with its default 95% interval, diagnostics and records. The
    /// bootstrap's interval has an infinite end when the values have too few distinct ones
    /// (tiny batches, or nearly all values equal); the t interval then takes its place, and
    /// [`SearchEstimate::ci_method`] says so, as `bps bpg` and `bps.search` do.
    ///
    /// # Errors
    /// As [`AskTell::report`], or an interval that cannot be computed.
    pub fn estimate(&self) -> Result<SearchEstimate> {
        let report = self.report()?;
        let interval = |method| -> Result<[f64; 2]> {
            Ok(report.confidence_bounds(method, None)?.interval(0.95)?)
        };
        let mut ci_method = IntervalMethod::DEFAULT;
        let mut ci95 = interval(ci_method)?;
        if !ci95.iter().all(|end| end.is_finite()) {
            ci_method = IntervalMethod::T;
            ci95 = interval(ci_method)?;
        }
        let last = report.last();
        Ok(SearchEstimate {
            estimate: last.estimate,
            std_error: last.std_error,
            ci95,
            ci_method,
            n_trajectories: last.n_trajectories,
            diagnostics: report.diagnostics,
            records: report.records,
        })
    }
}

impl<E, P> AskTell<E, P>
where
    E: Environment + 'static,
    E::Observation: Loggable + Serialize + DeserializeOwned + 'static,
    E::Action: Loggable + Serialize + DeserializeOwned + 'static,
    P: DifferentiablePolicy<E::Observation, E::Action>
        + Clone
        + Serialize
        + DeserializeOwned
        + 'static,
{
    /// Writes the search's state (see the [module documentation](self)).
    ///
    /// # Errors
    /// [`Error::State`] when it cannot be serialised or written.
    pub fn save(&self, mut writer: impl Write) -> Result<()> {
        let payload = serde_json::to_string(&Payload {
            method: self.method,
            batch_size: self.batch_size,
            seed: self.seed,
            evaluation_policy: &self.evaluation,
            metadata: &self.metadata,
            batches: &self.batches,
        })
        .map_err(|e| Error::State(format!("cannot serialise the state: {e}")))?;
        let file = StateFile {
            format: STATE_FORMAT.into(),
            version: STATE_VERSION,
            crc32: crc32fast::hash(payload.as_bytes()),
            payload,
        };
        serde_json::to_writer(&mut writer, &file)
            .map_err(|e| Error::State(format!("cannot write the state: {e}")))?;
        writer
            .write_all(b"\n")
            .map_err(|e| Error::State(format!("cannot write the state: {e}")))
    }

    /// Reads a state written by [`AskTell::save`] and re-tells its batches, with `environment`
    /// (the saved search's, which is not saved) for its shape.
    ///
    /// # Errors
    /// [`Error::State`] for a file that is not a state, is truncated, is of another version or
    /// whose checksum does not match; any error of [`AskTell::new`] or [`AskTell::tell`] for
    /// contents that do not fit together.
    pub fn load(reader: impl Read, environment: E) -> Result<Self> {
        Self::load_search(reader, environment, None)
    }

    /// [`AskTell::load`] for a search made by [`AskTell::new_with_model`], with `model` making
    /// the same fresh model as there: the batches are re-told, so the model is refitted as it
    /// was.
    ///
    /// # Errors
    /// As [`AskTell::load`].
    pub fn load_with_model(
        reader: impl Read,
        environment: E,
        model: ModelFactory<E::Observation, E::Action, P>,
    ) -> Result<Self> {
        Self::load_search(reader, environment, Some(model))
    }

    fn load_search(
        reader: impl Read,
        environment: E,
        model: Option<ModelFactory<E::Observation, E::Action, P>>,
    ) -> Result<Self> {
        let text = read_payload(reader)?;
        let payload: OwnedPayload<E::Observation, E::Action, P> = serde_json::from_str(&text)
            .map_err(|e| Error::State(format!("the payload does not parse: {e}")))?;
        let mut search = Self::start_search(
            environment,
            payload.evaluation_policy,
            payload.method,
            payload.batch_size,
            payload.seed,
            model,
        )?
        .with_metadata(payload.metadata);
        for (i, batch) in payload.batches.into_iter().enumerate() {
            search
                .tell(batch)
                .map_err(|e| Error::State(format!("batch {i} of the saved state: {e}")))?;
        }
        Ok(search)
    }
}

/// The metadata of a saved state ([`AskTell::with_metadata`]), after the same checks of the
/// format, version and checksum as [`AskTell::load`]: what a caller reads to know which
/// environment and policy types to load it with.
///
/// # Errors
/// As [`AskTell::load`]'s [`Error::State`].
pub fn saved_metadata(reader: impl Read) -> Result<serde_json::Value> {
    let payload = read_payload(reader)?;
    let mut value: serde_json::Value = serde_json::from_str(&payload)
        .map_err(|e| Error::State(format!("the payload does not parse: {e}")))?;
    Ok(value
        .get_mut("metadata")
        .map(serde_json::Value::take)
        .unwrap_or_default())
}

/// The payload of a saved state, its format, version and checksum checked.
fn read_payload(mut reader: impl Read) -> Result<String> {
    let mut text = String::new();
    reader
        .read_to_string(&mut text)
        .map_err(|e| Error::State(format!("cannot read the state: {e}")))?;
    let file: StateFile = serde_json::from_str(&text).map_err(|e| {
        Error::State(format!(
            "not a saved search (truncated or corrupt JSON?): {e}"
        ))
    })?;
    if file.format != STATE_FORMAT {
        return Err(Error::State(format!(
            "format {:?} is not {STATE_FORMAT:?}",
            file.format
        )));
    }
    if file.version != STATE_VERSION {
        return Err(Error::State(format!(
            "format version {} is not this version's {STATE_VERSION}",
            file.version
        )));
    }
    let computed = crc32fast::hash(file.payload.as_bytes());
    if computed != file.crc32 {
        return Err(Error::State(format!(
            "checksum mismatch (the file records CRC-32 {:#010x}, its payload has \
             {computed:#010x}): the file was changed or damaged",
            file.crc32
        )));
    }
    Ok(file.payload)
}

/// A search by `method` that has been told nothing.
fn start<E, P>(
    method: &SearchMethod,
    evaluation: &P,
    model: Option<&ModelFactory<E::Observation, E::Action, P>>,
) -> Result<Progress<E, P>>
where
    E: Environment + 'static,
    E::Observation: 'static,
    E::Action: 'static,
    P: DifferentiablePolicy<E::Observation, E::Action> + Clone + 'static,
{
    Ok(SearchState::new(method.build(evaluation, model)?, 0))
}

/// Why `value` is not in `space`, or `None` when it is (or no space is declared).
fn outside(value: &LoggedValue, space: Option<Space>) -> Option<String> {
    match (value, space?) {
        (LoggedValue::Discrete(i), Space::Discrete(n)) => {
            (*i >= n).then(|| format!("{i} is outside 0..{n}"))
        }
        (LoggedValue::Continuous(x), Space::Continuous(d)) => {
            if x.len() != d {
                Some(format!("has dimension {}, not {d}", x.len()))
            } else {
                x.iter()
                    .position(|v| !v.is_finite())
                    .map(|i| format!("has a non-finite coordinate {} at index {i}", x[i]))
            }
        }
        (LoggedValue::Discrete(i), space) => Some(format!("{i} is an index, not in {space}")),
        (LoggedValue::Continuous(_), space) => Some(format!("is a vector, not in {space}")),
    }
}

/// A 64-bit hash of a batch's contents, bit for bit (a repeated batch is refused by it).
fn batch_hash<O: Loggable, A: Loggable>(trajectories: &[Trajectory<O, A>]) -> u64 {
    let mut hasher = std::hash::DefaultHasher::new();
    let value = |v: &LoggedValue, hasher: &mut std::hash::DefaultHasher| match v {
        LoggedValue::Discrete(i) => (0u8, *i).hash(hasher),
        LoggedValue::Continuous(x) => {
            1u8.hash(hasher);
            x.len().hash(hasher);
            x.iter().for_each(|c| c.to_bits().hash(hasher));
        }
    };
    trajectories.len().hash(&mut hasher);
    for trajectory in trajectories {
        trajectory.len().hash(&mut hasher);
        trajectory.terminated.hash(&mut hasher);
        for step in &trajectory.steps {
            value(&step.observation.to_logged(), &mut hasher);
            value(&step.action.to_logged(), &mut hasher);
            step.reward.to_bits().hash(&mut hasher);
            step.behavior_log_prob.to_bits().hash(&mut hasher);
        }
    }
    hasher.finish()
}

/// The saved file: the payload as a string, so that its checksum is of exact bytes.
#[derive(Serialize, Deserialize)]
struct StateFile {
    format: String,
    version: u32,
    crc32: u32,
    payload: String,
}

#[derive(Serialize)]
struct Payload<'a, O, A, P> {
    method: SearchMethod,
    batch_size: usize,
    seed: u64,
    evaluation_policy: &'a P,
    metadata: &'a serde_json::Value,
    batches: &'a [Vec<Trajectory<O, A>>],
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct OwnedPayload<O, A, P> {
    method: SearchMethod,
    batch_size: usize,
    seed: u64,
    evaluation_policy: P,
    metadata: serde_json::Value,
    batches: Vec<Vec<Trajectory<O, A>>>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_value_outside_its_space_is_named() {
        let d = Some(Space::Discrete(4));
        assert_eq!(outside(&LoggedValue::Discrete(3), d), None);
        assert_eq!(
            outside(&LoggedValue::Discrete(4), d).as_deref(),
            Some("4 is outside 0..4")
        );
        let c = Some(Space::Continuous(2));
        assert_eq!(outside(&LoggedValue::Continuous(vec![0.0, 1.0]), c), None);
        assert!(
            outside(&LoggedValue::Continuous(vec![0.0]), c)
                .unwrap()
                .contains("dimension 1")
        );
        assert!(
            outside(&LoggedValue::Continuous(vec![0.0, f64::NAN]), c)
                .unwrap()
                .contains("non-finite")
        );
        assert_eq!(outside(&LoggedValue::Discrete(9), None), None);
    }
}
