//! `bps ask` and `bps tell`: a behavior search whose batches run in the user's own system, one
//! command per step, its state in a file ([`bps::ask_tell`]).
//!
//! - `bps ask --init --state S --domain D --policy P [--method mc|dr|bpg|pdis-bpg|dr-bpg]
//!   [--model state|action] [--batch K] [update flags] [--seed N] --out behavior.json` creates
//!   S (which must not exist) and writes the first behavior policy to run. For your own system,
//!   `--policy FILE --horizon L [--discount γ]` instead of `--domain`: the policy file (a
//!   softmax table or a Gaussian MLP) gives the states and actions.
//! - `bps ask --state S --out behavior.json [--force]` writes the behavior policy to run next
//!   (after the last batch: the behavior the search ended with), as a policy file.
//! - `bps tell --state S --data batch.jsonl [--json]` reads the batch as it was run (`ope-data`
//!   JSON Lines with states, actions, rewards and `behavior_log_prob` or `behavior_prob`),
//!   runs the method's iteration on it, rewrites S and prints the estimate so far; without
//!   `--data` it only prints the estimate.
//!
//! Every file is written to a temporary file beside it and renamed, so S is either the old state
//! or the new one; an error leaves S unchanged. `--out` and `--init`'s S are never overwritten
//! unless `--force` is given.

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use std::sync::Arc;

use bps::ask_tell::{AskTell, LoggedSystem, ModelFactory, SearchMethod, saved_metadata};
use bps::{BpgConfig, BpgEstimator, UpdateConfig};
use ope_core::{DifferentiablePolicy, Environment};
use ope_data::{Loggable, LoggedData};
use ope_policies::{GaussianMlp, SoftmaxTable};
use serde::Serialize;
use serde::de::DeserializeOwned;

use crate::args::{parse_count, parse_seed};
use crate::bpg::{Method, RunLabels, UpdateFlags, to_json, update_rule};
use crate::domains::{self, Domain, DomainPolicy, Loaded, ShippedPolicies};
use crate::intervals::IntervalFlags;
use crate::output::six;
use crate::search::{
    ValueModelKind, batch_size, default_step_size, default_update, default_value_model,
};

/// The flags of `bps ask`.
#[derive(clap::Args)]
#[command(allow_negative_numbers = true)]
pub struct AskArgs {
    /// The search's state file (JSON), created by --init and rewritten by `bps tell`.
    #[arg(long)]
    state: PathBuf,
    /// Where to write the behavior policy to run next (a policy file: a softmax table or a
    /// Gaussian MLP as JSON).
    #[arg(long)]
    out: PathBuf,
    /// Overwrite --out if it exists.
    #[arg(long)]
    force: bool,
    /// Create the state file first (it must not exist) from --domain, --policy, --method,
    /// --batch, the update flags and --seed.
    #[arg(long)]
    init: bool,
    /// With --init: the domain whose shape (spaces, horizon, discount) the batches have. For
    /// your own system, leave it out and give --policy FILE and --horizon.
    #[arg(long, value_enum)]
    domain: Option<Domain>,
    /// With --init: the evaluation policy (as `bps bpg --policy`); without --domain, a policy
    /// file (a softmax table or a Gaussian MLP, JSON or checkpoint) whose states and actions
    /// are your system's.
    #[arg(long)]
    policy: Option<String>,
    /// With --init, without --domain: the most steps an episode of your system has (a longer
    /// trajectory is refused).
    #[arg(long, value_parser = parse_count)]
    horizon: Option<usize>,
    /// With --init, without --domain: the discount γ in [0, 1] (default 1).
    #[arg(long)]
    discount: Option<f64>,
    /// With --init: mc, dr, bpg, pdis-bpg or dr-bpg (the default: bpg). dr and dr-bpg run
    /// without the start-state control variate, which needs a simulator.
    #[arg(long, value_enum)]
    method: Option<Method>,
    /// With --init, for dr and dr-bpg on the continuous domains: the value model (as `bps bpg
    /// --model`; default action). The gridworlds use the maximum-likelihood model.
    #[arg(long, value_enum)]
    model: Option<ValueModelKind>,
    /// With --init: k, trajectories per batch (default: 100 on the gridworlds, 500 on the
    /// continuous domains). BPG takes batches of exactly k, MC of any size from 2.
    #[arg(long, value_parser = parse_count)]
    batch: Option<usize>,
    /// With --init: the update rule (as `bps bpg`).
    #[command(flatten)]
    update: UpdateFlags,
    /// With --init: the seed of the method's random numbers (the bootstrap of the interval).
    #[arg(long, value_parser = parse_seed)]
    seed: Option<u64>,
}

