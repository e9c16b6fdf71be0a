//! Prototype of a continuous counterpart of the closed-form design (issue 22, item 5): does a
//! Gaussian behavior fitted, state by state, to the per-step optimum μ*(a|s) ∝ πe(a|s)·√U(s,a)
//! give DR a lower per-trajectory MSE than on-policy DR (and than DR-BPG) on the continuous
//! domains?
//!
//! ```text
//! cargo run --release -p bps --example continuous_design -- [options]
//!
//!   --domain cartpole-swingup   cartpole-swingup | acrobot (πe from data/policies/<domain>-pie.bin)
//!   --fit 5000                  on-policy trajectories q̂ is fitted on
//!   --moment 5000               trajectories per round the second-moment model Û is fitted on
//!   --rounds 1                  design rounds: round r fits Û on data of round r − 1's design
//!   --test 10000                test trajectories of each estimator
//!   --draws 32                  M, initial states per trajectory for the start-state control variate
//!   --shrink 1                  κ: the design's shift of the mean and log σ from πe's, times κ
//!   --seed 0
//! ```
//!
//! For DR with model q̂, v̂ = E_πe q̂, the value from step t is
//! DR_t = v̂(S_t) + ρ_t (R_t + γ DR_{t+1} − q̂(S_t, A_t)), and given S_t the only term the
//! behavior at step t changes is E_μ[ρ_t² X_t²] = ∫ πe²/μ · U(s, a) da, with
//! X_t = R_t + γ DR_{t+1} − q̂(S_t, A_t) and U(s, a) = E[X_t² | S_t = s, A_t = a]. It is least at
//! μ*(a|s) ∝ πe(a|s)·√U(s, a) (Cauchy–Schwarz), the per-step rule of SPEC §3.13. Here U is
//! fitted: the squared residuals X_t² of data collected with the previous round's behavior
//! (πe in round 1) are regressed on (s, a) with the same features as q̂
//! (`RidgeActionValueModel`, fitted to pseudo-rewards whose returns-to-go are X_t², so Û is
//! quadratic in the standardised action c = (a − μe(s))/σe). The behavior at (s, t) is the
//! Gaussian with the mean and variance of φ(c)·√max(Û(s, c), floor), computed on a grid of c.
//! It is not a policy of the MLP class: it is the best case for any fitted Gaussian MLP
//! behavior, so if it does not beat DR-BPG, no fitted MLP of it will.
//!
//! q̂ is fitted once, on on-policy data (stream 0), and every estimator uses it; MC and
//! on-policy DR share the πe test trajectories (paired intervals), the design's test
//! trajectories are independent of them.

use std::error::Error;
use std::path::PathBuf;

use ope_core::seeding::rng_for;
use ope_core::{
    Environment, Estimator, OffPolicyData, Policy, Step, Trajectory, Transition, rollout_into,
};
use ope_envs::{Acrobot, CartPoleSwingUp};
use ope_models::{RidgeActionValueModel, ValueRegressionConfig};
use ope_policies::{GaussianMlp, MlpWorkspace, checkpoint};
use rand::{Rng, RngExt};
use rand_distr::StandardNormal;
use rayon::prelude::*;

struct Options {
    domain: String,
    n_fit: u64,
    n_moment: u64,
    rounds: usize,
    n_test: u64,
    draws: usize,
    shrink: f64,
    seed: u64,
}

fn parse_options() -> Result<Options, Box<dyn Error>> {
    let mut options = Options {
        domain: "cartpole-swingup".into(),
        n_fit: 5000,
        n_moment: 5000,
        rounds: 1,
        n_test: 10000,
        draws: 32,
        shrink: 1.0,
        seed: 0,
    };
    let mut args = std::env::args().skip(1);
    while let Some(arg) = args.next() {
        let value = args.next().ok_or(format!("{arg} needs a value"))?;
        match arg.as_str() {
            "--domain" => options.domain = value,
            "--fit" => options.n_fit = value.parse()?,
            "--moment" => options.n_moment = value.parse()?,
            "--rounds" => options.rounds = value.parse()?,
            "--test" => options.n_test = value.parse()?,
            "--draws" => options.draws = value.parse()?,
            "--shrink" => options.shrink = value.parse()?,
            "--seed" => options.seed = value.parse()?,
            _ => return Err(format!("unknown option {arg}").into()),
        }
    }
    Ok(options)
}

