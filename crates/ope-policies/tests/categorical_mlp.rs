//! The categorical MLP: its score against central finite differences, the batched and taped
//! passes against single-sample ones, the Fisher-vector product against the Fisher matrix
//! built from the scores, the KL against the definition, probabilities and sampling, serde and
//! checkpoint round trips, and bad input as errors naming the problem.
//!
//! Finite differences: step h = 1e-5, so truncation O(h²) ≈ 1e-10 and rounding
//! O(ε·|log π|/h) ≈ 1e-10; the bound ‖analytic − numeric‖_∞ / ‖analytic‖_∞ < 1e-6 fails only
//! for a wrong gradient.

use ope_core::seeding::{SeedRng, rng_for};
use ope_core::{DifferentiablePolicy, Policy};
use ope_policies::checkpoint::{self, PolicyKind};
use ope_policies::{
    Activation, CategoricalMlp, CategoricalMlpConfig, CategoricalMlpFile, Error, GaussianMlp,
    MlpConfig, MlpWorkspace,
};
use rand::RngExt;

const STEP: f64 = 1e-5;
const TOLERANCE: f64 = 1e-6;

fn relative_error(analytic: &[f64], numeric: &[f64]) -> f64 {
    let scale = analytic.iter().fold(0.0f64, |m, g| m.max(g.abs()));
    assert!(
        scale > 1e-8,
        "the gradient is too small to check ({scale:e})"
    );
    let diff = analytic
        .iter()
        .zip(numeric)
        .fold(0.0f64, |m, (a, b)| m.max((a - b).abs()));
    diff / scale
}

fn finite_difference(theta: &[f64], mut f: impl FnMut(&[f64]) -> f64) -> Vec<f64> {
    let mut point = theta.to_vec();
    (0..theta.len())
        .map(|k| {
            point[k] = theta[k] + STEP;
            let up = f(&point);
            point[k] = theta[k] - STEP;
            let down = f(&point);
            point[k] = theta[k];
            (up - down) / (2.0 * STEP)
        })
        .collect()
}

/// The default (CartPole-v1's shape), a deeper net with three actions, a linear softmax
/// policy, and ReLU.
fn configs() -> Vec<CategoricalMlpConfig> {
    vec![
        CategoricalMlpConfig::new(4, 2),
        CategoricalMlpConfig::new(3, 3).with_hidden_sizes([8, 5]),
        CategoricalMlpConfig::new(2, 4).with_hidden_sizes([]),
        CategoricalMlpConfig::new(5, 3)
            .with_hidden_sizes([16])
            .with_activation(Activation::Relu),
    ]
}

/// A policy with every parameter random: Glorot weights doubled (tanh units leave their
/// linear range) and biases in ±0.5.
fn random_policy(rng: &mut SeedRng, config: CategoricalMlpConfig) -> CategoricalMlp {
    let mut policy = CategoricalMlp::new(config, rng).unwrap();
    let theta: Vec<f64> = policy
        .parameters()
        .iter()
        .map(|&w| {
            if w == 0.0 {
                rng.random_range(-0.5..0.5)
            } else {
                2.0 * w
            }
        })
        .collect();
    policy.set_parameters(&theta).unwrap();
    policy
}

fn random_vector(rng: &mut SeedRng, len: usize, half_width: f64) -> Vec<f64> {
    (0..len)
        .map(|_| rng.random_range(-half_width..half_width))
        .collect()
}

/// With ReLU a finite difference is wrong across a kink: a sample whose every first-layer
/// pre-activation is at least 1e-3 from 0 is safe (one hidden layer only).
fn relu_safe(policy: &CategoricalMlp, observation: &[f64]) -> bool {
    let config = policy.config();
    if config.activation != Activation::Relu {
        return true;
    }
    let (d_in, width) = (config.observation_dim, config.hidden_sizes[0]);
    let theta = policy.parameters();
    (0..width).all(|j| {
        let z = theta[d_in * width + j]
            + (0..d_in)
                .map(|i| observation[i] * theta[i * width + j])
                .sum::<f64>();
        z.abs() > 1e-3
    })
}