/// The flags of `bps tell`.
#[derive(clap::Args)]
pub struct TellArgs {
    /// The search's state file, rewritten with the batch.
    #[arg(long)]
    state: PathBuf,
    /// The batch as it was run, in JSON Lines (one trajectory per line, `bps estimate`'s
    /// format). Without it, only the estimate so far is printed.
    #[arg(long)]
    data: Option<PathBuf>,
    /// Print the estimate as `bps bpg --json` does.
    #[arg(long)]
    json: bool,
}

/// What a state file's metadata records: which domain's types to load it with (or, for your
/// own system, the policy class, horizon and discount), and for DR on a continuous domain the
/// value model to refit.
#[derive(serde::Serialize, serde::Deserialize)]
struct Metadata {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    domain: Option<Domain>,
    policy: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    model: Option<ValueModelKind>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    own_system: Option<OwnSystem>,
}

/// The shape of a system that is not a built-in domain: the spaces are the policy's.
#[derive(Clone, Copy, serde::Serialize, serde::Deserialize)]
struct OwnSystem {
    class: PolicyClass,
    horizon: usize,
    discount: f64,
}

#[derive(Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
enum PolicyClass {
    SoftmaxTable,
    GaussianMlp,
}

impl Metadata {
    /// The domain's name, or `own-system`.
    fn system_name(&self) -> &'static str {
        self.domain.map_or("own-system", |domain| domain.name())
    }

    /// Whether DR's model is the tabular maximum-likelihood one.
    fn tabular(&self) -> bool {
        match (self.domain, self.own_system) {
            (Some(domain), _) => domain.is_tabular(),
            (None, Some(own)) => own.class == PolicyClass::SoftmaxTable,
            (None, None) => false,
        }
    }
}

/// DR's model of a table: the maximum-likelihood model of an MDP with the table's states and
/// actions, `horizon` and `discount` (on a gridworld, `bps bpg`'s model of its MDP).
fn tabular_model(horizon: usize, discount: f64) -> ModelFactory<usize, usize, SoftmaxTable> {
    Arc::new(move |policy: &SoftmaxTable| {
        let config = ope_models::MaximumLikelihoodConfig::new(
            policy.n_states(),
            policy.n_actions(),
            horizon,
            discount,
        );
        Ok(Box::new(ope_models::MaximumLikelihoodModel::with_policy(
            config, policy,
        )?))
    })
}

/// DR's model of a Gaussian MLP: the ridge regression `kind` (as `bps bpg --model`), action by
/// default, on the policy's observations with `horizon` and `discount`.
fn continuous_model<O, A>(
    horizon: usize,
    discount: f64,
    kind: Option<ValueModelKind>,
) -> ModelFactory<O, A, GaussianMlp>
where
    O: AsRef<[f64]> + 'static,
    A: ope_policies::ContinuousAction + 'static,
{
    let config = move |policy: &GaussianMlp| {
        ope_models::ValueRegressionConfig::new(policy.observation_dim(), horizon, discount)
    };
    match kind.unwrap_or(ValueModelKind::Action) {
        ValueModelKind::State => Arc::new(move |policy: &GaussianMlp| {
            Ok(Box::new(ope_models::RidgeStateValueModel::new(config(
                policy,
            ))?))
        }),
        ValueModelKind::Action => Arc::new(move |policy: &GaussianMlp| {
            Ok(Box::new(ope_models::RidgeActionValueModel::new(
                config(policy),
                policy.clone(),
            )?))
        }),
    }
}

/// The policy classes a state can hold: how `bps ask` writes the behavior, and πe taken from a
/// resolved policy.
trait StatePolicy: Sized {
    fn file_bytes(&self) -> Result<Vec<u8>>;
    fn from_resolved(policy: DomainPolicy) -> Result<Self>;
}

