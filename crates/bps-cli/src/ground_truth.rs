//! `bps ground-truth DOMAIN --policy POLICY [--rollouts N] [--seed S] [--json]`: the true
//! value of a policy, exact by dynamic programming on the gridworlds (unless `--rollouts` is
//! given) and by Monte Carlo otherwise (default 1,000,000 roll-outs).

use anyhow::{Result, bail};
use ope_envs::DEFAULT_N_ROLLOUTS;

use crate::args::{parse_count, parse_seed};
use crate::domains::{self, Domain, DomainPolicy, GROUND_TRUTH_SEED, ShippedPolicies};
use crate::progress::with_progress;

/// Flags of `bps ground-truth`.
#[derive(clap::Args)]
#[command(allow_negative_numbers = true)]
pub struct Args {
    /// The domain.
    #[arg(value_enum)]
    domain: Domain,
    /// uniform, pi1 or pi2 (gridworlds), pie (continuous domains), or a policy file.
    #[arg(long)]
    policy: String,
    /// Estimate by this many Monte Carlo roll-outs, e.g. 100000 or 1e5 (default: exact on the
    /// gridworlds, 1,000,000 on the continuous domains).
    #[arg(long, value_parser = parse_count)]
    rollouts: Option<usize>,
    /// Seed of the Monte Carlo roll-outs (roll-out i is seeded from the pair seed, i); default
    /// 20170806, the seed of the shipped policies' values. Refused for exact values.
    #[arg(long, value_parser = parse_seed)]
    seed: Option<u64>,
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

/// Runs `bps ground-truth`.
pub fn run(args: &Args) -> Result<()> {
    let domain = args.domain;
    let policy = domains::resolve_policy(domain, &args.policy, ShippedPolicies::Embedded)?;
    let exact = matches!(policy, DomainPolicy::Table(_)) && args.rollouts.is_none();
    if exact && args.seed.is_some() {
        bail!(
            "--seed applies to Monte Carlo roll-outs, and the value of a policy on {} is exact \
             without --rollouts: drop --seed, or add --rollouts N to estimate by Monte Carlo",
            domain.name()
        );
    }
    let seed = args.seed.unwrap_or(GROUND_TRUTH_SEED);
    let (value, std_error, n_rollouts) = match (&policy, args.rollouts) {
        (DomainPolicy::Table(table), None) => (domains::exact_value(domain, table)?, 0.0, None),
        (_, rollouts) => {
            let n = rollouts.unwrap_or(DEFAULT_N_ROLLOUTS);
            if n < 2 {
                bail!("--rollouts must be at least 2 (a standard error needs two), got {n}");
            }
            let label = format!("{} {} roll-outs", domain.name(), args.policy);
            let estimate = with_progress(&label, n as u64, PROGRESS_MIN_ROLLOUTS, |progress| {
                domains::monte_carlo(domain, &policy, n, seed, progress)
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
        crate::outln!("{}", serde_json::to_string(&output)?)?;
    } else if let Some(n) = n_rollouts {
        crate::outln!(
            "{} under {}: {value:.6} ± {std_error:.6} (Monte Carlo, {n} roll-outs, seed {seed}; ± one standard error)",
            domain.name(),
            args.policy,
        )?;
    } else {
        crate::outln!(
            "{} under {}: {value} (exact, dynamic programming)",
            domain.name(),
            args.policy
        )?;
    }
    Ok(())
}
