//! `bps ask` and `bps tell`: a behavior search whose batches run in the user's own system, one
//! command per step, its state in a file ([`bps::ask_tell`]).
//!
//! - `bps ask --init --state S --domain D --policy P [--method mc|dr|bpg|pdis-bpg|dr-bpg]
//!   [--model state|action] [--batch K] [update flags] [--seed N] --out behavior.json` creates
//!   S (which must not exist) and writes the first behavior policy to run.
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

use bps::ask_tell::{AskTell, ModelFactory, SearchMethod, saved_metadata};
use bps::{BpgConfig, BpgEstimator, UpdateConfig};
use ope_core::{DifferentiablePolicy, Environment};
use ope_data::{Loggable, LoggedData};
use ope_policies::{GaussianMlp, SoftmaxTable};
use serde::Serialize;
use serde::de::DeserializeOwned;

use crate::args::{parse_count, parse_seed};
use crate::bpg::{Method, RunLabels, UpdateFlags, to_json, update_rule};
use crate::domains::{self, Domain, Loaded, ShippedPolicies};
use crate::intervals::IntervalFlags;
use crate::output::six;
use crate::search::{
    ValueModelKind, batch_size, continuous_model_config, default_step_size, default_update,
    default_value_model,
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
    /// With --init: the domain whose shape (spaces, horizon, discount) the batches have.
    #[arg(long, value_enum)]
    domain: Option<Domain>,
    /// With --init: the evaluation policy (as `bps bpg --policy`).
    #[arg(long)]
    policy: Option<String>,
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

/// What a state file's metadata records: which domain's types to load it with, and for DR on
/// a continuous domain the value model to refit.
#[derive(serde::Serialize, serde::Deserialize)]
struct Metadata {
    domain: Domain,
    policy: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    model: Option<ValueModelKind>,
}

/// DR's model on a gridworld: the maximum-likelihood model of the MDP's shape (as `bps bpg`).
fn tabular_model(gridworld: &ope_envs::Gridworld) -> ModelFactory<usize, usize, SoftmaxTable> {
    let config = ope_models::MaximumLikelihoodConfig::for_mdp(gridworld.mdp());
    Arc::new(move |policy| {
        Ok(Box::new(ope_models::MaximumLikelihoodModel::with_policy(
            config, policy,
        )?))
    })
}

/// DR's model on a continuous domain: the ridge regression `kind` (as `bps bpg --model`),
/// action by default.
fn continuous_model<E>(
    environment: &E,
    evaluation: &GaussianMlp,
    kind: Option<ValueModelKind>,
) -> ModelFactory<E::Observation, E::Action, GaussianMlp>
where
    E: Environment,
    E::Observation: AsRef<[f64]> + 'static,
    E::Action: ope_policies::ContinuousAction + 'static,
{
    let config = continuous_model_config(environment, evaluation);
    match kind.unwrap_or(ValueModelKind::Action) {
        ValueModelKind::State => Arc::new(move |_| {
            Ok(Box::new(ope_models::RidgeStateValueModel::new(
                config.clone(),
            )?))
        }),
        ValueModelKind::Action => Arc::new(move |policy: &GaussianMlp| {
            Ok(Box::new(ope_models::RidgeActionValueModel::new(
                config.clone(),
                policy.clone(),
            )?))
        }),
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
        ];
        if let Some((flag, _)) = given.iter().find(|(_, given)| *given) {
            bail!("{flag} is read only with --init; the state file holds the search's settings");
        }
    }
    let (metadata, bytes) = read_state(&args.state)?;
    match Loaded::new(metadata.domain, domains::uniform_policy(metadata.domain))? {
        Loaded::Tabular { gridworld, .. } => {
            let model = tabular_model(&gridworld);
            let search = AskTell::<_, SoftmaxTable>::load_with_model(&bytes[..], gridworld, model)?;
            write_atomically(&args.out, search.behavior().to_json().as_bytes())?;
            announce(&search, &args.out, &args.state)
        }
        Loaded::CartPole {
            environment,
            policy,
        } => {
            let model = continuous_model(&environment, &policy, metadata.model);
            let search =
                AskTell::<_, GaussianMlp>::load_with_model(&bytes[..], environment, model)?;
            write_atomically(&args.out, &serde_json::to_vec(search.behavior())?)?;
            announce(&search, &args.out, &args.state)
        }
        Loaded::Acrobot {
            environment,
            policy,
        } => {
            let model = continuous_model(&environment, &policy, metadata.model);
            let search =
                AskTell::<_, GaussianMlp>::load_with_model(&bytes[..], environment, model)?;
            write_atomically(&args.out, &serde_json::to_vec(search.behavior())?)?;
            announce(&search, &args.out, &args.state)
        }
    }
}

