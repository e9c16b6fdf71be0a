//! `cargo xtask bench`: environment steps per second during BPG, on one thread and on all
//! threads, against the minimal loop that does the same sampling, and the whole `bpg` process.
//!
//! For each domain (gridworld, stochastic-gridworld, cartpole-swingup, acrobot) it runs the real
//! `bps::Executor` with `bps::Bpg` (IS, a small step size so the behavior policy moves but
//! stays close to πe) inside a rayon pool of one thread and one of all threads, and counts the
//! environment steps of the run. Beside it:
//!
//! - the **minimal loop**, the machine's practical limit for the same sampling: on the grids,
//!   `rng_for` (ChaCha8) per trajectory, the action drawn by inverse CDF from a precomputed
//!   per-state table, the environment's step, and the return and log-ratio accumulated; on the
//!   continuous domains, one forward pass of the MLP batched over the k trajectories in
//!   lock-step (which samples the actions), the dynamics, the return and log-density;
//! - on the grids, the **instrumented loop** (the bench's earlier "bare loop"): the same through
//!   the `Policy` trait, with πe's log-probability and visit counts per step;
//! - the **whole process**: `cargo xtask bpg` (the `bps bpg` command) on the 4x4 gridworld,
//!   k = 100, one thread, 200 and 1,000 iterations, timed from spawn to exit, against the same
//!   200 iterations in process; and cart-pole with its default (natural-gradient) update;
//! - the **update's share** of a cart-pole iteration at k = 500: 1 − rate(natural)/rate(sgd),
//!   sgd's update being a vector addition;
//! - **DR's cost** on the continuous domains: seconds of CPU time per iteration, on one thread,
//!   of MC, BPG and on-policy DR and DR-BPG with each value model and the start-state control
//!   variate, run as the reproduce experiments run them (the shipped πe, k = 500, `run_search`),
//!   measured in interleaved rounds, with their ratios to MC and BPG.
//!
//! - **Python's per-step cost**: crates/bps-py/bench_step_cost.py (`bps.search` on a trivial
//!   environment, gymnasium's Pendulum-v1 and CartPole-v1, vector environments, and the
//!   binding's share per step), with the interpreter of `--python` (default `python3`) when it
//!   can import `bps` and `gymnasium`; otherwise the output says why it was skipped.
//!
//! `--scaling` prints instead the time per iteration against the batch size (100 to 10⁵) and
//! the horizon, on one thread and on all threads.
//!
//! The evaluation policies are built in code (the uniform softmax table; a Gaussian MLP with
//! two hidden layers of 32 units drawn from a fixed seed), so the command needs no files.
//! Each rate is calibrated to about [`MEASUREMENT_SECONDS`], split over [`REPEATS`] runs of
//! which the fastest counts.

use std::hint::black_box;
use std::process::Command;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use bps::{Bpg, BpgConfig, BpgEstimator, Executor, Problem, Termination, UpdateConfig};
use bps_cli::search::{MethodKind, RunSpec, run_search};

use crate::domains::Loaded;
use ope_core::seeding::{SeedRng, rng_for};
use ope_core::{DifferentiablePolicy, Environment, Policy};
use ope_envs::{Acrobot, CartPoleSwingUp, CartPoleSwingUpConfig, Gridworld, GridworldConfig};
use ope_policies::{GaussianMlp, MlpConfig, SoftmaxTable};
use rand::RngExt;
use serde::Serialize;

/// The target duration of one measurement (seconds), split over [`REPEATS`] runs.
const MEASUREMENT_SECONDS: f64 = 1.5;

/// The number of timed runs of a measurement, of which the fastest counts.
const REPEATS: usize = 5;

/// The seed of every run and of the fresh MLPs.
const SEED: u64 = 2017;

/// BPG's step sizes, tabular and continuous: small, so that the behavior policy differs from πe
/// after the first iteration (and πe's log-probabilities must be computed) without drifting
/// far (the mean KL(πe ‖ πb) stays below 1e-3 over the measured iterations).
const TABULAR_STEP_SIZE: f64 = 1e-6;
const CONTINUOUS_STEP_SIZE: f64 = 1e-8;

/// The iteration counts of the whole-process runs (4x4 gridworld, k = 100).
const PROCESS_ITERATIONS: [usize; 2] = [200, 1000];

/// The iterations of the whole-process cart-pole run (k = 500, default update rule).
const CARTPOLE_PROCESS_ITERATIONS: usize = 20;

/// Flags of `cargo xtask bench`.
#[derive(clap::Args)]
pub(crate) struct Args {
    /// Print one JSON object instead of a table.
    #[arg(long)]
    json: bool,
    /// Print the time per iteration against batch size and horizon instead.
    #[arg(long)]
    scaling: bool,
    /// The Python interpreter of the Python part (crates/bps-py/bench_step_cost.py), which
    /// runs when it can import `bps` and `gymnasium` and is skipped, saying why, otherwise.
    #[arg(long, default_value = "python3")]
    python: std::path::PathBuf,
    /// Print only DR's cost per iteration against MC's and BPG's (the last table), in
    /// a minute instead of the whole bench.
    #[arg(long, conflicts_with = "scaling")]
    dr_cost: bool,
}

