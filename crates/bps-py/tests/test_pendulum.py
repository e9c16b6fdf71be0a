"""A real client: gymnasium's Pendulum-v1 (continuous actions, an environment this project did
not write) with a small Gaussian MLP evaluation policy. BPS's estimate is unbiased against a
Monte Carlo truth: the mean over a few seeds lies within 4.5 combined standard errors of it
(two-sided p ≈ 7e-6; fixed seeds). Episodes are capped at 50 steps to keep this to seconds."""

import math
import warnings

import pytest

gymnasium = pytest.importorskip("gymnasium")

import bps

Z = 4.5
HORIZON = 50


def make_env():
    env = gymnasium.make("Pendulum-v1")
    # gymnasium's checker warns about float64 actions once per environment.
    warnings.filterwarnings("ignore", module="gymnasium")
    return env


def test_bps_on_pendulum_is_unbiased_against_monte_carlo():
    policy = bps.GaussianMlp(3, 1, hidden=[8], seed=1, log_std=-0.5)
    truth = bps.search(make_env(), policy, method="mc", iterations=1, batch=1000, seed=100, horizon=HORIZON)
    assert truth["n_steps"] == 1000 * HORIZON
    runs = [
        bps.search(make_env(), policy, method="bpg", iterations=3, batch=100, seed=seed, horizon=HORIZON)
        for seed in (1, 2, 3)
    ]
    for run in runs:
        assert run["domain"] == "TimeLimit"
        assert run["n_trajectories"] == 300
        assert run["update"]["rule"] == "natural"
    mean = sum(r["estimate"] for r in runs) / len(runs)
    se = math.sqrt(sum(r["std_error"] ** 2 for r in runs)) / len(runs)
    assert abs(mean - truth["estimate"]) < Z * math.hypot(se, truth["std_error"])
    # Pendulum's rewards lie in [-16.3, 0]: the truth is a sum of 50 of them.
    assert -16.3 * HORIZON < truth["estimate"] < 0


def test_the_policys_log_density_matches_a_hand_computation():
    policy = bps.GaussianMlp(3, 1, hidden=[8], seed=1, log_std=-0.5)
    obs, action = [0.3, -0.2, 1.0], [0.4]
    mu = policy.mean(obs)[0]
    sigma = math.exp(-0.5)
    expected = -0.5 * ((action[0] - mu) / sigma) ** 2 - math.log(sigma) - 0.5 * math.log(2 * math.pi)
    assert policy.log_prob(obs, action) == pytest.approx(expected, abs=1e-12)
    assert policy.prob(obs, action) == pytest.approx(math.exp(expected), rel=1e-12)


def test_a_state_dict_round_trips_through_the_parameter_layout():
    import numpy as np

    rng = np.random.default_rng(0)
    state = {
        "layers.0.weight": rng.normal(size=(5, 3)),
        "layers.0.bias": rng.normal(size=5),
        "layers.1.weight": rng.normal(size=(2, 5)),
        "layers.1.bias": rng.normal(size=2),
        "log_std": np.array([-0.1, 0.2]),
    }
    policy = bps.GaussianMlp.from_state_dict(state)
    assert (policy.obs_dim, policy.action_dim, policy.hidden) == (3, 2, [5])
    obs = np.array([0.5, -1.0, 2.0])
    # PyTorch's convention: y = W x + b with W of shape (out, in).
    hidden = np.tanh(state["layers.0.weight"] @ obs + state["layers.0.bias"])
    mean = state["layers.1.weight"] @ hidden + state["layers.1.bias"]
    assert np.allclose(policy.mean(obs), mean, atol=1e-12)
    copy = bps.GaussianMlp(3, 2, hidden=[5])
    copy.set_params(policy.get_params())
    assert np.array_equal(copy.get_params(), policy.get_params())
    assert np.allclose(copy.mean(obs), mean, atol=1e-12)
