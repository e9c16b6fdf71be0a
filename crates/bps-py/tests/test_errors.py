"""Errors: a policy of the wrong shape, an environment that raises, wrong observation or
action types, bad settings; each is a Python exception with a clear message, never a panic."""

import numpy as np
import pytest

import bps
from conftest import PyGridworld


class Raising(PyGridworld):
    """Raises on its fifth step."""

    def __init__(self):
        super().__init__()
        self.steps = 0

    def step(self, action):
        self.steps += 1
        if self.steps == 5:
            raise RuntimeError("the simulator broke")
        return super().step(action)


class FloatObservations(PyGridworld):
    def reset(self, *, seed=None, options=None):
        return np.zeros(2), {}


class IntObservations:
    def reset(self, *, seed=None):
        return 0, {}

    def step(self, action):
        return 0, 0.0, False, False, {}


def test_a_policy_of_the_wrong_shape():
    with pytest.raises(bps.BpsError, match="16"):
        bps.search("gridworld", bps.SoftmaxTable(np.zeros((3, 4))), iterations=1)
    with pytest.raises(bps.BpsError, match="does not fit"):
        bps.search("cartpole-swingup", bps.SoftmaxTable(np.zeros((16, 4))), iterations=1)
    with pytest.raises(ValueError, match="2-D"):
        bps.SoftmaxTable([[0.0, 1.0], [0.0]])
    mlp = bps.GaussianMlp(3, 1, hidden=[4])
    with pytest.raises(bps.BpsError):
        mlp.set_params(np.zeros(mlp.n_params + 1))
    with pytest.raises(ValueError, match="obs has 2 components, but the policy expects 3"):
        mlp.log_prob([0.0, 0.0], [0.0])
    table = bps.SoftmaxTable(np.zeros((2, 3)))
    with pytest.raises(ValueError, match="outside"):
        table.prob(2, 0)


def test_an_environment_that_raises_propagates_with_its_traceback():
    pi1 = bps.load_policy("pi1", domain="gridworld")
    env = Raising()
    with pytest.raises(RuntimeError, match="the simulator broke") as raised:
        bps.search(env, pi1, iterations=2, batch=10, horizon=100)
    assert any(entry.name == "step" for entry in raised.traceback)
    # The run stopped at the failing step.
    assert env.steps == 5


def test_a_callback_that_raises_propagates():
    def callback(record):
        raise KeyError("from the callback")

    with pytest.raises(KeyError, match="from the callback"):
        bps.search("gridworld", "pi1", iterations=2, batch=10, callback=callback)


def test_wrong_observation_and_action_types():
    table = bps.SoftmaxTable(np.zeros((16, 4)))
    with pytest.raises(TypeError, match="integer state index"):
        bps.search(FloatObservations(), table, iterations=1, batch=10, horizon=10)
    mlp = bps.GaussianMlp(3, 1, hidden=[4])
    with pytest.raises(TypeError, match="1-D array of floats"):
        bps.search(IntObservations(), mlp, iterations=1, batch=10, horizon=10)
    small = bps.SoftmaxTable(np.zeros((4, 4)))
    with pytest.raises(ValueError, match="outside the policy's states 0..4"):
        bps.search(PyGridworld(), small, iterations=1, batch=10, horizon=10)
    with pytest.raises(TypeError, match="policy must be"):
        bps.search("gridworld", 3)
    with pytest.raises(TypeError, match="needs a built-in domain"):
        bps.search(PyGridworld(), "pi1", horizon=10)


def test_bad_settings():
    with pytest.raises(ValueError, match="unknown method"):
        bps.search("gridworld", "pi1", method="nope")
    with pytest.raises(bps.BpsError, match="step_size= must be finite and positive"):
        bps.search("gridworld", "pi1", step_size=-1.0)
    with pytest.raises(bps.BpsError, match="kl_radius= and kappa= are natural's"):
        bps.search("gridworld", "pi1", update="sgd", kappa=0.1)
    with pytest.raises(bps.BpsError, match="batch= must be at least 2"):
        bps.search("gridworld", "pi1", batch=1)
    with pytest.raises(ValueError, match="horizon= is required"):
        bps.search(PyGridworld(), bps.SoftmaxTable(np.zeros((16, 4))))
    with pytest.raises(ValueError, match="horizon= applies to Python environments only"):
        bps.search("gridworld", "pi1", horizon=5)
    with pytest.raises(bps.BpsError, match="needs a tabular domain"):
        bps.best_behavior("cartpole-swingup", "pie")
    with pytest.raises(bps.BpsError, match="unknown domain"):
        bps.exact_mse("mountains", "pi1", "pi1")
    with pytest.raises(bps.BpsError, match="policy file"):
        bps.load_policy("/nonexistent/policy.json")