/// One domain's measurements, as printed by `--json`.
#[derive(Debug, Clone, Serialize)]
struct DomainRates {
    batch_size: usize,
    bpg_steps_per_s_1_thread: f64,
    bpg_steps_per_s_all_threads: f64,
    minimal_loop_steps_per_s: f64,
    /// The loop through the `Policy` trait (grids only).
    instrumented_loop_steps_per_s: Option<f64>,
    ratio_to_minimal_loop: f64,
    threads: usize,
}

/// The whole `bpg` process against the same work in process.
#[derive(Debug, Clone, Serialize)]
struct ProcessRates {
    /// 4x4 gridworld, k = 100, one thread, 200 iterations in process (executor only).
    gridworld_in_process_steps_per_s_200: f64,
    /// The same as a process (`xtask bpg`), spawn to exit.
    gridworld_process_steps_per_s_200: f64,
    /// 1,000 iterations as a process.
    gridworld_process_steps_per_s_1000: f64,
    gridworld_process_to_in_process_200: f64,
    gridworld_process_1000_to_minimal_loop: f64,
    /// Cart-pole with the shipped πe, k = 500, the default (natural) rule, one thread.
    cartpole_process_steps_per_s: f64,
}

/// Cart-pole (fresh MLP, k = 500, one thread) with the natural-gradient rule.
#[derive(Debug, Clone, Serialize)]
struct UpdateCost {
    cartpole_natural_steps_per_s_1_thread: f64,
    cartpole_sgd_steps_per_s_1_thread: f64,
    /// 1 − natural / sgd: the share of an iteration the natural update takes.
    natural_update_share: f64,
}

/// DR's cost per iteration against MC's and BPG's on one continuous domain.
#[derive(Debug, Clone, Serialize)]
struct DrCost {
    domain: &'static str,
    /// Environment steps per iteration (MC's).
    steps_per_iteration: f64,
    /// Seconds per iteration of each method, by name (`dr-action`, `dr-bpg-state`, ...).
    seconds_per_iteration: Vec<(String, f64)>,
}

#[derive(Serialize)]
struct JsonOutput {
    domains: serde_json::Map<String, serde_json::Value>,
    process: ProcessRates,
    update: UpdateCost,
    dr_cost: Vec<DrCost>,
    python: PythonBench,
}

/// The Python part: bench_step_cost.py's output, or why it did not run.
#[derive(Serialize)]
struct PythonBench {
    /// Its printed lines (steps per second through `bps.search`, the binding's share).
    output: Option<String>,
    /// Why it was skipped (no interpreter, `bps` or `gymnasium` not importable, it failed).
    skipped: Option<String>,
}

/// Python's repetitions in `cargo xtask bench` (the script's own default is 5).
const PYTHON_REPEATS: &str = "3";

/// Runs crates/bps-py/bench_step_cost.py with `python` if it can import `bps` and `gymnasium`.
fn python_bench(python: &std::path::Path) -> PythonBench {
    let skipped = |reason: String| PythonBench {
        output: None,
        skipped: Some(reason),
    };
    let importable = Command::new(python)
        .args(["-c", "import bps, gymnasium"])
        .output();
    match importable {
        Err(error) => {
            return skipped(format!("{} could not be run: {error}", python.display()));
        }
        Ok(out) if !out.status.success() => {
            return skipped(format!(
                "{} cannot import bps and gymnasium (pip install ./crates/bps-py gymnasium, \
                 or --python PATH for another interpreter)",
                python.display()
            ));
        }
        Ok(_) => {}
    }
    let script = crate::domains::workspace_root()
        .join("crates")
        .join("bps-py")
        .join("bench_step_cost.py");
    match Command::new(python)
        .arg(&script)
        .arg(PYTHON_REPEATS)
        .output()
    {
        Ok(out) if out.status.success() => PythonBench {
            output: Some(String::from_utf8_lossy(&out.stdout).into_owned()),
            skipped: None,
        },
        Ok(out) => skipped(format!(
            "{} failed: {}",
            script.display(),
            String::from_utf8_lossy(&out.stderr).trim()
        )),
        Err(error) => skipped(format!("{} could not be run: {error}", script.display())),
    }
}

/// A domain to measure: its name, k, and how to run BPG and the loops once.
struct Domain {
    name: &'static str,
    batch_size: usize,
    /// Runs BPG for the given number of iterations; returns the environment steps taken.
    bpg: Box<dyn Fn(usize) -> Result<usize> + Send + Sync>,
    /// Runs the minimal loop over k trajectories `repeats` times; returns the steps taken.
    minimal: Box<dyn Fn(usize) -> usize + Send + Sync>,
    /// The instrumented loop, where there is one.
    instrumented: Option<Box<dyn Fn(usize) -> usize + Send + Sync>>,
}

fn pools() -> Result<(usize, rayon::ThreadPool, rayon::ThreadPool)> {
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let one = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .context("cannot build a one-thread pool")?;
    let all = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .context("cannot build a thread pool")?;
    Ok((threads, one, all))
}

