"""A categorical policy on gymnasium's CartPole-v1 (a Box observation space, a Discrete action
space): πe is the linear softmax policy of crates/bps-py/cartpole.py, made with
CategoricalMlp.from_state_dict. Its value ρ (the mean episode length) comes from 10⁵ episodes
of a vectorised NumPy copy of CartPole-v1's dynamics, itself checked against gymnasium's
environment step by step. MC and BPG at the default settings, run by bps.search on the real
environment, are each unbiased: the mean over four seeds lies within 4.5 combined standard
errors of ρ (the runs' and the truth's; two-sided p ≈ 7e-6 each; fixed seeds)."""

import math
import sys

import numpy as np
import pytest

gymnasium = pytest.importorskip("gymnasium")

import bps
from conftest import ROOT

sys.path.insert(0, str(ROOT / "crates" / "bps-py"))
import cartpole  # noqa: E402

Z = 4.5
SEEDS = (1, 2, 3, 4)
TRUTH_EPISODES = 100_000


@pytest.fixture(scope="module")
def setup():
    env = gymnasium.make("CartPole-v1")
    policy = bps.CategoricalMlp.from_state_dict(cartpole.state_dict())
    returns = cartpole.monte_carlo_returns(TRUTH_EPISODES, seed=2024)
    return env, policy, returns.mean(), returns.std() / math.sqrt(returns.size)


def test_the_numpy_copy_steps_as_gymnasium_does():
    env = gymnasium.make("CartPole-v1")
    for seed in range(4):
        observation, _ = env.reset(seed=seed)
        state = env.unwrapped.state.reshape(4, 1).copy()
        actions = np.random.default_rng(seed).integers(0, 2, size=500)
        for t, action in enumerate(actions):
            observation, reward, terminated, truncated, _ = env.step(int(action))
            state, ended = cartpole.step(state, np.array([action]))
            assert np.array_equal(state[:, 0], env.unwrapped.state), (seed, t)
            assert np.array_equal(state[:, 0].astype(np.float32), observation)
            assert (reward, terminated) == (1.0, bool(ended[0]))
            if terminated or truncated:
                break
        assert terminated, "a random policy drops the pole within 500 steps"


def test_the_policy_is_the_state_dicts_linear_softmax(setup):
    _, policy, _, _ = setup
    assert (policy.obs_dim, policy.n_actions, policy.hidden, policy.n_params) == (4, 2, [], 10)
    rng = np.random.default_rng(5)
    for _ in range(20):
        state = rng.uniform(-0.2, 0.2, size=4)
        logits = cartpole.WEIGHT @ state + cartpole.BIAS
        expected = np.exp(logits) / np.exp(logits).sum()
        probs = policy.probs(state)
        assert abs(probs.sum() - 1.0) < 1e-15
        assert np.allclose(probs, expected, rtol=1e-14, atol=0)
        assert np.isclose(policy.log_prob(state, 1), math.log(expected[1]), rtol=1e-14)
        assert np.isclose(cartpole.push_right_probability(state.reshape(4, 1))[0],
                          expected[1], rtol=1e-14)


@pytest.mark.parametrize("method", ["mc", "bpg"])
def test_mc_and_bpg_are_unbiased_on_cartpole(setup, method):
    env, policy, rho, rho_se = setup
    # About 68 steps an episode: ρ ≈ 68.3 ± 0.16 from 10⁵ episodes.
    assert 60 < rho < 75
    runs = [bps.search(env, policy, method=method, iterations=5, batch=100, seed=seed)
            for seed in SEEDS]
    for run in runs:
        assert run["n_trajectories"] == 500
        assert run["diagnostics"]["reliable"]
    if method == "bpg":
        assert runs[0]["update"]["rule"] == "natural"
        # The behavior policy moved: off-policy weights, and steps of positive KL.
        assert all(r["iterations"][-1]["effective_sample_size"] < 100 - 1e-3 for r in runs)
        assert all(it["kl_step"] > 0 for r in runs for it in r["iterations"][:-1])
    mean = sum(r["estimate"] for r in runs) / len(runs)
    se = math.sqrt(sum(r["std_error"] ** 2 for r in runs)) / len(runs)
    assert abs(mean - rho) < Z * math.hypot(se, rho_se)


class Spaces:
    """An environment with declared spaces that must never be stepped."""

    class Discrete:
        def __init__(self, n, start=0):
            self.n, self.start = n, start

        def __repr__(self):
            return f"Discrete({self.n})"

    class Box:
        def __init__(self, shape):
            self.shape = shape

        def __repr__(self):
            return f"Box({self.shape})"

    def __init__(self, actions, observations):
        self.action_space, self.observation_space = actions, observations
        self.seeds = []

    def reset(self, seed=None):
        self.seeds.append(seed)
        return np.zeros(4), {}

    def step(self, action):
        raise AssertionError("never stepped")