impl StatePolicy for SoftmaxTable {
    fn file_bytes(&self) -> Result<Vec<u8>> {
        Ok(self.to_json().into_bytes())
    }

    fn from_resolved(policy: DomainPolicy) -> Result<Self> {
        match policy {
            DomainPolicy::Table(table) => Ok(table),
            DomainPolicy::Gaussian(_) => bail!("a Gaussian MLP where a softmax table was needed"),
        }
    }
}

impl StatePolicy for GaussianMlp {
    fn file_bytes(&self) -> Result<Vec<u8>> {
        Ok(serde_json::to_vec(self)?)
    }

    fn from_resolved(policy: DomainPolicy) -> Result<Self> {
        match policy {
            DomainPolicy::Gaussian(mlp) => Ok(mlp),
            DomainPolicy::Table(_) => bail!("a softmax table where a Gaussian MLP was needed"),
        }
    }
}

/// A search of each kind a state can hold: a built-in domain, or your own system with a table
/// or a Gaussian MLP.
enum Search {
    Gridworld(AskTell<ope_envs::Gridworld, SoftmaxTable>),
    CartPole(AskTell<ope_envs::CartPoleSwingUp, GaussianMlp>),
    Acrobot(AskTell<ope_envs::Acrobot, GaussianMlp>),
    OwnTable(AskTell<LoggedSystem<usize, usize>, SoftmaxTable>),
    OwnGaussian(AskTell<LoggedSystem<Vec<f64>, Vec<f64>>, GaussianMlp>),
}

/// `$body` with `$s` bound to the search, whatever its kind.
macro_rules! each {
    ($search:expr, $s:ident => $body:expr) => {
        match $search {
            Search::Gridworld($s) => $body,
            Search::CartPole($s) => $body,
            Search::Acrobot($s) => $body,
            Search::OwnTable($s) => $body,
            Search::OwnGaussian($s) => $body,
        }
    };
}

/// How a search is opened: made from its settings (`bps ask --init`), or loaded from a state.
enum Opening<'a> {
    New {
        evaluation: Box<DomainPolicy>,
        method: SearchMethod,
        batch: usize,
        seed: u64,
        metadata: serde_json::Value,
    },
    Saved {
        bytes: &'a [u8],
        state: &'a Path,
    },
}

/// Opens the search whose system `metadata` describes, with that system's types and DR's
/// model: the one place that maps a state's metadata to its types.
fn open(metadata: &Metadata, opening: Opening<'_>) -> Result<Search> {
    let kind = metadata.model;
    if let Some(domain) = metadata.domain {
        return Ok(
            match Loaded::new(domain, domains::uniform_policy(domain))? {
                Loaded::Tabular { gridworld, .. } => {
                    let model = tabular_model(gridworld.horizon(), gridworld.discount());
                    Search::Gridworld(open_one(gridworld, model, opening)?)
                }
                Loaded::CartPole { environment, .. } => {
                    let model =
                        continuous_model(environment.horizon(), environment.discount(), kind);
                    Search::CartPole(open_one(environment, model, opening)?)
                }
                Loaded::Acrobot { environment, .. } => {
                    let model =
                        continuous_model(environment.horizon(), environment.discount(), kind);
                    Search::Acrobot(open_one(environment, model, opening)?)
                }
            },
        );
    }
    let Some(own) = metadata.own_system else {
        bail!("the state's metadata names neither a domain nor a system of your own");
    };
    let (horizon, discount) = (own.horizon, own.discount);
    Ok(match own.class {
        PolicyClass::SoftmaxTable => {
            let system = LoggedSystem::new(horizon, discount, None, None)?;
            let model = tabular_model(horizon, discount);
            Search::OwnTable(open_one(system, model, opening)?)
        }
        PolicyClass::GaussianMlp => {
            let system = LoggedSystem::new(horizon, discount, None, None)?;
            let model = continuous_model(horizon, discount, kind);
            Search::OwnGaussian(open_one(system, model, opening)?)
        }
    })
}