/// The environment with the time step in the observation, for a behavior that depends on it.
struct Timed<'a, E> {
    inner: &'a E,
}

impl<E: Environment> Environment for Timed<'_, E> {
    type Observation = (E::Observation, usize);
    type Action = E::Action;
    type State = (E::State, usize);
    fn horizon(&self) -> usize {
        self.inner.horizon()
    }
    fn discount(&self) -> f64 {
        self.inner.discount()
    }
    fn reset<R: Rng + ?Sized>(&self, rng: &mut R) -> Self::State {
        (self.inner.reset(rng), 0)
    }
    fn observe(&self, state: &Self::State) -> Self::Observation {
        (self.inner.observe(&state.0), state.1)
    }
    fn step<R: Rng + ?Sized>(
        &self,
        state: &mut Self::State,
        action: &E::Action,
        rng: &mut R,
    ) -> ope_core::Result<Transition> {
        state.1 += 1;
        self.inner.step(&mut state.0, action, rng)
    }
}

/// A Gaussian behavior N(μe(s) + σe·m_c(s,t), (σe·s_c(s,t))²) from the moments of
/// φ(c)·√Û(s, c) at steps left L − t; πe itself when no model is given.
struct Designed<'a> {
    evaluation: &'a GaussianMlp,
    second_moment: Option<&'a RidgeActionValueModel>,
    horizon: usize,
    /// κ, the share of the design's move away from πe that is taken.
    shrink: f64,
}

/// The grid of standardised actions the moments are computed on.
const GRID: std::ops::RangeInclusive<i32> = -400..=400;
const GRID_STEP: f64 = 0.02;

impl Designed<'_> {
    fn gaussian<O: AsRef<[f64]>>(
        &self,
        observation: &O,
        t: usize,
        ws: &mut MlpWorkspace,
    ) -> (f64, f64) {
        let mut mean = [0.0];
        self.evaluation
            .mean_batch(std::slice::from_ref(observation), &mut mean, ws);
        let sigma = self.evaluation.std()[0];
        let Some(model) = self.second_moment else {
            return (mean[0], sigma);
        };
        let steps_left = self.horizon - t;
        let u = |c: f64| model.action_value(observation, &[mean[0] + sigma * c], steps_left);
        let (minus, zero, plus) = (u(-1.0), u(0.0), u(1.0));
        let (a1, a2) = ((plus - minus) / 2.0, (plus + minus) / 2.0 - zero);
        let quadratic = |c: f64| zero + a1 * c + a2 * c * c;
        let peak = GRID
            .map(|i| quadratic(f64::from(i) * GRID_STEP))
            .fold(f64::MIN, f64::max);
        // A fitted quadratic can dip below 0 where U is small: floor it at a small share of its
        // largest value on the grid, so μ keeps πe's support.
        let floor = (1e-3 * peak).max(1e-12);
        let (mut w_sum, mut c_sum, mut cc_sum) = (0.0, 0.0, 0.0);
        for i in GRID {
            let c = f64::from(i) * GRID_STEP;
            let w = (-0.5 * c * c).exp() * quadratic(c).max(floor).sqrt();
            w_sum += w;
            c_sum += w * c;
            cc_sum += w * c * c;
        }
        let m = c_sum / w_sum;
        let var = (cc_sum / w_sum - m * m).max(1e-6);
        (
            mean[0] + self.shrink * sigma * m,
            sigma * (0.5 * self.shrink * var.ln()).exp(),
        )
    }
}

fn gaussian_log_density(x: f64, mean: f64, std: f64) -> f64 {
    let z = (x - mean) / std;
    -0.5 * z * z - std.ln() - 0.5 * (2.0 * std::f64::consts::PI).ln()
}

