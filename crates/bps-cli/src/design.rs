//! `bps design`: the variance-optimal time-dependent behavior policy of a tabular problem
//! (`bps::design`, μ*_t ∝ πe √U_t mixed with ε πe), written as a time-dependent-table file, with
//! its exact per-trajectory MSE beside on-policy Monte Carlo's and the best stationary softmax
//! behavior policy's (`best-behavior`'s descent).

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Result, bail};
use bps::design::{DEFAULT_DESIGN_EPSILON, DesignConfig, optimal_behavior};
use bps::exact::{DescentConfig, ExactOracle};
use ope_core::Estimator;
use ope_policies::TimeDependentTable;

use crate::args::{ExactEstimatorArg, parse_count};
use crate::exact_mse::{ExactQuery, Model, setup};
use crate::output::NewFile;
use crate::tabular::{Source, TabularProblem};

/// The estimators the closed-form design is for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum DesignEstimatorArg {
    /// Per-decision importance sampling.
    Pdis,
    /// Doubly robust, with the fixed model of `--model`.
    Dr,
}

impl From<DesignEstimatorArg> for ExactEstimatorArg {
    fn from(arg: DesignEstimatorArg) -> Self {
        match arg {
            DesignEstimatorArg::Pdis => Self::Pdis,
            DesignEstimatorArg::Dr => Self::Dr,
        }
    }
}

/// Flags of `bps design`.
#[derive(clap::Args)]
#[command(allow_negative_numbers = true)]
pub struct Args {
    #[command(flatten)]
    source: Source,
    /// The evaluation policy: uniform, pi1, pi2 (built-in domains) or a softmax-table file.
    #[arg(long)]
    eval: String,
    /// The estimator the behavior is designed for.
    #[arg(long, value_enum, default_value = "pdis")]
    estimator: DesignEstimatorArg,
    /// DR's fixed model (default exact); only with --estimator dr.
    #[arg(long, value_enum)]
    model: Option<Model>,
    /// ε in (0, 1]: the behavior written is (1 − ε) μ* + ε πe, so no ratio exceeds 1/ε.
    #[arg(long, default_value_t = DEFAULT_DESIGN_EPSILON)]
    epsilon: f64,
    /// Where to write the behavior (time-dependent-table JSON, SPEC §8.1); an existing file is
    /// refused unless --force is given.
    #[arg(long)]
    out: PathBuf,
    /// Replace --out if it exists.
    #[arg(long)]
    force: bool,
    /// The most L-BFGS iterations of the best stationary softmax behavior compared with.
    #[arg(long, value_parser = parse_count, default_value_t = DescentConfig::default().max_iterations)]
    max_iterations: usize,
    /// Print one JSON object instead of a summary.
    #[arg(long)]
    json: bool,
}

/// What `bps design` is asked: the oracle's query (its estimator PDIS or DR), ε, and the
/// iterations of the stationary descent it is compared with.
#[derive(Debug, Clone)]
pub struct DesignQuery {
    /// The MDP, πe, the estimator (pdis or dr) and DR's model.
    pub exact: ExactQuery,
    /// ε ∈ (0, 1].
    pub epsilon: f64,
    /// The most L-BFGS iterations of the best stationary softmax behavior.
    pub max_iterations: usize,
}

/// The `design --json` output but its `out`, fields in the documented order. Every MSE is the
/// exact per-trajectory MSE E\[OPE²\] − ρ² computed by the forward recursion of the exact
/// oracle; every ratio divides by Monte Carlo's and is null when that is 0 to rounding.
#[derive(Debug, Clone, serde::Serialize)]
pub struct DesignJson {
    /// pdis or dr.
    pub estimator: &'static str,
    /// DR's model (exact or zero); null for PDIS.
    pub model: Option<&'static str>,
    /// ε.
    pub epsilon: f64,
    /// ρ(πe).
    pub value: f64,
    /// L, the number of step tables written.
    pub horizon: usize,
    /// On-policy Monte Carlo: Var(G) under πe.
    pub mc_mse_per_trajectory: f64,
    /// The estimator on-policy (μ = πe): Monte Carlo's for PDIS.
    pub on_policy_mse_per_trajectory: f64,
    /// The best stationary softmax behavior policy found by L-BFGS from θe.
    pub best_stationary_mse_per_trajectory: f64,
    /// Whether that descent converged.
    pub best_stationary_converged: bool,
    /// The time-dependent behavior written (the floored optimum).
    pub design_mse_per_trajectory: f64,
    /// on-policy / MC.
    pub on_policy_ratio: Option<f64>,
    /// best stationary / MC.
    pub best_stationary_ratio: Option<f64>,
    /// design / MC.
    pub design_ratio: Option<f64>,
    /// Wall-clock seconds of the design and the descent.
    pub seconds: f64,
}

/// The `design --json` output.
#[derive(serde::Serialize)]
struct DesignFileJson<'a> {
    #[serde(flatten)]
    design: &'a DesignJson,
    out: String,
}

/// Checks ε ∈ (0, 1].
///
/// # Errors
/// Naming `--epsilon` and the value.
pub fn check_epsilon(epsilon: f64) -> Result<()> {
    if !(epsilon > 0.0 && epsilon <= 1.0) {
        bail!(
            "--epsilon must lie in (0, 1], got {epsilon}: the behavior is (1 − ε) μ* + ε πe, \
             whose ratios are at most 1/ε"
        );
    }
    Ok(())
}