fn open_one<E, P>(
    environment: E,
    model: ModelFactory<E::Observation, E::Action, P>,
    opening: Opening<'_>,
) -> Result<AskTell<E, P>>
where
    E: Environment + 'static,
    E::Observation: Loggable + Serialize + DeserializeOwned + 'static,
    E::Action: Loggable + Serialize + DeserializeOwned + 'static,
    P: DifferentiablePolicy<E::Observation, E::Action>
        + Clone
        + Serialize
        + DeserializeOwned
        + StatePolicy
        + 'static,
{
    match opening {
        Opening::New {
            evaluation,
            method,
            batch,
            seed,
            metadata,
        } => {
            let evaluation = P::from_resolved(*evaluation)?;
            Ok(
                AskTell::new_with_model(environment, evaluation, method, batch, seed, model)?
                    .with_metadata(metadata),
            )
        }
        Opening::Saved { bytes, state } => AskTell::load_with_model(bytes, environment, model)
            .with_context(|| format!("cannot load {}", state.display())),
    }
}

/// Runs `bps ask`.
pub fn ask(args: &AskArgs) -> Result<()> {
    if args.out.exists() && !args.force {
        bail!(
            "{} exists; give --force to overwrite it, or another --out",
            args.out.display()
        );
    }
    if args.init {
        init(args)?;
    } else {
        let given = [
            ("--domain", args.domain.is_some()),
            ("--policy", args.policy.is_some()),
            ("--method", args.method.is_some()),
            ("--model", args.model.is_some()),
            ("--batch", args.batch.is_some()),
            ("--seed", args.seed.is_some()),
            ("--horizon", args.horizon.is_some()),
            ("--discount", args.discount.is_some()),
        ];
        if let Some((flag, _)) = given.iter().find(|(_, given)| *given) {
            bail!("{flag} is read only with --init; the state file holds the search's settings");
        }
    }
    let (metadata, bytes) = read_state(&args.state)?;
    let opening = Opening::Saved {
        bytes: &bytes,
        state: &args.state,
    };
    each!(open(&metadata, opening)?, search => {
        write_atomically(&args.out, &search.behavior().file_bytes()?)?;
        announce(&search, &args.out, &args.state)
    })
}

/// `bps ask --init`: a new state file.
fn init(args: &AskArgs) -> Result<()> {
    if args.state.exists() {
        bail!(
            "{} exists: --init creates a new search and never overwrites one",
            args.state.display()
        );
    }
    let Some(policy) = args.policy.as_deref() else {
        bail!("--init needs --policy, and --domain or (for your own system) --horizon");
    };
    // Your own system: the policy file gives the spaces, --horizon and --discount the rest.
    let (resolved, own_system, like) = match (args.domain, args.horizon, args.discount) {
        (Some(domain), None, None) => (
            domains::resolve_policy(domain, policy, ShippedPolicies::Embedded)?,
            None,
            domain,
        ),
        (Some(_), _, _) => {
            bail!("--horizon and --discount are for your own system; a --domain has its own")
        }
        (None, None, _) => {
            bail!("--init needs --domain, or for your own system --horizon (and --policy FILE)")
        }
        (None, Some(horizon), discount) => {
            let discount = discount.unwrap_or(1.0);
            if !(0.0..=1.0).contains(&discount) {
                bail!("--discount must lie in [0, 1], got {discount}");
            }
            let resolved = domains::read_policy_file(Path::new(policy))?;
            let (class, like) = match resolved {
                DomainPolicy::Table(_) => (PolicyClass::SoftmaxTable, Domain::Gridworld),
                DomainPolicy::Gaussian(_) => (PolicyClass::GaussianMlp, Domain::CartPoleSwingUp),
            };
            let own = OwnSystem {
                class,
                horizon,
                discount,
            };
            (resolved, Some(own), like)
        }
    };
    let method = args.method.unwrap_or(Method::Bpg);
    let estimator = match method {
        Method::Mc | Method::Dr => None,
        Method::Bpg => Some(BpgEstimator::Is),
        Method::PdisBpg => Some(BpgEstimator::Pdis),
        Method::DrBpg => Some(BpgEstimator::Dr),
        other => bail!(
            "--method {} is not available in ask/tell, which runs mc, dr, bpg, pdis-bpg and \
             dr-bpg: {}",
            other.name(),
            match other {
                Method::OracleCem => "Oracle-CEM scores candidates with extra simulator roll-outs",
                _ => "the closed-form designs need the MDP's model",
            }
        ),
    };
    // On your own system, the defaults of the built-in domain of the same policy class (as
    // Python's bps.BehaviorSearch).
    if let (Some(own), Some(kind)) = (own_system, args.model) {
        if own.class == PolicyClass::SoftmaxTable {
            bail!(
                "--model {} is for Gaussian MLP policies: with a softmax table, dr and dr-bpg \
                 use the maximum-likelihood model of your system's states and actions",
                kind.name()
            );
        }
    }
    let model = crate::bpg::value_model(method, args.model, like)?;
    let update = update_rule(
        &args.update,
        method,
        default_update(like),
        default_step_size(
            like,
            if own_system.is_some() { "" } else { policy },
            method.is_per_decision(),
        ),
    )?;
    let search_method = match (estimator, update) {
        (Some(estimator), Some(update)) => SearchMethod::Bpg(BpgConfig {
            estimator,
            update,
            ..BpgConfig::default()
        }),
        _ if method == Method::Dr => SearchMethod::Dr,
        _ => SearchMethod::Mc,
    };
    let batch = args.batch.unwrap_or_else(|| batch_size(like));
    let seed = args.seed.unwrap_or(0);
    let metadata = Metadata {
        domain: own_system.is_none().then_some(like),
        policy: policy.to_string(),
        model: model.filter(|_| default_value_model(like).is_some()),
        own_system,
    };
    let opening = Opening::New {
        evaluation: Box::new(resolved),
        method: search_method,
        batch,
        seed,
        metadata: serde_json::to_value(&metadata)?,
    };
    let mut bytes = Vec::new();
    each!(open(&metadata, opening)?, search => search.save(&mut bytes)?);
    create_new(&args.state, &bytes)
}

