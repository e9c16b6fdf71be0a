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
enum Model {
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

/// A gridworld, its evaluation policy and the oracle's model.
struct Setup {
    domain: Domain,
    gridworld: ope_envs::Gridworld,
    evaluation: SoftmaxTable,
    estimator: Estimator,
    model: Option<FiniteHorizonValues>,
}

fn table(domain: Domain, name: &str) -> Result<SoftmaxTable> {
    match domains::resolve_policy(domain, name, ShippedPolicies::Embedded)? {
        DomainPolicy::Table(table) => Ok(table),
        DomainPolicy::Gaussian(_) => bail!("{name} is not a softmax table"),
    }
}

fn setup(common: &Common) -> Result<Setup> {
    let domain = common.domain;
    let Some(gridworld) = domain.gridworld() else {
        bail!(
            "the exact oracle needs a tabular domain (gridworld or stochastic-gridworld), not {}",
            domain.name()
        );
    };
    let estimator = Estimator::from(common.estimator);
    if estimator != Estimator::Dr {
        if let Some(model) = common.model {
            bail!(
                "--model {} applies to --estimator dr only: {} uses no model",
                clap::ValueEnum::to_possible_value(&model)
                    .map_or_else(String::new, |v| v.get_name().to_owned()),
                estimator.name()
            );
        }
    }
    let evaluation = table(domain, &common.eval)?;
    let model = match (estimator, common.model.unwrap_or(Model::Exact)) {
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
#[derive(serde::Serialize)]
struct ExactJson<'a> {
    estimator: &'a str,
    value: f64,
    second_moment: f64,
    mse_per_trajectory: f64,
    gradient_norm: f64,
}

/// Runs `bps exact-mse`.
pub fn run(args: &Args) -> Result<()> {
    let setup = setup(&args.common)?;
    let behavior = table(setup.domain, &args.behavior)?;
    behavior.check_shape(setup.evaluation.n_states(), setup.evaluation.n_actions())?;
    let oracle = setup.oracle()?;
    let (mse, gradient) = oracle.mse_and_gradient(behavior.theta(), behavior.temperature())?;
    let gradient_norm = gradient.iter().map(|g| g * g).sum::<f64>().sqrt();
    if args.common.json {
        let output = ExactJson {
            estimator: Estimator::from(args.common.estimator).name(),
            value: mse.value,
            second_moment: mse.second_moment,
            mse_per_trajectory: mse.mse_per_trajectory,
            gradient_norm,
        };
        println!("{}", serde_json::to_string(&output)?);
    } else {
        println!(
            "{} on {} with πe = {}, πb = {}: ρ(πe) = {:.6}, E[OPE²] = {:.6e}, per-trajectory MSE {:.6e} (‖∇θ MSE‖ = {:.3e})",
            Estimator::from(args.common.estimator).name().to_uppercase(),
            setup.domain.name(),
            args.common.eval,
            args.behavior,
            mse.value,
            mse.second_moment,
            mse.mse_per_trajectory,
            gradient_norm
        );
    }
    Ok(())
}

/// The `best-behavior --json` output.
#[derive(serde::Serialize)]
struct BestJson<'a> {
    estimator: &'a str,
    value: f64,
    on_policy_mse_per_trajectory: f64,
    best_mse_per_trajectory: f64,
    /// best / on-policy; null when the on-policy MSE is 0 to rounding (DR with an exact model
    /// of deterministic dynamics), where there is nothing to reduce.
    ratio: Option<f64>,
    importance_sampling_floor: Option<f64>,
    iterations: usize,
    converged: bool,
    seconds: f64,
    out: String,
}

/// Runs `bps best-behavior`.
pub fn best(args: &BestArgs) -> Result<()> {
    let setup = setup(&args.common)?;
    // Refused before the search, so that no work is lost; checked again when written.
    let out = NewFile::check(&args.out, args.force)?;
    let oracle = setup.oracle()?;
    let started = Instant::now();
    let config = DescentConfig {
        max_iterations: args.max_iterations,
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
    out.write(format!("{}\n", policy.to_json()).as_bytes())?;
    let floor = (setup.estimator == Estimator::Is)
        .then(|| oracle.importance_sampling_floor())
        .flatten();
    let (on_policy, found) = (best.initial.mse_per_trajectory, best.mse.mse_per_trajectory);
    let rho2 = best.mse.value * best.mse.value;
    let ratio = (on_policy > 1e-12 * rho2.max(1.0)).then(|| found / on_policy);
    if args.common.json {
        let output = BestJson {
            estimator: Estimator::from(args.common.estimator).name(),
            value: best.mse.value,
            on_policy_mse_per_trajectory: on_policy,
            best_mse_per_trajectory: found,
            ratio,
            importance_sampling_floor: floor,
            iterations: best.history.len() - 1,
            converged: best.converged,
            seconds,
            out: args.out.display().to_string(),
        };
        println!("{}", serde_json::to_string(&output)?);
    } else if ratio.is_none() {
        println!(
            "{} on {} with πe = {} already has zero MSE on-policy (to rounding): there is nothing for a behavior policy to reduce; πe written to {}",
            Estimator::from(args.common.estimator).name().to_uppercase(),
            setup.domain.name(),
            args.common.eval,
            args.out.display()
        );
    } else {
        println!(
            "best softmax behavior policy for {} on {} with πe = {}: per-trajectory MSE {found:.6} against {on_policy:.6} on-policy (ratio {:.4}); {} L-BFGS steps in {seconds:.2}s{}; written to {}",
            Estimator::from(args.common.estimator).name().to_uppercase(),
            setup.domain.name(),
            args.common.eval,
            ratio.unwrap_or(1.0),
            best.history.len() - 1,
            if best.converged {
                ""
            } else {
                " (stopped before convergence)"
            },
            args.out.display()
        );
        if let Some(floor) = floor {
            println!(
                "no behavior distribution over trajectories, Markov or not, goes below {floor:.6} with IS"
            );
        }
    }
    Ok(())
}
