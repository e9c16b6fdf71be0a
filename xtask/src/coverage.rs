//! `cargo xtask coverage`: how often each interval method's 95% interval, and its one-sided
//! 95% lower bound, holds the exact value ρ(πe) over many independent runs on the gridworlds,
//! with the diagnostics of every run (the mean-weight test and the Pareto k̂). Run s of a run
//! type is `bps bpg --domain D --policy P --method M [--update sgd] --seed s`, so any row
//! can be checked by hand (but for the sampled Fisher matrix, which the command no longer
//! offers on tables); ρ is exact, by dynamic programming.
//!
//! It prints one table of coverage per run type and interval method, with 95% Wilson intervals
//! and mean widths, and one of diagnostics per run type; `--out FILE` also writes one JSON
//! object per run.

use std::fmt::Write as _;
use std::io::Write as _;
use std::path::PathBuf;

use anyhow::{Context, Result};
use bps::{UpdateConfig, WarningKind};
use bps_cli::bpg::{Method, method_kind};
use bps_cli::search::{RunSpec, batch_size, default_step_size, default_update, run_search};
use ope_core::intervals::IntervalMethod;
use ope_core::stats::wilson_interval;
use rayon::prelude::*;
use serde::Serialize;

use crate::domains::{self, Domain, Loaded};

/// Flags of `cargo xtask coverage`.
#[derive(clap::Args)]
pub(crate) struct Args {
    /// Runs per run type: seeds 0 to N − 1.
    #[arg(long, default_value_t = 300)]
    seeds: u64,
    /// Iterations per run (k = 100 trajectories each).
    #[arg(long, default_value_t = 100)]
    iterations: usize,
    /// Only the run types whose name contains this (for example `pi2` or `sgd`).
    #[arg(long)]
    only: Option<String>,
    /// Also write one JSON object per run to this file.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Worker threads (default: all cores). The numbers do not depend on it.
    #[arg(long)]
    threads: Option<usize>,
}

/// One kind of run: a domain, an evaluation policy and a method with its update rule.
struct RunType {
    name: String,
    domain: Domain,
    policy: &'static str,
    method: Method,
    /// The update rule of a BPG method.
    rule: Rule,
}

/// A BPG method's update rule in a run type.
#[derive(Clone, Copy, PartialEq)]
enum Rule {
    /// The default: the natural rule with its Fisher matrix on every step of the batch.
    Default,
    /// Plain descent at the domain's default step size.
    Sgd,
    /// The natural rule with its Fisher matrix on 2,500 evenly spaced states
    /// ([`bps::NaturalConfig::sampled`]): the tables' default before, which collapses on π2.
    Sampled,
}

/// The run types: on each gridworld experiment of `reproduce`, MC, BPG with its default
/// (natural) rule and with sgd, and the adaptive designs; on π2 also BPG with the sampled
/// Fisher matrix, whose collapses the diagnostics must catch; on the stochastic grid also
/// on-policy DR, DR-BPG and PDIS-BPG.
fn run_types() -> Vec<RunType> {
    let mut types = Vec::new();
    for (domain, policy) in [
        (Domain::Gridworld, "pi1"),
        (Domain::Gridworld, "pi2"),
        (Domain::StochasticGridworld, "pi1"),
    ] {
        let mut methods = vec![
            (Method::Mc, Rule::Default),
            (Method::Bpg, Rule::Default),
            (Method::Bpg, Rule::Sgd),
            (Method::Design, Rule::Default),
            (Method::DrDesign, Rule::Default),
        ];
        if policy == "pi2" {
            methods.push((Method::Bpg, Rule::Sampled));
        }
        if domain == Domain::StochasticGridworld {
            methods.extend([
                (Method::Dr, Rule::Default),
                (Method::DrBpg, Rule::Default),
                (Method::PdisBpg, Rule::Default),
            ]);
        }
        for (method, rule) in methods {
            let suffix = match rule {
                Rule::Default => "",
                Rule::Sgd => "-sgd",
                Rule::Sampled => "-sampled-fisher",
            };
            types.push(RunType {
                name: format!("{} {policy} {}{suffix}", domain.name(), method.name()),
                domain,
                policy,
                method,
                rule,
            });
        }
    }
    types
}