impl<O: AsRef<[f64]> + Send + Sync> Policy<(O, usize), [f64; 1]> for Designed<'_> {
    type Workspace = MlpWorkspace;
    fn workspace(&self) -> MlpWorkspace {
        MlpWorkspace::default()
    }
    fn log_prob(&self, observation: &(O, usize), action: &[f64; 1], ws: &mut MlpWorkspace) -> f64 {
        let (mean, std) = self.gaussian(&observation.0, observation.1, ws);
        gaussian_log_density(action[0], mean, std)
    }
    fn sample<R: Rng + ?Sized>(
        &self,
        observation: &(O, usize),
        rng: &mut R,
        ws: &mut MlpWorkspace,
    ) -> ([f64; 1], f64) {
        let (mean, std) = self.gaussian(&observation.0, observation.1, ws);
        let z: f64 = rng.sample(StandardNormal);
        let a = mean + std * z;
        ([a], gaussian_log_density(a, mean, std))
    }
}

/// The trajectories of an environment with one continuous action.
type Batch<E> = Vec<Trajectory<<E as Environment>::Observation, [f64; 1]>>;

/// Trajectories of `behavior` (time in the observation, stripped from the result).
fn rollouts<E>(
    environment: &E,
    behavior: &Designed<'_>,
    seed: u64,
    stream: u64,
    n: u64,
) -> Result<Batch<E>, String>
where
    E: Environment<Action = [f64; 1]>,
    E::Observation: AsRef<[f64]>,
{
    let timed = Timed { inner: environment };
    (0..n)
        .into_par_iter()
        .map(|i| {
            let mut ws = MlpWorkspace::default();
            let mut trajectory = Trajectory::new();
            rollout_into(
                &timed,
                behavior,
                &mut rng_for(seed, &[stream, i]),
                &mut ws,
                &mut trajectory,
            )
            .map_err(|e| e.to_string())?;
            Ok(Trajectory {
                steps: trajectory
                    .steps
                    .into_iter()
                    .map(|s| Step {
                        observation: s.observation.0,
                        action: s.action,
                        reward: s.reward,
                        behavior_log_prob: s.behavior_log_prob,
                    })
                    .collect(),
                final_observation: trajectory.final_observation.map(|o| o.0),
                terminated: trajectory.terminated,
            })
        })
        .collect()
}

/// Per-trajectory DR values, and the same with the start-state control variate over `draws`
/// initial states per trajectory from stream `[draw_stream, i]`.
fn dr_values<E>(
    environment: &E,
    trajectories: &[Trajectory<E::Observation, [f64; 1]>],
    evaluation: &GaussianMlp,
    q_hat: &RidgeActionValueModel,
    draws: usize,
    seed: u64,
    draw_stream: u64,
) -> Result<(Vec<f64>, Vec<f64>), Box<dyn Error>>
where
    E: Environment<Action = [f64; 1]>,
    E::Observation: AsRef<[f64]>,
{
    let horizon = environment.horizon();
    let mut data = OffPolicyData::new(environment.discount())?;
    let mut ws = MlpWorkspace::default();
    for h in trajectories {
        data.push_logged_with_model(h, evaluation, q_hat, horizon, &mut ws)?;
    }
    let dr = Estimator::Dr.per_trajectory_values(&data)?;
    let controlled = dr
        .iter()
        .zip(trajectories)
        .enumerate()
        .map(|(i, (value, h))| {
            let mut rng = rng_for(seed, &[draw_stream, i as u64]);
            let mean_start: f64 = (0..draws)
                .map(|_| {
                    let state = environment.reset(&mut rng);
                    q_hat.value(environment.observe(&state).as_ref(), horizon)
                })
                .sum::<f64>()
                / draws as f64;
            value - q_hat.value(h.steps[0].observation.as_ref(), horizon) + mean_start
        })
        .collect();
    Ok((dr, controlled))
}

