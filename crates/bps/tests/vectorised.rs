//! A vectorised environment ([`Environment::episodes_per_call`], as the Python bindings' gymnasium
//! vector environments are): the collector rolls trajectories out in lock-step groups of at most
//! n, one `reset_many` and one `step_many` per time step of a group, and the batch is the one
//! an environment stepped one episode at a time gives, trajectory for trajectory.

use std::sync::Mutex;

use bps::collect::{Batch, BatchSpec, Collector};
use ope_core::{Environment, Transition};
use ope_envs::Gridworld;
use ope_policies::SoftmaxTable;
use rand::Rng;

/// The stochastic gridworld, declaring that it steps `width` episodes per call, and recording
/// the number of episodes of each `reset_many` and `step_many` call.
struct Vectorised {
    inner: Gridworld,
    width: usize,
    resets: Mutex<Vec<usize>>,
    steps: Mutex<Vec<usize>>,
}

impl Environment for Vectorised {
    type Observation = usize;
    type Action = usize;
    type State = <Gridworld as Environment>::State;

    fn horizon(&self) -> usize {
        self.inner.horizon()
    }

    fn discount(&self) -> f64 {
        self.inner.discount()
    }

    fn reset<R: Rng + ?Sized>(&self, rng: &mut R) -> Self::State {
        self.inner.reset(rng)
    }

    fn observe(&self, state: &Self::State) -> usize {
        self.inner.observe(state)
    }

    fn step<R: Rng + ?Sized>(
        &self,
        state: &mut Self::State,
        action: &usize,
        rng: &mut R,
    ) -> ope_core::Result<Transition> {
        self.inner.step(state, action, rng)
    }

    fn episodes_per_call(&self) -> Option<usize> {
        Some(self.width)
    }

    fn reset_many<R: Rng>(&self, rngs: &mut [R], states: &mut Vec<Self::State>) {
        self.resets.lock().unwrap().push(rngs.len());
        for rng in rngs {
            states.push(self.inner.reset(rng));
        }
    }

    fn step_many<R: Rng>(
        &self,
        states: &mut [Self::State],
        actions: &[usize],
        rngs: &mut [R],
        transitions: &mut Vec<Transition>,
    ) -> ope_core::Result<()> {
        self.steps.lock().unwrap().push(states.len());
        for ((state, action), rng) in states.iter_mut().zip(actions).zip(rngs) {
            transitions.push(self.inner.step(state, action, rng)?);
        }
        Ok(())
    }
}

fn batch<E: Environment<Observation = usize, Action = usize>>(
    environment: &E,
    policy: &SoftmaxTable,
) -> Batch<usize, usize> {
    let mut collector = Collector::new(2);
    let mut batch = Batch::new();
    let spec = BatchSpec {
        environment,
        behavior: policy,
        evaluation: policy,
        model: None,
        initial_states: None,
        n_trajectories: 23,
        seed: 7,
        stream: &[1],
        logged: None,
    };
    collector.collect(spec, &mut batch).unwrap();
    batch
}

#[test]
fn lock_step_groups_of_a_vectorised_environment_give_the_one_by_one_trajectories() {
    let policy = SoftmaxTable::uniform(100, 4).unwrap();
    let vectorised = Vectorised {
        inner: Gridworld::stochastic(),
        width: 5,
        resets: Mutex::new(Vec::new()),
        steps: Mutex::new(Vec::new()),
    };
    let one_by_one = batch(&Gridworld::stochastic(), &policy);
    // One thread, so that the chunks' calls are recorded in chunk order.
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    let grouped = pool.install(|| batch(&vectorised, &policy));
    assert_eq!(grouped.n_steps(), one_by_one.n_steps());
    for (g, o) in grouped.trajectories.iter().zip(&one_by_one.trajectories) {
        assert_eq!(g.len(), o.len());
        assert_eq!(g.terminated, o.terminated);
        assert_eq!(g.final_observation, o.final_observation);
        for (a, b) in g.steps.iter().zip(&o.steps) {
            assert_eq!((a.observation, a.action), (b.observation, b.action));
            assert_eq!(a.reward.to_bits(), b.reward.to_bits());
            assert_eq!(a.behavior_log_prob.to_bits(), b.behavior_log_prob.to_bits());
        }
    }
    // 23 trajectories in 2 chunks of 12 and 11: groups of 5, 5, 2 and 5, 5, 1.
    assert_eq!(*vectorised.resets.lock().unwrap(), [5, 5, 2, 5, 5, 1]);
    // A group takes one step call per time step until its longest trajectory ends, with the
    // trajectories still running: worked out here from the trajectories' lengths.
    let lengths: Vec<usize> = grouped.trajectories.iter().map(|t| t.len()).collect();
    let mut expected = Vec::new();
    for (start, end) in [(0, 5), (5, 10), (10, 12), (12, 17), (17, 22), (22, 23)] {
        let group = &lengths[start..end];
        let longest = *group.iter().max().unwrap();
        expected.extend((0..longest).map(|t| group.iter().filter(|&&l| l > t).count()));
    }
    assert_eq!(*vectorised.steps.lock().unwrap(), expected);
}