pub(crate) fn run(args: &Args) -> Result<()> {
    if args.scaling {
        return scaling(args);
    }
    let (threads, one, all) = pools()?;
    if args.dr_cost {
        let dr_cost = one.install(dr_costs)?;
        if args.json {
            println!("{}", serde_json::to_string(&dr_cost)?);
        } else {
            print_dr_costs(&dr_cost);
        }
        return Ok(());
    }
    let mut results = Vec::new();
    for domain in domains()? {
        if !args.json {
            eprintln!("measuring {} ...", domain.name);
        }
        let bpg_one = one.install(|| rate(|n| (domain.bpg)(n)))?;
        let bpg_all = all.install(|| rate(|n| (domain.bpg)(n)))?;
        let minimal = rate(|n| Ok((domain.minimal)(n)))?;
        let instrumented = match &domain.instrumented {
            Some(instrumented) => Some(rate(|n| Ok(instrumented(n)))?),
            None => None,
        };
        results.push((
            domain.name,
            DomainRates {
                batch_size: domain.batch_size,
                bpg_steps_per_s_1_thread: bpg_one,
                bpg_steps_per_s_all_threads: bpg_all,
                minimal_loop_steps_per_s: minimal,
                instrumented_loop_steps_per_s: instrumented,
                ratio_to_minimal_loop: bpg_one / minimal,
                threads,
            },
        ));
    }
    if !args.json {
        eprintln!("measuring the whole process ...");
    }
    let gridworld_minimal = results[0].1.minimal_loop_steps_per_s;
    let process = one.install(|| process_rates(gridworld_minimal))?;
    if !args.json {
        eprintln!("measuring the natural-gradient update ...");
    }
    let update = one.install(update_cost)?;
    if !args.json {
        eprintln!("measuring DR's cost ...");
    }
    let dr_cost = one.install(dr_costs)?;
    if !args.json {
        eprintln!("measuring Python's per-step cost ...");
    }
    let python = python_bench(&args.python);
    if args.json {
        let mut domains = serde_json::Map::new();
        for (name, rates) in &results {
            domains.insert((*name).to_owned(), serde_json::to_value(rates)?);
        }
        let output = JsonOutput {
            domains,
            process,
            update,
            dr_cost,
            python,
        };
        println!("{}", serde_json::to_string(&output)?);
    } else {
        print_table(&results, &process, &update);
        print_dr_costs(&dr_cost);
        println!("\nPython environments through bps.search (crates/bps-py/bench_step_cost.py):");
        match (&python.output, &python.skipped) {
            (Some(output), _) => print!("{output}"),
            (None, Some(reason)) => println!("skipped: {reason}"),
            (None, None) => {}
        }
    }
    Ok(())
}

/// The methods whose cost per iteration [`dr_costs`] measures, by name.
fn dr_cost_methods(domain: crate::domains::Domain) -> Vec<(String, MethodKind)> {
    use bps_cli::search::ValueModelKind;
    let draws = bps_cli::search::default_initial_state_draws(domain);
    let natural = UpdateConfig::Natural(bps::NaturalConfig::default());
    let mut methods = vec![
        ("mc".to_string(), MethodKind::Mc),
        ("bpg".to_string(), MethodKind::Bpg { update: natural }),
    ];
    for model in [ValueModelKind::State, ValueModelKind::Action] {
        methods.push((
            format!("dr-{}", model.name()),
            MethodKind::Dr {
                initial_state_draws: draws,
                model: Some(model),
            },
        ));
        methods.push((
            format!("dr-bpg-{}", model.name()),
            MethodKind::DrBpg {
                update: natural,
                initial_state_draws: draws,
                model: Some(model),
            },
        ));
    }
    methods
}

/// The iterations of the longer of the two runs whose difference [`dr_costs`] times.
const DR_COST_ITERATIONS: usize = 20;

/// How many times [`dr_costs`] measures every method, interleaved, keeping the fastest.
const DR_COST_REPEATS: usize = 5;

/// The CPU time of the calling thread in seconds (Linux: `/proc/thread-self/stat`, in clock
/// ticks of 10 ms), or the wall clock since `start` where that is not available. CPU time does
/// not count the time other processes on the machine take from the thread.
fn thread_seconds(start: Instant) -> f64 {
    let cpu = std::fs::read_to_string("/proc/thread-self/stat")
        .ok()
        .and_then(|stat| {
            let fields: Vec<&str> = stat.rsplit(')').next()?.split_whitespace().collect();
            let ticks = |i: usize| fields.get(i)?.parse::<f64>().ok();
            Some((ticks(11)? + ticks(12)?) / 100.0)
        });
    cpu.unwrap_or_else(|| start.elapsed().as_secs_f64())
}

