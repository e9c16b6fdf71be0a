//! Behavior policy search on an environment and a policy defined in this file, through the
//! public traits only: what to copy to evaluate your own policy.
//!
//! The environment is a corridor of `LENGTH` cells; each step the agent moves right or stays,
//! and reaching the last cell pays 100 and ends the episode. The evaluation policy moves right
//! with probability 0.3, so the payoff is rare and Monte Carlo estimates of its value are noisy.
//! BPG learns to move right more often and reweights, which lowers the MSE.
//!
//! Run with `cargo run --release -p bps --example custom_environment`.

use bps::{Bpg, BpgConfig, Executor, OnPolicy, Problem, UpdateConfig};
use ope_core::{DifferentiablePolicy, Environment, Error, Policy, Result, Transition};
use rand::{Rng, RngExt};

const LENGTH: usize = 5;
const HORIZON: usize = 8;

/// The corridor: state = position, actions 0 (stay) and 1 (move right).
struct Corridor;

impl Environment for Corridor {
    type Observation = usize;
    type Action = usize;
    type State = usize;

    fn horizon(&self) -> usize {
        HORIZON
    }

    fn discount(&self) -> f64 {
        1.0
    }

    fn reset<R: Rng + ?Sized>(&self, _rng: &mut R) -> usize {
        0
    }

    fn observe(&self, state: &usize) -> usize {
        *state
    }

    fn step<R: Rng + ?Sized>(
        &self,
        state: &mut usize,
        action: &usize,
        _rng: &mut R,
    ) -> Result<Transition> {
        if *action > 1 {
            return Err(Error::InvalidAction {
                reason: format!("the corridor has actions 0 and 1, got {action}"),
            });
        }
        *state += action;
        let arrived = *state == LENGTH;
        Ok(Transition {
            reward: if arrived { 100.0 } else { 0.0 },
            terminated: arrived,
        })
    }
}

/// π(right | s) = sigmoid(θ_s): one logit per cell.
#[derive(Clone)]
struct Logistic {
    theta: Vec<f64>,
}

impl Logistic {
    fn p_right(&self, state: usize) -> f64 {
        1.0 / (1.0 + (-self.theta[state]).exp())
    }
}

impl Policy<usize, usize> for Logistic {
    type Workspace = ();

    fn workspace(&self) {}

    fn log_prob(&self, state: &usize, action: &usize, _: &mut ()) -> f64 {
        let p = self.p_right(*state);
        if *action == 1 { p.ln() } else { (1.0 - p).ln() }
    }

    fn sample<R: Rng + ?Sized>(&self, state: &usize, rng: &mut R, _: &mut ()) -> (usize, f64) {
        let p = self.p_right(*state);
        let action = usize::from(rng.random::<f64>() < p);
        (action, if action == 1 { p.ln() } else { (1.0 - p).ln() })
    }
}

impl DifferentiablePolicy<usize, usize> for Logistic {
    fn parameters(&self) -> &[f64] {
        &self.theta
    }

    fn set_parameters(&mut self, parameters: &[f64]) -> Result<()> {
        if parameters.len() != self.theta.len() || parameters.iter().any(|p| !p.is_finite()) {
            return Err(Error::InvalidParameter {
                name: "theta",
                reason: "need one finite logit per cell".into(),
            });
        }
        self.theta.copy_from_slice(parameters);
        Ok(())
    }

    fn add_grad_log_prob(
        &self,
        state: &usize,
        action: &usize,
        weight: f64,
        grad: &mut [f64],
        _: &mut (),
    ) {
        // d/dθ log sigmoid(θ) = 1 − p; d/dθ log(1 − sigmoid(θ)) = −p.
        grad[*state] += weight * (*action as f64 - self.p_right(*state));
    }
}

fn main() -> bps::Result<()> {
    // πe moves right with probability 0.3: θ = ln(0.3/0.7) in every cell.
    let evaluation = Logistic {
        theta: vec![(0.3f64 / 0.7).ln(); LENGTH],
    };
    // ρ(πe) = 100 · P(at least 5 moves right in 8 tries) = 100 · 0.0579677 (binomial sum).
    let truth = 5.796765;
    let (trials, iterations, batch_size) = (40, 30, 50);
    for method in ["mc", "bpg"] {
        let mut squared_errors = 0.0;
        for trial in 0..trials {
            let problem = Problem {
                environment: &Corridor,
                evaluation_policy: &evaluation,
                batch_size,
                seed: trial,
            };
            let report = match method {
                "mc" => {
                    Executor::new(problem, OnPolicy::monte_carlo(&evaluation), iterations).run()?
                }
                _ => {
                    let config = BpgConfig {
                        update: UpdateConfig::sgd(2e-4),
                        ..BpgConfig::default()
                    };
                    Executor::new(problem, Bpg::new(&evaluation, config)?, iterations).run()?
                }
            };
            squared_errors += (report.last().estimate - truth).powi(2);
        }
        println!(
            "{method:>4}: MSE of the estimate after {} trajectories, over {trials} trials: {:.4}",
            iterations * batch_size,
            squared_errors / trials as f64
        );
    }
    Ok(())
}
