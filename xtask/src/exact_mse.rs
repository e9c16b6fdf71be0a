//! `cargo xtask exact-mse` and `cargo xtask best-behavior`: the exact per-trajectory MSE of IS,
//! PDIS or DR under a softmax behavior policy on a gridworld, and the best softmax behavior
//! policy (the exact oracle of `bps::exact`).

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Result, bail};
use bps::exact::{DescentConfig, ExactOracle};
use ope_core::Estimator;
use ope_envs::FiniteHorizonValues;
use ope_policies::SoftmaxTable;

use crate::domains::{self, Domain, DomainPolicy};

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
    #[arg(long)]
    domain: String,
    /// The evaluation policy: uniform, pi1, pi2 or a softmax-table JSON file.
    #[arg(long)]
    eval: String,
    /// is, pdis or dr.
    #[arg(long, default_value = "is")]
    estimator: String,
    /// DR's fixed model.
    #[arg(long, value_enum, default_value = "exact")]
    model: Model,
    /// Print one JSON object instead of a summary.
    #[arg(long)]
    json: bool,
}

/// Flags of `cargo xtask exact-mse`.
#[derive(clap::Args)]
pub(crate) struct Args {
    #[command(flatten)]
    common: Common,
    /// The behavior policy: uniform, pi1, pi2 or a softmax-table JSON file.
    #[arg(long)]
    behavior: String,
}

/// Flags of `cargo xtask best-behavior`.
#[derive(clap::Args)]
pub(crate) struct BestArgs {
    #[command(flatten)]
    common: Common,
    /// Where to write the best behavior policy (softmax-table JSON, SPEC §4).
    #[arg(long)]
    out: PathBuf,
    /// The most L-BFGS iterations.
    #[arg(long, default_value_t = DescentConfig::default().max_iterations)]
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
    match domains::resolve_policy(domain, name, &domains::shipped_policies_dir())? {
        DomainPolicy::Table(table) => Ok(table),
        DomainPolicy::Gaussian(_) => bail!("{name} is not a softmax table"),
    }
}

fn setup(common: &Common) -> Result<Setup> {
    let domain = Domain::from_name(&common.domain)?;
    let Some(gridworld) = domain.gridworld() else {
        bail!(
            "the exact oracle needs a tabular domain (gridworld or stochastic-gridworld), not {}",
            domain.name()
        );
    };
    let estimator = match common.estimator.as_str() {
        "is" => Estimator::Is,
        "pdis" => Estimator::Pdis,
        "dr" => Estimator::Dr,
        other => bail!("unknown estimator {other:?}; expected is, pdis or dr"),
    };
    let evaluation = table(domain, &common.eval)?;
    let model = match (estimator, common.model) {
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

pub(crate) fn run(args: &Args) -> Result<()> {
    let setup = setup(&args.common)?;
    let behavior = table(setup.domain, &args.behavior)?;
    behavior.check_shape(setup.evaluation.n_states(), setup.evaluation.n_actions())?;
    let oracle = setup.oracle()?;
    let (mse, gradient) = oracle.mse_and_gradient(behavior.theta(), behavior.temperature())?;
    let gradient_norm = gradient.iter().map(|g| g * g).sum::<f64>().sqrt();
    if args.common.json {
        let output = ExactJson {
            estimator: &args.common.estimator,
            value: mse.value,
            second_moment: mse.second_moment,
            mse_per_trajectory: mse.mse_per_trajectory,
            gradient_norm,
        };
        println!("{}", serde_json::to_string(&output)?);
    } else {
        println!(
            "{} on {} with πe = {}, πb = {}: ρ(πe) = {:.6}, E[OPE²] = {:.6e}, per-trajectory MSE {:.6e} (‖∇θ MSE‖ = {:.3e})",
            args.common.estimator.to_uppercase(),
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

pub(crate) fn best(args: &BestArgs) -> Result<()> {
    let setup = setup(&args.common)?;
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
    policy.save_json(&args.out)?;
    let floor = (setup.estimator == Estimator::Is)
        .then(|| oracle.importance_sampling_floor())
        .flatten();
    let (on_policy, found) = (best.initial.mse_per_trajectory, best.mse.mse_per_trajectory);
    let rho2 = best.mse.value * best.mse.value;
    let ratio = (on_policy > 1e-12 * rho2.max(1.0)).then(|| found / on_policy);
    if args.common.json {
        let output = BestJson {
            estimator: &args.common.estimator,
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
            args.common.estimator.to_uppercase(),
            setup.domain.name(),
            args.common.eval,
            args.out.display()
        );
    } else {
        println!(
            "best softmax behavior policy for {} on {} with πe = {}: per-trajectory MSE {found:.6} against {on_policy:.6} on-policy (ratio {:.4}); {} L-BFGS steps in {seconds:.2}s{}; written to {}",
            args.common.estimator.to_uppercase(),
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
