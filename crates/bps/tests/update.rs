//! The update rules, the collapse diagnostics and the per-trajectory squared error, against
//! values worked out independently: Fisher-vector products against finite differences of the
//! closed-form KL, the natural step's KL against its radius, the automatic radius by hand,
//! collapse detection on a run that collapses and on healthy ones, and the per-trajectory
//! (martingale) squared error against brute force.

use bps::update::{BatchSummary, NaturalGradient, UpdateInput, UpdateRule};
use bps::{
    Bpg, BpgConfig, Executor, NaturalConfig, OnPolicy, Problem, RunReport, SgdConfig, TrustRadius,
    Update, UpdateConfig, WarningKind,
};
use ope_core::seeding::rng_for;
use ope_core::stats::Summary;
use ope_core::{DifferentiablePolicy, Policy};
use ope_envs::Gridworld;
use ope_policies::{GaussianMlp, MlpConfig, SoftmaxTable};
use rand::RngExt;
use rayon::prelude::*;

/// ρ(uniform) on the 4x4 gridworld (pinned in ope-envs' tests).
const UNIFORM_VALUE: f64 = -72.41272259825301;

/// A softmax table over 3 states and 4 actions with unequal logits and τ = 0.7.
fn table() -> SoftmaxTable {
    let theta = vec![
        0.3, -1.2, 0.8, 0.0, //
        2.0, 0.1, -0.5, 1.1, //
        -0.7, -0.7, 0.4, 0.9,
    ];
    SoftmaxTable::new(3, 4, 0.7, theta).unwrap()
}

/// A 3 → 2 MLP with one hidden layer of 5 tanh units, random weights and log σ = (−0.3, 0.2).
fn mlp() -> GaussianMlp {
    let config = MlpConfig::new(3, 2).with_hidden_sizes(vec![5]);
    let mut policy = GaussianMlp::new(config, &mut rng_for(9, &[0])).unwrap();
    let mut parameters = policy.parameters().to_vec();
    let n = parameters.len();
    parameters[n - 2] = -0.3;
    parameters[n - 1] = 0.2;
    policy.set_parameters(&parameters).unwrap();
    policy
}

fn random_vector(n: usize, seed: u64) -> Vec<f64> {
    let mut rng = rng_for(seed, &[1]);
    (0..n).map(|_| rng.random_range(-1.0..1.0)).collect()
}

/// Checks ½ ε² vᵀF v against the mean KL(π_θ ‖ π_{θ+εv}) over `observations`, computed in closed
/// form by the policy class. With ε = 1e-3 the cubic term of the KL's expansion is about 1e-3
/// of the quadratic one, so they agree to 1% (and, being the second derivative, to no better
/// than ~ε).
fn check_fisher<O, A, P>(policy: &P, observations: &[O], seed: u64)
where
    P: DifferentiablePolicy<O, A> + Clone,
{
    let n = policy.n_parameters();
    let v = random_vector(n, seed);
    let mut fv = vec![0.0; n];
    let mut workspace = policy.workspace();
    policy
        .fisher_vector_product(observations, &v, &mut fv, &mut workspace)
        .expect("the class has a Fisher-vector product");
    let quadratic: f64 = v.iter().zip(&fv).map(|(a, b)| a * b).sum();
    let epsilon = 1e-3;
    let mut moved = policy.clone();
    let shifted: Vec<f64> = policy
        .parameters()
        .iter()
        .zip(&v)
        .map(|(t, d)| t + epsilon * d)
        .collect();
    moved.set_parameters(&shifted).unwrap();
    let kl = policy
        .kl_divergence_sum(&moved, observations, &mut workspace)
        .unwrap()
        / observations.len() as f64;
    let predicted = 0.5 * epsilon * epsilon * quadratic;
    assert!(
        (kl - predicted).abs() <= 0.01 * predicted,
        "KL {kl} vs ½ε²vᵀFv {predicted}"
    );
}

