//! Ground truth for the uniform policy on all four domains: exact values on the gridworlds, and
//! Monte Carlo values with their standard errors on the continuous domains under a zero-mean,
//! unit-deviation Gaussian policy (what `cargo xtask ground-truth DOMAIN --policy uniform` will
//! report).
//!
//! ```sh
//! cargo run --release -p ope-envs --example ground_truth -- 100000
//! ```

use std::time::Instant;

use ope_core::Policy;
use ope_envs::{Acrobot, CartPoleSwingUp, Gridworld, monte_carlo_value};
use rand::{Rng, RngExt};
use rand_distr::StandardNormal;

/// The uniform random policy over four moves.
struct Uniform;

impl Policy<usize, usize> for Uniform {
    type Workspace = ();
    fn workspace(&self) {}
    fn log_prob(&self, _state: &usize, _action: &usize, _ws: &mut ()) -> f64 {
        0.25f64.ln()
    }
    fn sample<R: Rng + ?Sized>(&self, _state: &usize, rng: &mut R, _ws: &mut ()) -> (usize, f64) {
        (rng.random_range(0..4), 0.25f64.ln())
    }
}

/// a ~ N(0, 1) whatever the observation.
struct StandardGaussian;

impl<O> Policy<O, [f64; 1]> for StandardGaussian {
    type Workspace = ();
    fn workspace(&self) {}
    fn log_prob(&self, _observation: &O, action: &[f64; 1], _ws: &mut ()) -> f64 {
        -0.5 * action[0] * action[0] - 0.5 * (2.0 * std::f64::consts::PI).ln()
    }
    fn sample<R: Rng + ?Sized>(&self, o: &O, rng: &mut R, ws: &mut ()) -> ([f64; 1], f64) {
        let action = [rng.sample::<f64, _>(StandardNormal)];
        (action, self.log_prob(o, &action, ws))
    }
}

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
        let value = gridworld.evaluate_policy(&Uniform)?.value();
        println!("{name}: exact {value:?}");
    }
    let start = Instant::now();
    let estimate = monte_carlo_value(
        &CartPoleSwingUp::default(),
        &StandardGaussian,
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
    let estimate = monte_carlo_value(&Acrobot::default(), &StandardGaussian, n_rollouts, 0)?;
    println!(
        "acrobot: {} ± {} ({} roll-outs, {:.2?})",
        estimate.value,
        estimate.std_error,
        estimate.n_rollouts,
        start.elapsed()
    );
    Ok(())
}
