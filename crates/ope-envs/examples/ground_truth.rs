//! Ground truth for the uniform policy on all four domains: exact values on the gridworlds, and
//! Monte Carlo values with their standard errors on the continuous domains under a zero-mean,
//! unit-deviation Gaussian policy (what `cargo xtask ground-truth DOMAIN --policy uniform` will
//! report).
//!
//! ```sh
//! cargo run --release -p ope-envs --example ground_truth -- 100000
//! ```

use std::time::Instant;

use ope_core::testing::{GaussianPolicy, UniformPolicy};
use ope_envs::{Acrobot, CartPoleSwingUp, Gridworld, monte_carlo_value};

/// a ~ N(0, 1) whatever the observation.
const STANDARD_GAUSSIAN: GaussianPolicy = GaussianPolicy {
    mean: 0.0,
    std: 1.0,
};

fn main() -> Result<(), ope_envs::Error> {
    let n_rollouts = match std::env::args().nth(1) {
        Some(n) => n
            .parse()
            .expect("the number of roll-outs is a positive integer"),
        None => 100_000,
    };
    for (name, gridworld) in [
        ("gridworld", Gridworld::deterministic()),
        ("stochastic-gridworld", Gridworld::stochastic()),
    ] {
        let value = gridworld
            .evaluate_policy(&UniformPolicy { n_actions: 4 })?
            .value();
        println!("{name}: exact {value:?}");
    }
    let start = Instant::now();
    let estimate = monte_carlo_value(
        &CartPoleSwingUp::default(),
        &STANDARD_GAUSSIAN,
        n_rollouts,
        0,
    )?;
    println!(
        "cartpole-swingup: {} ± {} ({} roll-outs, {:.2?})",
        estimate.value,
        estimate.std_error,
        estimate.n_rollouts,
        start.elapsed()
    );
    let start = Instant::now();
    let estimate = monte_carlo_value(&Acrobot::default(), &STANDARD_GAUSSIAN, n_rollouts, 0)?;
    println!(
        "acrobot: {} ± {} ({} roll-outs, {:.2?})",
        estimate.value,
        estimate.std_error,
        estimate.n_rollouts,
        start.elapsed()
    );
    Ok(())
}
