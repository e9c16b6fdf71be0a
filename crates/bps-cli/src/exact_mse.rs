//! `bps exact-mse` and `bps best-behavior`: the exact per-trajectory MSE of IS, PDIS or DR
//! under a softmax behavior policy on a gridworld, and the best softmax behavior policy (the
//! exact oracle of `bps::exact`).

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Result, bail};
use bps::exact::{DescentConfig, ExactOracle};
use ope_core::Estimator;
use ope_envs::FiniteHorizonValues;
use ope_policies::SoftmaxTable;

use crate::args::{ExactEstimatorArg, parse_count};
use crate::domains::{self, Domain, DomainPolicy, ShippedPolicies};
use crate::output::NewFile;

/// The DR model for the exact oracle.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Model {
    /// v̂, q̂ of πe in the true MDP (the best case for DR).
    Exact,
    /// v̂ = q̂ = 0 (DR is then PDIS).
    Zero,
}

/// Flags shared by both commands.
#[derive(clap::Args)]
struct Common {
    /// gridworld or stochastic-gridworld.
    #[arg(long, value_enum)]
    domain: Domain,
    /// The evaluation policy: uniform, pi1, pi2 or a softmax-table JSON file.
    #[arg(long)]
    eval: String,
    /// The estimator whose MSE is computed.
    #[arg(long, value_enum, default_value = "is")]
    estimator: ExactEstimatorArg,
    /// DR's fixed model (default exact); only with --estimator dr.
    #[arg(long, value_enum)]
    model: Option<Model>,
    /// Print one JSON object instead of a summary.
    #[arg(long)]
    json: bool,
}

/// Flags of `bps exact-mse`.
#[derive(clap::Args)]
#[command(allow_negative_numbers = true)]
pub struct Args {
    #[command(flatten)]
    common: Common,
    /// The behavior policy: uniform, pi1, pi2 or a softmax-table JSON file.
    #[arg(long)]
    behavior: String,
}

/// Flags of `bps best-behavior`.
#[derive(clap::Args)]
#[command(allow_negative_numbers = true)]
pub struct BestArgs {
    #[command(flatten)]
    common: Common,
    /// Where to write the best behavior policy (softmax-table JSON, SPEC §4); an existing file
    /// is refused unless --force is given.
    #[arg(long)]
    out: PathBuf,
    /// Replace --out if it exists.
    #[arg(long)]
    force: bool,
    /// The most L-BFGS iterations.
    #[arg(long, value_parser = parse_count, default_value_t = DescentConfig::default().max_iterations)]
    max_iterations: usize,
}

/// What the exact oracle is asked about: a gridworld, an evaluation policy, an estimator and
/// DR's model (default exact; only with DR).
#[derive(Debug, Clone)]
pub struct ExactQuery {
    /// gridworld or stochastic-gridworld.
    pub domain: Domain,
    /// The evaluation policy.
    pub evaluation: SoftmaxTable,
    /// The estimator whose MSE is computed.
    pub estimator: ExactEstimatorArg,
    /// DR's fixed model.
    pub model: Option<Model>,
}

/// A gridworld, its evaluation policy and the oracle's model.
struct Setup {
    domain: Domain,
    gridworld: ope_envs::Gridworld,
    evaluation: SoftmaxTable,
    estimator: Estimator,
    model: Option<FiniteHorizonValues>,
}

/// The softmax table `name` (uniform, pi1, pi2 or a file) of a gridworld.
pub fn table(domain: Domain, name: &str) -> Result<SoftmaxTable> {
    match domains::resolve_policy(domain, name, ShippedPolicies::Embedded)? {
        DomainPolicy::Table(table) => Ok(table),
        DomainPolicy::Gaussian(_) => bail!("{name} is not a softmax table"),
    }
}

/// The gridworld of a tabular domain; the exact oracle has no other.
pub fn require_gridworld(domain: Domain) -> Result<ope_envs::Gridworld> {
    let Some(gridworld) = domain.gridworld() else {
        bail!(
            "the exact oracle needs a tabular domain (gridworld or stochastic-gridworld), not {}",
            domain.name()
        );
    };
    Ok(gridworld)
}

fn query(common: &Common) -> Result<ExactQuery> {
    require_gridworld(common.domain)?;
    Ok(ExactQuery {
        domain: common.domain,
        evaluation: table(common.domain, &common.eval)?,
        estimator: common.estimator,
        model: common.model,
    })
}