/// The variance-optimal time-dependent behavior of `query` and the comparison of `bps design`
/// (without the file).
///
/// # Errors
/// A bad ε, `--model` without DR, a policy that does not fit, or the design's errors.
pub fn design(query: &DesignQuery) -> Result<(TimeDependentTable, DesignJson)> {
    check_epsilon(query.epsilon)?;
    let exact = &query.exact;
    let asked = Estimator::from(exact.estimator);
    if !matches!(asked, Estimator::Pdis | Estimator::Dr) {
        bail!(
            "the closed-form design is for --estimator pdis or dr, not {}",
            asked.name()
        );
    }
    let setup = setup(exact)?;
    let started = Instant::now();
    let mdp = &exact.problem.mdp;
    let evaluation = exact.evaluation.probability_matrix();
    let config = DesignConfig {
        epsilon: query.epsilon,
        ..DesignConfig::default()
    };
    let optimum = optimal_behavior(
        mdp,
        evaluation,
        setup.estimator,
        setup.model.as_ref(),
        config,
    )?;
    let table = optimum.to_table()?;
    let oracle = setup.oracle()?;
    let designed = oracle.mse_time_dependent(table.probability_layers())?;
    let on_policy = oracle.mse(evaluation)?;
    let mc = ExactOracle::new(mdp, evaluation, Estimator::Pdis, None)?.mse(evaluation)?;
    let descent = DescentConfig {
        max_iterations: query.max_iterations,
        ..DescentConfig::default()
    };
    let best = oracle.best_behavior(
        exact.evaluation.theta(),
        exact.evaluation.temperature(),
        descent,
    )?;
    let seconds = started.elapsed().as_secs_f64();
    let mc_mse = mc.mse_per_trajectory;
    let rho2 = mc.value * mc.value;
    let ratio = |mse: f64| (mc_mse > 1e-12 * rho2.max(1.0)).then(|| mse / mc_mse);
    let output = DesignJson {
        estimator: asked.name(),
        model: (asked == Estimator::Dr).then(|| exact.model.unwrap_or(Model::Exact).name()),
        epsilon: query.epsilon,
        value: mc.value,
        horizon: table.n_steps(),
        mc_mse_per_trajectory: mc_mse,
        on_policy_mse_per_trajectory: on_policy.mse_per_trajectory,
        best_stationary_mse_per_trajectory: best.mse.mse_per_trajectory,
        best_stationary_converged: best.converged,
        design_mse_per_trajectory: designed.mse_per_trajectory,
        on_policy_ratio: ratio(on_policy.mse_per_trajectory),
        best_stationary_ratio: ratio(best.mse.mse_per_trajectory),
        design_ratio: ratio(designed.mse_per_trajectory),
        seconds,
    };
    Ok((table, output))
}

/// Runs `bps design`.
pub fn run(args: &Args) -> Result<()> {
    check_epsilon(args.epsilon)?;
    // Refused before the work, so that none is lost; checked again when written.
    let out = NewFile::check(&args.out, args.force)?;
    let problem = TabularProblem::from_source(&args.source)?;
    let evaluation = problem.evaluation_policy(&args.eval)?;
    let query = DesignQuery {
        exact: ExactQuery {
            problem,
            evaluation,
            estimator: args.estimator.into(),
            model: args.model,
        },
        epsilon: args.epsilon,
        max_iterations: args.max_iterations,
    };
    let (table, design) = design(&query)?;
    out.write(format!("{}\n", table.to_json()).as_bytes())?;
    if args.json {
        let output = DesignFileJson {
            design: &design,
            out: args.out.display().to_string(),
        };
        crate::outln!("{}", serde_json::to_string(&output)?)?;
        return Ok(());
    }
    let name = design.estimator.to_uppercase();
    let model = design
        .model
        .map_or_else(String::new, |m| format!(" ({m} model)"));
    crate::outln!(
        "{name}{model} on {} with πe = {} (ρ(πe) = {:.6}, horizon {}): exact per-trajectory MSE, and its ratio to Monte Carlo's",
        query.exact.problem.name,
        args.eval,
        design.value,
        design.horizon
    )?;
    let ratio = |r: Option<f64>| r.map_or_else(|| "-".to_owned(), |r| format!("{r:.4}"));
    let mut rows = vec![(
        "on-policy Monte Carlo".to_owned(),
        design.mc_mse_per_trajectory,
        ratio(design.on_policy_ratio.map(|_| 1.0)),
    )];
    if design.estimator == "dr" {
        rows.push((
            format!("on-policy {name}"),
            design.on_policy_mse_per_trajectory,
            ratio(design.on_policy_ratio),
        ));
    }
    let stopped = if design.best_stationary_converged {
        ""
    } else {
        " (not converged)"
    };
    rows.push((
        format!("best stationary softmax{stopped}"),
        design.best_stationary_mse_per_trajectory,
        ratio(design.best_stationary_ratio),
    ));
    rows.push((
        format!("time-dependent optimum (ε = {})", design.epsilon),
        design.design_mse_per_trajectory,
        ratio(design.design_ratio),
    ));
    for (label, mse, ratio) in rows {
        crate::outln!("  {label:<40} {mse:>14.6e}  {ratio}")?;
    }
    if design.design_ratio.is_none() {
        crate::outln!(
            "  Monte Carlo already has zero MSE (to rounding): there is nothing for a behavior policy to reduce"
        )?;
    }
    crate::outln!(
        "the time-dependent behavior ({} step table{}) written to {}",
        design.horizon,
        if design.horizon == 1 { "" } else { "s" },
        args.out.display()
    )?;
    Ok(())
}