#[test]
fn the_softmax_fisher_product_is_the_hessian_of_the_kl() {
    // States with repeats: F is the mean over the list, visits included.
    check_fisher(&table(), &[0usize, 2, 2, 1, 0, 2], 1);
    // One state's block by hand: π = softmax(θ_0/τ), (Fv)_a = π_a (v_a − π·v)/τ², other rows 0.
    let policy = table();
    let v = random_vector(12, 2);
    let mut fv = vec![0.0; 12];
    policy
        .fisher_vector_product(&[0usize], &v, &mut fv, &mut ())
        .unwrap();
    let p = policy.probabilities(0);
    let mean: f64 = (0..4).map(|a| p[a] * v[a]).sum();
    for a in 0..4 {
        let expected = p[a] * (v[a] - mean) / (0.7 * 0.7);
        assert!((fv[a] - expected).abs() < 1e-15, "{} vs {expected}", fv[a]);
    }
    assert!(fv[4..].iter().all(|&x| x == 0.0), "unvisited rows get 0");
}

#[test]
fn the_mlp_fisher_product_is_the_hessian_of_the_kl() {
    let observations: Vec<Vec<f64>> = (0..7)
        .map(|i| {
            random_vector(3, 100 + i)
                .into_iter()
                .map(|x| 2.0 * x)
                .collect()
        })
        .collect();
    check_fisher::<Vec<f64>, Vec<f64>, _>(&mlp(), &observations, 3);
}

/// A gradient in the range of the Fisher matrix on `observations` (F u for a random u), as a
/// batch's score-weighted gradient is: the undamped solve F x = ĝ then has a solution.
fn gradient_in_range<O, A, P>(policy: &P, observations: &[O]) -> Vec<f64>
where
    P: DifferentiablePolicy<O, A>,
{
    let u = random_vector(policy.n_parameters(), 4);
    let mut gradient = vec![0.0; u.len()];
    policy
        .fisher_vector_product(observations, &u, &mut gradient, &mut policy.workspace())
        .unwrap();
    gradient
}

/// One natural step with a fixed radius δ on `policy` along [`gradient_in_range`]; returns the
/// step's sample KL and the new policy.
fn natural_step<O, A, P>(policy: &P, observations: &[O], radius: f64) -> (f64, P)
where
    P: DifferentiablePolicy<O, A> + Clone,
{
    let mut rule = NaturalGradient::new(NaturalConfig {
        radius: TrustRadius::Fixed { kl: radius },
        cg_iterations: 50,
        damping: 0.0,
        ..NaturalConfig::default()
    })
    .unwrap();
    let gradient = gradient_in_range(policy, observations);
    let input = UpdateInput {
        gradient: &gradient,
        states: observations,
        batch: BatchSummary::new(&[1.0, 2.0], 2),
    };
    let mut moved = policy.clone();
    let mut workspace = policy.workspace();
    let report =
        UpdateRule::<O, A, P>::step(&mut rule, &mut moved, &input, &mut workspace).unwrap();
    assert_eq!(report.refusal, None);
    assert_eq!(report.radius, Some(radius));
    assert_eq!(
        report.backtracks, 0,
        "a small step is within the tolerance at once"
    );
    // The reported KL is the closed-form KL between the two policies.
    let kl = policy
        .kl_divergence_sum(&moved, observations, &mut workspace)
        .unwrap()
        / observations.len() as f64;
    assert!((report.kl.unwrap() - kl).abs() <= 1e-12 * kl.max(1e-300));
    (kl, moved)
}

#[test]
fn a_natural_step_moves_the_policy_by_its_radius_in_kl() {
    // For a small radius the KL is quadratic, so a step scaled to a predicted KL of δ has a
    // sample KL of δ up to the cubic term (relative size ~√δ): within 1% at δ = 1e-6.
    for radius in [1e-6, 1e-7] {
        let (kl, _) = natural_step::<usize, usize, _>(&table(), &[0usize, 1, 2, 2], radius);
        assert!(
            (kl - radius).abs() <= 0.01 * radius,
            "table: {kl} vs {radius}"
        );
        let observations: Vec<Vec<f64>> = (0..9).map(|i| random_vector(3, 200 + i)).collect();
        let (kl, _) = natural_step::<Vec<f64>, Vec<f64>, _>(&mlp(), &observations, radius);
        assert!(
            (kl - radius).abs() <= 0.01 * radius,
            "MLP: {kl} vs {radius}"
        );
    }
}

