//! How much of the variance of Monte Carlo returns the ridge-regression value models remove on
//! cart-pole swing-up or acrobot, for the shipped evaluation policy πe.
//!
//! ```text
//! cargo run --release -p ope-models --example continuous_value -- [options]
//!
//!   --domain cartpole-swingup   cartpole-swingup | acrobot
//!                               (πe from data/policies/<domain>-pie.bin)
//!   --fit 2000                  trajectories the models are fitted on
//!   --test 2000                 fresh trajectories the estimators are compared on
//!   --paired 2000               start states rolled out twice, for the start state's share
//!   --behavior-log-std 0        log σ of the behavior policy minus πe's (0: on-policy);
//!                               the models are fitted on, and tested on, behavior data
//!   --fourier M --bandwidth ℓ --knots m --ridge λ --basis affine|full
//!                               change ValueRegressionConfig::new's defaults
//!   --seed 0                    seeds the roll-outs and the random features
//! ```
//!
//! Fit trajectory i is rolled out with `rng_for(seed, &[0, i])`, test trajectory i with
//! `[1, i]` (behavior) and `[2, i]` (πe, for Monte Carlo). Start state i of the paired
//! roll-outs comes from `[3, i]` and its two continuations from `[4, i]` and `[5, i]`; the
//! covariance of the two returns estimates Var(E[g | S_0]), the share of Var(g) that no
//! estimator conditionally unbiased given S_0 (IS, PDIS, DR with any model) can remove.
//! Ratios are Var(estimator) / Var(MC) per trajectory, with 95% bootstrap intervals (1,000
//! resamples of the test trajectories, paired).

use std::error::Error;
use std::path::PathBuf;
use std::time::Instant;

use ope_core::seeding::rng_for;
use ope_core::{Environment, Estimator, OffPolicyData, Trajectory, ValueModel, rollout_into};
use ope_envs::{Acrobot, CartPoleSwingUp};
use ope_models::{
    AdvantageBasis, RidgeActionValueModel, RidgeStateValueModel, ValueRegressionConfig,
};
use ope_policies::{GaussianMlp, checkpoint};
use rand::{Rng, RngExt};

struct Options {
    domain: String,
    n_fit: u64,
    n_test: u64,
    n_paired: u64,
    behavior_log_std: f64,
    seed: u64,
    /// What to change in `ValueRegressionConfig::new`'s defaults.
    fourier: Option<usize>,
    bandwidth: Option<f64>,
    knots: Option<usize>,
    ridge: Option<f64>,
    basis: Option<AdvantageBasis>,
}

fn parse_options() -> Result<Options, Box<dyn Error>> {
    let mut options = Options {
        domain: "cartpole-swingup".into(),
        n_fit: 2000,
        n_test: 2000,
        n_paired: 2000,
        behavior_log_std: 0.0,
        seed: 0,
        fourier: None,
        bandwidth: None,
        knots: None,
        ridge: None,
        basis: None,
    };
    let mut args = std::env::args().skip(1);
    while let Some(arg) = args.next() {
        let value = args.next().ok_or(format!("{arg} needs a value"))?;
        match arg.as_str() {
            "--domain" => options.domain = value,
            "--fit" => options.n_fit = value.parse()?,
            "--test" => options.n_test = value.parse()?,
            "--paired" => options.n_paired = value.parse()?,
            "--behavior-log-std" => options.behavior_log_std = value.parse()?,
            "--seed" => options.seed = value.parse()?,
            "--fourier" => options.fourier = Some(value.parse()?),
            "--bandwidth" => options.bandwidth = Some(value.parse()?),
            "--knots" => options.knots = Some(value.parse()?),
            "--ridge" => options.ridge = Some(value.parse()?),
            "--basis" => {
                options.basis = Some(match value.as_str() {
                    "affine" => AdvantageBasis::Affine,
                    "full" => AdvantageBasis::Full,
                    _ => return Err(format!("unknown --basis {value}").into()),
                })
            }
            _ => return Err(format!("unknown option {arg}").into()),
        }
    }
    Ok(options)
}

impl Options {
    /// The defaults for the domain, with the options' changes; the seed seeds the features too.
    fn config(
        &self,
        observation_dim: usize,
        horizon: usize,
        discount: f64,
    ) -> ValueRegressionConfig {
        let mut config =
            ValueRegressionConfig::new(observation_dim, horizon, discount).with_seed(self.seed);
        config.n_fourier_features = self.fourier.unwrap_or(config.n_fourier_features);
        config.bandwidth = self.bandwidth.unwrap_or(config.bandwidth);
        config.n_time_knots = self.knots.unwrap_or(config.n_time_knots);
        config.ridge = self.ridge.unwrap_or(config.ridge);
        config.advantage_basis = self.basis.unwrap_or(config.advantage_basis);
        config
    }
}