/// Seconds per iteration of MC, BPG, DR and DR-BPG (both value models, the control variate's
/// default draws) on each continuous domain with its shipped πe, k = 500, in the calling pool
/// (one thread): the CPU time of a run of [`DR_COST_ITERATIONS`] + 1 iterations less that of
/// one iteration, over [`DR_COST_ITERATIONS`], the fastest of [`DR_COST_REPEATS`] rounds in which
/// every method is measured once, so that a change in the machine's load falls on all alike.
fn dr_costs() -> Result<Vec<DrCost>> {
    use crate::domains::{self, Domain as Name};
    let dir = domains::shipped_policies_dir();
    let mut costs = Vec::new();
    for name in [Name::CartPoleSwingUp, Name::Acrobot] {
        let policy = domains::resolve_policy(name, "pie", &dir)?;
        let loaded = Loaded::new(name, policy)?;
        let methods = dr_cost_methods(name);
        let run = |kind: MethodKind, iterations: usize| -> Result<(f64, usize)> {
            let spec = RunSpec {
                kind,
                iterations,
                batch_size: 500,
                seed: SEED,
            };
            let start = Instant::now();
            let before = thread_seconds(start);
            let steps = run_search(&loaded, &spec, &mut |_| {})?.last().n_steps;
            Ok((thread_seconds(start) - before, steps))
        };
        let mut best = vec![f64::INFINITY; methods.len()];
        let mut steps_per_iteration = 0.0;
        for _ in 0..DR_COST_REPEATS {
            for (i, (key, kind)) in methods.iter().enumerate() {
                let (one, one_steps) = run(*kind, 1)?;
                let (many, many_steps) = run(*kind, DR_COST_ITERATIONS + 1)?;
                best[i] = best[i].min((many - one).max(0.0) / DR_COST_ITERATIONS as f64);
                if key == "mc" {
                    steps_per_iteration =
                        (many_steps - one_steps) as f64 / DR_COST_ITERATIONS as f64;
                }
            }
        }
        costs.push(DrCost {
            domain: name.name(),
            steps_per_iteration,
            seconds_per_iteration: methods.into_iter().map(|(k, _)| k).zip(best).collect(),
        });
    }
    Ok(costs)
}

fn print_dr_costs(costs: &[DrCost]) {
    println!();
    println!(
        "DR's cost per iteration, shipped πe, k = 500, one thread, CPU time (start-state control \
         variate over {} draws; DR-BPG with the natural rule):",
        bps_cli::search::default_initial_state_draws(crate::domains::Domain::Acrobot)
    );
    for cost in costs {
        let of = |key: &str| {
            cost.seconds_per_iteration
                .iter()
                .find(|(k, _)| k == key)
                .map_or(f64::NAN, |(_, s)| *s)
        };
        let (mc, bpg) = (of("mc"), of("bpg"));
        let cells: Vec<String> = cost
            .seconds_per_iteration
            .iter()
            .map(|(key, seconds)| {
                let against = if key.starts_with("dr-bpg") { bpg } else { mc };
                let base = if key.starts_with("dr-bpg") {
                    "BPG"
                } else {
                    "MC"
                };
                if key == "mc" || key == "bpg" {
                    format!("{key} {}", duration(*seconds))
                } else {
                    format!(
                        "{key} {} ({:.1}x {base})",
                        duration(*seconds),
                        seconds / against
                    )
                }
            })
            .collect();
        println!(
            "  {} ({:.0} steps per iteration): {}",
            cost.domain,
            cost.steps_per_iteration,
            cells.join(", ")
        );
    }
}

fn mega(x: f64) -> String {
    format!("{:.2} M/s", x / 1e6)
}

fn print_table(results: &[(&str, DomainRates)], process: &ProcessRates, update: &UpdateCost) {
    let threads = results.first().map_or(1, |r| r.1.threads);
    println!(
        "{:<22} {:>4} {:>12} {:>12} {:>8} {:>12} {:>9} {:>12}",
        "domain",
        "k",
        "BPG 1 thread",
        format!("BPG {threads} thr."),
        "speed-up",
        "minimal loop",
        "BPG/min.",
        "instrumented"
    );
    for (name, r) in results {
        println!(
            "{:<22} {:>4} {:>12} {:>12} {:>7.2}x {:>12} {:>8.1}% {:>12}",
            name,
            r.batch_size,
            mega(r.bpg_steps_per_s_1_thread),
            mega(r.bpg_steps_per_s_all_threads),
            r.bpg_steps_per_s_all_threads / r.bpg_steps_per_s_1_thread,
            mega(r.minimal_loop_steps_per_s),
            100.0 * r.ratio_to_minimal_loop,
            r.instrumented_loop_steps_per_s.map_or("-".into(), mega),
        );
    }
    println!(
        "environment steps per second; BPG = bps::Executor + Bpg (IS, sgd, α = \
         {TABULAR_STEP_SIZE:e} tabular, {CONTINUOUS_STEP_SIZE:e} continuous); minimal loop = \
         sample from a fixed policy and step, one thread"
    );
    println!();
    println!("whole process, 4x4 gridworld, k = 100, one thread (xtask bpg, spawn to exit):");
    println!(
        "  200 iterations: {} in process, {} as a process ({:.0}%)",
        mega(process.gridworld_in_process_steps_per_s_200),
        mega(process.gridworld_process_steps_per_s_200),
        100.0 * process.gridworld_process_to_in_process_200
    );
    println!(
        "  1,000 iterations: {} as a process, {:.0}% of the minimal loop",
        mega(process.gridworld_process_steps_per_s_1000),
        100.0 * process.gridworld_process_1000_to_minimal_loop
    );
    println!(
        "  cart-pole, shipped πe, k = 500, default (natural) rule, {CARTPOLE_PROCESS_ITERATIONS} \
         iterations: {}",
        mega(process.cartpole_process_steps_per_s)
    );
    println!(
        "natural-gradient update, cart-pole, k = 500, one thread: {} (sgd {}), the update \
         {:.0}% of an iteration",
        mega(update.cartpole_natural_steps_per_s_1_thread),
        mega(update.cartpole_sgd_steps_per_s_1_thread),
        100.0 * update.natural_update_share
    );
}