#[test]
fn a_natural_step_goes_down_the_gradient() {
    // Δ = −s (F + λI)⁻¹ ĝ with F positive semi-definite: ĝ·Δ < 0.
    let policy = table();
    let states = [0usize, 1, 2];
    let (_, moved) = natural_step::<usize, usize, _>(&policy, &states, 1e-4);
    let gradient = gradient_in_range(&policy, &states);
    let descent: f64 = gradient
        .iter()
        .zip(moved.parameters().iter().zip(policy.parameters()))
        .map(|(g, (new, old))| g * (new - old))
        .sum();
    assert!(descent < 0.0, "ĝ·Δ = {descent}");
}

#[test]
fn the_default_natural_step_bounds_the_kl_of_every_visited_state() {
    // Four trajectories of a deterministic chain, each visiting states 0, 1, 2 once and then
    // staying in 3: 0 1 2 3 3 3 3 3. Every fourth step of the 32 — what 8 evenly spaced states
    // are — is state 0 or 3: states 1 and 2 have no rows in F, so their step is ĝ/λ, and the
    // rule's own KL check cannot see them (SPEC §3.4, the π2 collapse): the mean KL over the
    // whole batch comes out at about 7,000 δ. With every step, the default, it is within the
    // rule's tolerance of 1.5 δ (δ up to the cubic term of the KL).
    let trajectory = [0usize, 1, 2, 3, 3, 3, 3, 3];
    let every_step: Vec<usize> = trajectory.iter().copied().cycle().take(32).collect();
    let evenly_spaced: Vec<usize> = every_step.iter().copied().step_by(4).collect();
    assert!(evenly_spaced.iter().all(|&s| s == 0 || s == 3));
    // ĝ as a batch with one informative trajectory makes it: the scores of an action taken in
    // state 1 and of one taken in state 3 (any ĝ is a weighted sum of such scores).
    let theta = vec![
        0.0, 0.0, 0.0, //
        2.0, 0.0, 0.0, //
        2.0, 0.0, 0.0, //
        0.0, 0.0, 0.0,
    ];
    let policy = SoftmaxTable::new(4, 3, 1.0, theta).unwrap();
    let mut gradient = vec![0.0; 12];
    policy.add_grad_log_prob(&1, &2, 1.0, &mut gradient, &mut ());
    policy.add_grad_log_prob(&3, &1, 1.0, &mut gradient, &mut ());
    let radius = 1e-6;
    let batch_kl = |states: &[usize]| {
        let mut rule = NaturalGradient::new(NaturalConfig {
            radius: TrustRadius::Fixed { kl: radius },
            ..NaturalConfig::default()
        })
        .unwrap();
        let input = UpdateInput {
            gradient: &gradient,
            states,
            batch: BatchSummary::new(&[1.0, 2.0], 2),
        };
        let mut moved = policy.clone();
        let report =
            UpdateRule::<usize, usize, _>::step(&mut rule, &mut moved, &input, &mut ()).unwrap();
        assert_eq!(report.refusal, None);
        assert!(report.kl.unwrap() <= 1.5 * radius, "{report:?}");
        policy
            .kl_divergence_sum(&moved, &every_step, &mut ())
            .unwrap()
            / every_step.len() as f64
    };
    let exact = batch_kl(&every_step);
    assert!(exact <= 1.5 * radius, "every step: {exact}");
    let aliased = batch_kl(&evenly_spaced);
    assert!(aliased > 100.0 * radius, "evenly spaced: {aliased}");
    // The default asks for every step; the continuous domains' rule for 2,500.
    let rule = |config| NaturalGradient::<SoftmaxTable>::new(config).unwrap();
    let wanted = |rule: &NaturalGradient<SoftmaxTable>| {
        UpdateRule::<usize, usize, SoftmaxTable>::wanted_states(rule)
    };
    assert_eq!(wanted(&rule(NaturalConfig::default())), usize::MAX);
    assert_eq!(wanted(&rule(NaturalConfig::sampled())), 2500);
}

