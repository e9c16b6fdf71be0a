//! `cargo xtask bench`: environment steps per second during BPG, on one thread and on all
//! threads, beside the rate of a bare loop over the same environment.
//!
//! For each domain (gridworld, stochastic-gridworld, cartpole-swingup, acrobot) it runs the real
//! `bps::Executor` with `bps::Bpg` (IS, a small step size so the behavior policy moves but
//! stays close to πe) inside a rayon pool of one thread and one of all threads, and counts the
//! environment steps of the run. The bare loop is the machine's practical limit for the same
//! work: the same environment, the same generators (`rng_for` per trajectory), actions sampled
//! from a fixed policy (the softmax table; for the continuous domains a forward pass of the MLP
//! batched over the k trajectories in lock-step, as BPG does), and nothing else but
//! accumulating the return, the log-ratio and visit counts.
//!
//! The evaluation policies are built in code (the uniform softmax table; a Gaussian MLP with
//! two hidden layers of 32 units drawn from a fixed seed), so the command needs no files.
//! Each measurement is calibrated to about [`MEASUREMENT_SECONDS`], split over [`REPEATS`]
//! runs of which the fastest counts.

use std::hint::black_box;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use bps::{Bpg, BpgConfig, BpgEstimator, Executor, Problem, Termination};
use ope_core::seeding::{SeedRng, rng_for};
use ope_core::{DifferentiablePolicy, Environment, Policy};
use ope_envs::{Acrobot, CartPoleSwingUp, Gridworld};
use ope_policies::{GaussianMlp, MlpConfig, SoftmaxTable};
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

/// Flags of `cargo xtask bench`.
#[derive(clap::Args)]
pub(crate) struct Args {
    /// Print one JSON object instead of a table.
    #[arg(long)]
    json: bool,
}

/// One domain's measurements, as printed by `--json`.
#[derive(Debug, Clone, Serialize)]
struct DomainRates {
    bpg_steps_per_s_1_thread: f64,
    bpg_steps_per_s_all_threads: f64,
    bare_loop_steps_per_s: f64,
    ratio_to_bare_loop: f64,
    threads: usize,
}

#[derive(Serialize)]
struct JsonOutput {
    domains: serde_json::Map<String, serde_json::Value>,
}

/// A domain to measure: its name, k, and how to run BPG and the bare loop once.
struct Domain {
    name: &'static str,
    batch_size: usize,
    /// Runs BPG for the given number of iterations; returns the environment steps taken.
    bpg: Box<dyn Fn(usize) -> Result<usize> + Send + Sync>,
    /// Runs the bare loop over k trajectories `repeats` times; returns the steps taken.
    bare: Box<dyn Fn(usize) -> usize + Send + Sync>,
}

pub(crate) fn run(args: &Args) -> Result<()> {
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let one = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .context("cannot build a one-thread pool")?;
    let all = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .context("cannot build a thread pool")?;
    let mut results = Vec::new();
    for domain in domains()? {
        if !args.json {
            eprintln!("measuring {} ...", domain.name);
        }
        let bpg_one = one.install(|| rate(|n| (domain.bpg)(n)))?;
        let bpg_all = all.install(|| rate(|n| (domain.bpg)(n)))?;
        let bare = rate(|n| Ok((domain.bare)(n)))?;
        results.push((
            domain.name,
            domain.batch_size,
            DomainRates {
                bpg_steps_per_s_1_thread: bpg_one,
                bpg_steps_per_s_all_threads: bpg_all,
                bare_loop_steps_per_s: bare,
                ratio_to_bare_loop: bpg_one / bare,
                threads,
            },
        ));
    }
    if args.json {
        let mut domains = serde_json::Map::new();
        for (name, _, rates) in &results {
            domains.insert((*name).to_owned(), serde_json::to_value(rates)?);
        }
        println!("{}", serde_json::to_string(&JsonOutput { domains })?);
    } else {
        print_table(&results);
    }
    Ok(())
}