/// What one run gives.
#[derive(Debug, Clone, Serialize)]
struct RunResult {
    run: String,
    seed: u64,
    estimate: f64,
    reliable: bool,
    warnings: Vec<WarningKind>,
    pareto_k: Option<f64>,
    mean_weight: f64,
    mean_weight_std_error: f64,
    /// The run's most significant shortfall of the mean weight below 1, in standard errors,
    /// over the windows the diagnostics test (`bps::diagnostics::worst_mean_weight_window`).
    mean_weight_z: Option<f64>,
    /// Per interval method that applies: the 95% interval and the 95% lower bound.
    intervals: Vec<(IntervalMethod, [f64; 2], f64)>,
    /// Per batch, for further analysis: the mean weight, its standard error and the mean
    /// KL(πe ‖ πb).
    batches: Vec<(f64, f64, Option<f64>)>,
}

/// Runs `run` with seed `seed` and computes every interval that applies.
fn one_run(run: &RunType, loaded: &Loaded, seed: u64, iterations: usize) -> Result<RunResult> {
    let per_decision = run.method.is_per_decision();
    let update = run.method.has_update_rule().then(|| match run.rule {
        Rule::Default => default_update(run.domain),
        Rule::Sgd => UpdateConfig::sgd(default_step_size(run.domain, run.policy, per_decision)),
        Rule::Sampled => UpdateConfig::Natural(bps::NaturalConfig::sampled()),
    });
    let draws = matches!(run.method, Method::Dr | Method::DrBpg).then_some(0);
    let kind = method_kind(run.method, update, draws, None);
    let spec = RunSpec {
        kind,
        iterations,
        batch_size: batch_size(run.domain),
        seed,
    };
    let report = run_search(loaded, &spec, &mut |_| {})?;
    let bounds = bps_cli::intervals::value_bounds(loaded, &kind);
    let mut intervals = Vec::new();
    for method in IntervalMethod::ALL {
        if method.needs_bounds() && bounds.is_none() {
            continue;
        }
        let confidence = report.confidence_bounds(method, bounds)?;
        intervals.push((
            method,
            confidence.interval(0.95)?,
            confidence.lower_bound(0.95)?,
        ));
    }
    let diagnostics = &report.diagnostics;
    Ok(RunResult {
        run: run.name.clone(),
        seed,
        estimate: report.last().estimate,
        reliable: diagnostics.reliable,
        warnings: diagnostics.warnings.iter().map(|w| w.kind).collect(),
        pareto_k: diagnostics.pareto_k,
        mean_weight: diagnostics.mean_weight,
        mean_weight_std_error: diagnostics.mean_weight_std_error,
        mean_weight_z: bps::diagnostics::worst_mean_weight_window(&report.records).map(|w| w.z),
        intervals,
        batches: report
            .records
            .iter()
            .map(|r| (r.mean_weight, r.mean_weight_std_error, r.kl_divergence))
            .collect(),
    })
}

/// `k/n [lo, hi]` with the 95% Wilson interval.
fn share(k: usize, n: usize) -> String {
    match wilson_interval(k, n, 0.95) {
        Ok([lo, hi]) => format!("{:.3} [{lo:.3}, {hi:.3}]", k as f64 / n as f64),
        Err(_) => "—".into(),
    }
}

/// The coverage table of one run type's results over `results` (all runs, or the reliable
/// ones).
fn coverage_rows(name: &str, results: &[&RunResult], truth: f64, table: &mut String) {
    let n = results.len();
    if n == 0 {
        return;
    }
    let normal_width: f64 = results
        .iter()
        .map(|r| r.intervals[0].1[1] - r.intervals[0].1[0])
        .sum::<f64>()
        / n as f64;
    for (m, method) in results[0].intervals.iter().map(|i| i.0).enumerate() {
        let covered = results
            .iter()
            .filter(|r| {
                let [lo, hi] = r.intervals[m].1;
                lo <= truth && truth <= hi
            })
            .count();
        let below = results.iter().filter(|r| r.intervals[m].2 <= truth).count();
        let width: f64 = results
            .iter()
            .map(|r| r.intervals[m].1[1] - r.intervals[m].1[0])
            .sum::<f64>()
            / n as f64;
        let _ = writeln!(
            table,
            "| {name} | {n} | {method} | {} | {} | {width:.4} | {:.2} |",
            share(covered, n),
            share(below, n),
            width / normal_width
        );
    }
}

