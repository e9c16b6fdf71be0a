//! The start-state value v̂_L(start) of an evaluation policy on the stochastic 10x10 gridworld in
//! maximum-likelihood models fitted from growing numbers of on-policy trajectories, against the
//! exact value (dynamic programming in the true MDP) and the Monte Carlo mean of the same data.
//!
//! ```text
//! cargo run --release -p ope-models --example fitted_value -- [POLICY_FILE] [options]
//!
//!   POLICY_FILE           the evaluation policy as 100 × 4 probabilities πe(a|s), row-major
//!                         (state s = x + 10·y; actions north, south, west, east), separated by
//!                         spaces, commas or newlines; `#` starts a comment. Default: uniform.
//!   --sizes 100,1000,10000  numbers of trajectories (nested: the first n of one run)
//!   --seed 0              trajectory i is rolled out with rng_for(seed, &[i])
//!   --unvisited zero      zero | self-loop | prior:<pseudo_count>:<reward>
//! ```
//!
//! The model is fitted incrementally: each size adds the trajectories after the previous size
//! and refits.

use std::error::Error;

use ope_core::stats::RunningMoments;
use ope_core::testing::TablePolicy;
use ope_core::{Trajectory, ValueModel, rollout_into, seeding::rng_for};
use ope_envs::Gridworld;
use ope_models::{MaximumLikelihoodConfig, MaximumLikelihoodModel, UnvisitedPairs};

struct Options {
    policy_file: Option<String>,
    sizes: Vec<u64>,
    seed: u64,
    unvisited: UnvisitedPairs,
}

fn parse_options() -> Result<Options, Box<dyn Error>> {
    let mut options = Options {
        policy_file: None,
        sizes: vec![100, 1_000, 10_000],
        seed: 0,
        unvisited: UnvisitedPairs::Zero,
    };
    let mut args = std::env::args().skip(1);
    while let Some(arg) = args.next() {
        let mut value = || args.next().ok_or(format!("{arg} needs a value"));
        match arg.as_str() {
            "--sizes" => {
                options.sizes = value()?
                    .split(',')
                    .map(str::parse)
                    .collect::<Result<_, _>>()?;
                if options.sizes.windows(2).any(|w| w[0] > w[1]) {
                    return Err("--sizes must be increasing".into());
                }
            }
            "--seed" => options.seed = value()?.parse()?,
            "--unvisited" => {
                let value = value()?;
                options.unvisited = match value.split(':').collect::<Vec<_>>()[..] {
                    ["zero"] => UnvisitedPairs::Zero,
                    ["self-loop"] => UnvisitedPairs::SelfLoop,
                    ["prior", pseudo_count, reward] => UnvisitedPairs::UniformPrior {
                        pseudo_count: pseudo_count.parse()?,
                        reward: reward.parse()?,
                    },
                    _ => return Err(format!("unknown --unvisited {value}").into()),
                };
            }
            _ if arg.starts_with("--") => return Err(format!("unknown option {arg}").into()),
            _ => options.policy_file = Some(arg),
        }
    }
    Ok(options)
}

/// The probabilities of a policy file: numbers separated by whitespace or commas, `#` comments.
fn read_table(path: &str) -> Result<Vec<f64>, Box<dyn Error>> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("reading {path}: {e}"))?;
    let mut table = Vec::new();
    for line in text.lines() {
        let line = line.split('#').next().unwrap_or("");
        for token in line.split(|c: char| c.is_whitespace() || c == ',') {
            if !token.is_empty() {
                table.push(
                    token
                        .parse()
                        .map_err(|e| format!("{path}: {token:?}: {e}"))?,
                );
            }
        }
    }
    Ok(table)
}

fn main() -> Result<(), Box<dyn Error>> {
    let options = parse_options()?;
    let gridworld = Gridworld::stochastic();
    let mdp = gridworld.mdp();
    let n_actions = mdp.n_actions();
    let probabilities = match &options.policy_file {
        Some(path) => read_table(path)?,
        None => vec![1.0 / n_actions as f64; mdp.n_states() * n_actions],
    };
    // Checks the table (length, rows summing to 1) before anything is rolled out.
    let policy = TablePolicy::new(n_actions, probabilities)?;
    let exact = mdp.evaluate_table(policy.probabilities())?;
    let config = MaximumLikelihoodConfig::for_mdp(mdp).with_unvisited(options.unvisited);
    let mut model = MaximumLikelihoodModel::new(config, policy.probabilities().to_vec())?;
    let start = gridworld.state_index(0, 0);
    let horizon = mdp.horizon();

    println!(
        "policy: {}; unvisited pairs: {:?}; seed {}",
        options.policy_file.as_deref().unwrap_or("uniform"),
        options.unvisited,
        options.seed
    );
    println!("exact v_L(start) = {}", exact.value());
    println!();
    println!(
        "| trajectories | model v̂_L(start) | model − exact | MC mean | MC − exact | MC std. error | pairs visited |"
    );
    println!("|---:|---:|---:|---:|---:|---:|---:|");
    let mut trajectory = Trajectory::new();
    let mut returns = RunningMoments::new();
    let mut n_done = 0;
    for &n in &options.sizes {
        let mut batch = Vec::with_capacity((n - n_done) as usize);
        for i in n_done..n {
            rollout_into(
                &gridworld,
                &policy,
                &mut rng_for(options.seed, &[i]),
                &mut (),
                &mut trajectory,
            )?;
            let g = trajectory.discounted_return(mdp.discount());
            returns.push(g);
            batch.push(trajectory.clone());
        }
        n_done = n;
        model.add_batch(&batch)?;
        model.refit()?;
        let v_hat = model.values().state_value(&start, horizon);
        let mc_mean = returns.mean();
        // One trajectory has no standard error.
        let mc_std_error = returns
            .std_error()
            .map_or_else(|| "n/a".to_string(), |se| format!("{se:.4}"));
        let visited = (0..mdp.n_states())
            .flat_map(|s| (0..n_actions).map(move |a| (s, a)))
            .filter(|&(s, a)| model.n_visits(s, a) > 0)
            .count();
        println!(
            "| {n} | {v_hat:.4} | {:+.4} | {mc_mean:.4} | {:+.4} | {mc_std_error} | {visited} |",
            v_hat - exact.value(),
            mc_mean - exact.value()
        );
    }
    Ok(())
}