#[test]
fn score_matches_finite_differences() {
    for (c, config) in configs().into_iter().enumerate() {
        let mut checked = 0;
        for case in 0..12u64 {
            let mut rng = rng_for(31, &[c as u64, case]);
            let policy = random_policy(&mut rng, config.clone());
            let observation = random_vector(&mut rng, config.observation_dim, 2.0);
            if !relu_safe(&policy, &observation) {
                continue;
            }
            let action = rng.random_range(0..config.n_actions);
            let weight = rng.random_range(0.5..2.0);
            let mut workspace = MlpWorkspace::default();
            let mut analytic = vec![0.0; policy.n_parameters()];
            policy.add_grad_log_prob(&observation, &action, weight, &mut analytic, &mut workspace);
            let mut probe = policy.clone();
            let numeric = finite_difference(policy.parameters(), |theta| {
                probe.set_parameters(theta).unwrap();
                weight * probe.log_prob(&observation, &action, &mut workspace)
            });
            let error = relative_error(&analytic, &numeric);
            assert!(
                error < TOLERANCE,
                "config {c}, case {case}: relative error {error:e}"
            );
            checked += 1;
        }
        assert!(checked >= 6, "config {c}: only {checked} ReLU-safe cases");
    }
}

fn random_batch(
    rng: &mut SeedRng,
    policy: &CategoricalMlp,
    n: usize,
) -> (Vec<Vec<f64>>, Vec<usize>, Vec<f64>) {
    let observations = (0..n)
        .map(|_| random_vector(rng, policy.observation_dim(), 2.0))
        .collect();
    let actions = (0..n)
        .map(|_| rng.random_range(0..policy.n_actions()))
        .collect();
    let weights = random_vector(rng, n, 1.0);
    (observations, actions, weights)
}

#[test]
fn batched_score_is_the_sum_of_single_scores_and_the_tape_changes_no_bit() {
    let mut rng = rng_for(32, &[]);
    for config in configs() {
        let policy = random_policy(&mut rng, config);
        // 150 rows: three tiles of the forward pass, the last one partial.
        let (observations, _, weights) = random_batch(&mut rng, &policy, 150);
        let mut workspace = MlpWorkspace::default();
        // Actions sampled while recording, so the gradient may reuse the recorded pass.
        let mut rngs: Vec<SeedRng> = (0..150).map(|i| rng_for(33, &[i])).collect();
        let mut actions = vec![0usize; 150];
        let mut log_probs = vec![0.0; 150];
        DifferentiablePolicy::<Vec<f64>, usize>::start_recording(&policy, &mut workspace);
        policy.sample_batch(
            &observations,
            &mut rngs,
            &mut actions,
            &mut log_probs,
            &mut workspace,
        );
        DifferentiablePolicy::<Vec<f64>, usize>::stop_recording(&policy, &mut workspace);
        let mut taped = vec![0.0; policy.n_parameters()];
        policy.add_weighted_grad_log_probs(
            &observations,
            &actions,
            &weights,
            &mut taped,
            &mut workspace,
        );
        let mut fresh = vec![0.0; policy.n_parameters()];
        policy.add_weighted_grad_log_probs(
            &observations,
            &actions,
            &weights,
            &mut fresh,
            &mut MlpWorkspace::default(),
        );
        assert_eq!(taped, fresh, "the tape must give the same bits");
        let mut summed = vec![0.0; policy.n_parameters()];
        for i in 0..150 {
            policy.add_grad_log_prob(
                &observations[i],
                &actions[i],
                weights[i],
                &mut summed,
                &mut workspace,
            );
            // The sampled log-probabilities are the policy's own.
            let single = policy.log_prob(&observations[i], &actions[i], &mut workspace);
            assert_eq!(single, log_probs[i]);
        }
        assert!(relative_error(&summed, &fresh) < 1e-12);
    }
}

