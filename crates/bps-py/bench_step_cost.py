"""What one step of a Python environment costs through bps.search, and the binding's own share
of it: python bench_step_cost.py [REPEATS] (needs gymnasium). Not a test: the README and
docs/PERFORMANCE.md quote its output.

Each case times bps.search (Monte Carlo, one batch) and, right after it, a plain Python loop that
makes the same calls to the same environment (a reset per episode, a step per step, a fresh
action array per step as bps passes one); the difference per step is the binding's share
(bps's Rust side included: the policy's sampling, the trajectory's recording, the estimate).
The two alternate REPEATS times (default 5) and are timed in CPU time of the process (all its
threads: time.process_time), which a loaded machine inflates far less than wall-clock time; the
medians are printed."""
import statistics
import sys
import time
import warnings

import numpy as np

import bps

warnings.filterwarnings("ignore")
REPEATS = int(sys.argv[1]) if len(sys.argv) > 1 else 5


class Constant:
    """The cheapest environment: one Python call per step that does nothing."""

    def reset(self, *, seed=None):
        return 0, {}

    def step(self, action):
        return 0, 0.0, False, False, {}


class ConstantVec:
    """The cheapest environment with float observations (a NumPy array of 3)."""

    def __init__(self):
        self.o = np.zeros(3)

    def reset(self, *, seed=None):
        return self.o, {}

    def step(self, action):
        return self.o, 0.0, False, False, {}


def bps_time(env, policy, batch, horizon):
    t = time.process_time()
    r = bps.search(env, policy, method="mc", iterations=1, batch=batch, horizon=horizon)
    return time.process_time() - t, r["n_steps"]


def loop_time(env, make_action, batch, horizon):
    """The same calls from Python: reset(seed=...) per episode, step(action) per step."""
    t = time.process_time()
    for episode in range(batch):
        env.reset(seed=episode)
        for _ in range(horizon):
            env.step(make_action())
    return time.process_time() - t


def compare(name, env, policy, make_action, batch, horizon, pairs=REPEATS):
    through_bps, alone = [], []
    for _ in range(pairs):
        dt, steps = bps_time(env, policy, batch, horizon)
        through_bps.append(dt / steps * 1e6)
        alone.append(loop_time(env, make_action, batch, horizon) / (batch * horizon) * 1e6)
    share = [b - a for b, a in zip(through_bps, alone)]
    print(f"{name:<26} bps.search {statistics.median(through_bps):6.2f} us/step, "
          f"Python loop {statistics.median(alone):6.2f}; binding's share: median of "
          f"{pairs} pairs {statistics.median(share):5.2f} us/step (range {min(share):.2f} to "
          f"{max(share):.2f}), best against best {min(through_bps) - min(alone):5.2f}")


table = bps.SoftmaxTable(np.zeros((1, 4)))
mlp = bps.GaussianMlp(3, 1, hidden=[8])
compare("integer env, SoftmaxTable", Constant(), table, lambda: 0, 1000, 200)
compare("float env, GaussianMlp", ConstantVec(), mlp, lambda: np.array([0.0]), 1000, 200)

import gymnasium  # noqa: E402

pendulum = gymnasium.make("Pendulum-v1")
# Shorter timings, more pairs: Pendulum's own 10-25 us per step make the difference noisy.
compare("Pendulum-v1, GaussianMlp", pendulum, mlp, lambda: np.array([0.0]), 20, 200, 4 * REPEATS)