/// An environment whose every episode starts in one given state: rolls out continuations of
/// a start state with [`rollout_into`], whose generator then drives the actions only.
struct FixedStart<'a, E: Environment> {
    environment: &'a E,
    start: E::State,
}

impl<E: Environment> Environment for FixedStart<'_, E> {
    type Observation = E::Observation;
    type Action = E::Action;
    type State = E::State;
    fn horizon(&self) -> usize {
        self.environment.horizon()
    }
    fn discount(&self) -> f64 {
        self.environment.discount()
    }
    fn reset<R: Rng + ?Sized>(&self, _rng: &mut R) -> E::State {
        self.start.clone()
    }
    fn observe(&self, state: &E::State) -> E::Observation {
        self.environment.observe(state)
    }
    fn step<R: Rng + ?Sized>(
        &self,
        state: &mut E::State,
        action: &E::Action,
        rng: &mut R,
    ) -> ope_core::Result<ope_core::Transition> {
        self.environment.step(state, action, rng)
    }
}

/// Var (divisor n − 1).
fn variance(values: &[f64]) -> f64 {
    let n = values.len() as f64;
    let mean = values.iter().sum::<f64>() / n;
    values.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / (n - 1.0)
}

/// Var(estimates) / Var(reference) and a 95% percentile-bootstrap interval; with
/// `paired` the two are resampled together (the same trajectories), otherwise independently.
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

/// The trajectories of one environment.
type Batch<E> = Vec<Trajectory<<E as Environment>::Observation, <E as Environment>::Action>>;

fn rollouts<E: Environment>(
    environment: &E,
    policy: &GaussianMlp,
    seed: u64,
    stream: u64,
    n: u64,
) -> Result<Batch<E>, Box<dyn Error>>
where
    E::Observation: AsRef<[f64]>,
    E::Action: ope_policies::ContinuousAction,
{
    let mut workspace = ope_policies::MlpWorkspace::default();
    let mut trajectory = Trajectory::new();
    let mut batch = Vec::with_capacity(n as usize);
    for i in 0..n {
        rollout_into(
            environment,
            policy,
            &mut rng_for(seed, &[stream, i]),
            &mut workspace,
            &mut trajectory,
        )?;
        batch.push(trajectory.clone());
    }
    Ok(batch)
}

