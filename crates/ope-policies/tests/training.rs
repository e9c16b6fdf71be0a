//! Training against independent computations: the linear baseline against a least-squares
//! solve by Gauss–Jordan elimination written here, REINFORCE on a two-state chain whose optimum
//! is known, and thread-count independence. (One TRPO update on a fixed batch, and the linear
//! algebra, are checked by unit tests beside the crate-private steps they exercise.)

use ope_core::seeding::rng_for;
use ope_core::{Environment, Transition};
use ope_policies::training::{
    LinearBaselineConfig, LinearFeatureBaseline, ReinforceConfig, TrpoConfig, initial_policy,
    reinforce, trpo,
};
use rand::{Rng, RngExt};

/// Solves the n×n system A x = b by Gauss–Jordan elimination with partial pivoting.
fn gauss_jordan(mut a: Vec<Vec<f64>>, mut b: Vec<f64>) -> Vec<f64> {
    let n = b.len();
    for col in 0..n {
        let pivot = (col..n)
            .max_by(|&i, &j| a[i][col].abs().total_cmp(&a[j][col].abs()))
            .unwrap();
        a.swap(col, pivot);
        b.swap(col, pivot);
        for row in 0..n {
            if row != col {
                let factor = a[row][col] / a[col][col];
                for k in col..n {
                    a[row][k] -= factor * a[col][k];
                }
                b[row] -= factor * b[col];
            }
        }
    }
    (0..n).map(|i| b[i] / a[i][i]).collect()
}

#[test]
fn the_linear_baseline_is_the_ridge_least_squares_solution() {
    // Three paths of two-dimensional observations, returns that are not linear in the features.
    let mut rng = rng_for(3, &[0]);
    let paths: Vec<(Vec<[f64; 2]>, Vec<f64>)> = [7usize, 12, 30]
        .iter()
        .map(|&len| {
            // One component beyond the clip of 10, to exercise it.
            let observations: Vec<[f64; 2]> = (0..len)
                .map(|_| [rng.random_range(-3.0..3.0), rng.random_range(-15.0..15.0)])
                .collect();
            let returns = (0..len)
                .map(|t| (t as f64 * 0.3).cos() * 5.0 + rng.random_range(-1.0..1.0))
                .collect();
            (observations, returns)
        })
        .collect();
    let config = LinearBaselineConfig::default();
    let mut baseline = LinearFeatureBaseline::new(2, config.clone());
    baseline
        .fit(paths.iter().map(|(o, r)| (o.as_slice(), r.as_slice())))
        .unwrap();
    // The features written out here: [ô1, ô2, ô1², ô2², τ, τ², τ³, 1], ô = clip(o, ±10).
    let features = |o: &[f64; 2], t: usize| {
        let (a, b) = (o[0].clamp(-10.0, 10.0), o[1].clamp(-10.0, 10.0));
        let tau = t as f64 / 100.0;
        vec![a, b, a * a, b * b, tau, tau * tau, tau * tau * tau, 1.0]
    };
    let mut gram = vec![vec![0.0; 8]; 8];
    let mut moment = vec![0.0; 8];
    for (observations, returns) in &paths {
        for (t, (o, y)) in observations.iter().zip(returns).enumerate() {
            let f = features(o, t);
            for i in 0..8 {
                for j in 0..8 {
                    gram[i][j] += f[i] * f[j];
                }
                moment[i] += f[i] * y;
            }
        }
    }
    for (i, row) in gram.iter_mut().enumerate() {
        row[i] += config.ridge;
    }
    let expected = gauss_jordan(gram, moment);
    let found = baseline.coefficients().unwrap();
    for (f, e) in found.iter().zip(&expected) {
        assert!(
            (f - e).abs() <= 1e-8 * (1.0 + e.abs()),
            "{found:?} vs {expected:?}"
        );
    }
    // Predictions are wᵀφ.
    let (observations, _) = &paths[1];
    let mut predicted = vec![0.0; observations.len()];
    baseline.predict(observations, &mut predicted);
    for (t, (o, p)) in observations.iter().zip(&predicted).enumerate() {
        let by_hand: f64 = features(o, t)
            .iter()
            .zip(&expected)
            .map(|(f, w)| f * w)
            .sum();
        assert!((p - by_hand).abs() < 1e-8 * (1.0 + by_hand.abs()));
    }
    // Unfitted, it predicts 0; a mismatched path is an error that keeps the fit.
    let unfitted = LinearFeatureBaseline::new(2, config);
    let mut zeros = vec![1.0; 3];
    unfitted.predict(&observations[..3], &mut zeros);
    assert_eq!(zeros, vec![0.0; 3]);
    let before = baseline.coefficients().unwrap().to_vec();
    assert!(
        baseline
            .fit([(&observations[..3], &[1.0, 2.0][..])])
            .is_err()
    );
    assert_eq!(baseline.coefficients().unwrap(), &before[..]);
}