/// The pseudo-trajectories whose returns-to-go are the squared DR residuals X_t² of
/// `trajectories` (collected with any behavior; X uses their own ratios from t + 1 on).
fn squared_residuals<E>(
    environment: &E,
    trajectories: &[Trajectory<E::Observation, [f64; 1]>],
    evaluation: &GaussianMlp,
    q_hat: &RidgeActionValueModel,
) -> Vec<Trajectory<E::Observation, [f64; 1]>>
where
    E: Environment<Action = [f64; 1]>,
    E::Observation: AsRef<[f64]> + Clone,
{
    let (horizon, gamma) = (environment.horizon(), environment.discount());
    let mut ws = MlpWorkspace::default();
    trajectories
        .iter()
        .map(|h| {
            let n = h.steps.len();
            let mut residual_squared = vec![0.0; n + 1];
            let mut dr_next = 0.0;
            for t in (0..n).rev() {
                let step = &h.steps[t];
                let left = horizon - t;
                let q = q_hat.action_value(&step.observation, &step.action, left);
                let v = q_hat.value(step.observation.as_ref(), left);
                let x = step.reward + gamma * dr_next - q;
                let rho = (evaluation.log_prob(&step.observation, &step.action, &mut ws)
                    - step.behavior_log_prob)
                    .exp();
                residual_squared[t] = x * x;
                dr_next = v + rho * x;
            }
            Trajectory {
                steps: h
                    .steps
                    .iter()
                    .enumerate()
                    .map(|(t, s)| Step {
                        observation: s.observation.clone(),
                        action: s.action,
                        reward: residual_squared[t] - gamma * residual_squared[t + 1],
                        behavior_log_prob: s.behavior_log_prob,
                    })
                    .collect(),
                final_observation: h.final_observation.clone(),
                terminated: h.terminated,
            }
        })
        .collect()
}

fn mean(values: &[f64]) -> f64 {
    ope_core::stats::mean(values).unwrap_or(f64::NAN)
}

fn variance(values: &[f64]) -> f64 {
    ope_core::stats::sample_variance(values).unwrap_or(f64::NAN)
}

/// Var(estimates) / Var(reference), 95% percentile bootstrap (1,000 resamples), paired or not.
fn variance_ratio(
    estimates: &[f64],
    reference: &[f64],
    paired: bool,
    seed: u64,
) -> (f64, f64, f64) {
    let ratio = variance(estimates) / variance(reference);
    let mut rng = rng_for(seed, &[9]);
    let mut ratios: Vec<f64> = (0..1000)
        .map(|_| {
            let (n, m) = (estimates.len(), reference.len());
            let picks: Vec<usize> = (0..n).map(|_| rng.random_range(0..n)).collect();
            let e: Vec<f64> = picks.iter().map(|&i| estimates[i]).collect();
            let r: Vec<f64> = if paired {
                picks.iter().map(|&i| reference[i]).collect()
            } else {
                (0..m).map(|_| reference[rng.random_range(0..m)]).collect()
            };
            variance(&e) / variance(&r)
        })
        .collect();
    ratios.sort_by(f64::total_cmp);
    (ratio, ratios[25], ratios[974])
}