fn print_table(results: &[(&str, usize, DomainRates)]) {
    let threads = results.first().map_or(1, |r| r.2.threads);
    println!(
        "{:<22} {:>4} {:>14} {:>14} {:>8} {:>14} {:>9}",
        "domain",
        "k",
        "BPG 1 thread",
        format!("BPG {threads} threads"),
        "speed-up",
        "bare loop",
        "BPG/bare"
    );
    let mega = |x: f64| format!("{:.2} M/s", x / 1e6);
    for (name, k, r) in results {
        println!(
            "{:<22} {:>4} {:>14} {:>14} {:>7.2}x {:>14} {:>8.1}%",
            name,
            k,
            mega(r.bpg_steps_per_s_1_thread),
            mega(r.bpg_steps_per_s_all_threads),
            r.bpg_steps_per_s_all_threads / r.bpg_steps_per_s_1_thread,
            mega(r.bare_loop_steps_per_s),
            100.0 * r.ratio_to_bare_loop
        );
    }
    println!(
        "environment steps per second; BPG = bps::Executor + Bpg (IS, α = {TABULAR_STEP_SIZE:e} \
         tabular, {CONTINUOUS_STEP_SIZE:e} continuous); bare loop = sample from a fixed policy \
         and step, one thread"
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
    let mut best = 0.0f64;
    for _ in 0..REPEATS {
        let start = Instant::now();
        let steps = work(n)?;
        let elapsed = start.elapsed().as_secs_f64();
        if steps == 0 {
            bail!("the measured run took no environment steps");
        }
        best = best.max(steps as f64 / elapsed);
    }
    Ok(best)
}

fn domains() -> Result<Vec<Domain>> {
    let gridworld = Gridworld::deterministic();
    let stochastic = Gridworld::stochastic();
    let cartpole = CartPoleSwingUp::default();
    let acrobot = Acrobot::default();
    let table = |env: &Gridworld| SoftmaxTable::uniform(env.n_states(), Gridworld::N_ACTIONS);
    let mlp = |observation_dim: usize| {
        GaussianMlp::new(
            MlpConfig::new(observation_dim, 1),
            &mut rng_for(SEED, &[observation_dim as u64]),
        )
    };
    Ok(vec![
        tabular_domain("gridworld", gridworld.clone(), table(&gridworld)?, 100),
        tabular_domain(
            "stochastic-gridworld",
            stochastic.clone(),
            table(&stochastic)?,
            100,
        ),
        continuous_domain("cartpole-swingup", cartpole, mlp(4)?, 500),
        continuous_domain("acrobot", acrobot, mlp(6)?, 500),
    ])
}

/// BPG (IS) for `iterations` iterations through the executor; the environment steps taken.
fn run_bpg<E, P>(
    environment: &E,
    evaluation_policy: &P,
    batch_size: usize,
    step_size: f64,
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
        update: bps::UpdateConfig::sgd(step_size),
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
    Domain {
        name,
        batch_size,
        bpg: Box::new(move |iterations| {
            run_bpg(
                &bpg_env,
                &bpg_policy,
                batch_size,
                TABULAR_STEP_SIZE,
                iterations,
            )
        }),
        bare: Box::new(move |repeats| {
            tabular_bare_loop(&environment, &policy, batch_size, repeats)
        }),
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
            run_bpg(
                &bpg_env,
                &bpg_policy,
                batch_size,
                CONTINUOUS_STEP_SIZE,
                iterations,
            )
        }),
        bare: Box::new(move |repeats| {
            continuous_bare_loop(&environment, &policy, batch_size, repeats)
        }),
    }
}

/// k trajectories, one after the other, `repeats` times: sample from the table, step,
/// accumulate return, log-ratio against the same table, and visits. Returns the steps taken.
fn tabular_bare_loop(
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
fn continuous_bare_loop<E>(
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