fn setup(query: &ExactQuery) -> Result<Setup> {
    let domain = query.domain;
    let gridworld = require_gridworld(domain)?;
    let estimator = Estimator::from(query.estimator);
    if estimator != Estimator::Dr {
        if let Some(model) = query.model {
            bail!(
                "--model {} applies to --estimator dr only: {} uses no model",
                clap::ValueEnum::to_possible_value(&model)
                    .map_or_else(String::new, |v| v.get_name().to_owned()),
                estimator.name()
            );
        }
    }
    let evaluation = query.evaluation.clone();
    evaluation
        .check_shape(gridworld.mdp().n_states(), ope_envs::Gridworld::N_ACTIONS)
        .map_err(|e| {
            anyhow::anyhow!("the evaluation policy does not fit {}: {e}", domain.name())
        })?;
    let model = match (estimator, query.model.unwrap_or(Model::Exact)) {
        (Estimator::Dr, Model::Exact) => Some(
            gridworld
                .mdp()
                .evaluate_table(evaluation.probability_matrix())?,
        ),
        _ => None,
    };
    // A zero model is the PDIS oracle: DR with v̂ = q̂ = 0 is PDIS trajectory by trajectory.
    let estimator = if estimator == Estimator::Dr && model.is_none() {
        Estimator::Pdis
    } else {
        estimator
    };
    Ok(Setup {
        domain,
        gridworld,
        evaluation,
        estimator,
        model,
    })
}

impl Setup {
    fn oracle(&self) -> Result<ExactOracle<'_>> {
        Ok(ExactOracle::new(
            self.gridworld.mdp(),
            self.evaluation.probability_matrix(),
            self.estimator,
            self.model.as_ref(),
        )?)
    }
}

/// The `exact-mse --json` output, fields in the documented order.
#[derive(Debug, serde::Serialize)]
pub struct ExactJson {
    /// The estimator.
    pub estimator: &'static str,
    /// ρ(πe).
    pub value: f64,
    /// E\[OPE²\] under the behavior policy.
    pub second_moment: f64,
    /// E\[OPE²\] − ρ², the MSE of one trajectory's estimate.
    pub mse_per_trajectory: f64,
    /// ‖∇θ MSE‖ at the behavior policy's logits.
    pub gradient_norm: f64,
}

/// The exact per-trajectory MSE of `query` under `behavior` (`bps exact-mse --json`).
pub fn exact_mse(query: &ExactQuery, behavior: &SoftmaxTable) -> Result<ExactJson> {
    let setup = setup(query)?;
    behavior
        .check_shape(setup.evaluation.n_states(), setup.evaluation.n_actions())
        .map_err(|e| {
            anyhow::anyhow!(
                "the behavior policy does not fit {}: {e}",
                setup.domain.name()
            )
        })?;
    let oracle = setup.oracle()?;
    let (mse, gradient) = oracle.mse_and_gradient(behavior.theta(), behavior.temperature())?;
    Ok(ExactJson {
        estimator: Estimator::from(query.estimator).name(),
        value: mse.value,
        second_moment: mse.second_moment,
        mse_per_trajectory: mse.mse_per_trajectory,
        gradient_norm: gradient.iter().map(|g| g * g).sum::<f64>().sqrt(),
    })
}

/// Runs `bps exact-mse`.
pub fn run(args: &Args) -> Result<()> {
    let query = query(&args.common)?;
    let behavior = table(query.domain, &args.behavior)?;
    let mse = exact_mse(&query, &behavior)?;
    if args.common.json {
        crate::outln!("{}", serde_json::to_string(&mse)?)?;
    } else {
        crate::outln!(
            "{} on {} with πe = {}, πb = {}: ρ(πe) = {:.6}, E[OPE²] = {:.6e}, per-trajectory MSE {:.6e} (‖∇θ MSE‖ = {:.3e})",
            Estimator::from(args.common.estimator).name().to_uppercase(),
            query.domain.name(),
            args.common.eval,
            args.behavior,
            mse.value,
            mse.second_moment,
            mse.mse_per_trajectory,
            mse.gradient_norm
        )?;
    }
    Ok(())
}