fn run<E>(
    environment: &E,
    evaluation: &GaussianMlp,
    observation_dim: usize,
    o: &Options,
) -> Result<(), Box<dyn Error>>
where
    E: Environment<Action = [f64; 1]>,
    E::Observation: AsRef<[f64]> + Clone,
{
    let (horizon, discount) = (environment.horizon(), environment.discount());
    let config = ValueRegressionConfig::new(observation_dim, horizon, discount).with_seed(o.seed);
    let on_policy = Designed {
        evaluation,
        second_moment: None,
        horizon,
        shrink: o.shrink,
    };

    let fit = rollouts(environment, &on_policy, o.seed, 0, o.n_fit)?;
    let mut q_hat = RidgeActionValueModel::new(config.clone(), evaluation.clone())?;
    q_hat.add_batch(&fit)?;
    q_hat.refit()?;
    println!(
        "q̂ fitted on {} on-policy trajectories: R² {:.4}",
        o.n_fit,
        q_hat.summary().unwrap().r_squared()
    );

    let mut models: Vec<RidgeActionValueModel> = Vec::new();
    for round in 0..o.rounds {
        let behavior = Designed {
            evaluation,
            second_moment: models.last(),
            horizon,
            shrink: o.shrink,
        };
        let data = rollouts(
            environment,
            &behavior,
            o.seed,
            10 + round as u64,
            o.n_moment,
        )?;
        let pseudo = squared_residuals(environment, &data, evaluation, &q_hat);
        let mut u_hat = RidgeActionValueModel::new(config.clone(), evaluation.clone())?;
        u_hat.add_batch(&pseudo)?;
        u_hat.refit()?;
        println!(
            "round {}: Û fitted on {} trajectories of the {} behavior: R² {:.4}",
            round + 1,
            o.n_moment,
            if round == 0 {
                "on-policy"
            } else {
                "previous round's"
            },
            u_hat.summary().unwrap().r_squared()
        );
        models.push(u_hat);
    }

    let test_pie = rollouts(environment, &on_policy, o.seed, 1, o.n_test)?;
    let monte_carlo: Vec<f64> = test_pie
        .iter()
        .map(|h| h.discounted_return(discount))
        .collect();
    let (dr, dr_cv) = dr_values(
        environment,
        &test_pie,
        evaluation,
        &q_hat,
        o.draws,
        o.seed,
        2,
    )?;
    println!(
        "\n{} test trajectories each; MC mean {:.4}, variance {:.4}\n",
        o.n_test,
        mean(&monte_carlo),
        variance(&monte_carlo)
    );
    println!(
        "| estimator | mean | (mean − MC mean) / SE | Var / Var(MC) | 95% interval |\n|---|---:|---:|---:|---|"
    );
    let se_mc = (variance(&monte_carlo) / monte_carlo.len() as f64).sqrt();
    let row = |name: &str, values: &[f64], paired: bool| {
        let (r, lo, hi) = variance_ratio(values, &monte_carlo, paired, o.seed);
        let se = (variance(values) / values.len() as f64
            + if paired { 0.0 } else { se_mc * se_mc })
        .sqrt();
        println!(
            "| {name} | {:.4} | {:+.2} | {r:.4} | [{lo:.4}, {hi:.4}] |",
            mean(values),
            (mean(values) - mean(&monte_carlo)) / se
        );
    };
    row("DR on-policy", &dr, true);
    row(
        &format!("DR on-policy, start-state CV (M = {})", o.draws),
        &dr_cv,
        true,
    );
    for (round, model) in models.iter().enumerate() {
        let behavior = Designed {
            evaluation,
            second_moment: Some(model),
            horizon,
            shrink: o.shrink,
        };
        let test = rollouts(environment, &behavior, o.seed, 20 + round as u64, o.n_test)?;
        let (d, d_cv) = dr_values(
            environment,
            &test,
            evaluation,
            &q_hat,
            o.draws,
            o.seed,
            30 + round as u64,
        )?;
        row(&format!("DR, design round {}", round + 1), &d, false);
        row(
            &format!("DR, design round {}, start-state CV", round + 1),
            &d_cv,
            false,
        );
        // How far the design moved from πe, on the test states.
        let mut ws = MlpWorkspace::default();
        let (mut shift, mut widen, mut n) = (0.0, 0.0, 0.0);
        for h in test.iter().take(200) {
            for (t, s) in h.steps.iter().enumerate() {
                let (m, sd) = behavior.gaussian(&s.observation, t, &mut ws);
                let (me, se) = on_policy.gaussian(&s.observation, t, &mut ws);
                shift += ((m - me) / se).abs();
                widen += sd / se;
                n += 1.0;
            }
        }
        println!(
            "  (design round {}: mean |μ − μe| / σe {:.3}, mean σ / σe {:.3} over the first 200 test trajectories' steps)",
            round + 1,
            shift / n,
            widen / n
        );
    }
    Ok(())
}

fn main() -> Result<(), Box<dyn Error>> {
    let options = parse_options()?;
    let policies = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../data/policies");
    let evaluation: GaussianMlp =
        checkpoint::load(policies.join(format!("{}-pie.bin", options.domain)))?;
    match options.domain.as_str() {
        "cartpole-swingup" => run(&CartPoleSwingUp::default(), &evaluation, 4, &options),
        "acrobot" => run(&Acrobot::default(), &evaluation, 6, &options),
        other => Err(format!("unknown --domain {other}").into()),
    }
}
