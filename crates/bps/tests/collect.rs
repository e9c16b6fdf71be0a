//! The collector's gradient pass at importance weights whose Lemma 1 coefficients overflow f64
//! (log-weights 350–365): an error naming the trajectory when the caller needs the gradient
//! itself, and otherwise coefficients and a gradient scaled by one power of two for the whole
//! batch, equal to the bit to the whole-batch computation and, in log space, to the hand
//! computation.

use bps::collect::{Batch, BatchSpec, Collector, GradientRequest};
use ope_core::gradient::{
    Baseline, BatchCoefficients, OnOverflow, scaled_batch_gradient_coefficients,
};
use ope_core::{DifferentiablePolicy, Environment, ImportanceSampling, Policy, Transition};
use rand::{Rng, RngExt};

const N_STATES: usize = 4;

/// One step from a uniformly drawn state s ∈ {0, 1, 2, 3}, reward 1 + s, whatever the action.
struct Ladder;

impl Environment for Ladder {
    type Observation = usize;
    type Action = usize;
    type State = usize;

    fn horizon(&self) -> usize {
        1
    }

    fn discount(&self) -> f64 {
        1.0
    }

    fn reset<R: Rng + ?Sized>(&self, rng: &mut R) -> usize {
        rng.random_range(0..N_STATES)
    }

    fn observe(&self, state: &usize) -> usize {
        *state
    }

    fn step<R: Rng + ?Sized>(
        &self,
        state: &mut usize,
        _action: &usize,
        _rng: &mut R,
    ) -> ope_core::Result<Transition> {
        Ok(Transition {
            reward: 1.0 + *state as f64,
            terminated: true,
        })
    }
}

/// One action whose log-"probability" in state s is θ\[s\] (not normalised: the collector never
/// asks), so ∂ log π(0|s)/∂θ\[s\] = 1 and log-ratios against θ = 0 are −θ\[s\].
#[derive(Clone)]
struct LogTable {
    theta: Vec<f64>,
    lock_step: bool,
}

impl Policy<usize, usize> for LogTable {
    type Workspace = ();

    fn workspace(&self) {}

    fn log_prob(&self, state: &usize, _action: &usize, _ws: &mut ()) -> f64 {
        self.theta[*state]
    }

    fn sample<R: Rng + ?Sized>(&self, state: &usize, _rng: &mut R, _ws: &mut ()) -> (usize, f64) {
        (0, self.theta[*state])
    }

    fn prefers_batches(&self) -> bool {
        self.lock_step
    }
}

impl DifferentiablePolicy<usize, usize> for LogTable {
    fn parameters(&self) -> &[f64] {
        &self.theta
    }

    fn set_parameters(&mut self, parameters: &[f64]) -> ope_core::Result<()> {
        self.theta.copy_from_slice(parameters);
        Ok(())
    }

    fn add_grad_log_prob(
        &self,
        state: &usize,
        _action: &usize,
        weight: f64,
        grad: &mut [f64],
        _ws: &mut (),
    ) {
        grad[*state] += weight;
    }
}

/// log w = 350 + 5s: IS = (1 + s)e^(350+5s) and c = −IS², finite (1.01e304) only for s = 0.
fn policies(lock_step: bool) -> (LogTable, LogTable) {
    let evaluation = LogTable {
        theta: vec![0.0; N_STATES],
        lock_step,
    };
    let behavior = LogTable {
        theta: (0..N_STATES).map(|s| -(350.0 + 5.0 * s as f64)).collect(),
        lock_step,
    };
    (evaluation, behavior)
}

const K: usize = 40;

/// One batch of K trajectories of `behavior` in 8 chunks, with the IS gradient at baseline 0.
struct Collected {
    collector: Collector<Ladder, LogTable>,
    batch: Batch<usize, usize>,
    coefficients: BatchCoefficients,
    grad: Vec<f64>,
    result: bps::Result<()>,
}