/// Says which batch the behavior file is for.
fn announce<E, P>(search: &AskTell<E, P>, out: &Path, state: &Path) -> Result<()>
where
    E: Environment + 'static,
    E::Observation: Loggable + 'static,
    E::Action: Loggable + 'static,
    P: DifferentiablePolicy<E::Observation, E::Action> + Clone + 'static,
{
    crate::outln!(
        "batch {}: run {} trajectories with the behavior policy in {}, log them (with \
         behavior_log_prob) as JSON Lines, then `bps tell --state {} --data FILE`",
        search.n_batches(),
        search.batch_size(),
        out.display(),
        state.display()
    )?;
    Ok(())
}

/// Runs `bps tell`.
pub fn tell(args: &TellArgs) -> Result<()> {
    let (metadata, bytes) = read_state(&args.state)?;
    let opening = Opening::Saved {
        bytes: &bytes,
        state: &args.state,
    };
    each!(open(&metadata, opening)?, search => tell_one(args, &metadata, search))
}

fn tell_one<E, P>(args: &TellArgs, metadata: &Metadata, mut search: AskTell<E, P>) -> Result<()>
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
    if let Some(path) = &args.data {
        let shown = path.display();
        let logged = LoggedData::load(path).with_context(|| format!("cannot read {shown}"))?;
        let dataset = logged
            .to_dataset::<E::Observation, E::Action>()
            .with_context(|| format!("{shown} does not fit the search's domain"))?;
        let n_batches = search.n_batches();
        search.tell(dataset.trajectories).map_err(|error| {
            let line = match &error {
                bps::Error::BehaviorMismatch { trajectory, .. }
                | bps::Error::InvalidBatch { trajectory, .. } => {
                    format!(
                        " (trajectory {trajectory} is line {})",
                        logged.line(*trajectory)
                    )
                }
                _ => String::new(),
            };
            anyhow::anyhow!(
                "{shown} refused as batch {n_batches}{line}: {error}; {} is unchanged",
                args.state.display()
            )
        })?;
        let mut bytes = Vec::new();
        search.save(&mut bytes)?;
        write_atomically(&args.state, &bytes)?;
    }
    let report = search.report()?;
    let update = match search.method() {
        SearchMethod::Bpg(config) => Some(config.update),
        SearchMethod::Mc | SearchMethod::Dr => None,
    };
    let model = search
        .method()
        .needs_model()
        .then(|| match (metadata.tabular(), metadata.model) {
            (true, _) => "maximum-likelihood",
            (false, kind) => kind.unwrap_or(ValueModelKind::Action).name(),
        });
    let labels = RunLabels {
        method: search.method().name(),
        domain: metadata.system_name(),
        policy: &metadata.policy,
        update,
        initial_state_draws: None,
        epsilon: None,
        model,
        seed: search.seed(),
        batch_size: search.batch_size(),
        intervals: IntervalFlags::default(),
        value_bounds: None,
    };
    if args.json {
        crate::outln!("{}", to_json(&labels, &report)?)?;
        return Ok(());
    }
    let estimate = search.estimate()?;
    let [lo, hi] = estimate.ci95;
    crate::outln!(
        "{} on {} with πe = {}{}: estimate {}, 95% interval [{}, {}] ({}) after {} \
         batches, {} trajectories",
        labels.method,
        labels.domain,
        labels.policy,
        update_label(update),
        six(estimate.estimate),
        six(lo),
        six(hi),
        if estimate.ci_method == ope_core::intervals::IntervalMethod::DEFAULT {
            "bootstrap".to_string()
        } else {
            format!(
                "{}: the bootstrap's is unbounded with so few distinct values",
                estimate.ci_method
            )
        },
        search.n_batches(),
        estimate.n_trajectories
    )?;
    if !estimate.diagnostics.reliable {
        crate::outln!(
            "WARNING: this search is not reliable; do not trust its estimate or its interval:"
        )?;
    }
    for warning in &estimate.diagnostics.warnings {
        crate::outln!("  - {warning}")?;
    }
    Ok(())
}