/// Runs `cargo xtask coverage`.
pub(crate) fn run(args: &Args) -> Result<()> {
    let mut pool = rayon::ThreadPoolBuilder::new();
    if let Some(threads) = args.threads {
        pool = pool.num_threads(threads.max(1));
    }
    let pool = pool.build().context("cannot start the worker threads")?;
    let types: Vec<RunType> = run_types()
        .into_iter()
        .filter(|t| {
            args.only
                .as_ref()
                .is_none_or(|o| t.name.contains(o.as_str()))
        })
        .collect();
    let mut file = args
        .out
        .as_ref()
        .map(|path| {
            std::fs::File::create(path).with_context(|| format!("cannot write {}", path.display()))
        })
        .transpose()?;
    let mut coverage = String::from(
        "| run | runs | interval | covers ρ [95%] | lower bound ≤ ρ [95%] | mean width | width / normal |\n|---|---|---|---|---|---|---|\n",
    );
    let mut diagnostics = String::from(
        "| run | runs | reliable | flagged by the mean weight | median k̂ | largest k̂ | most negative z of the mean weight (any window) |\n|---|---|---|---|---|---|---|\n",
    );
    let mut reliable_coverage = coverage.clone();
    for run in &types {
        let policy =
            domains::resolve_policy(run.domain, run.policy, &domains::shipped_policies_dir())?;
        let loaded = Loaded::new(run.domain, policy)?;
        let Loaded::Tabular { policy, .. } = &loaded else {
            unreachable!("the run types are gridworlds");
        };
        let truth = domains::exact_value(run.domain, policy)?;
        eprintln!("{}: {} runs", run.name, args.seeds);
        let results: Vec<RunResult> = pool.install(|| {
            (0..args.seeds)
                .into_par_iter()
                .map(|seed| one_run(run, &loaded, seed, args.iterations))
                .collect::<Result<_>>()
        })?;
        if let Some(file) = &mut file {
            for result in &results {
                writeln!(file, "{}", serde_json::to_string(result)?)?;
            }
        }
        let all: Vec<&RunResult> = results.iter().collect();
        coverage_rows(&run.name, &all, truth, &mut coverage);
        let reliable: Vec<&RunResult> = results.iter().filter(|r| r.reliable).collect();
        coverage_rows(&run.name, &reliable, truth, &mut reliable_coverage);
        let flagged = results
            .iter()
            .filter(|r| r.warnings.contains(&WarningKind::MeanWeightShortfall))
            .count();
        let mut ks: Vec<f64> = results.iter().filter_map(|r| r.pareto_k).collect();
        ks.sort_by(f64::total_cmp);
        let k_cell = |k: Option<&f64>| k.map_or("—".into(), |k| format!("{k:.2}"));
        let smallest_z = results
            .iter()
            .filter_map(|r| r.mean_weight_z)
            .reduce(f64::min);
        let _ = writeln!(
            diagnostics,
            "| {} | {} | {} | {} | {} | {} | {} |",
            run.name,
            results.len(),
            share(reliable.len(), results.len()),
            share(flagged, results.len()),
            k_cell(ks.get(ks.len() / 2)),
            k_cell(ks.last()),
            smallest_z.map_or("—".into(), |z| format!("{z:.1}"))
        );
    }
    println!(
        "Coverage of ρ over seeds 0–{} ({} iterations × 100 trajectories), all runs:\n\n{coverage}\nThe runs marked reliable only:\n\n{reliable_coverage}\nDiagnostics:\n\n{diagnostics}",
        args.seeds.saturating_sub(1),
        args.iterations
    );
    std::io::stdout().flush()?;
    Ok(())
}