/// Steps per second of `work(n)` (which returns its step count): the best of [`REPEATS`]
/// runs, each with an n calibrated to take about [`MEASUREMENT_SECONDS`] / [`REPEATS`], after
/// a short warm-up that also calibrates. The best rather than the mean, because other
/// processes on the machine only ever slow a run down.
fn rate(work: impl Fn(usize) -> Result<usize>) -> Result<f64> {
    let mut n = 1;
    let per_unit = loop {
        let start = Instant::now();
        black_box(work(n)?);
        let elapsed = start.elapsed();
        if elapsed >= Duration::from_millis(50) || n >= 1 << 20 {
            break elapsed.as_secs_f64() / n as f64;
        }
        n *= 4;
    };
    let n = ((MEASUREMENT_SECONDS / REPEATS as f64 / per_unit).ceil() as usize).max(1);
    best_rate(|| work(n))
}

/// The best of [`REPEATS`] runs of `work` (which returns its step count), in steps per second.
fn best_rate(work: impl Fn() -> Result<usize>) -> Result<f64> {
    let mut best = 0.0f64;
    for _ in 0..REPEATS {
        let start = Instant::now();
        let steps = work()?;
        let elapsed = start.elapsed().as_secs_f64();
        if steps == 0 {
            bail!("the measured run took no environment steps");
        }
        best = best.max(steps as f64 / elapsed);
    }
    Ok(best)
}

/// Runs this program as `xtask bpg ARGS --threads 1 --json`, spawn to exit; the steps it took.
fn bpg_process(args: &[&str]) -> Result<usize> {
    let exe = std::env::current_exe().context("cannot find the xtask executable")?;
    let output = Command::new(&exe)
        .arg("bpg")
        .args(args)
        .args(["--threads", "1", "--json"])
        .output()
        .with_context(|| format!("cannot run {}", exe.display()))?;
    if !output.status.success() {
        bail!(
            "xtask bpg {} failed: {}",
            args.join(" "),
            String::from_utf8_lossy(&output.stderr)
        );
    }
    let report: serde_json::Value =
        serde_json::from_slice(&output.stdout).context("xtask bpg printed no JSON")?;
    report["n_steps"]
        .as_u64()
        .map(|n| n as usize)
        .context("xtask bpg's JSON has no n_steps")
}

/// The whole-process figures, and the same 200 gridworld iterations in process; called in a
/// one-thread pool.
fn process_rates(gridworld_minimal: f64) -> Result<ProcessRates> {
    let gridworld = Gridworld::deterministic();
    let uniform = SoftmaxTable::uniform(gridworld.n_states(), Gridworld::N_ACTIONS)?;
    let (step, seed) = (TABULAR_STEP_SIZE.to_string(), SEED.to_string());
    let gridworld_process = |iterations: usize| {
        let iterations = iterations.to_string();
        best_rate(|| {
            bpg_process(&[
                "--domain",
                "gridworld",
                "--policy",
                "uniform",
                "--method",
                "bpg",
                "--batch",
                "100",
                "--step-size",
                &step,
                "--seed",
                &seed,
                "--iterations",
                &iterations,
            ])
        })
    };
    let in_process = best_rate(|| {
        run_bpg(
            &gridworld,
            &uniform,
            100,
            UpdateConfig::sgd(TABULAR_STEP_SIZE),
            PROCESS_ITERATIONS[0],
        )
    })?;
    let process_200 = gridworld_process(PROCESS_ITERATIONS[0])?;
    let process_1000 = gridworld_process(PROCESS_ITERATIONS[1])?;
    let cartpole_iterations = CARTPOLE_PROCESS_ITERATIONS.to_string();
    let cartpole = best_rate(|| {
        bpg_process(&[
            "--domain",
            "cartpole-swingup",
            "--policy",
            "pie",
            "--method",
            "bpg",
            "--batch",
            "500",
            "--seed",
            &seed,
            "--iterations",
            &cartpole_iterations,
        ])
    })?;
    Ok(ProcessRates {
        gridworld_in_process_steps_per_s_200: in_process,
        gridworld_process_steps_per_s_200: process_200,
        gridworld_process_steps_per_s_1000: process_1000,
        gridworld_process_to_in_process_200: process_200 / in_process,
        gridworld_process_1000_to_minimal_loop: process_1000 / gridworld_minimal,
        cartpole_process_steps_per_s: cartpole,
    })
}

/// Cart-pole BPG at k = 500 with the natural rule and with sgd; called in a one-thread pool.
fn update_cost() -> Result<UpdateCost> {
    let cartpole = CartPoleSwingUp::default();
    let policy = fresh_mlp(4)?;
    let natural = UpdateConfig::natural_automatic(bps::update::DEFAULT_KAPPA);
    let sgd = UpdateConfig::sgd(CONTINUOUS_STEP_SIZE);
    let natural_rate = rate(|n| run_bpg(&cartpole, &policy, 500, natural, n))?;
    let sgd_rate = rate(|n| run_bpg(&cartpole, &policy, 500, sgd, n))?;
    Ok(UpdateCost {
        cartpole_natural_steps_per_s_1_thread: natural_rate,
        cartpole_sgd_steps_per_s_1_thread: sgd_rate,
        natural_update_share: 1.0 - natural_rate / sgd_rate,
    })
}