fn update_label(update: Option<UpdateConfig>) -> String {
    update.map(|u| format!(", update {u}")).unwrap_or_default()
}

/// The state file's bytes and the metadata that says how to load it.
fn read_state(path: &Path) -> Result<(Metadata, Vec<u8>)> {
    let shown = path.display();
    let bytes = std::fs::read(path).with_context(|| format!("cannot read state file {shown}"))?;
    let metadata = saved_metadata(&bytes[..]).with_context(|| shown.to_string())?;
    let metadata: Metadata = serde_json::from_value(metadata).with_context(|| {
        format!("{shown} is not a `bps ask` state: its metadata names no domain and policy")
    })?;
    if metadata.domain.is_none() && metadata.own_system.is_none() {
        bail!("{shown} is not a `bps ask` state: its metadata names no domain and no system");
    }
    Ok((metadata, bytes))
}

/// A temporary file beside `path`, for an atomic write.
fn temporary_beside(path: &Path) -> PathBuf {
    let name = path
        .file_name()
        .map_or_else(|| "state".into(), |n| n.to_string_lossy().into_owned());
    path.with_file_name(format!(".{name}.tmp-{}", std::process::id()))
}

/// Writes `bytes` to a temporary file beside `path` and renames it over `path`: a reader sees
/// the old file or the new one, never half of one.
fn write_atomically(path: &Path, bytes: &[u8]) -> Result<()> {
    let temporary = temporary_beside(path);
    let written = (|| {
        let mut file = std::fs::File::create(&temporary)?;
        file.write_all(bytes)?;
        file.sync_all()?;
        std::fs::rename(&temporary, path)
    })();
    if written.is_err() {
        let _ = std::fs::remove_file(&temporary);
    }
    written.with_context(|| format!("cannot write {}", path.display()))
}

/// [`write_atomically`] to a file that must not exist yet.
fn create_new(path: &Path, bytes: &[u8]) -> Result<()> {
    let temporary = temporary_beside(path);
    let written = (|| {
        let mut file = std::fs::File::create(&temporary)?;
        file.write_all(bytes)?;
        file.sync_all()?;
        // A hard link fails if `path` exists, so a file created meanwhile is not replaced.
        std::fs::hard_link(&temporary, path)
    })();
    let _ = std::fs::remove_file(&temporary);
    written.with_context(|| format!("cannot create {}", path.display()))
}
