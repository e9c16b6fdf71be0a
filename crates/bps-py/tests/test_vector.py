"""bps.search on gymnasium vector environments (SyncVectorEnv, AsyncVectorEnv, make_vec): one
`step` call advances a lock-step group of trajectories, one per copy.

Trajectory j's copy is reset with the first draw of trajectory j's own generator, the seed a
single environment gets for it (SPEC §3.11), so a vector run is the single run's trajectories:
the same Monte Carlo estimate to the bit, and the same BPG estimate up to the summation order
of the gradient (rows in time order instead of trajectory order)."""

import json
import math
import sys

import pytest

gymnasium = pytest.importorskip("gymnasium")

import numpy as np

import bps
from conftest import ROOT

sys.path.insert(0, str(ROOT / "crates" / "bps-py"))
from frozen_lake import optimal_action_values, value  # noqa: E402

# Two-sided z-test at level p ≈ 7e-6 (|z| < 4.5) under unbiasedness, on fixed seeds.
Z = 4.5
COPIES = 8


@pytest.fixture(scope="module")
def frozen_lake():
    """FrozenLake-v1 (slippery, 100 steps), πe = softmax(Q*/0.05) and ρ by dynamic programming."""
    env = gymnasium.make("FrozenLake-v1")
    P = env.unwrapped.P
    n_states, n_actions = env.observation_space.n, env.action_space.n
    policy = bps.SoftmaxTable(optimal_action_values(P, n_states, n_actions, 0.99) / 0.05)
    probs = np.array([policy.probs(s) for s in range(n_states)])
    return env, policy, value(P, probs, env.spec.max_episode_steps)


def vector_lake(copies=COPIES):
    return gymnasium.make_vec("FrozenLake-v1", num_envs=copies, vectorization_mode="sync")


@pytest.mark.parametrize("method", ["mc", "bpg"])
def test_a_vector_env_of_8_copies_is_deterministic_for_a_seed(frozen_lake, method):
    _, policy, _ = frozen_lake
    results = [
        bps.search(vector_lake(), policy, method=method, iterations=3, batch=40, seed=5)
        for _ in range(2)
    ]
    assert results[0]["behavior"] == results[1]["behavior"]
    runs = [json.dumps({k: v for k, v in r.items() if k != "behavior"}) for r in results]
    assert runs[0] == runs[1]
    assert json.loads(runs[0])["domain"] == "SyncVectorEnv"


def test_a_vector_env_runs_the_single_envs_trajectories(frozen_lake):
    env, policy, _ = frozen_lake
    # design rolls out in the time-indexed environment, which passes the copies on.
    for method in ("mc", "bpg", "design"):
        single = bps.search(env, policy, method=method, iterations=3, batch=40, seed=9)
        vector = bps.search(vector_lake(), policy, method=method, iterations=3, batch=40, seed=9)
        assert vector["n_steps"] == single["n_steps"]
        if method == "mc":
            # The same trajectories in the same order: the same mean, bit for bit.
            assert vector["estimate"] == single["estimate"]
        else:
            # The gradient (bpg) and the model's counts (design) sum the same terms in another
            # order: last-bit differences only.
            assert vector["estimate"] == pytest.approx(single["estimate"], rel=1e-9, abs=1e-12)


@pytest.mark.parametrize("method", ["mc", "bpg"])
def test_a_vector_env_is_unbiased_on_frozen_lake(frozen_lake, method):
    _, policy, rho = frozen_lake
    runs = [
        bps.search(vector_lake(), policy, method=method, iterations=10, batch=100, seed=seed)
        for seed in (11, 12, 13)
    ]
    mean = sum(r["estimate"] for r in runs) / len(runs)
    se = math.sqrt(sum(r["std_error"] ** 2 for r in runs)) / len(runs)
    assert abs(mean - rho) < Z * se