/// `--scaling`: seconds per BPG iteration (IS, sgd) against k and the horizon, one thread and
/// all threads, on the 4x4 gridworld and cart-pole.
fn scaling(args: &Args) -> Result<()> {
    let (threads, one, all) = pools()?;
    let mut rows = Vec::new();
    let uniform = SoftmaxTable::uniform(16, Gridworld::N_ACTIONS)?;
    let mlp = fresh_mlp(4)?;
    let gridworld_with = |horizon: usize| {
        Gridworld::new(GridworldConfig {
            horizon,
            ..GridworldConfig::deterministic()
        })
    };
    let cartpole_with = |horizon: usize| {
        CartPoleSwingUp::new(CartPoleSwingUpConfig {
            horizon,
            ..CartPoleSwingUpConfig::default()
        })
    };
    let mut cases: Vec<(&str, usize, usize)> = Vec::new();
    for k in [100, 1_000, 10_000, 100_000] {
        cases.push(("gridworld", k, 100));
        cases.push(("cartpole-swingup", k, 50));
    }
    for horizon in [25, 50, 200, 400] {
        cases.push(("gridworld", 1_000, horizon));
        cases.push(("cartpole-swingup", 500, horizon));
    }
    for (name, k, horizon) in cases {
        if !args.json {
            eprintln!("measuring {name}, k = {k}, horizon {horizon} ...");
        }
        let work = |iterations: usize| -> Result<usize> {
            if name == "gridworld" {
                let update = UpdateConfig::sgd(TABULAR_STEP_SIZE);
                run_bpg(&gridworld_with(horizon)?, &uniform, k, update, iterations)
            } else {
                let update = UpdateConfig::sgd(CONTINUOUS_STEP_SIZE);
                run_bpg(&cartpole_with(horizon)?, &mlp, k, update, iterations)
            }
        };
        let (one_s, steps) = one.install(|| seconds_per_iteration(&work))?;
        let (all_s, _) = all.install(|| seconds_per_iteration(&work))?;
        rows.push(serde_json::json!({
            "domain": name, "batch_size": k, "horizon": horizon,
            "steps_per_iteration": steps,
            "seconds_per_iteration_1_thread": one_s,
            "seconds_per_iteration_all_threads": all_s, "threads": threads,
        }));
    }
    if args.json {
        println!("{}", serde_json::to_string(&rows)?);
        return Ok(());
    }
    println!(
        "| domain | k | horizon | steps / iteration | 1 thread | {threads} threads | speed-up | \
         ns / step, 1 thread |"
    );
    println!("|---|---|---|---|---|---|---|---|");
    for row in &rows {
        let (one_s, all_s) = (
            row["seconds_per_iteration_1_thread"]
                .as_f64()
                .unwrap_or(f64::NAN),
            row["seconds_per_iteration_all_threads"]
                .as_f64()
                .unwrap_or(f64::NAN),
        );
        let steps = row["steps_per_iteration"].as_f64().unwrap_or(f64::NAN);
        println!(
            "| {} | {} | {} | {:.0} | {} | {} | {:.2}× | {:.1} |",
            row["domain"].as_str().unwrap_or("?"),
            row["batch_size"],
            row["horizon"],
            steps,
            duration(one_s),
            duration(all_s),
            one_s / all_s,
            1e9 * one_s / steps
        );
    }
    Ok(())
}

/// A duration in s or ms, three significant figures.
fn duration(seconds: f64) -> String {
    if seconds >= 1.0 {
        format!("{seconds:.2} s")
    } else if seconds >= 0.01 {
        format!("{:.1} ms", 1e3 * seconds)
    } else {
        format!("{:.2} ms", 1e3 * seconds)
    }
}

/// Seconds per iteration of `work(iterations)` (which returns its steps) and steps per
/// iteration: the difference between the fastest of [`REPEATS`] runs of n + 1 iterations and
/// the fastest of as many runs of 1 (so that set-up and the first iteration's allocations do
/// not count), over n, n making a run last about 0.2 s. Each minimum is taken on its own: the
/// minimum of paired differences let one slow run of 1 iteration make the difference near 0.
fn seconds_per_iteration(work: &dyn Fn(usize) -> Result<usize>) -> Result<(f64, f64)> {
    let time = |iterations: usize| -> Result<(f64, usize)> {
        let start = Instant::now();
        let steps = work(iterations)?;
        Ok((start.elapsed().as_secs_f64(), steps))
    };
    let (first, _) = time(2)?;
    let n = ((0.2 / first.max(1e-6)).ceil() as usize).clamp(1, 200);
    let (mut one, mut many) = (f64::INFINITY, f64::INFINITY);
    let mut steps_per_iteration = 0.0;
    for _ in 0..REPEATS {
        let (one_seconds, one_steps) = time(1)?;
        let (many_seconds, many_steps) = time(n + 1)?;
        one = one.min(one_seconds);
        many = many.min(many_seconds);
        steps_per_iteration = (many_steps - one_steps) as f64 / n as f64;
    }
    Ok((((many - one) / n as f64).max(0.0), steps_per_iteration))
}

