"""NumPy in and out for the policy classes: `parameters` as an ndarray (read and assigned),
and batches of observations, states and actions in `probs`, `mean`, `log_prob` and `prob`,
each checked against the class's formula computed here in NumPy."""

import math

import numpy as np
import pytest

import bps

RNG = np.random.default_rng(11)


def softmax(logits):
    z = np.exp(logits - logits.max(axis=-1, keepdims=True))
    return z / z.sum(axis=-1, keepdims=True)


@pytest.mark.parametrize("make", [
    lambda: bps.SoftmaxTable(RNG.normal(size=(5, 3)), temperature=0.5),
    lambda: bps.GaussianMlp(3, 2, hidden=[4], seed=1),
    lambda: bps.CategoricalMlp(4, 3, hidden=[5], seed=2),
])
def test_parameters_is_an_ndarray_that_can_be_assigned(make):
    policy = make()
    assert isinstance(policy.parameters, np.ndarray) and policy.parameters.dtype == np.float64
    assert policy.parameters.tobytes() == policy.get_params().tobytes()
    new = RNG.normal(size=policy.parameters.shape)
    policy.parameters = new
    assert policy.parameters.tobytes() == new.tobytes()
    with pytest.raises(ValueError):
        policy.parameters = new[:-1]
    assert policy.parameters.tobytes() == new.tobytes()


def test_a_table_takes_arrays_of_states_and_actions():
    theta = RNG.normal(size=(5, 3))
    table = bps.SoftmaxTable(theta, temperature=0.5)
    expected = softmax(theta / 0.5)
    states = np.array([4, 0, 2, 2])
    actions = np.array([1, 2, 0, 1])
    assert np.allclose(table.probs(states), expected[states], atol=1e-15)
    assert table.probs(states).shape == (4, 3)
    assert np.allclose(table.prob(states, actions), expected[states, actions], atol=1e-15)
    assert np.allclose(table.log_prob(states, actions), np.log(expected[states, actions]),
                       atol=1e-12)
    # Lists work as arrays; one state stays one row, a float.
    assert np.array_equal(table.probs([4, 0]), table.probs(states[:2]))
    assert isinstance(table.log_prob(4, 1), float)
    assert table.log_prob(4, 1) == table.log_prob(states, actions)[0]
    with pytest.raises(ValueError, match=r"state\[1\] = 7 is outside 0..5"):
        table.probs(np.array([0, 7]))
    with pytest.raises(ValueError, match="state has 4 rows but action has 3"):
        table.log_prob(states, actions[:3])
    with pytest.raises(TypeError, match="state must be an array of integers, got dtype float64"):
        table.probs(np.array([0.5, 1.0]))


def test_a_gaussian_mlp_takes_batches_of_observations_and_actions():
    state = {
        "layers.0.weight": RNG.normal(size=(4, 3)), "layers.0.bias": RNG.normal(size=4),
        "layers.1.weight": RNG.normal(size=(2, 4)), "layers.1.bias": RNG.normal(size=2),
        "log_std": np.array([-0.3, 0.4]),
    }
    mlp = bps.GaussianMlp.from_state_dict(state)
    obs = RNG.normal(size=(6, 3))
    actions = RNG.normal(size=(6, 2))
    hidden = np.tanh(obs @ state["layers.0.weight"].T + state["layers.0.bias"])
    mean = hidden @ state["layers.1.weight"].T + state["layers.1.bias"]
    assert mlp.mean(obs).shape == (6, 2)
    assert np.allclose(mlp.mean(obs), mean, atol=1e-12)
    sigma = np.exp(state["log_std"])
    log_density = (-0.5 * ((actions - mean) / sigma) ** 2 - np.log(sigma)
                   - 0.5 * math.log(2 * math.pi)).sum(axis=1)
    assert np.allclose(mlp.log_prob(obs, actions), log_density, atol=1e-12)
    assert np.allclose(mlp.prob(obs, actions), np.exp(log_density), atol=1e-12)
    assert mlp.log_prob(obs[2], actions[2]) == mlp.log_prob(obs, actions)[2]
    with pytest.raises(ValueError, match="obs has rows of 2 components, but the policy expects 3"):
        mlp.mean(obs[:, :2])
    bad = obs.copy()
    bad[4, 1] = np.nan
    with pytest.raises(ValueError, match=r"obs\[4\] is not finite"):
        mlp.log_prob(bad, actions)


def test_a_categorical_mlp_takes_batches_of_observations_and_actions():
    weight, bias = RNG.normal(size=(3, 4)), RNG.normal(size=3)
    mlp = bps.CategoricalMlp.from_state_dict({"layers.0.weight": weight, "layers.0.bias": bias})
    obs = RNG.normal(size=(5, 4))
    actions = np.array([0, 2, 1, 1, 2])
    expected = softmax(obs @ weight.T + bias)
    assert mlp.probs(obs).shape == (5, 3)
    assert np.allclose(mlp.probs(obs), expected, atol=1e-12)
    picked = expected[np.arange(5), actions]
    assert np.allclose(mlp.log_prob(obs, actions), np.log(picked), atol=1e-12)
    assert np.allclose(mlp.prob(obs, actions), picked, atol=1e-12)
    assert mlp.log_prob(obs[3], 1) == mlp.log_prob(obs, actions)[3]
    assert np.array_equal(mlp.probs(obs[0]), mlp.probs(obs)[0])
    with pytest.raises(ValueError, match=r"action\[1\] = 3 is outside 0..3"):
        mlp.log_prob(obs[:2], [0, 3])
    with pytest.raises(ValueError, match="obs has 5 rows but action has 2"):
        mlp.log_prob(obs, [0, 1])
