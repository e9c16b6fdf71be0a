//! `cargo xtask train-policies [--check] [--force] [--data DIR] [--out DIR] [--only DOMAIN]...`:
//! trains the shipped evaluation policies from fixed seeds and writes them, with a metadata file
//! each, into `data/policies/` (SPEC §6), and their learning curves (CSV and SVG) into `--out`.
//! It replaces no existing file unless given `--force`, and checks that before training.
//!
//! - gridworld, stochastic-gridworld: REINFORCE from θ = 0 ([`ReinforceConfig`]'s defaults),
//!   π1 = the first iterate whose exact value exceeds the midpoint between the uniform policy's
//!   and the converged policy's values, π2 = the converged iterate; values exact.
//! - cartpole-swingup (10 iterations), acrobot (60): TRPO with SPEC §6's settings from a seeded
//!   Glorot initialisation; value by 1,000,000 Monte Carlo roll-outs with its standard error.
//!
//! Everything is bit-identical for any number of threads and on any CPU the environments give
//! the same bits on (see docs/ARCHITECTURE.md, "Reproducible training"). `--check` regenerates
//! everything, including the full Monte Carlo values, into a temporary folder and fails, naming
//! each file that differs, if a file in `--data` is not identical to its regeneration; it writes
//! nowhere else.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use ope_envs::{Acrobot, CartPoleSwingUp, DEFAULT_N_ROLLOUTS};
use ope_policies::GaussianMlp;
use ope_policies::checkpoint;
use ope_policies::training::{
    ReinforceConfig, ReinforceRun, TrpoConfig, TrpoIteration, initial_policy, reinforce, trpo,
};
use serde::Serialize;

use crate::domains::{self, Domain, DomainPolicy, GROUND_TRUTH_SEED};
use crate::plot::{LineChart, Series, write_line_chart};
use crate::progress::with_progress;

/// The command that regenerates the shipped policies, as recorded in their metadata.
pub(crate) const COMMAND: &str = "cargo xtask train-policies";

/// Flags of `cargo xtask train-policies`.
#[derive(clap::Args)]
pub(crate) struct Args {
    /// Regenerate into a temporary folder and fail if any file in --data differs; writes
    /// nothing else.
    #[arg(long)]
    check: bool,
    /// Replace existing files in --data and --out (without it, the command refuses before
    /// training if any file it would write exists).
    #[arg(long)]
    force: bool,
    /// Where the policies and their metadata go (default: the repository's data/policies).
    #[arg(long)]
    data: Option<PathBuf>,
    /// Where the learning curves (CSV and SVG) go.
    #[arg(long, default_value = "results/training")]
    out: PathBuf,
    /// Train only this domain (repeatable): gridworld, stochastic-gridworld,
    /// cartpole-swingup or acrobot.
    #[arg(long = "only", value_name = "DOMAIN")]
    only: Vec<String>,
}

/// The seed each domain's policies are trained from.
fn training_seed(domain: Domain) -> u64 {
    match domain {
        Domain::Gridworld => 1,
        Domain::StochasticGridworld => 2,
        Domain::CartPoleSwingUp => 3,
        Domain::Acrobot => 4,
    }
}

/// REINFORCE's settings for a gridworld: the documented defaults and the domain's seed.
fn reinforce_config(domain: Domain) -> ReinforceConfig {
    ReinforceConfig {
        seed: training_seed(domain),
        ..ReinforceConfig::default()
    }
}

/// TRPO's settings for a continuous domain: SPEC §6's, 10 iterations for cart-pole and 60 for
/// acrobot.
fn trpo_config(domain: Domain) -> TrpoConfig {
    TrpoConfig {
        n_iterations: if domain == Domain::Acrobot { 60 } else { 10 },
        seed: training_seed(domain),
        ..TrpoConfig::default()
    }
}