class PendulumVector(gymnasium.vector.VectorEnv):
    """Pendulum-v1's equations for n copies at once in NumPy arrays (what a vectorised simulator
    gains; gymnasium's own SyncVectorEnv steps its copies in a Python loop), 200-step episodes,
    next-step autoreset."""

    def __init__(self, n):
        self.num_envs = n
        self.single_observation_space = gymnasium.spaces.Box(-8.0, 8.0, (3,), np.float32)
        self.single_action_space = gymnasium.spaces.Box(-2.0, 2.0, (1,), np.float32)
        self.metadata = {"autoreset_mode": gymnasium.vector.AutoresetMode.NEXT_STEP}
        self.rng = np.random.default_rng(0)

    def _observations(self):
        return np.stack([np.cos(self.th), np.sin(self.th), self.thdot], axis=1).astype(np.float32)

    def reset(self, *, seed=None, options=None):
        self.rng = np.random.default_rng(seed)
        self.th = self.rng.uniform(-np.pi, np.pi, self.num_envs)
        self.thdot = self.rng.uniform(-1.0, 1.0, self.num_envs)
        self.t = np.zeros(self.num_envs, dtype=np.int64)
        self.done = np.zeros(self.num_envs, dtype=bool)
        return self._observations(), {}

    def step(self, actions):
        u = np.clip(np.asarray(actions, dtype=np.float64)[:, 0], -2.0, 2.0)
        th = ((self.th + np.pi) % (2 * np.pi)) - np.pi
        costs = th**2 + 0.1 * self.thdot**2 + 0.001 * u**2
        self.thdot = np.clip(self.thdot + (15.0 * np.sin(self.th) + 3.0 * u) * 0.05, -8.0, 8.0)
        self.th = self.th + self.thdot * 0.05
        self.t += 1
        # Next-step autoreset: a copy that ended on the last call starts a new episode.
        n = int(self.done.sum())
        if n:
            self.th[self.done] = self.rng.uniform(-np.pi, np.pi, n)
            self.thdot[self.done] = self.rng.uniform(-1.0, 1.0, n)
            self.t[self.done] = 0
            costs[self.done] = 0.0
        truncations = self.t >= 200
        self.done = truncations.copy()
        return self._observations(), -costs, np.zeros(self.num_envs, dtype=bool), truncations, {}


def steps_per_second(env, policy, batch):
    dt, steps = bps_time(env, policy, batch, 200)
    return steps / dt


# Vector environments of 8 copies beside the single environment, alternating, through bps.search.
copies = 8
categorical = bps.CategoricalMlp(4, 2, hidden=[8])
cases = [
    ("Pendulum-v1", pendulum, mlp),
    ("SyncVectorEnv of 8 Pendulum-v1", gymnasium.make_vec("Pendulum-v1", num_envs=copies,
                                                          vectorization_mode="sync"), mlp),
    ("CartPole-v1 (CategoricalMlp)", gymnasium.make("CartPole-v1"), categorical),
    # gymnasium's own NumPy CartPole for n copies (one reset seed for all).
    ("CartPoleVectorEnv of 8", gymnasium.make_vec("CartPole-v1", num_envs=copies,
                                                  vectorization_mode="vector_entry_point"),
     categorical),
    ("NumPy Pendulum, 8 copies", PendulumVector(copies), mlp),
]
rates = {case[0]: [] for case in cases}
shares = []
numpy_pendulum = cases[-1][1]
for _ in range(REPEATS):
    for name, env, policy in cases:
        # 8 chunks of 16 trajectories: one lock-step group of 8 copies twice per chunk.
        rates[name].append(steps_per_second(env, policy, 128))
    # The same step calls on the NumPy Pendulum from Python: 16 groups of 200 steps.
    t = time.process_time()
    for group in range(128 // copies):
        numpy_pendulum.reset(seed=list(range(copies)))
        for _ in range(200):
            numpy_pendulum.step(np.zeros((copies, 1)))
    alone = (time.process_time() - t) / (128 * 200)
    shares.append(1e6 / rates[cases[-1][0]][-1] - 1e6 * alone)
for name, _, _ in cases:
    print(f"{name:<32} {statistics.median(rates[name]):9.0f} env steps/s through bps.search "
          f"(median of {REPEATS})")
print(f"NumPy Pendulum, 8 copies: binding's share {statistics.median(shares):.2f} us per env step "
      f"(range {min(shares):.2f} to {max(shares):.2f}) against its step calls from a Python loop")
