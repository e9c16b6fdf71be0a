"""bps.BehaviorSearch: ask/tell on gymnasium environments this test defines. A client loop that
follows bps.search's generators (search.generator(j)) gets bps.search's numbers to the bit; a
client with its own generator gets an unbiased estimate; bad batches are refused naming the
trajectory and step, and leave the search unchanged."""

import math

import gymnasium as gym
import numpy as np
import pytest

import bps


class Corridor(gym.Env):
    """States 0..4, actions left/right; a move slips the other way with probability 0.2
    (drawn from the env's own np_random); -1 per step; state 4 ends the episode."""

    observation_space = gym.spaces.Discrete(5)
    action_space = gym.spaces.Discrete(2)

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.state = 0
        return self.state, {}

    def step(self, action):
        move = 1 if action == 1 else -1
        if self.np_random.random() < 0.2:
            move = -move
        self.state = min(max(self.state + move, 0), 4)
        return self.state, -1.0, self.state == 4, False, {}


class Slider(gym.Env):
    """A point on [-1, 1] pushed left or right (Discrete(2)) or by a real force (Box(1)), with
    Gaussian noise; reward -x²; leaving [-1, 1] ends the episode."""

    observation_space = gym.spaces.Box(-2.0, 2.0, shape=(2,), dtype=np.float32)

    def __init__(self, continuous=False):
        self.continuous = continuous
        self.action_space = (
            gym.spaces.Box(-1.0, 1.0, shape=(1,)) if continuous else gym.spaces.Discrete(2)
        )

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.x, self.v = self.np_random.uniform(-0.5, 0.5), 0.0
        return self._obs(), {}

    def _obs(self):
        return np.array([self.x, self.v], dtype=np.float32)

    def step(self, action):
        force = float(np.asarray(action).reshape(-1)[0]) if self.continuous else 2.0 * action - 1.0
        self.v = 0.9 * self.v + 0.1 * force + 0.05 * self.np_random.standard_normal()
        self.x += self.v
        return self._obs(), -self.x * self.x, abs(self.x) > 1.0, False, {}


def client_loop(env, search, batches, horizon):
    """The user's system: each episode run with the generator bps.search gives it."""
    for _ in range(batches):
        behavior = search.behavior()
        batch = []
        for j in range(search.batch):
            generator = search.generator(j)
            obs, _ = env.reset(seed=generator.reset_seed())
            steps, terminated = [], False
            for _ in range(horizon):
                action, log_prob = behavior.sample(obs, generator)
                next_obs, reward, terminated, truncated, _ = env.step(action)
                steps.append(
                    {"state": obs, "action": action, "reward": reward, "behavior_log_prob": log_prob}
                )
                obs = next_obs
                if terminated or truncated:
                    break
            # DR's model of a Discrete environment needs the state the last step led to.
            batch.append({"steps": steps, "final_state": obs, "terminated": bool(terminated)})
        search.tell(batch)


@pytest.mark.parametrize("method", ["mc", "bpg", "pdis-bpg"])
@pytest.mark.parametrize("case", ["table", "categorical", "gaussian"])
def test_a_client_following_the_generators_gets_bps_search_to_the_bit(method, case):
    horizon = 12
    if case == "table":
        policy, env = bps.SoftmaxTable(np.zeros((5, 2))), Corridor()
    elif case == "categorical":
        policy, env = bps.CategoricalMlp(2, 2, hidden=[4], seed=3), Slider()
    else:
        policy, env = bps.GaussianMlp(2, 1, hidden=[4], seed=3, log_std=-0.5), Slider(True)
    ran = bps.search(env, policy, method=method, iterations=3, batch=10, seed=5, horizon=horizon)
    search = bps.BehaviorSearch(policy, method=method, batch=10, seed=5, horizon=horizon)
    client_loop(env, search, 3, horizon)
    told = search.estimate()
    for key in ["estimate", "std_error", "ci95", "n_trajectories", "n_steps", "diagnostics"]:
        assert told[key] == ran[key], key
    assert told["iterations"] == ran["iterations"]
    assert told["termination"] == "open"
    # The behavior it ended with is what the next batch runs; BPG moved it.
    final = told["behavior"].get_params()
    assert np.array_equal(final, search.behavior().get_params())
    assert np.array_equal(final, policy.get_params()) == (method == "mc")