pub(crate) fn run(args: &Args) -> Result<()> {
    let domains = if args.only.is_empty() {
        Domain::ALL.to_vec()
    } else {
        args.only
            .iter()
            .map(|name| Domain::from_name(name))
            .collect::<Result<Vec<_>>>()?
    };
    let data_dir = args
        .data
        .clone()
        .unwrap_or_else(domains::shipped_policies_dir);
    if args.check {
        let scratch = tempfile::Builder::new()
            .prefix("bps-train-policies-check-")
            .tempdir()
            .context("cannot create a temporary folder")?;
        let produced = generate(&domains, scratch.path(), &scratch.path().join("curves"))?;
        compare(&produced, scratch.path(), &data_dir, &domains)
    } else {
        refuse_to_replace(&domains, &data_dir, &args.out, args.force)?;
        generate(&domains, &data_dir, &args.out)?;
        eprintln!(
            "wrote the policies to {} and the learning curves to {}",
            data_dir.display(),
            args.out.display()
        );
        Ok(())
    }
}

/// The policy of `domain` named `name` (`pi1`, `pi2`, `pie`) and its metadata file, as written
/// into the data folder.
fn policy_files(domain: Domain, name: &str) -> [String; 2] {
    [
        domain.shipped_file(name),
        format!("{}-{name}.meta.json", domain.name()),
    ]
}

/// The policies a domain's training ships: π1 and π2 on the gridworlds, πe otherwise.
fn policy_names(domain: Domain) -> &'static [&'static str] {
    if domain.is_tabular() {
        &["pi1", "pi2"]
    } else {
        &["pie"]
    }
}

/// The stem of a domain's learning-curve files (`.csv`, `.svg`).
fn curve_stem(domain: Domain) -> String {
    let algorithm = if domain.is_tabular() {
        "reinforce"
    } else {
        "trpo"
    };
    format!("{}-{algorithm}", domain.name())
}

/// The timings of the training runs, beside the learning curves.
const TIMINGS_FILE: &str = "timings.csv";

/// Refuses, before anything is trained, to replace any file the run would write, unless
/// `force`.
fn refuse_to_replace(
    domains: &[Domain],
    data_dir: &Path,
    out_dir: &Path,
    force: bool,
) -> Result<()> {
    let mut planned = vec![out_dir.join(TIMINGS_FILE)];
    for &domain in domains {
        for name in policy_names(domain) {
            planned.extend(policy_files(domain, name).iter().map(|f| data_dir.join(f)));
        }
        let stem = curve_stem(domain);
        planned.extend(["csv", "svg"].map(|e| out_dir.join(format!("{stem}.{e}"))));
    }
    let existing: Vec<String> = planned
        .iter()
        .filter(|path| path.exists())
        .map(|path| path.display().to_string())
        .collect();
    if existing.is_empty() || force {
        return Ok(());
    }
    let mut message = format!(
        "train-policies would replace {} existing file{}, and has trained nothing:",
        existing.len(),
        if existing.len() == 1 { "" } else { "s" }
    );
    for path in &existing {
        message.push_str(&format!("\n  {path}"));
    }
    message.push_str(
        "\npass --force to replace them (for data/policies, `git diff data/policies` then shows \
         what changed), or choose other folders with --data and --out; \
         `cargo xtask train-policies --check` compares without writing",
    );
    bail!(message)
}