#[test]
fn the_automatic_radius_by_hand() {
    // Estimates 1, 2, 3, 4 over 10 steps: mean 2.5, sample variance 5/3, mean of squares 7.5,
    // T̄ = 2.5, so δ = κ · (5/3) / (2 · 7.5 · 2.5) = κ · 2/45.
    let batch = BatchSummary::new(&[1.0, 2.0, 3.0, 4.0], 10);
    assert_eq!(batch.mean, 2.5);
    assert!((batch.variance - 5.0 / 3.0).abs() < 1e-15);
    assert_eq!(batch.uncentered_variance, 7.5);
    assert_eq!(batch.mean_length(), 2.5);
    let radius = TrustRadius::Automatic { kappa: 0.01 }.radius(&batch);
    assert!((radius - 0.01 * 2.0 / 45.0).abs() < 1e-17, "{radius}");
    // Equal estimates: no variance to remove, no step.
    let flat = BatchSummary::new(&[3.0; 4], 8);
    assert_eq!(TrustRadius::Automatic { kappa: 0.01 }.radius(&flat), 0.0);
    assert_eq!(TrustRadius::Fixed { kl: 1e-4 }.radius(&flat), 1e-4);
}

#[test]
fn bad_update_settings_are_errors_that_name_the_setting() {
    let cases = [
        (UpdateConfig::sgd(0.0), "step_size"),
        (UpdateConfig::sgd(f64::NAN), "step_size"),
        (
            UpdateConfig::Sgd(SgdConfig {
                max_step_kl: Some(-1.0),
                ..SgdConfig::default()
            }),
            "max_step_kl",
        ),
        (UpdateConfig::natural_fixed(0.0), "kl_radius"),
        (UpdateConfig::natural_automatic(f64::INFINITY), "kappa"),
        (
            UpdateConfig::Natural(NaturalConfig {
                kl_tolerance: 0.5,
                ..NaturalConfig::default()
            }),
            "kl_tolerance",
        ),
        (
            UpdateConfig::Natural(NaturalConfig {
                backtrack_ratio: 1.0,
                ..NaturalConfig::default()
            }),
            "backtrack_ratio",
        ),
        (
            UpdateConfig::Natural(NaturalConfig {
                max_fisher_states: Some(0),
                ..NaturalConfig::default()
            }),
            "max_fisher_states",
        ),
    ];
    for (config, name) in cases {
        let error = config.validate().unwrap_err().to_string();
        assert!(error.contains(name), "{config:?}: {error}");
        let bpg = BpgConfig {
            update: config,
            ..BpgConfig::default()
        };
        assert!(Bpg::<usize, usize, _>::new(&table(), bpg).is_err());
    }
}

fn gridworld_run(
    update: UpdateConfig,
    iterations: usize,
    batch_size: usize,
    seed: u64,
) -> RunReport {
    let gridworld = Gridworld::deterministic();
    let evaluation = SoftmaxTable::uniform(16, 4).unwrap();
    let problem = Problem {
        environment: &gridworld,
        evaluation_policy: &evaluation,
        batch_size,
        seed,
    };
    let config = BpgConfig {
        update,
        ..BpgConfig::default()
    };
    let bpg = Bpg::new(&evaluation, config).unwrap();
    Executor::new(problem, bpg, iterations).run().unwrap()
}

#[test]
fn a_collapsing_run_is_flagged_and_healthy_ones_are_not() {
    // Plain descent at α = 0.01 without a KL bound collapses the behavior policy on the
    // uniform πe within a few iterations (its weights go to 0 and its estimates with them):
    // every one of 4 seeds must be flagged. The natural rule's default and bounded sgd at the
    // tuned step size must not be, on any of 4 seeds (deterministic given the seeds).
    let collapsing = UpdateConfig::Sgd(SgdConfig {
        step_size: 1e-2,
        max_step_kl: None,
        ..SgdConfig::default()
    });
    for seed in 0..4 {
        let report = gridworld_run(collapsing, 30, 100, seed);
        let diagnostics = &report.diagnostics;
        assert!(!diagnostics.reliable, "seed {seed}: {diagnostics:?}");
        assert!(
            diagnostics.warnings.iter().any(|w| matches!(
                w.kind,
                WarningKind::LowEffectiveSampleSize
                    | WarningKind::DominantWeight
                    | WarningKind::VarianceCollapse
            )),
            "seed {seed}: {:?}",
            diagnostics.warnings
        );
    }
    for update in [
        UpdateConfig::Natural(NaturalConfig::default()),
        UpdateConfig::sgd(2e-5),
    ] {
        for seed in 0..4 {
            let report = gridworld_run(update, 30, 100, seed);
            assert!(
                report.diagnostics.reliable,
                "{update} seed {seed}: {:?}",
                report.diagnostics
            );
            assert!(report.diagnostics.warnings.is_empty());
            assert!(report.records.iter().all(|r| r.update == Update::Applied));
        }
    }
}