fn run<E: Environment>(
    environment: &E,
    evaluation: &GaussianMlp,
    observation_dim: usize,
    options: &Options,
) -> Result<(), Box<dyn Error>>
where
    E::Observation: AsRef<[f64]>,
    E::Action: ope_policies::ContinuousAction,
{
    let (horizon, discount) = (environment.horizon(), environment.discount());
    let mut parameters = evaluation.parameters().to_vec();
    for log_std in &mut parameters[evaluation.log_std_offset()..] {
        *log_std += options.behavior_log_std;
    }
    let behavior = GaussianMlp::from_parameters(evaluation.config().clone(), parameters)?;
    let on_policy = options.behavior_log_std == 0.0;

    let config = options.config(observation_dim, horizon, discount);
    println!("{config:?}");
    let fit = rollouts(environment, &behavior, options.seed, 0, options.n_fit)?;
    let mut state_model = RidgeStateValueModel::new(config.clone())?;
    let mut action_model = RidgeActionValueModel::new(config, evaluation.clone())?;
    let clock = Instant::now();
    state_model.add_batch(&fit)?;
    state_model.refit()?;
    let state_time = clock.elapsed();
    let clock = Instant::now();
    action_model.add_batch(&fit)?;
    action_model.refit()?;
    let action_time = clock.elapsed();
    let (s, a) = (
        state_model.summary().unwrap(),
        action_model.summary().unwrap(),
    );
    println!(
        "fit on {} trajectories ({} steps): state-value model R² {:.4} ({:?}, {:.2?}); \
         action-value model R² {:.4} ({:?}, {:.2?})",
        options.n_fit,
        s.n_steps,
        s.r_squared(),
        s.solver,
        state_time,
        a.r_squared(),
        a.solver,
        action_time
    );

    let test = rollouts(environment, &behavior, options.seed, 1, options.n_test)?;
    let monte_carlo: Vec<f64> = if on_policy {
        test.iter().map(|h| h.discounted_return(discount)).collect()
    } else {
        rollouts(environment, evaluation, options.seed, 2, options.n_test)?
            .iter()
            .map(|h| h.discounted_return(discount))
            .collect()
    };
    let mut workspace = ope_policies::MlpWorkspace::default();
    let per_trajectory = |model: &dyn ValueModel<E::Observation, E::Action>,
                          estimator: Estimator,
                          workspace: &mut _|
     -> Result<Vec<f64>, Box<dyn Error>> {
        let mut data = OffPolicyData::new(discount)?;
        for h in &test {
            data.push_logged_with_model(h, evaluation, model, horizon, workspace)?;
        }
        Ok(estimator.per_trajectory_values(&data)?)
    };
    let zero = ope_models::ZeroModel;
    let is = per_trajectory(&zero, Estimator::Is, &mut workspace)?;
    let pdis = per_trajectory(&zero, Estimator::Pdis, &mut workspace)?;
    let dr_state = per_trajectory(&state_model, Estimator::Dr, &mut workspace)?;
    let dr_action = per_trajectory(&action_model, Estimator::Dr, &mut workspace)?;
    // DR − v̂_L(S_0): what DR would vary by if E v̂_L(S_0) were known (not an estimator here).
    let known_start: Vec<f64> = dr_action
        .iter()
        .zip(&test)
        .map(|(dr, h)| dr - action_model.value(h.steps[0].observation.as_ref(), horizon))
        .collect();
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    println!(
        "\n{} test trajectories ({}); Monte Carlo: mean {:.4}, variance {:.4}",
        options.n_test,
        if on_policy {
            "on-policy".to_owned()
        } else {
            format!("behavior log σ + {}", options.behavior_log_std)
        },
        mean(&monte_carlo),
        variance(&monte_carlo)
    );
    println!("\n| estimator | mean | Var / Var(MC) | 95% interval |\n|---|---:|---:|---|");
    for (name, values) in [
        ("IS", &is),
        ("PDIS", &pdis),
        ("DR, state-value model", &dr_state),
        ("DR, action-value model", &dr_action),
        (
            "DR, action-value model − v̂(S_0) (start mean known)",
            &known_start,
        ),
    ] {
        let (ratio, low, high) = variance_ratio(values, &monte_carlo, on_policy, options.seed);
        println!(
            "| {name} | {:.4} | {ratio:.4} | [{low:.4}, {high:.4}] |",
            mean(values)
        );
    }
    if on_policy {
        let largest = dr_state
            .iter()
            .zip(&monte_carlo)
            .map(|(d, g)| (d - g).abs())
            .fold(0.0, f64::max);
        println!("\nOn-policy state-only DR equals the return: largest |DR − g| = {largest:.3e}");
    }

    // The start state's share: Cov(g, g') over pairs of continuations of one start state.
    let mut workspace = ope_policies::MlpWorkspace::default();
    let mut trajectory = Trajectory::new();
    let mut pairs = Vec::with_capacity(options.n_paired as usize);
    for i in 0..options.n_paired {
        let start = environment.reset(&mut rng_for(options.seed, &[3, i]));
        let fixed = FixedStart { environment, start };
        let mut pair = [0.0; 2];
        for (g, stream) in pair.iter_mut().zip([4, 5]) {
            rollout_into(
                &fixed,
                evaluation,
                &mut rng_for(options.seed, &[stream, i]),
                &mut workspace,
                &mut trajectory,
            )?;
            *g = trajectory.discounted_return(discount);
        }
        pairs.push(pair);
    }
    let share = |pairs: &[[f64; 2]]| {
        let all: Vec<f64> = pairs.iter().flatten().copied().collect();
        let m = mean(&all);
        let n = pairs.len() as f64;
        let covariance = pairs.iter().map(|[a, b]| (a - m) * (b - m)).sum::<f64>() / (n - 1.0);
        covariance / variance(&all)
    };
    let estimate = share(&pairs);
    let mut rng = rng_for(options.seed, &[8]);
    let mut shares: Vec<f64> = (0..1000)
        .map(|_| {
            let resample: Vec<[f64; 2]> = (0..pairs.len())
                .map(|_| pairs[rng.random_range(0..pairs.len())])
                .collect();
            share(&resample)
        })
        .collect();
    shares.sort_by(f64::total_cmp);
    println!(
        "\nStart state's share of Var(g), Var(E[g|S_0]) / Var(g), from {} paired roll-outs: \
         {estimate:.4} [{:.4}, {:.4}]",
        options.n_paired, shares[25], shares[974]
    );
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