def test_an_async_vector_env_gives_the_sync_result(frozen_lake):
    _, policy, _ = frozen_lake
    sync = bps.search(vector_lake(2), policy, method="bpg", iterations=2, batch=16, seed=3)
    async_env = gymnasium.make_vec("FrozenLake-v1", num_envs=2, vectorization_mode="async")
    try:
        result = bps.search(async_env, policy, method="bpg", iterations=2, batch=16, seed=3)
    finally:
        async_env.close()
    assert result["domain"] == "AsyncVectorEnv"
    assert result["estimate"] == sync["estimate"]


def test_pendulum_copies_give_the_single_envs_monte_carlo_estimate():
    mlp = bps.GaussianMlp(3, 1, hidden=[8])
    single = bps.search(gymnasium.make("Pendulum-v1"), mlp, method="mc", iterations=2, batch=10,
                        seed=4, horizon=20)
    vector = bps.search(gymnasium.make_vec("Pendulum-v1", num_envs=4), mlp, method="mc",
                        iterations=2, batch=10, seed=4, horizon=20)
    assert vector["n_steps"] == single["n_steps"] == 2 * 10 * 20
    assert vector["estimate"] == single["estimate"]


def test_vector_env_modes_and_spaces_that_do_not_fit_are_refused(frozen_lake):
    _, policy, _ = frozen_lake
    same_step = gymnasium.vector.SyncVectorEnv(
        [lambda: gymnasium.make("FrozenLake-v1")] * 2,
        autoreset_mode=gymnasium.vector.AutoresetMode.SAME_STEP,
    )
    with pytest.raises(ValueError, match="autoreset_mode is SameStep"):
        bps.search(same_step, policy, method="mc", iterations=1, batch=4)
    with pytest.raises(ValueError, match=r"env.single_action_space is Discrete\(4\)"):
        bps.search(vector_lake(2), bps.SoftmaxTable(np.zeros((16, 3))), method="mc",
                   iterations=1, batch=4)


class OldStyleVector:
    """A vector environment of 2 copies whose step returns gym's old 4-tuple."""

    num_envs = 2
    single_action_space = gymnasium.spaces.Discrete(4)
    single_observation_space = gymnasium.spaces.Discrete(16)
    metadata = {}

    def reset(self, *, seed=None, options=None):
        return np.zeros(2, dtype=np.int64), {}

    def step(self, actions):
        return np.zeros(2, dtype=np.int64), np.zeros(2), np.zeros(2, dtype=bool), {}


class ShortVector(OldStyleVector):
    """Its reset returns one observation for its 2 copies."""

    def reset(self, *, seed=None, options=None):
        return np.zeros(1, dtype=np.int64), {}


def test_a_vector_env_returning_the_wrong_shapes_is_named(frozen_lake):
    _, policy, _ = frozen_lake
    with pytest.raises(TypeError, match=r"step\(actions\) must return \(observations, rewards, "
                                        r"terminations, truncations, infos\), got a tuple of 4"):
        bps.search(OldStyleVector(), policy, method="mc", iterations=1, batch=16, horizon=5)
    with pytest.raises(ValueError, match="reset returned 1 observations for its 2 copies"):
        bps.search(ShortVector(), policy, method="mc", iterations=1, batch=16, horizon=5)


def test_a_vector_env_with_one_reset_seed_is_deterministic_for_a_seed():
    # gymnasium's CartPoleVectorEnv takes one integer seed for all its copies (a list raises):
    # each group gets its first trajectory's seed, so the run is deterministic, though its
    # trajectories are not the single environment's.
    policy = bps.CategoricalMlp(4, 2, hidden=[8])

    def run():
        env = gymnasium.make_vec("CartPole-v1", num_envs=COPIES,
                                 vectorization_mode="vector_entry_point")
        return bps.search(env, policy, method="bpg", iterations=2, batch=64, seed=2)

    first, second = run(), run()
    assert first["domain"] == "CartPoleVectorEnv"
    assert first.pop("behavior") == second.pop("behavior")
    assert json.dumps(first) == json.dumps(second)
