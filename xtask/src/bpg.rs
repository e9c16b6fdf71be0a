//! `cargo xtask bpg --domain D --policy P --method M [--iterations N] [--batch K]
//! [--step-size A] [--seed S] [--json]`: one behavior-policy-search run, with its final
//! estimate and how the uncentered variance moved.

use anyhow::{Result, bail};

use crate::domains::{self, Domain, Loaded};
use crate::progress::with_progress;
use crate::reproduce::config::{MethodKind, batch_size, default_step_size};
use crate::reproduce::run::{RunSpec, run_search};

/// Flags of `cargo xtask bpg`.
#[derive(clap::Args)]
pub(crate) struct Args {
    /// gridworld, stochastic-gridworld, cartpole-swingup or acrobot.
    #[arg(long)]
    domain: String,
    /// uniform, pi1 or pi2 (gridworlds), pie (continuous domains), or a policy file.
    #[arg(long)]
    policy: String,
    /// mc, bpg (IS), pdis-bpg, dr-bpg (gridworlds) or oracle-cem.
    #[arg(long, default_value = "bpg")]
    method: String,
    /// Iterations (default 100 on the gridworlds, 50 on the continuous domains).
    #[arg(long)]
    iterations: Option<usize>,
    /// k, trajectories per iteration (default SPEC §4's: 100 on the gridworlds, 500 otherwise).
    #[arg(long)]
    batch: Option<usize>,
    /// α (default: the step size the reproduce experiments use for this domain, policy and
    /// method).
    #[arg(long, allow_hyphen_values = true)]
    step_size: Option<f64>,
    /// The run's seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Print one JSON object instead of a summary.
    #[arg(long)]
    json: bool,
}

/// One iteration in the `--json` output.
#[derive(serde::Serialize)]
struct JsonIteration {
    iteration: usize,
    n_trajectories: usize,
    estimate: f64,
    uncentered_variance: f64,
}

/// The `--json` output, fields in the documented order.
#[derive(serde::Serialize)]
struct JsonOutput<'a> {
    method: &'a str,
    domain: &'a str,
    policy: &'a str,
    estimate: f64,
    std_error: f64,
    n_trajectories: usize,
    n_steps: usize,
    termination: &'a str,
    iterations: Vec<JsonIteration>,
}

fn method_kind(method: &str, step_size: f64) -> Result<MethodKind> {
    Ok(match method {
        "mc" => MethodKind::Mc,
        "bpg" => MethodKind::Bpg { step_size },
        "pdis-bpg" => MethodKind::PdisBpg { step_size },
        "dr-bpg" => MethodKind::DrBpg { step_size },
        "oracle-cem" => MethodKind::OracleCem,
        other => {
            bail!("unknown method {other:?}; expected one of mc, bpg, pdis-bpg, dr-bpg, oracle-cem")
        }
    })
}

pub(crate) fn run(args: &Args) -> Result<()> {
    let domain = Domain::from_name(&args.domain)?;
    let per_decision = matches!(args.method.as_str(), "pdis-bpg" | "dr-bpg");
    let step_size = args
        .step_size
        .unwrap_or_else(|| default_step_size(domain, &args.policy, per_decision));
    if !(step_size.is_finite() && step_size > 0.0) {
        bail!("--step-size must be finite and positive, got {step_size}");
    }
    let kind = method_kind(&args.method, step_size)?;
    if matches!(kind, MethodKind::DrBpg { .. }) && !domain.is_tabular() {
        bail!("dr-bpg needs a model of the MDP, which only the gridworlds have");
    }
    let batch = args.batch.unwrap_or_else(|| batch_size(domain));
    if batch < 2 {
        bail!(
            "--batch must be at least 2 (the baseline and the standard error need two), got {batch}"
        );
    }
    let iterations = args
        .iterations
        .unwrap_or(if domain.is_tabular() { 100 } else { 50 });
    if iterations == 0 {
        bail!("--iterations must be at least 1");
    }
    let policy = domains::resolve_policy(domain, &args.policy, &domains::shipped_policies_dir())?;
    let loaded = Loaded::new(domain, policy)?;
    let spec = RunSpec {
        kind,
        iterations,
        batch_size: batch,
        seed: args.seed,
    };
    let label = format!("{} {} {}", args.method, domain.name(), args.policy);
    let report = with_progress(&label, iterations as u64, 2, |progress| {
        run_search(&loaded, &spec, &mut |_| {
            progress.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        })
    })?;
    let last = report.last();
    if args.json {
        let output = JsonOutput {
            method: &args.method,
            domain: domain.name(),
            policy: &args.policy,
            estimate: last.estimate,
            std_error: last.std_error,
            n_trajectories: last.n_trajectories,
            n_steps: last.n_steps,
            termination: report.termination.name(),
            iterations: report
                .records
                .iter()
                .map(|r| JsonIteration {
                    iteration: r.iteration,
                    n_trajectories: r.n_trajectories,
                    estimate: r.estimate,
                    uncentered_variance: r.uncentered_variance,
                })
                .collect(),
        };
        println!("{}", serde_json::to_string(&output)?);
        return Ok(());
    }
    let (lo, hi) = (
        last.estimate - 1.959964 * last.std_error,
        last.estimate + 1.959964 * last.std_error,
    );
    println!(
        "{} on {} with πe = {}: estimate {:.6}, 95% interval [{lo:.6}, {hi:.6}] (naive: the terms are unbiased but not independent)",
        args.method,
        domain.name(),
        args.policy,
        last.estimate
    );
    println!(
        "{} trajectories, {} environment steps{}; {}",
        last.n_trajectories,
        last.n_steps,
        if last.n_extra_trajectories > 0 {
            format!(
                " (+{} uncounted scoring trajectories)",
                last.n_extra_trajectories
            )
        } else {
            String::new()
        },
        report.termination
    );
    // The uncentered variance (1/k) Σ OPE² is noisy batch to batch: compare the first and last
    // tenths of the run.
    let n = report.records.len();
    let tenth = (n / 10).max(1);
    let mean = |records: &[bps::IterationRecord]| {
        records.iter().map(|r| r.uncentered_variance).sum::<f64>() / records.len() as f64
    };
    println!(
        "uncentered variance (1/k)Σ OPE²: {:.6} over the first {tenth} iteration(s), {:.6} over the last {tenth}",
        mean(&report.records[..tenth]),
        mean(&report.records[n - tenth..])
    );
    Ok(())
}