@pytest.mark.parametrize("method", ["dr", "dr-bpg"])
def test_dr_with_a_table_gets_bps_search_to_the_bit_and_refits_its_model_on_load(method, tmp_path):
    # bps.search fits the maximum-likelihood model of the Discrete environment after each
    # batch; ask/tell fits the same model on the batches told, and again when it is loaded.
    horizon = 12
    policy, env = bps.SoftmaxTable(np.zeros((5, 2))), Corridor()
    ran = bps.search(env, policy, method=method, iterations=4, batch=10, seed=5, horizon=horizon)
    search = bps.BehaviorSearch(policy, method=method, batch=10, seed=5, horizon=horizon)
    client_loop(env, search, 3, horizon)
    path = tmp_path / "search.json"
    search.save(path)
    loaded = bps.BehaviorSearch.load(path)
    client_loop(env, search, 1, horizon)
    client_loop(env, loaded, 1, horizon)
    told = search.estimate()
    for key in ["estimate", "std_error", "ci95", "n_trajectories", "diagnostics", "iterations", "model"]:
        assert told[key] == ran[key], key
        assert loaded.estimate()[key] == ran[key], key
    assert told["model"] == "maximum-likelihood"
    # The model was used: every batch after the first has its held-out R².
    assert all(r["model_r_squared"] is not None for r in told["iterations"][1:])


def test_dr_needs_a_table_and_a_horizon():
    with pytest.raises(ValueError, match="takes a SoftmaxTable"):
        bps.BehaviorSearch(bps.GaussianMlp(2, 1, hidden=[4], seed=3), method="dr-bpg", horizon=5)
    with pytest.raises(ValueError, match="needs horizon"):
        bps.BehaviorSearch(bps.SoftmaxTable(np.zeros((5, 2))), method="dr")
    # A model too large to hold is an error, not an allocation that aborts the interpreter.
    with pytest.raises(bps.BpsError, match="shorter horizon"):
        bps.BehaviorSearch(bps.SoftmaxTable(np.zeros((5, 2))), method="dr", horizon=10**12)


def test_ask_tell_over_seeds_is_unbiased_with_the_clients_own_generator():
    """A two-step problem: from state 0 either action pays 1 or 3 (mean 2 under the uniform
    πe) and moves to state 1 or 2 with probability 1/2; state 1 pays 0 or 2 (mean 1), state 2
    pays 4 or 0 (mean 2); so ρ(πe) = 2 + (1 + 2)/2 = 3.5."""

    class TwoStep(gym.Env):
        observation_space = gym.spaces.Discrete(3)
        action_space = gym.spaces.Discrete(2)

        def reset(self, seed=None, options=None):
            super().reset(seed=seed)
            self.state = 0
            return 0, {}

        def step(self, action):
            if self.state == 0:
                self.state = 1 + int(self.np_random.random() < 0.5)
                return self.state, [1.0, 3.0][action], False, False, {}
            reward = [[0.0, 2.0], [4.0, 0.0]][self.state - 1][action]
            return self.state, reward, True, False, {}

    env = TwoStep()
    for method in ["mc", "bpg"]:
        estimates = []
        for seed in range(150):
            rng = np.random.default_rng(seed)
            search = bps.BehaviorSearch(bps.SoftmaxTable(np.zeros((3, 2))), method=method, batch=10, seed=seed, horizon=2)
            for _ in range(3):
                behavior = search.behavior()
                batch = []
                for _ in range(10):
                    obs, _ = env.reset(seed=int(rng.integers(2**31)))
                    steps, done = [], False
                    while not done:
                        action = int(rng.choice(2, p=behavior.probs(obs)))
                        next_obs, reward, done, _, _ = env.step(action)
                        steps.append({"state": obs, "action": action, "reward": reward,
                                      "behavior_log_prob": behavior.log_prob(obs, action)})
                        obs = next_obs
                    batch.append({"steps": steps, "terminated": True})
                search.tell(batch)
            estimates.append(search.estimate()["estimate"])
        mean, sd = np.mean(estimates), np.std(estimates, ddof=1)
        z = (mean - 3.5) / (sd / math.sqrt(len(estimates)))
        # Two-sided z-test at level 6e-5 (|z| < 4): fails only if the estimate is biased.
        assert abs(z) < 4.0, (method, mean, sd, z)


def corridor_search():
    search = bps.BehaviorSearch(bps.SoftmaxTable(np.zeros((5, 2))), method="bpg", batch=10, seed=2, horizon=12)
    client_loop(Corridor(), search, 2, 12)
    return search


def next_batch(search):
    """The next batch, as client_loop would run it, without telling it."""
    behavior, env, batch = search.behavior(), Corridor(), []
    for j in range(search.batch):
        generator = search.generator(j)
        obs, _ = env.reset(seed=generator.reset_seed())
        steps = []
        for _ in range(12):
            action, log_prob = behavior.sample(obs, generator)
            next_obs, reward, terminated, _, _ = env.step(action)
            steps.append({"state": obs, "action": action, "reward": reward, "behavior_log_prob": log_prob})
            obs = next_obs
            if terminated:
                break
        batch.append({"steps": steps, "terminated": terminated})
    return batch