/// A Gaussian MLP (two hidden layers of 32) for observations of `observation_dim`, from
/// [`SEED`].
fn fresh_mlp(observation_dim: usize) -> Result<GaussianMlp> {
    Ok(GaussianMlp::new(
        MlpConfig::new(observation_dim, 1),
        &mut rng_for(SEED, &[observation_dim as u64]),
    )?)
}

fn domains() -> Result<Vec<Domain>> {
    let gridworld = Gridworld::deterministic();
    let stochastic = Gridworld::stochastic();
    let table = |env: &Gridworld| SoftmaxTable::uniform(env.n_states(), Gridworld::N_ACTIONS);
    Ok(vec![
        tabular_domain("gridworld", gridworld.clone(), table(&gridworld)?, 100),
        tabular_domain(
            "stochastic-gridworld",
            stochastic.clone(),
            table(&stochastic)?,
            100,
        ),
        continuous_domain(
            "cartpole-swingup",
            CartPoleSwingUp::default(),
            fresh_mlp(4)?,
            500,
        ),
        continuous_domain("acrobot", Acrobot::default(), fresh_mlp(6)?, 500),
    ])
}

/// BPG (IS) with `update` for `iterations` iterations through the executor; the environment
/// steps taken.
fn run_bpg<E, P>(
    environment: &E,
    evaluation_policy: &P,
    batch_size: usize,
    update: UpdateConfig,
    iterations: usize,
) -> Result<usize>
where
    E: Environment,
    E::Observation: 'static,
    E::Action: 'static,
    P: DifferentiablePolicy<E::Observation, E::Action> + Clone + 'static,
{
    let config = BpgConfig {
        estimator: BpgEstimator::Is,
        update,
        ..BpgConfig::default()
    };
    let problem = Problem {
        environment,
        evaluation_policy,
        batch_size,
        seed: SEED,
    };
    let bpg = Bpg::new(evaluation_policy, config)?;
    let report = Executor::new(problem, bpg, iterations).run()?;
    if report.termination != Termination::MaxIterations {
        eprintln!(
            "warning: BPG ended early ({}) after {} iterations",
            report.termination,
            report.records.len()
        );
    }
    Ok(report.last().n_steps)
}

fn tabular_domain(
    name: &'static str,
    environment: Gridworld,
    policy: SoftmaxTable,
    batch_size: usize,
) -> Domain {
    let (bpg_env, bpg_policy) = (environment.clone(), policy.clone());
    let (minimal_env, minimal_policy) = (environment.clone(), policy.clone());
    Domain {
        name,
        batch_size,
        bpg: Box::new(move |iterations| {
            let update = UpdateConfig::sgd(TABULAR_STEP_SIZE);
            run_bpg(&bpg_env, &bpg_policy, batch_size, update, iterations)
        }),
        minimal: Box::new(move |repeats| {
            tabular_minimal_loop(&minimal_env, &minimal_policy, batch_size, repeats)
        }),
        instrumented: Some(Box::new(move |repeats| {
            tabular_instrumented_loop(&environment, &policy, batch_size, repeats)
        })),
    }
}

fn continuous_domain<E>(
    name: &'static str,
    environment: E,
    policy: GaussianMlp,
    batch_size: usize,
) -> Domain
where
    E: Environment<Action = [f64; 1], State = [f64; 4]> + Clone + 'static,
    E::Observation: AsRef<[f64]>,
{
    let (bpg_env, bpg_policy) = (environment.clone(), policy.clone());
    Domain {
        name,
        batch_size,
        bpg: Box::new(move |iterations| {
            let update = UpdateConfig::sgd(CONTINUOUS_STEP_SIZE);
            run_bpg(&bpg_env, &bpg_policy, batch_size, update, iterations)
        }),
        minimal: Box::new(move |repeats| {
            continuous_minimal_loop(&environment, &policy, batch_size, repeats)
        }),
        instrumented: None,
    }
}

/// The least a tabular BPG batch must do: k trajectories, `repeats` times, each drawing from
/// its own ChaCha8 (`rng_for`), the action by inverse CDF from a per-state table computed once,
/// the environment's step, and the return and log-ratio (πe against πb, here two copies of the
/// same table) accumulated. Returns the steps taken.
fn tabular_minimal_loop(
    environment: &Gridworld,
    policy: &SoftmaxTable,
    batch_size: usize,
    repeats: usize,
) -> usize {
    const N_ACTIONS: usize = Gridworld::N_ACTIONS;
    let n_states = environment.n_states();
    let mut thresholds = vec![[0.0; N_ACTIONS - 1]; n_states];
    let mut behavior_log_probs = vec![[0.0; N_ACTIONS]; n_states];
    for s in 0..n_states {
        let mut cumulative = 0.0;
        for a in 0..N_ACTIONS - 1 {
            cumulative += policy.probabilities(s)[a];
            thresholds[s][a] = cumulative;
        }
        behavior_log_probs[s].copy_from_slice(policy.log_probabilities(s));
    }
    let target_log_probs = behavior_log_probs.clone();
    let (mut total_return, mut total_log_ratio, mut n_steps) = (0.0, 0.0, 0);
    for repeat in 0..repeats {
        for j in 0..batch_size {
            let mut rng = rng_for(SEED, &[repeat as u64, j as u64]);
            let mut state = environment.reset(&mut rng);
            for _ in 0..environment.horizon() {
                let u: f64 = rng.random();
                // The number of thresholds at or below u: the inverse CDF, without branches.
                let action = thresholds[state].iter().map(|&c| usize::from(c <= u)).sum();
                total_log_ratio +=
                    target_log_probs[state][action] - behavior_log_probs[state][action];
                let transition = environment
                    .step(&mut state, &action, &mut rng)
                    .expect("the table's actions are valid");
                total_return += transition.reward;
                n_steps += 1;
                if transition.terminated {
                    break;
                }
            }
        }
    }
    black_box((total_return, total_log_ratio));
    n_steps
}