/// A two-state chain, horizon 3: in state 0 action 1 moves to state 1 (reward 0) and action 0
/// stays (reward 0); in state 1 action 1 pays 1 and stays, action 0 pays 0 and stays. The best
/// policy takes action 1 everywhere: value 0 + 1 + 1 = 2.
struct Chain;

impl Environment for Chain {
    type Observation = usize;
    type Action = usize;
    type State = usize;
    fn horizon(&self) -> usize {
        3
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
    ) -> ope_core::Result<Transition> {
        let reward = if *state == 1 && *action == 1 {
            1.0
        } else {
            0.0
        };
        if *action == 1 {
            *state = 1;
        }
        Ok(Transition {
            reward,
            terminated: false,
        })
    }
}

/// The chain's exact value for a table p = π(1|0), q = π(1|1), by enumerating the horizon:
/// rewards come at steps 1 and 2 from being in state 1 and taking action 1.
fn chain_value(table: &ope_policies::SoftmaxTable) -> f64 {
    let (p, q) = (table.probabilities(0)[1], table.probabilities(1)[1]);
    // P(in state 1 at step 1) = p; at step 2 = p + (1 − p) p.
    let in_1_step_1 = p;
    let in_1_step_2 = p + (1.0 - p) * p;
    q * (in_1_step_1 + in_1_step_2)
}

#[test]
fn reinforce_converges_to_the_best_policy_of_a_chain_and_picks_pi1_at_the_midpoint() {
    let config = ReinforceConfig {
        step_size: 0.5,
        convergence_window: 50,
        convergence_tolerance: 1e-3,
        seed: 9,
        ..ReinforceConfig::default()
    };
    let run = reinforce(&Chain, 2, 2, &config, |t| Ok::<_, String>(chain_value(t))).unwrap();
    assert!(run.converged);
    // Uniform: q (p + p + (1 − p) p) = ½ (½ + ¾) = 0.625.
    assert_eq!(run.records[0].value, 0.625);
    let last = run.records[run.final_iteration()].value;
    assert!(last > 1.9 && last <= 2.0, "{last}");
    let pi1 = run.midpoint_iteration().unwrap();
    let midpoint = 0.5 * (0.625 + last);
    assert!(run.records[pi1].value > midpoint);
    assert!(run.records[..pi1].iter().all(|r| r.value <= midpoint));
    // The tables of the run are the recorded iterates.
    assert_eq!(chain_value(&run.policy(pi1)), run.records[pi1].value);
    // An evaluation that fails stops training with its message.
    let error = reinforce(&Chain, 2, 2, &config, |_| Err::<f64, _>("no model")).unwrap_err();
    assert!(error.to_string().contains("no model"), "{error}");
}

#[test]
fn training_does_not_depend_on_the_number_of_threads() {
    let train = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            let config = ReinforceConfig {
                step_size: 0.5,
                max_iterations: 30,
                ..ReinforceConfig::default()
            };
            let run =
                reinforce(&Chain, 2, 2, &config, |t| Ok::<_, String>(chain_value(t))).unwrap();
            let table = run.policy(run.final_iteration()).theta().to_vec();
            let mut policy = initial_policy(1, 1, 2).unwrap();
            let config = TrpoConfig {
                n_iterations: 2,
                n_paths: 8,
                ..TrpoConfig::default()
            };
            let curve = trpo(&ChainLine, &mut policy, &config, |_| {}).unwrap();
            (table, policy.parameters().to_vec(), curve)
        })
    };
    assert_eq!(train(1), train(3));
}

/// A one-dimensional continuous task for TRPO: x ← x + a, reward −x², horizon 10.
struct ChainLine;

impl Environment for ChainLine {
    type Observation = [f64; 1];
    type Action = [f64; 1];
    type State = f64;
    fn horizon(&self) -> usize {
        10
    }
    fn discount(&self) -> f64 {
        1.0
    }
    fn reset<R: Rng + ?Sized>(&self, rng: &mut R) -> f64 {
        rng.random_range(-1.0..1.0)
    }
    fn observe(&self, state: &f64) -> [f64; 1] {
        [*state]
    }
    fn step<R: Rng + ?Sized>(
        &self,
        state: &mut f64,
        action: &[f64; 1],
        _rng: &mut R,
    ) -> ope_core::Result<Transition> {
        *state += action[0];
        Ok(Transition {
            reward: -*state * *state,
            terminated: false,
        })
    }
}