/// The Fisher matrix from its definition, F = (1/n) Σ_i Σ_a π(a|o_i) g_ia g_iaᵀ with
/// g_ia = ∇θ log π(a|o_i) (the score checked against finite differences above).
fn explicit_fisher(policy: &CategoricalMlp, observations: &[Vec<f64>]) -> Vec<Vec<f64>> {
    let d = policy.n_parameters();
    let mut fisher = vec![vec![0.0; d]; d];
    let mut workspace = MlpWorkspace::default();
    for observation in observations {
        let probabilities = policy.probabilities(observation, &mut workspace).unwrap();
        for (a, &p) in probabilities.iter().enumerate() {
            let mut score = vec![0.0; d];
            policy.add_grad_log_prob(observation, &a, 1.0, &mut score, &mut workspace);
            for j in 0..d {
                for k in 0..d {
                    fisher[j][k] += p * score[j] * score[k] / observations.len() as f64;
                }
            }
        }
    }
    fisher
}

#[test]
fn fisher_vector_product_equals_the_explicit_fisher_matrix() {
    let mut rng = rng_for(34, &[]);
    let tiny = [
        CategoricalMlpConfig::new(2, 3).with_hidden_sizes([3]),
        CategoricalMlpConfig::new(3, 2).with_hidden_sizes([]),
        CategoricalMlpConfig::new(2, 3)
            .with_hidden_sizes([4])
            .with_activation(Activation::Relu),
    ];
    for config in tiny {
        let policy = random_policy(&mut rng, config);
        let (observations, _, _) = random_batch(&mut rng, &policy, 7);
        let fisher = explicit_fisher(&policy, &observations);
        let d = policy.n_parameters();
        let mut workspace = MlpWorkspace::default();
        // Every column (F e_k), then a random direction.
        let mut directions: Vec<Vec<f64>> = (0..d)
            .map(|k| (0..d).map(|j| f64::from(u8::from(j == k))).collect())
            .collect();
        directions.push(random_vector(&mut rng, d, 1.0));
        for vector in &directions {
            let mut product = vec![0.0; d];
            policy
                .fisher_vector_product(&observations, vector, &mut product, &mut workspace)
                .expect("the categorical MLP provides the product");
            let expected: Vec<f64> = fisher
                .iter()
                .map(|row| row.iter().zip(vector).map(|(f, v)| f * v).sum())
                .collect();
            let error = product
                .iter()
                .zip(&expected)
                .fold(0.0f64, |m, (a, b)| m.max((a - b).abs()));
            assert!(error < 1e-12, "‖Fv − F_explicit v‖_∞ = {error:e}");
        }
        let mut empty = vec![1.0; d];
        policy.fisher_vector_product(
            &Vec::<Vec<f64>>::new(),
            &directions[0],
            &mut empty,
            &mut workspace,
        );
        assert!(empty.iter().all(|&x| x == 0.0));
    }
}

