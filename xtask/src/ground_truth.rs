//! `cargo xtask ground-truth DOMAIN --policy POLICY [--rollouts N] [--seed S] [--json]`: the
//! true value of a policy, exact by dynamic programming on the gridworlds (unless `--rollouts`
//! is given) and by Monte Carlo otherwise (default 1,000,000 roll-outs, SPEC §6).

use anyhow::{Result, bail};
use ope_envs::DEFAULT_N_ROLLOUTS;

use crate::domains::{self, Domain, DomainPolicy, GROUND_TRUTH_SEED};
use crate::progress::with_progress;

/// Flags of `cargo xtask ground-truth`.
#[derive(clap::Args)]
pub(crate) struct Args {
    /// gridworld, stochastic-gridworld, cartpole-swingup or acrobot.
    domain: String,
    /// uniform, pi1 or pi2 (gridworlds), pie (continuous domains), or a policy file.
    #[arg(long)]
    policy: String,
    /// Estimate by this many Monte Carlo roll-outs (default: exact on the gridworlds,
    /// 1,000,000 on the continuous domains).
    #[arg(long)]
    rollouts: Option<usize>,
    /// Seed of the Monte Carlo roll-outs (roll-out i is seeded from the pair seed, i).
    #[arg(long, default_value_t = GROUND_TRUTH_SEED)]
    seed: u64,
    /// Print one JSON object instead of a sentence.
    #[arg(long)]
    json: bool,
}

/// The `--json` output, fields in the documented order.
#[derive(serde::Serialize)]
struct JsonOutput<'a> {
    domain: &'a str,
    policy: &'a str,
    value: f64,
    std_error: f64,
    method: &'static str,
    n_rollouts: Option<usize>,
}

/// Runs below this many roll-outs show no progress.
const PROGRESS_MIN_ROLLOUTS: u64 = 50_000;

pub(crate) fn run(args: &Args) -> Result<()> {
    let domain = Domain::from_name(&args.domain)?;
    let policy = domains::resolve_policy(domain, &args.policy, &domains::shipped_policies_dir())?;
    let (value, std_error, n_rollouts) = match (&policy, args.rollouts) {
        (DomainPolicy::Table(table), None) => (domains::exact_value(domain, table)?, 0.0, None),
        (_, rollouts) => {
            let n = rollouts.unwrap_or(DEFAULT_N_ROLLOUTS);
            if n < 2 {
                bail!("--rollouts must be at least 2 (a standard error needs two), got {n}");
            }
            let label = format!("{} {}", domain.name(), args.policy);
            let estimate = with_progress(&label, n as u64, PROGRESS_MIN_ROLLOUTS, |progress| {
                domains::monte_carlo(domain, &policy, n, args.seed, progress)
            })?;
            (estimate.value, estimate.std_error, Some(n))
        }
    };
    let method = if n_rollouts.is_some() {
        "monte-carlo"
    } else {
        "exact"
    };
    if args.json {
        let output = JsonOutput {
            domain: domain.name(),
            policy: &args.policy,
            value,
            std_error,
            method,
            n_rollouts,
        };
        println!("{}", serde_json::to_string(&output)?);
    } else if let Some(n) = n_rollouts {
        println!(
            "{} under {}: {value:.6} ± {std_error:.6} (Monte Carlo, {n} roll-outs, seed {}; ± one standard error)",
            domain.name(),
            args.policy,
            args.seed
        );
    } else {
        println!(
            "{} under {}: {value} (exact, dynamic programming)",
            domain.name(),
            args.policy
        );
    }
    Ok(())
}