def test_bad_batches_are_refused_and_leave_the_search_unchanged(tmp_path):
    search = corridor_search()
    before = search.estimate()
    batch = next_batch(search)
    changed = [dict(t, steps=[dict(s) for s in t["steps"]]) for t in batch]
    changed[3]["steps"][1]["behavior_log_prob"] += 1e-6
    with pytest.raises(bps.BpsError, match="trajectory 3, step 1.*another policy"):
        search.tell(changed)
    with pytest.raises(bps.BpsError, match="exactly the batch size, 10"):
        search.tell(batch[:9])
    with pytest.raises(bps.BpsError, match="no trajectories"):
        search.tell([])
    after = search.estimate()
    assert np.array_equal(after.pop("behavior").get_params(), before.pop("behavior").get_params())
    assert after == before
    assert search.n_batches == 2
    search.tell(batch)
    with pytest.raises(bps.BpsError, match="batch 2 again"):
        search.tell(batch)
    assert search.n_batches == 3


def test_save_and_load_resume_the_same_search_and_refuse_a_damaged_file(tmp_path):
    search = corridor_search()
    path = tmp_path / "search.json"
    search.save(path)
    loaded = bps.BehaviorSearch.load(path)
    batch = next_batch(search)
    assert search.tell(batch) == loaded.tell(batch)
    assert search.estimate()["estimate"] == loaded.estimate()["estimate"]
    text = path.read_text()
    path.write_text(text.replace('\\"reward\\":-1.0', '\\"reward\\":-2.0', 1))
    with pytest.raises(bps.BpsError, match="checksum mismatch"):
        bps.BehaviorSearch.load(path)
    path.write_text(text[: len(text) // 2])
    with pytest.raises(bps.BpsError, match="truncated or corrupt"):
        bps.BehaviorSearch.load(path)


def test_methods_that_need_a_simulator_are_refused():
    with pytest.raises(ValueError, match="not available in ask/tell"):
        bps.BehaviorSearch(bps.SoftmaxTable(np.zeros((5, 2))), method="oracle-cem")
    with pytest.raises(bps.BpsError, match="batch_size"):
        bps.BehaviorSearch(bps.SoftmaxTable(np.zeros((5, 2))), batch=1)


def test_the_readme_ask_tell_examples_run(tmp_path):
    from conftest import ROOT
    from test_readme import python_block, run

    lines = run(python_block(ROOT / "README.md", "Your own system: ask/tell"), tmp_path)
    estimate, lo, hi, reliable = lines[0].replace("[", " ").replace("]", " ").replace(",", " ").split()
    # The corridor's value by dynamic programming: −E[min(T, 10)], T the steps to reach cell 4
    # moving right with probability e/(1+e).
    p = math.e / (1 + math.e)
    value = [0.0] * 5  # value[c]: expected return from cell c with t steps left
    for _ in range(10):
        value = [0.0 if c == 4 else -1.0 + p * value[min(c + 1, 4)] + (1 - p) * value[max(c - 1, 0)]
                 for c in range(5)]
    truth = value[0]
    # 500 trajectories; the interval's half-width is about 0.16: 4 half-widths is far outside
    # what chance gives (normal approximation, level < 1e-4).
    half_width = (float(hi) - float(lo)) / 2
    assert abs(float(estimate) - truth) < 4 * half_width, (estimate, truth)
    assert reliable == "True"
    pytest.importorskip("gymnasium")
    block = python_block(ROOT / "crates" / "bps-py" / "README.md", "Your own system: ask/tell")
    assert run(block, tmp_path)[0].startswith("True ")


def test_a_batch_told_as_columns_is_the_batch_told_as_dicts():
    a, b = corridor_search(), corridor_search()
    batch = next_batch(a)
    rows = [(j, s) for j, t in enumerate(batch) for s in t["steps"]]
    columns = {
        "episode": np.array([j for j, _ in rows]),
        "state": np.array([s["state"] for _, s in rows]),
        "action": np.array([s["action"] for _, s in rows]),
        "reward": np.array([s["reward"] for _, s in rows]),
        "behavior_log_prob": np.array([s["behavior_log_prob"] for _, s in rows]),
    }
    assert a.tell(batch) == b.tell(columns)
    assert np.array_equal(a.behavior().parameters, b.behavior().parameters)
