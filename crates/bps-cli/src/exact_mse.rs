//! `bps exact-mse` and `bps best-behavior`: the exact per-trajectory MSE of IS, PDIS or DR
//! under a behavior policy on a gridworld or a user's MDP, and the best softmax behavior policy
//! (the exact oracle of `bps::exact`).

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Result, bail};
use bps::exact::{DescentConfig, ExactOracle};
use ope_core::Estimator;
use ope_envs::FiniteHorizonValues;
use ope_policies::SoftmaxTable;

use crate::args::{ExactEstimatorArg, parse_count};
use crate::output::NewFile;
use crate::tabular::{Behavior, Source, TabularProblem};

/// The DR model for the exact oracle.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Model {
    /// v̂, q̂ of πe in the true MDP (the best case for DR).
    Exact,
    /// v̂ = q̂ = 0 (DR is then PDIS).
    Zero,
}

impl Model {
    /// The flag value.
    pub fn name(self) -> &'static str {
        match self {
            Self::Exact => "exact",
            Self::Zero => "zero",
        }
    }
}

/// Flags shared by both commands.
#[derive(clap::Args)]
struct Common {
    #[command(flatten)]
    source: Source,
    /// The evaluation policy: uniform, pi1, pi2 (built-in domains) or a softmax-table file.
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
    /// The behavior policy: uniform, pi1, pi2 (built-in domains), a softmax-table file or a
    /// time-dependent-table file (as `bps design` writes).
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

/// What the exact oracle is asked about: a tabular MDP, an evaluation policy, an estimator and
/// DR's model (default exact; only with DR).
#[derive(Debug, Clone)]
pub struct ExactQuery {
    /// A gridworld or a user's MDP.
    pub problem: TabularProblem,
    /// The evaluation policy.
    pub evaluation: SoftmaxTable,
    /// The estimator whose MSE is computed.
    pub estimator: ExactEstimatorArg,
    /// DR's fixed model.
    pub model: Option<Model>,
}

/// A checked query: the estimator the oracle runs (DR with the zero model is PDIS) and DR's
/// model.
pub(crate) struct Setup<'a> {
    pub(crate) query: &'a ExactQuery,
    pub(crate) estimator: Estimator,
    pub(crate) model: Option<FiniteHorizonValues>,
}

fn query(common: &Common) -> Result<ExactQuery> {
    let problem = TabularProblem::from_source(&common.source)?;
    let evaluation = problem.evaluation_policy(&common.eval)?;
    Ok(ExactQuery {
        problem,
        evaluation,
        estimator: common.estimator,
        model: common.model,
    })
}

/// Checks that `--model` goes with DR only, and the evaluation policy's shape; builds DR's
/// model.
pub(crate) fn setup(query: &ExactQuery) -> Result<Setup<'_>> {
    let estimator = Estimator::from(query.estimator);
    if estimator != Estimator::Dr {
        if let Some(model) = query.model {
            bail!(
                "--model {} applies to --estimator dr only: {} uses no model",
                model.name(),
                estimator.name()
            );
        }
    }
    query.problem.check_table(&query.evaluation, "evaluation")?;
    let mdp = &query.problem.mdp;
    let model = match (estimator, query.model.unwrap_or(Model::Exact)) {
        (Estimator::Dr, Model::Exact) => {
            Some(mdp.evaluate_table(query.evaluation.probability_matrix())?)
        }
        _ => None,
    };
    // A zero model is the PDIS oracle: DR with v̂ = q̂ = 0 is PDIS trajectory by trajectory.
    let estimator = if estimator == Estimator::Dr && model.is_none() {
        Estimator::Pdis
    } else {
        estimator
    };
    Ok(Setup {
        query,
        estimator,
        model,
    })
}

impl Setup<'_> {
    pub(crate) fn oracle(&self) -> Result<ExactOracle<'_>> {
        Ok(ExactOracle::new(
            &self.query.problem.mdp,
            self.query.evaluation.probability_matrix(),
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
    /// ‖∇θ MSE‖ at a softmax behavior policy's logits; null for a time-dependent behavior.
    pub gradient_norm: Option<f64>,
}

/// The exact per-trajectory MSE of `query` under `behavior` (`bps exact-mse --json`).
pub fn exact_mse(query: &ExactQuery, behavior: &Behavior) -> Result<ExactJson> {
    let setup = setup(query)?;
    let oracle = setup.oracle()?;
    let (mse, gradient_norm) = match behavior {
        Behavior::Stationary(table) => {
            query.problem.check_table(table, "behavior")?;
            let (mse, gradient) = oracle.mse_and_gradient(table.theta(), table.temperature())?;
            (
                mse,
                Some(gradient.iter().map(|g| g * g).sum::<f64>().sqrt()),
            )
        }
        Behavior::TimeDependent(table) => {
            let (n_states, n_actions) = query.problem.shape();
            if (table.n_states(), table.n_actions()) != (n_states, n_actions) {
                bail!(
                    "the behavior policy does not fit {}: it has {} states × {} actions, the \
                     MDP {n_states} × {n_actions}",
                    query.problem.name,
                    table.n_states(),
                    table.n_actions()
                );
            }
            (oracle.mse_time_dependent(table.probability_layers())?, None)
        }
    };
    Ok(ExactJson {
        estimator: Estimator::from(query.estimator).name(),
        value: mse.value,
        second_moment: mse.second_moment,
        mse_per_trajectory: mse.mse_per_trajectory,
        gradient_norm,
    })
}

/// Runs `bps exact-mse`.
pub fn run(args: &Args) -> Result<()> {
    let query = query(&args.common)?;
    let behavior = query.problem.behavior_policy(&args.behavior)?;
    let mse = exact_mse(&query, &behavior)?;
    if args.common.json {
        crate::outln!("{}", serde_json::to_string(&mse)?)?;
    } else {
        let gradient = mse
            .gradient_norm
            .map_or_else(String::new, |g| format!(" (‖∇θ MSE‖ = {g:.3e})"));
        crate::outln!(
            "{} on {} with πe = {}, πb = {}: ρ(πe) = {:.6}, E[OPE²] = {:.6e}, per-trajectory MSE {:.6e}{gradient}",
            Estimator::from(args.common.estimator).name().to_uppercase(),
            query.problem.name,
            args.common.eval,
            args.behavior,
            mse.value,
            mse.second_moment,
            mse.mse_per_trajectory,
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
        query.evaluation.theta(),
        query.evaluation.temperature(),
        config,
    )?;
    let seconds = started.elapsed().as_secs_f64();
    let policy = SoftmaxTable::new(
        query.evaluation.n_states(),
        query.evaluation.n_actions(),
        query.evaluation.temperature(),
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
            query.problem.name,
            args.common.eval,
            args.out.display()
        )?;
    } else {
        crate::outln!(
            "best softmax behavior policy for {} on {} with πe = {}: per-trajectory MSE {found:.6} against {on_policy:.6} on-policy (ratio {:.4}); {} L-BFGS steps in {seconds:.2}s{}; written to {}",
            Estimator::from(args.common.estimator).name().to_uppercase(),
            query.problem.name,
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