#[test]
fn kl_matches_the_definition_and_its_hessian_is_the_fisher_matrix() {
    // A linear policy on one observation, logits ℓ = (o·w_0 + b_0, o·w_1 + b_1): at o = 1
    // the logits are (0.5, −0.25) for θ and (0, 0) for θ', so π = (e^0.5, e^−0.25)/Z and
    // π' = (½, ½).
    let config = CategoricalMlpConfig::new(1, 2).with_hidden_sizes([]);
    let p = CategoricalMlp::from_parameters(config.clone(), vec![0.25, -0.5, 0.25, 0.25]).unwrap();
    let q = CategoricalMlp::from_parameters(config, vec![0.0; 4]).unwrap();
    let z = 0.5f64.exp() + (-0.25f64).exp();
    let (p0, p1) = (0.5f64.exp() / z, (-0.25f64).exp() / z);
    let by_hand = p0 * (p0 / 0.5).ln() + p1 * (p1 / 0.5).ln();
    let mut workspace = MlpWorkspace::default();
    let kl = p.mean_kl_divergence(&q, &[[1.0]], &mut workspace);
    assert!((kl - by_hand).abs() < 1e-15, "{kl} against {by_hand}");
    assert_eq!(p.mean_kl_divergence(&p, &[[1.0]], &mut workspace), 0.0);
    let single = Policy::<[f64; 1], usize>::kl_divergence(&p, &q, &[1.0], &mut workspace);
    assert_eq!(single, Some(kl));

    // On a hidden-layer net: the sum over a batch is the sum of single KLs, and the KL's
    // Hessian at θ' = θ in a direction v, by central second differences, is vᵀFv.
    let mut rng = rng_for(35, &[]);
    let policy = random_policy(
        &mut rng,
        CategoricalMlpConfig::new(3, 3).with_hidden_sizes([5]),
    );
    let (observations, _, _) = random_batch(&mut rng, &policy, 20);
    let other = random_policy(
        &mut rng,
        CategoricalMlpConfig::new(3, 3).with_hidden_sizes([5]),
    );
    let sum = policy
        .kl_divergence_sum(&other, &observations, &mut workspace)
        .unwrap();
    let singles: f64 = observations
        .iter()
        .map(|o| policy.kl_divergence(&other, o, &mut workspace).unwrap())
        .sum();
    assert!((sum - singles).abs() < 1e-12 * sum.abs().max(1.0));
    assert!(sum > 0.0);
    let vector = random_vector(&mut rng, policy.n_parameters(), 1.0);
    let h = 1e-4;
    let shifted = |t: f64| {
        let theta: Vec<f64> = policy
            .parameters()
            .iter()
            .zip(&vector)
            .map(|(p, v)| p + t * v)
            .collect();
        let mut moved = policy.clone();
        moved.set_parameters(&theta).unwrap();
        policy.mean_kl_divergence(&moved, &observations, &mut MlpWorkspace::default())
    };
    // KL(θ‖θ) = 0, so the second difference is (KL(+h) + KL(−h)) / h².
    let curvature = (shifted(h) + shifted(-h)) / (h * h);
    let mut product = vec![0.0; policy.n_parameters()];
    policy.fisher_vector_product(&observations, &vector, &mut product, &mut workspace);
    let quadratic: f64 = product.iter().zip(&vector).map(|(f, v)| f * v).sum();
    assert!(
        (curvature - quadratic).abs() < 1e-5 * quadratic.abs(),
        "second difference {curvature} against vᵀFv {quadratic}"
    );
}

#[test]
fn probabilities_sum_to_one_and_sampling_follows_them() {
    let mut rng = rng_for(36, &[]);
    let policy = random_policy(
        &mut rng,
        CategoricalMlpConfig::new(4, 3).with_hidden_sizes([6]),
    );
    let mut workspace = MlpWorkspace::default();
    for _ in 0..50 {
        let observation = random_vector(&mut rng, 4, 3.0);
        let probabilities = policy.probabilities(&observation, &mut workspace).unwrap();
        let total: f64 = probabilities.iter().sum();
        assert!((total - 1.0).abs() < 1e-15, "sum {total}");
        for (a, &p) in probabilities.iter().enumerate() {
            let log_prob = policy.log_prob(&observation, &a, &mut workspace);
            assert!((log_prob.exp() - p).abs() < 1e-15);
        }
    }
    // Large logits (±800) overflow a naive exp; the shifted log-sum-exp does not.
    let config = CategoricalMlpConfig::new(1, 2).with_hidden_sizes([]);
    let extreme = CategoricalMlp::from_parameters(config, vec![800.0, -800.0, 0.0, 0.0]).unwrap();
    assert_eq!(
        extreme.probabilities(&[1.0], &mut workspace).unwrap(),
        vec![1.0, 0.0]
    );
    assert_eq!(extreme.log_prob(&[1.0], &0usize, &mut workspace), 0.0);
    assert_eq!(extreme.log_prob(&[1.0], &1usize, &mut workspace), -1600.0);

    // 10⁵ draws at one observation: each action's count is within 5 binomial standard
    // deviations of n·π(a|o) (a false alarm has probability below 2e-6 per action).
    let observation = [0.3, -1.2, 0.8, 2.0];
    let probabilities = policy.probabilities(&observation, &mut workspace).unwrap();
    let n = 100_000;
    let mut counts = [0usize; 3];
    let mut draws = rng_for(37, &[]);
    for _ in 0..n {
        let (action, log_prob) = policy.sample(&observation, &mut draws, &mut workspace);
        assert_eq!(
            log_prob,
            policy.log_prob(&observation, &action, &mut workspace)
        );
        counts[action] += 1;
    }
    for (a, &p) in probabilities.iter().enumerate() {
        let expected = n as f64 * p;
        let sd = (n as f64 * p * (1.0 - p)).sqrt();
        assert!(
            (counts[a] as f64 - expected).abs() < 5.0 * sd,
            "action {a}: {} draws, expected {expected:.0} ± {sd:.0}",
            counts[a]
        );
    }
}

