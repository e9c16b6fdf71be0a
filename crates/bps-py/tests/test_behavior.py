"""bps.search returns the behavior policy it ended with, result["behavior"]: an object of the
evaluation policy's class (for the design methods the time-dependent probabilities), usable
in a further search."""

import math

import numpy as np
import pytest

import bps
from conftest import PyGridworld

gymnasium = pytest.importorskip("gymnasium")


class Logged:
    """An environment that records each episode's (observation, action) pairs."""

    def __init__(self, env):
        self.env = env
        self.episodes = []
        self.observation = None
        for name in ("spec", "observation_space", "action_space"):
            if hasattr(env, name):
                setattr(self, name, getattr(env, name))

    def reset(self, *, seed=None, options=None):
        self.observation, info = self.env.reset(seed=seed)
        self.episodes.append([])
        return self.observation, info

    def step(self, action):
        self.episodes[-1].append((self.observation, action))
        self.observation, *rest = self.env.step(action)
        return (self.observation, *rest)


def mean_weight(episodes, target, behavior):
    """(1/k) Σ_j Π_t πe(a_t|s_t) / πb(a_t|s_t) over the episodes, in logs."""
    weights = [
        math.exp(sum(target.log_prob(s, a) - behavior.log_prob(s, a) for s, a in episode))
        for episode in episodes
    ]
    return sum(weights) / len(weights)


def test_mc_ends_with_the_evaluation_policy_itself():
    pi1 = bps.load_policy("pi1", domain="gridworld")
    for env, extra in [("gridworld", {}), (PyGridworld(), {"horizon": 100})]:
        behavior = bps.search(env, pi1, method="mc", iterations=2, batch=10, **extra)["behavior"]
        assert isinstance(behavior, bps.SoftmaxTable)
        assert behavior == pi1
        assert behavior.get_params().tobytes() == pi1.get_params().tobytes()
    pie = bps.load_policy("pie", domain="cartpole-swingup")
    behavior = bps.search("cartpole-swingup", "pie", method="mc", iterations=1, batch=5)["behavior"]
    assert isinstance(behavior, bps.GaussianMlp)
    assert behavior.get_params().tobytes() == pie.get_params().tobytes()
    mlp = bps.CategoricalMlp(4, 2, hidden=[3], seed=7)
    behavior = bps.search(gymnasium.make("CartPole-v1"), mlp, method="mc", iterations=1,
                          batch=4)["behavior"]
    assert isinstance(behavior, bps.CategoricalMlp)
    assert behavior.get_params().tobytes() == mlp.get_params().tobytes()


@pytest.mark.parametrize("case", ["table", "categorical"])
def test_bpg_ends_with_the_behavior_that_collects_the_next_batch(case):
    """A run of n + 1 iterations collects its last batch with the behavior a run of n
    iterations of the same seed ended with: that batch's recorded mean importance weight
    equals the one recomputed from the logged actions with result["behavior"]'s and πe's
    log-probabilities (to 1e-12: only the order of summation differs)."""
    if case == "table":
        policy = bps.load_policy("pi1", domain="gridworld")
        make, extra, batch = PyGridworld, {"horizon": 100}, 20
    else:
        policy = bps.CategoricalMlp(4, 2, hidden=[3], seed=7)
        make, extra, batch = (lambda: gymnasium.make("CartPole-v1")), {}, 16
    n = 3
    short = bps.search(make(), policy, method="bpg", iterations=n, batch=batch, seed=4, **extra)
    behavior = short["behavior"]
    assert type(behavior) is type(policy)
    assert behavior != policy
    env = Logged(make())
    long = bps.search(env, policy, method="bpg", iterations=n + 1, batch=batch, seed=4, **extra)
    assert long["iterations"][:n] == short["iterations"]
    last = long["iterations"][n]
    assert len(env.episodes) == (n + 1) * batch
    recomputed = mean_weight(env.episodes[-batch:], policy, behavior)
    assert recomputed == pytest.approx(last["mean_weight"], rel=1e-12)
    # ... and not with the evaluation policy (a check that can fail).
    assert mean_weight(env.episodes[-batch:], policy, policy) == 1.0 != last["mean_weight"]


def test_the_behavior_runs_a_further_search():
    pi1 = bps.load_policy("pi1", domain="gridworld")
    behavior = bps.search("gridworld", pi1, method="bpg", iterations=3, batch=20)["behavior"]
    again = bps.search("gridworld", behavior, method="mc", iterations=1, batch=20)
    assert again["behavior"] == behavior
    assert again["n_trajectories"] == 20


def test_a_design_ends_with_time_dependent_probabilities():
    result = bps.search("gridworld", "pi1", method="design", iterations=3, batch=20)
    behavior = result["behavior"]
    assert isinstance(behavior, np.ndarray)
    assert behavior.shape[1:] == (16, 4)
    assert np.allclose(behavior.sum(axis=2), 1.0, atol=1e-12) and (behavior > 0).all()
    # The array is a behavior bps.exact_mse takes, as bps.optimal_behavior's is.
    exact = bps.exact_mse("gridworld", "pi1", behavior, estimator="pdis")
    assert exact["mse_per_trajectory"] > 0