#[test]
fn on_policy_data_has_full_effective_sample_size() {
    let gridworld = Gridworld::deterministic();
    let evaluation = SoftmaxTable::uniform(16, 4).unwrap();
    let problem = Problem {
        environment: &gridworld,
        evaluation_policy: &evaluation,
        batch_size: 25,
        seed: 3,
    };
    let report = Executor::new(problem, OnPolicy::monte_carlo(&evaluation), 3)
        .run()
        .unwrap();
    for record in &report.records {
        assert!((record.effective_sample_size - 25.0).abs() < 1e-9);
        assert!((record.max_weight_share - 1.0 / 25.0).abs() < 1e-15);
    }
    assert!(report.diagnostics.reliable);
}

#[test]
fn the_per_trajectory_squared_error_is_the_mean_of_squared_errors() {
    // Brute force: replay MC's trajectories (the collector's documented generators) and average
    // (g − ρ)² over all of them.
    let gridworld = Gridworld::deterministic();
    let evaluation = SoftmaxTable::uniform(16, 4).unwrap();
    let problem = Problem {
        environment: &gridworld,
        evaluation_policy: &evaluation,
        batch_size: 10,
        seed: 11,
    };
    let report = Executor::new(problem, OnPolicy::monte_carlo(&evaluation), 4)
        .run()
        .unwrap();
    let mut trajectory = ope_core::Trajectory::new();
    let mut total = 0.0;
    for i in 0..4u64 {
        for j in 0..10 {
            let mut rng = rng_for(11, &[0, i, j]);
            ope_core::rollout_into(&gridworld, &evaluation, &mut rng, &mut (), &mut trajectory)
                .unwrap();
            total += (trajectory.discounted_return(1.0) - UNIFORM_VALUE).powi(2);
        }
    }
    let brute_force = total / 40.0;
    let martingale = report.squared_error_per_trajectory(UNIFORM_VALUE);
    assert!(
        (martingale - brute_force).abs() <= 1e-9 * brute_force,
        "{martingale} vs {brute_force}"
    );
}

#[test]
fn the_martingale_form_estimates_the_final_estimates_mse() {
    // For an unbiased adaptive method, E[(estimate_N − ρ)²] = (1/N²) Σ_j E[Σ_h (OPE_h − ρ)²]:
    // the cross terms between batches vanish because each batch's behavior policy depends only
    // on earlier batches. Over 2,000 BPG trials of 4 iterations × 10 trajectories, the mean of
    // the two sides must agree within 4 standard errors of their paired difference (a correct
    // implementation fails with probability about 6e-5; the seeds are fixed).
    let n = 40.0;
    let pairs: Vec<(f64, f64)> = (0..2000u64)
        .into_par_iter()
        .map(|seed| {
            let report = gridworld_run(UpdateConfig::sgd(2e-4), 4, 10, 5000 + seed);
            let final_error = (report.last().estimate - UNIFORM_VALUE).powi(2);
            (
                final_error,
                report.squared_error_per_trajectory(UNIFORM_VALUE) / n,
            )
        })
        .collect();
    let differences: Vec<f64> = pairs.iter().map(|(a, b)| a - b).collect();
    let difference = Summary::of(&differences).unwrap();
    let std_error = difference.std_error().unwrap();
    let final_mse = ope_core::stats::mean(&pairs.iter().map(|p| p.0).collect::<Vec<_>>()).unwrap();
    assert!(
        difference.mean.abs() <= 4.0 * std_error,
        "final-estimate MSE {final_mse}, difference {} ± {std_error}",
        difference.mean
    );
    // The behavior policy did move: this is off-policy data.
    let moved = gridworld_run(UpdateConfig::sgd(2e-4), 4, 10, 5000);
    assert!(moved.last().kl_divergence.unwrap() > 1e-4);
}