def test_a_categorical_policy_that_does_not_fit_the_spaces_is_refused_before_the_first_reset():
    D, B = Spaces.Discrete, Spaces.Box
    policy = bps.CategoricalMlp(4, 2)
    cases = [
        (Spaces(B((1,)), B((4,))), "action_space is Box\\(\\(1,\\)\\), not Discrete: a CategoricalMlp"),
        (Spaces(D(3), B((4,))), "the policy has 2 actions, but env.action_space is Discrete\\(3\\)"),
        (Spaces(D(2, start=1), B((4,))), "actions start at 1"),
        (Spaces(D(2), B((6,))), "obs_dim is 4, but env.observation_space is Box\\(\\(6,\\)\\) \\(6 values\\)"),
        (Spaces(D(2), D(16)), "observation_space is Discrete\\(16\\), which is discrete"),
    ]
    for env, message in cases:
        with pytest.raises(ValueError, match=message):
            bps.search(env, policy, iterations=1, batch=2, horizon=10)
        assert env.seeds == [], "refused before the first reset"
    # A GaussianMlp on Discrete actions is pointed to the categorical class.
    with pytest.raises(ValueError, match="use a CategoricalMlp for Discrete actions"):
        bps.search(Spaces(D(2), B((4,))), bps.GaussianMlp(4, 1), iterations=1, batch=2, horizon=10)
    # The built-in domains do not take it.
    with pytest.raises(TypeError, match="CategoricalMlp runs on Python environments"):
        bps.search("cartpole-swingup", policy)


def test_bad_input_to_the_class_is_an_error_naming_it():
    policy = bps.CategoricalMlp(4, 2, hidden=[3], seed=7)
    assert policy.n_params == 4 * 3 + 3 + 3 * 2 + 2
    with pytest.raises(bps.BpsError, match="length 3 but the policy expects 4"):
        policy.probs([0.0, 1.0, 2.0])
    with pytest.raises(ValueError, match="action 2 is outside 0..2"):
        policy.log_prob(np.zeros(4), 2)
    with pytest.raises(ValueError, match="obs is not finite"):
        policy.probs([0.0, math.nan, 0.0, 0.0])
    params = policy.get_params()
    params[3] = math.inf
    with pytest.raises(ValueError, match="params is not finite"):
        policy.set_params(params)
    with pytest.raises(bps.BpsError, match="categorical-mlp parameters"):
        policy.set_params(np.zeros(policy.n_params - 1))
    good = {"layers.0.weight": np.zeros((3, 4)), "layers.0.bias": np.zeros(3),
            "layers.1.weight": np.zeros((2, 3)), "layers.1.bias": np.zeros(2)}
    assert bps.CategoricalMlp.from_state_dict(good).hidden == [3]
    unchained = dict(good, **{"layers.1.weight": np.zeros((2, 5))})
    with pytest.raises(ValueError, match="layers.1.weight has 5 inputs, but layer 0 has 3 outputs"):
        bps.CategoricalMlp.from_state_dict(unchained)
    with pytest.raises(ValueError, match="layers.1.bias has 3 values, but layers.1.weight has 2"):
        bps.CategoricalMlp.from_state_dict(dict(good, **{"layers.1.bias": np.zeros(3)}))
    with pytest.raises(KeyError, match='unknown key "log_std": expected layers.0 to layers.1'):
        bps.CategoricalMlp.from_state_dict(dict(good, log_std=np.zeros(2)))
    with pytest.raises(KeyError, match='no "layers.0.weight"'):
        bps.CategoricalMlp.from_state_dict({})


def test_from_state_dict_reads_pytorchs_layout():
    # y = W x + b with W of shape (out, in), through one tanh hidden layer.
    rng = np.random.default_rng(3)
    w0, b0, w1, b1 = rng.normal(size=(5, 4)), rng.normal(size=5), rng.normal(size=(3, 5)), rng.normal(size=3)
    policy = bps.CategoricalMlp.from_state_dict(
        {"layers.0.weight": w0, "layers.0.bias": b0, "layers.1.weight": w1, "layers.1.bias": b1})
    assert (policy.obs_dim, policy.n_actions, policy.hidden) == (4, 3, [5])
    obs = rng.normal(size=4)
    logits = w1 @ np.tanh(w0 @ obs + b0) + b1
    expected = np.exp(logits - logits.max())
    expected /= expected.sum()
    assert np.allclose(policy.probs(obs), expected, rtol=1e-13, atol=0)
    # θ is input-major: get_params starts with W_0ᵀ flattened.
    assert np.array_equal(policy.get_params()[:20], w0.T.reshape(-1))
    assert '"kind":"categorical-mlp"' in policy.to_json()