fn log_probs(policy: &CategoricalMlp) -> Vec<f64> {
    let mut rng = rng_for(38, &[]);
    let (observations, actions, _) = random_batch(&mut rng, policy, 40);
    let mut out = vec![0.0; 40];
    policy.log_prob_batch(
        &observations,
        &actions,
        &mut out,
        &mut MlpWorkspace::default(),
    );
    out
}

#[test]
fn serde_and_checkpoint_round_trips_keep_every_bit() {
    let mut rng = rng_for(39, &[]);
    let policy = random_policy(&mut rng, CategoricalMlpConfig::new(4, 2));
    let json = serde_json::to_string(&policy).unwrap();
    assert!(json.contains("\"kind\":\"categorical-mlp\""));
    let from_json: CategoricalMlp = serde_json::from_str(&json).unwrap();
    assert_eq!(from_json, policy);
    assert_eq!(log_probs(&from_json), log_probs(&policy));

    let bytes = checkpoint::to_bytes(&policy).unwrap();
    assert_eq!(
        checkpoint::peek_kind(&bytes).unwrap(),
        PolicyKind::CategoricalMlp
    );
    assert_eq!(u16::from_le_bytes([bytes[10], bytes[11]]), 4);
    let restored: CategoricalMlp = checkpoint::from_bytes(&bytes).unwrap();
    assert_eq!(restored, policy);
    assert_eq!(log_probs(&restored), log_probs(&policy));

    // Read as another class, or another class read as this one: the kind is named.
    let error = checkpoint::from_bytes::<GaussianMlp>(&bytes).unwrap_err();
    assert!(error.to_string().contains("categorical-mlp"), "{error}");
    let gaussian = GaussianMlp::new(MlpConfig::new(4, 2), &mut rng).unwrap();
    let error = checkpoint::from_bytes::<CategoricalMlp>(&checkpoint::to_bytes(&gaussian).unwrap())
        .unwrap_err();
    assert!(error.to_string().contains("gaussian-mlp"), "{error}");
    let mut corrupt = bytes.clone();
    *corrupt.last_mut().unwrap() ^= 1;
    let error = checkpoint::from_bytes::<CategoricalMlp>(&corrupt).unwrap_err();
    assert!(error.to_string().contains("checksum"), "{error}");
}