fn collect(behavior: &LogTable, evaluation: &LogTable, on_overflow: OnOverflow) -> Collected {
    let spec = BatchSpec {
        environment: &Ladder,
        behavior,
        evaluation,
        model: None,
        initial_states: None,
        n_trajectories: K,
        seed: 3,
        stream: &[0, 0],
        logged: None,
    };
    let request = GradientRequest {
        estimator: &ImportanceSampling,
        baseline: 0.0,
        divisor: K as f64,
        on_overflow,
    };
    let mut collected = Collected {
        collector: Collector::new(8),
        batch: Batch::new(),
        coefficients: BatchCoefficients::default(),
        grad: vec![0.0; N_STATES],
        result: Ok(()),
    };
    collected.result = collected.collector.collect_with_gradient(
        spec,
        &mut collected.batch,
        request,
        &mut collected.coefficients,
        &mut collected.grad,
    );
    collected
}

#[test]
fn overflowing_coefficients_are_an_error_naming_the_first_such_trajectory() {
    let (evaluation, behavior) = policies(false);
    let Collected { batch, result, .. } = collect(&behavior, &evaluation, OnOverflow::Error);
    let error = result.unwrap_err();
    let first = batch
        .trajectories
        .iter()
        .position(|h| h.steps[0].observation > 0)
        .unwrap();
    assert!(
        error
            .to_string()
            .contains(&format!("at trajectory {first}, step 0")),
        "{error}"
    );
}

#[test]
fn scaled_coefficients_and_gradient_match_the_whole_batch_and_the_hand_computation() {
    for lock_step in [false, true] {
        let (evaluation, behavior) = policies(lock_step);
        let Collected {
            mut collector,
            batch,
            coefficients,
            grad,
            result,
        } = collect(&behavior, &evaluation, OnOverflow::Rescale);
        result.unwrap();
        // 8 chunks of 5 trajectories: a chunk's scale follows its largest state, so chunks are
        // scaled by different powers of two and brought to the largest.
        let largest_states: Vec<usize> = batch
            .trajectories
            .chunks(K / 8)
            .map(|chunk| chunk.iter().map(|h| h.steps[0].observation).max().unwrap())
            .collect();
        assert!(
            largest_states.iter().any(|&s| s != largest_states[0]),
            "{largest_states:?}"
        );
        let mut whole = BatchCoefficients::default();
        scaled_batch_gradient_coefficients(
            &ImportanceSampling,
            &batch.data,
            Baseline::Constant(0.0),
            &mut whole,
        )
        .unwrap();
        assert!(whole.log2_scale > 0);
        assert_eq!(coefficients, whole, "lock-step {lock_step}");
        let mut accumulated = vec![0.0; N_STATES];
        collector.accumulate_gradient(
            &behavior,
            K,
            &whole.coefficients,
            K as f64,
            &mut accumulated,
        );
        assert_eq!(grad, accumulated);

        // By hand: ∂/∂θ[s] = −(n_s/k)·(1 + s)²e^(2(350+5s)), n_s the trajectories from s.
        let ln_scale = whole.log2_scale as f64 * std::f64::consts::LN_2;
        for (s, g) in grad.iter().enumerate() {
            let n_s = batch
                .trajectories
                .iter()
                .filter(|h| h.steps[0].observation == s)
                .count();
            assert!(n_s > 0, "seed 3 starts some trajectory in every state");
            let expected = (n_s as f64 / K as f64).ln()
                + 2.0 * (1.0 + s as f64).ln()
                + 2.0 * (350.0 + 5.0 * s as f64);
            assert!(((-g).ln() + ln_scale - expected).abs() < 1e-12 * expected);
        }
        // The true gradient does not fit in f64: a caller that needs it gets an error.
        let mut unscaled = grad.clone();
        assert!(coefficients.unscale(&mut unscaled).is_err());
    }
}