/// `bps ask --init`: a new state file.
fn init(args: &AskArgs) -> Result<()> {
    if args.state.exists() {
        bail!(
            "{} exists: --init creates a new search and never overwrites one",
            args.state.display()
        );
    }
    let (Some(domain), Some(policy)) = (args.domain, args.policy.as_deref()) else {
        bail!("--init needs --domain and --policy");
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
    let model = crate::bpg::value_model(method, args.model, domain)?;
    let update = update_rule(
        &args.update,
        method,
        default_update(domain),
        default_step_size(
            domain,
            policy,
            matches!(estimator, Some(BpgEstimator::Pdis | BpgEstimator::Dr)),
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
    let batch = args.batch.unwrap_or_else(|| batch_size(domain));
    let seed = args.seed.unwrap_or(0);
    let metadata = serde_json::to_value(Metadata {
        domain,
        policy: policy.to_string(),
        model: model.filter(|_| default_value_model(domain).is_some()),
    })?;
    let resolved = domains::resolve_policy(domain, policy, ShippedPolicies::Embedded)?;
    let mut bytes = Vec::new();
    match Loaded::new(domain, resolved)? {
        Loaded::Tabular { gridworld, policy } => {
            let factory = tabular_model(&gridworld);
            AskTell::new_with_model(gridworld, policy, search_method, batch, seed, factory)?
                .with_metadata(metadata)
                .save(&mut bytes)?
        }
        Loaded::CartPole {
            environment,
            policy,
        } => {
            let factory = continuous_model(&environment, &policy, model);
            AskTell::new_with_model(environment, policy, search_method, batch, seed, factory)?
                .with_metadata(metadata)
                .save(&mut bytes)?
        }
        Loaded::Acrobot {
            environment,
            policy,
        } => {
            let factory = continuous_model(&environment, &policy, model);
            AskTell::new_with_model(environment, policy, search_method, batch, seed, factory)?
                .with_metadata(metadata)
                .save(&mut bytes)?
        }
    }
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
    match Loaded::new(metadata.domain, domains::uniform_policy(metadata.domain))? {
        Loaded::Tabular { gridworld, .. } => {
            let model = tabular_model(&gridworld);
            tell_one(args, &metadata, &bytes, gridworld, model)
        }
        Loaded::CartPole {
            environment,
            policy,
        } => {
            let model = continuous_model(&environment, &policy, metadata.model);
            tell_one(args, &metadata, &bytes, environment, model)
        }
        Loaded::Acrobot {
            environment,
            policy,
        } => {
            let model = continuous_model(&environment, &policy, metadata.model);
            tell_one(args, &metadata, &bytes, environment, model)
        }
    }
}

fn tell_one<E, P>(
    args: &TellArgs,
    metadata: &Metadata,
    state: &[u8],
    environment: E,
    model: ModelFactory<E::Observation, E::Action, P>,
) -> Result<()>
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
    let mut search = AskTell::<E, P>::load_with_model(state, environment, model)
        .with_context(|| format!("cannot load {}", args.state.display()))?;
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
    let model = search.method().needs_model().then(|| {
        match (metadata.domain.is_tabular(), metadata.model) {
            (true, _) => "maximum-likelihood",
            (false, kind) => kind.unwrap_or(ValueModelKind::Action).name(),
        }
    });
    let labels = RunLabels {
        method: search.method().name(),
        domain: metadata.domain.name(),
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
        "{} on {} with πe = {}{}: estimate {}, 95% interval [{}, {}] (bootstrap) after {} \
         batches, {} trajectories",
        labels.method,
        labels.domain,
        labels.policy,
        update_label(update),
        six(estimate.estimate),
        six(lo),
        six(hi),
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