#[test]
fn bad_input_is_an_error_naming_the_problem() {
    let config = CategoricalMlpConfig::new(4, 2).with_hidden_sizes([3]);
    let n = config.n_parameters();
    assert_eq!(n, 4 * 3 + 3 + 3 * 2 + 2);
    let message = |e: Error| e.to_string();

    let mut theta = vec![0.1; n];
    theta[5] = f64::NAN;
    let error = message(CategoricalMlp::from_parameters(config.clone(), theta).unwrap_err());
    assert!(error.contains("parameter 5 is not finite"), "{error}");
    let error =
        message(CategoricalMlp::from_parameters(config.clone(), vec![0.0; n - 1]).unwrap_err());
    assert!(
        error.contains("categorical-mlp parameters") && error.contains(&n.to_string()),
        "{error}"
    );
    let error = message(
        CategoricalMlp::from_parameters(CategoricalMlpConfig::new(4, 0), vec![]).unwrap_err(),
    );
    assert!(error.contains("n_actions must be positive"), "{error}");
    let error = message(
        CategoricalMlp::from_parameters(config.clone().with_hidden_sizes([3, 0]), vec![])
            .unwrap_err(),
    );
    assert!(error.contains("hidden layer 1 has width 0"), "{error}");

    let mut policy = CategoricalMlp::from_parameters(config.clone(), vec![0.1; n]).unwrap();
    let mut infinite = vec![0.0; n];
    infinite[0] = f64::INFINITY;
    let error = policy.set_parameters(&infinite).unwrap_err().to_string();
    assert!(error.contains("parameter 0 is not finite"), "{error}");
    assert_eq!(policy.parameters(), vec![0.1; n].as_slice(), "unchanged");

    let mut workspace = MlpWorkspace::default();
    let error = message(
        policy
            .probabilities(&[1.0, 2.0, 3.0], &mut workspace)
            .unwrap_err(),
    );
    assert!(
        error.contains("length 3 but the policy expects 4"),
        "{error}"
    );
    let error = message(
        policy
            .probabilities(&[1.0, f64::NAN, 3.0, 0.0], &mut workspace)
            .unwrap_err(),
    );
    assert!(error.contains("entry 1 is not finite"), "{error}");
    let error = message(
        policy
            .try_log_prob(&[0.0; 4], 2, &mut workspace)
            .unwrap_err(),
    );
    assert!(error.contains("action 2 is outside"), "{error}");
    assert!(policy.check_dims(4, 2).is_ok());
    let error = message(policy.check_dims(6, 3).unwrap_err());
    assert!(error.contains("length 6 and 3 actions"), "{error}");
    // Through the trait, an action the policy never takes has probability 0.
    assert_eq!(
        policy.log_prob(&[0.0; 4], &2usize, &mut workspace),
        f64::NEG_INFINITY
    );

    // A file of the wrong length or kind.
    let file = CategoricalMlpFile {
        kind: "categorical-mlp".into(),
        config: config.clone(),
        parameters: vec![0.0; n + 1],
    };
    let error = serde_json::from_str::<CategoricalMlp>(&serde_json::to_string(&file).unwrap())
        .unwrap_err()
        .to_string();
    assert!(error.contains("categorical-mlp parameters"), "{error}");
    let file = CategoricalMlpFile {
        kind: "gaussian-mlp".into(),
        config,
        parameters: vec![0.0; n],
    };
    let error = serde_json::from_str::<CategoricalMlp>(&serde_json::to_string(&file).unwrap())
        .unwrap_err()
        .to_string();
    assert!(
        error.contains("expected a categorical-mlp policy"),
        "{error}"
    );
}

#[test]
#[should_panic(expected = "action 2 is outside the policy's actions 0..2")]
fn differentiating_at_an_action_out_of_range_panics_naming_it() {
    let policy = CategoricalMlp::from_parameters(
        CategoricalMlpConfig::new(1, 2).with_hidden_sizes([]),
        vec![0.0; 4],
    )
    .unwrap();
    let mut grad = vec![0.0; 4];
    policy.add_grad_log_prob(&[0.0], &2, 1.0, &mut grad, &mut MlpWorkspace::default());
}

#[test]
#[should_panic(expected = "an observation has length 2 but the policy expects 1")]
fn an_observation_of_the_wrong_length_panics_naming_both_lengths() {
    let policy = CategoricalMlp::from_parameters(
        CategoricalMlpConfig::new(1, 2).with_hidden_sizes([]),
        vec![0.0; 4],
    )
    .unwrap();
    policy.log_prob(&[0.0, 1.0], &0, &mut MlpWorkspace::default());
}