/// The `best-behavior --json` output but its `out`, fields in the documented order.
#[derive(Debug, serde::Serialize)]
pub struct BestJson {
    /// The estimator.
    pub estimator: &'static str,
    /// ρ(πe).
    pub value: f64,
    /// The per-trajectory MSE on-policy (πb = πe).
    pub on_policy_mse_per_trajectory: f64,
    /// The per-trajectory MSE under the best behavior policy found.
    pub best_mse_per_trajectory: f64,
    /// best / on-policy; null when the on-policy MSE is 0 to rounding (DR with an exact model
    /// of deterministic dynamics), where there is nothing to reduce.
    pub ratio: Option<f64>,
    /// IS only: the lowest MSE any behavior distribution over trajectories reaches.
    pub importance_sampling_floor: Option<f64>,
    /// L-BFGS iterations.
    pub iterations: usize,
    /// Whether the descent converged.
    pub converged: bool,
    /// Wall-clock seconds of the descent.
    pub seconds: f64,
}

/// The `best-behavior --json` output.
#[derive(serde::Serialize)]
struct BestFileJson<'a> {
    #[serde(flatten)]
    best: &'a BestJson,
    out: String,
}

/// The best softmax behavior policy for `query` by L-BFGS on the exact MSE, at most
/// `max_iterations` steps (`bps best-behavior`, without the file).
pub fn best_behavior(
    query: &ExactQuery,
    max_iterations: usize,
) -> Result<(SoftmaxTable, BestJson)> {
    let setup = setup(query)?;
    let oracle = setup.oracle()?;
    let started = Instant::now();
    let config = DescentConfig {
        max_iterations,
        ..DescentConfig::default()
    };
    let best = oracle.best_behavior(
        setup.evaluation.theta(),
        setup.evaluation.temperature(),
        config,
    )?;
    let seconds = started.elapsed().as_secs_f64();
    let policy = SoftmaxTable::new(
        setup.evaluation.n_states(),
        setup.evaluation.n_actions(),
        setup.evaluation.temperature(),
        best.logits.clone(),
    )?;
    let floor = (setup.estimator == Estimator::Is)
        .then(|| oracle.importance_sampling_floor())
        .flatten();
    let (on_policy, found) = (best.initial.mse_per_trajectory, best.mse.mse_per_trajectory);
    let rho2 = best.mse.value * best.mse.value;
    let ratio = (on_policy > 1e-12 * rho2.max(1.0)).then(|| found / on_policy);
    let output = BestJson {
        estimator: Estimator::from(query.estimator).name(),
        value: best.mse.value,
        on_policy_mse_per_trajectory: on_policy,
        best_mse_per_trajectory: found,
        ratio,
        importance_sampling_floor: floor,
        iterations: best.history.len() - 1,
        converged: best.converged,
        seconds,
    };
    Ok((policy, output))
}

/// Runs `bps best-behavior`.
pub fn best(args: &BestArgs) -> Result<()> {
    let query = query(&args.common)?;
    // Refused before the search, so that no work is lost; checked again when written.
    let out = NewFile::check(&args.out, args.force)?;
    let (policy, best) = best_behavior(&query, args.max_iterations)?;
    out.write(format!("{}\n", policy.to_json()).as_bytes())?;
    let BestJson {
        on_policy_mse_per_trajectory: on_policy,
        best_mse_per_trajectory: found,
        ratio,
        importance_sampling_floor: floor,
        iterations,
        converged,
        seconds,
        ..
    } = best;
    if args.common.json {
        let output = BestFileJson {
            best: &best,
            out: args.out.display().to_string(),
        };
        crate::outln!("{}", serde_json::to_string(&output)?)?;
    } else if ratio.is_none() {
        crate::outln!(
            "{} on {} with πe = {} already has zero MSE on-policy (to rounding): there is nothing for a behavior policy to reduce; πe written to {}",
            Estimator::from(args.common.estimator).name().to_uppercase(),
            query.domain.name(),
            args.common.eval,
            args.out.display()
        )?;
    } else {
        crate::outln!(
            "best softmax behavior policy for {} on {} with πe = {}: per-trajectory MSE {found:.6} against {on_policy:.6} on-policy (ratio {:.4}); {} L-BFGS steps in {seconds:.2}s{}; written to {}",
            Estimator::from(args.common.estimator).name().to_uppercase(),
            query.domain.name(),
            args.common.eval,
            ratio.unwrap_or(1.0),
            iterations,
            if converged {
                ""
            } else {
                " (stopped before convergence)"
            },
            args.out.display()
        )?;
        if let Some(floor) = floor {
            crate::outln!(
                "no behavior distribution over trajectories, Markov or not, goes below {floor:.6} with IS"
            )?;
        }
    }
    Ok(())
}