/// The instrumented loop: k trajectories, one after the other, `repeats` times, through the
/// `Policy` trait: sample from the table, step, accumulate return, log-ratio against the same
/// table (looked up again), and visits. Returns the steps taken.
fn tabular_instrumented_loop(
    environment: &Gridworld,
    policy: &SoftmaxTable,
    batch_size: usize,
    repeats: usize,
) -> usize {
    let mut visits = vec![0u64; environment.n_states()];
    let (mut total_return, mut total_log_ratio, mut n_steps) = (0.0, 0.0, 0);
    for repeat in 0..repeats {
        for j in 0..batch_size {
            let mut rng = rng_for(SEED, &[repeat as u64, j as u64]);
            let mut state = environment.reset(&mut rng);
            for _ in 0..environment.horizon() {
                let (action, behavior_log_prob) = policy.sample(&state, &mut rng, &mut ());
                let target_log_prob = policy.log_prob(&state, &action, &mut ());
                visits[state] += 1;
                let transition = environment
                    .step(&mut state, &action, &mut rng)
                    .expect("the table's actions are valid");
                total_return += transition.reward;
                total_log_ratio += target_log_prob - behavior_log_prob;
                n_steps += 1;
                if transition.terminated {
                    break;
                }
            }
        }
    }
    black_box((total_return, total_log_ratio, &visits));
    n_steps
}

/// k trajectories in lock-step, `repeats` times: one batched forward pass of the fixed MLP per
/// time step over the running trajectories (which samples their actions), a step of each, and
/// the return, the log-density and the step count accumulated. Returns the steps taken.
fn continuous_minimal_loop<E>(
    environment: &E,
    policy: &GaussianMlp,
    batch_size: usize,
    repeats: usize,
) -> usize
where
    E: Environment<Action = [f64; 1], State = [f64; 4]>,
    E::Observation: AsRef<[f64]>,
{
    let mut workspace = Policy::<E::Observation, [f64; 1]>::workspace(policy);
    let mut states = Vec::with_capacity(batch_size);
    let mut rngs: Vec<SeedRng> = Vec::with_capacity(batch_size);
    let mut observations = Vec::with_capacity(batch_size);
    let mut actions = vec![[0.0]; batch_size];
    let mut log_probs = vec![0.0; batch_size];
    let mut lengths = vec![0usize; batch_size];
    let mut slots = Vec::with_capacity(batch_size);
    let (mut total_return, mut total_log_ratio, mut n_steps) = (0.0, 0.0, 0);
    for repeat in 0..repeats {
        states.clear();
        rngs.clear();
        slots.clear();
        for j in 0..batch_size {
            let mut rng = rng_for(SEED, &[repeat as u64, j as u64]);
            states.push(environment.reset(&mut rng));
            rngs.push(rng);
            slots.push(j);
        }
        let mut n_active = batch_size;
        for _ in 0..environment.horizon() {
            if n_active == 0 {
                break;
            }
            observations.clear();
            observations.extend(states[..n_active].iter().map(|s| environment.observe(s)));
            policy.sample_batch(
                &observations,
                &mut rngs[..n_active],
                &mut actions[..n_active],
                &mut log_probs[..n_active],
                &mut workspace,
            );
            let mut p = 0;
            while p < n_active {
                let transition = environment
                    .step(&mut states[p], &actions[p], &mut rngs[p])
                    .expect("the MLP's actions are finite");
                total_return += transition.reward;
                total_log_ratio += log_probs[p];
                lengths[slots[p]] += 1;
                n_steps += 1;
                if transition.terminated {
                    n_active -= 1;
                    states.swap(p, n_active);
                    rngs.swap(p, n_active);
                    slots.swap(p, n_active);
                    actions.swap(p, n_active);
                    log_probs.swap(p, n_active);
                } else {
                    p += 1;
                }
            }
        }
    }
    black_box((total_return, total_log_ratio, &lengths));
    n_steps
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_python_part_says_why_it_was_skipped() {
        let missing = python_bench(std::path::Path::new("/nonexistent/python3"));
        assert!(missing.output.is_none());
        let reason = missing.skipped.expect("a reason");
        assert!(
            reason.starts_with("/nonexistent/python3 could not be run"),
            "{reason}"
        );
        // An interpreter that cannot import bps (`false` exits with status 1 whatever it is
        // given) is skipped with the install command.
        let failing = python_bench(std::path::Path::new("false"));
        let reason = failing.skipped.expect("a reason");
        assert!(
            reason.contains("pip install ./crates/bps-py gymnasium"),
            "{reason}"
        );
    }
}