/// Trains every domain's policies into `data_dir` and their curves into `out_dir`; returns the
/// names of the files written into `data_dir`.
fn generate(domains: &[Domain], data_dir: &Path, out_dir: &Path) -> Result<Vec<String>> {
    for dir in [data_dir, out_dir] {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    let mut files = Vec::new();
    let mut timings = String::from("policy,training_seconds,ground_truth_seconds\n");
    for &domain in domains {
        let (written, timing) = if domain.is_tabular() {
            train_tabular(domain, data_dir, out_dir)?
        } else {
            train_continuous(domain, data_dir, out_dir)?
        };
        files.extend(written);
        timings.push_str(&timing);
    }
    write(&out_dir.join(TIMINGS_FILE), timings.as_bytes())?;
    Ok(files)
}

fn write(path: &Path, bytes: &[u8]) -> Result<()> {
    std::fs::write(path, bytes).with_context(|| format!("cannot write {}", path.display()))
}

/// The metadata file beside each shipped policy.
#[derive(Serialize)]
struct Metadata {
    policy: String,
    domain: &'static str,
    file: String,
    algorithm: &'static str,
    seed: u64,
    /// The iterate shipped (tabular) or the number of iterations (continuous).
    iteration: usize,
    /// The iterations the training run took.
    iterations: usize,
    value: f64,
    std_error: f64,
    method: &'static str,
    n_rollouts: Option<usize>,
    ground_truth_seed: Option<u64>,
    command: &'static str,
    #[serde(flatten)]
    details: Details,
}

/// Algorithm-specific metadata.
#[derive(Serialize)]
#[serde(untagged)]
enum Details {
    Reinforce {
        batch_size: usize,
        step_size: f64,
        convergence_window: usize,
        convergence_tolerance: f64,
        uniform_value: f64,
        converged_value: f64,
        midpoint: f64,
    },
    Trpo {
        n_paths: usize,
        discount: f64,
        gae_lambda: f64,
        max_kl: f64,
        cg_iterations: usize,
        cg_damping: f64,
        backtrack_ratio: f64,
        max_backtracks: usize,
        final_mean_return: f64,
    },
}

fn metadata_json(metadata: &Metadata) -> Result<Vec<u8>> {
    let mut text = serde_json::to_string_pretty(metadata)?;
    text.push('\n');
    Ok(text.into_bytes())
}

fn train_tabular(domain: Domain, data_dir: &Path, out_dir: &Path) -> Result<(Vec<String>, String)> {
    let gridworld = domain.gridworld().expect("a tabular domain");
    let config = reinforce_config(domain);
    eprintln!("{}: REINFORCE (seed {})", domain.name(), config.seed);
    let start = Instant::now();
    let run = reinforce(
        &gridworld,
        gridworld.n_states(),
        ope_envs::Gridworld::N_ACTIONS,
        &config,
        |table| domains::exact_value(domain, table),
    )?;
    let seconds = start.elapsed().as_secs_f64();
    if !run.converged {
        bail!(
            "{}: REINFORCE did not converge within {} iterations",
            domain.name(),
            config.max_iterations
        );
    }
    let pi2 = run.final_iteration();
    let pi1 = run.midpoint_iteration().with_context(|| {
        format!(
            "{}: REINFORCE did not improve on the uniform policy",
            domain.name()
        )
    })?;
    let uniform_value = run.records[0].value;
    let converged_value = run.records[pi2].value;
    eprintln!(
        "{}: converged after {pi2} iterations in {seconds:.1} s; uniform {uniform_value}, \
         π1 (iterate {pi1}) {}, π2 {converged_value}",
        domain.name(),
        run.records[pi1].value
    );
    let mut files = Vec::new();
    for (name, iteration) in [("pi1", pi1), ("pi2", pi2)] {
        let [file, meta_file] = policy_files(domain, name);
        let mut json = run.policy(iteration).to_json();
        json.push('\n');
        write(&data_dir.join(&file), json.as_bytes())?;
        let metadata = Metadata {
            policy: format!("{}-{name}", domain.name()),
            domain: domain.name(),
            file: file.clone(),
            algorithm: "REINFORCE",
            seed: config.seed,
            iteration,
            iterations: pi2,
            value: run.records[iteration].value,
            std_error: 0.0,
            method: "exact",
            n_rollouts: None,
            ground_truth_seed: None,
            command: COMMAND,
            details: Details::Reinforce {
                batch_size: config.batch_size,
                step_size: config.step_size,
                convergence_window: config.convergence_window,
                convergence_tolerance: config.convergence_tolerance,
                uniform_value,
                converged_value,
                midpoint: 0.5 * (uniform_value + converged_value),
            },
        };
        write(&data_dir.join(&meta_file), &metadata_json(&metadata)?)?;
        files.push(file);
        files.push(meta_file);
    }
    write_reinforce_curve(domain, &run, out_dir)?;
    Ok((files, format!("{},{seconds:.3},0\n", domain.name())))
}

fn write_reinforce_curve(domain: Domain, run: &ReinforceRun, out_dir: &Path) -> Result<()> {
    let stem = curve_stem(domain);
    let mut csv = String::from("iteration,mean_return,exact_value\n");
    for r in &run.records {
        csv.push_str(&format!("{},{},{}\n", r.iteration, r.mean_return, r.value));
    }
    write(&out_dir.join(format!("{stem}.csv")), csv.as_bytes())?;
    let points = |f: fn(&ope_policies::training::ReinforceRecord) -> f64| {
        run.records
            .iter()
            .map(|r| (r.iteration as f64, f(r)))
            .collect()
    };
    write_line_chart(
        &out_dir.join(format!("{stem}.svg")),
        &LineChart {
            title: format!("REINFORCE on {}", domain.name()),
            x_label: "iteration".to_owned(),
            y_label: "return".to_owned(),
            series: vec![
                Series {
                    label: "mean return of the batch".to_owned(),
                    points: points(|r| r.mean_return),
                },
                Series {
                    label: "exact value".to_owned(),
                    points: points(|r| r.value),
                },
            ],
        },
    )
}

fn train_continuous(
    domain: Domain,
    data_dir: &Path,
    out_dir: &Path,
) -> Result<(Vec<String>, String)> {
    let config = trpo_config(domain);
    let observation_dim = domain.observation_dim().expect("a continuous domain");
    let mut policy = initial_policy(observation_dim, 1, config.seed)?;
    eprintln!(
        "{}: TRPO, {} iterations (seed {})",
        domain.name(),
        config.n_iterations,
        config.seed
    );
    let start = Instant::now();
    let report = |it: &TrpoIteration| {
        eprintln!(
            "  iteration {:>2}: mean return {:>9.3}, {} steps, {}",
            it.iteration,
            it.mean_return,
            it.n_steps,
            if it.step.accepted {
                format!(
                    "step {:.3} accepted after {} tries (KL {:.5})",
                    it.step.step_fraction, it.step.n_tries, it.step.kl
                )
            } else {
                "no step accepted".to_owned()
            }
        )
    };
    let curve = match domain {
        Domain::CartPoleSwingUp => trpo(&CartPoleSwingUp::default(), &mut policy, &config, report)?,
        Domain::Acrobot => trpo(&Acrobot::default(), &mut policy, &config, report)?,
        _ => unreachable!("a continuous domain"),
    };
    let training_seconds = start.elapsed().as_secs_f64();
    let [file, meta_file] = policy_files(domain, "pie");
    let bytes = checkpoint::to_bytes(&policy)?;
    write(&data_dir.join(&file), &bytes)?;

    let start = Instant::now();
    let estimate = monte_carlo_ground_truth(domain, policy)?;
    let ground_truth_seconds = start.elapsed().as_secs_f64();
    eprintln!(
        "{}: trained in {training_seconds:.1} s; value {} ± {} ({} roll-outs in {ground_truth_seconds:.1} s)",
        domain.name(),
        estimate.value,
        estimate.std_error,
        estimate.n_rollouts
    );
    let metadata = Metadata {
        policy: format!("{}-pie", domain.name()),
        domain: domain.name(),
        file: file.clone(),
        algorithm: "TRPO",
        seed: config.seed,
        iteration: config.n_iterations,
        iterations: config.n_iterations,
        value: estimate.value,
        std_error: estimate.std_error,
        method: "monte-carlo",
        n_rollouts: Some(estimate.n_rollouts),
        ground_truth_seed: Some(GROUND_TRUTH_SEED),
        command: COMMAND,
        details: Details::Trpo {
            n_paths: config.n_paths,
            discount: config.discount,
            gae_lambda: config.gae_lambda,
            max_kl: config.max_kl,
            cg_iterations: config.cg_iterations,
            cg_damping: config.cg_damping,
            backtrack_ratio: config.backtrack_ratio,
            max_backtracks: config.max_backtracks,
            final_mean_return: curve.last().map_or(f64::NAN, |it| it.mean_return),
        },
    };
    write(&data_dir.join(&meta_file), &metadata_json(&metadata)?)?;
    write_trpo_curve(domain, &curve, out_dir)?;
    Ok((
        vec![file, meta_file],
        format!(
            "{},{training_seconds:.3},{ground_truth_seconds:.3}\n",
            domain.name()
        ),
    ))
}

/// SPEC §6's ground truth: 1,000,000 roll-outs seeded by [`GROUND_TRUTH_SEED`], the same as
/// `cargo xtask ground-truth DOMAIN --policy pie` computes.
fn monte_carlo_ground_truth(
    domain: Domain,
    policy: GaussianMlp,
) -> Result<ope_envs::MonteCarloValue> {
    let policy = DomainPolicy::Gaussian(policy);
    let label = format!("{} ground truth", domain.name());
    with_progress(&label, DEFAULT_N_ROLLOUTS as u64, 0, |progress| {
        domains::monte_carlo(
            domain,
            &policy,
            DEFAULT_N_ROLLOUTS,
            GROUND_TRUTH_SEED,
            progress,
        )
    })
}

fn write_trpo_curve(domain: Domain, curve: &[TrpoIteration], out_dir: &Path) -> Result<()> {
    let stem = curve_stem(domain);
    let mut csv = String::from(
        "iteration,mean_return,n_steps,accepted,step_fraction,kl,surrogate_improvement\n",
    );
    for it in curve {
        csv.push_str(&format!(
            "{},{},{},{},{},{},{}\n",
            it.iteration,
            it.mean_return,
            it.n_steps,
            it.step.accepted,
            it.step.step_fraction,
            it.step.kl,
            it.step.surrogate_after - it.step.surrogate_before
        ));
    }
    write(&out_dir.join(format!("{stem}.csv")), csv.as_bytes())?;
    write_line_chart(
        &out_dir.join(format!("{stem}.svg")),
        &LineChart {
            title: format!("TRPO on {}", domain.name()),
            x_label: "iteration".to_owned(),
            y_label: "mean return of the batch".to_owned(),
            series: vec![Series {
                label: String::new(),
                points: curve
                    .iter()
                    .map(|it| (it.iteration as f64, it.mean_return))
                    .collect(),
            }],
        },
    )
}

/// Compares each regenerated file with the committed one; fails naming every difference.
fn compare(produced: &[String], scratch: &Path, data_dir: &Path, domains: &[Domain]) -> Result<()> {
    let mut problems = Vec::new();
    for name in produced {
        let committed_path = data_dir.join(name);
        let fresh = std::fs::read(scratch.join(name))?;
        match std::fs::read(&committed_path) {
            Err(_) => problems.push(format!("{} is missing", committed_path.display())),
            Ok(committed) if committed != fresh => {
                let at = committed
                    .iter()
                    .zip(&fresh)
                    .position(|(a, b)| a != b)
                    .unwrap_or(committed.len().min(fresh.len()));
                problems.push(format!(
                    "{} differs from its regeneration (first difference at byte {at})",
                    committed_path.display()
                ));
            }
            Ok(_) => {}
        }
    }
    if problems.is_empty() {
        eprintln!(
            "all {} files in {} are identical to their regeneration",
            produced.len(),
            data_dir.display()
        );
        return Ok(());
    }
    let only: String = if domains.len() == Domain::ALL.len() {
        String::new()
    } else {
        domains
            .iter()
            .map(|d| format!(" --only {}", d.name()))
            .collect()
    };
    bail!(
        "{}\nregenerate with `{COMMAND}{only}` and commit the result (if the change in \
         training is intended)",
        problems.join("\n")
    )
}
