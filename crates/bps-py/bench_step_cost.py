"""What one step of a Python environment costs through bps.search, and the binding's own share
of it: python bench_step_cost.py [REPEATS] (needs gymnasium). Not a test: the README and
docs/PERFORMANCE.md quote its output.

Each case times bps.search (Monte Carlo, one batch) and, right after it, a plain Python loop that
makes the same calls to the same environment (a reset per episode, a step per step, a fresh
action array per step as bps passes one); the difference per step is the binding's share
(bps's Rust side included: the policy's sampling, the trajectory's recording, the estimate).
The two alternate REPEATS times (default 5) so that a loaded machine slows both alike; the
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
    t = time.perf_counter()
    r = bps.search(env, policy, method="mc", iterations=1, batch=batch, horizon=horizon)
    return time.perf_counter() - t, r["n_steps"]


def loop_time(env, make_action, batch, horizon):
    """The same calls from Python: reset(seed=...) per episode, step(action) per step."""
    t = time.perf_counter()
    for episode in range(batch):
        env.reset(seed=episode)
        for _ in range(horizon):
            env.step(make_action())
    return time.perf_counter() - t


def compare(name, env, policy, make_action, batch, horizon):
    through_bps, alone = [], []
    for _ in range(REPEATS):
        dt, steps = bps_time(env, policy, batch, horizon)
        through_bps.append(dt / steps * 1e6)
        alone.append(loop_time(env, make_action, batch, horizon) / (batch * horizon) * 1e6)
    share = [b - a for b, a in zip(through_bps, alone)]
    print(f"{name:<28} bps.search {statistics.median(through_bps):6.2f} us/step   "
          f"Python loop {statistics.median(alone):6.2f} us/step   "
          f"binding's share {statistics.median(share):5.2f} us/step "
          f"(range {min(share):.2f} to {max(share):.2f}, {REPEATS} pairs)")


table = bps.SoftmaxTable(np.zeros((1, 4)))
mlp = bps.GaussianMlp(3, 1, hidden=[8])
compare("integer env, SoftmaxTable", Constant(), table, lambda: 0, 1000, 200)
compare("float env, GaussianMlp", ConstantVec(), mlp, lambda: np.array([0.0]), 1000, 200)

import gymnasium  # noqa: E402

pendulum = gymnasium.make("Pendulum-v1")
compare("Pendulum-v1, GaussianMlp", pendulum, mlp, lambda: np.array([0.0]), 100, 200)

# A vector environment of 8 copies: one step call advances 8 trajectories.
copies = 8
vector = gymnasium.make_vec("Pendulum-v1", num_envs=copies, vectorization_mode="sync")
single_rate, vector_rate, vector_alone = [], [], []
for _ in range(REPEATS):
    dt, steps = bps_time(pendulum, mlp, 64, 200)
    single_rate.append(steps / dt)
    dt, steps = bps_time(vector, mlp, 64, 200)
    vector_rate.append(steps / dt)
    t = time.perf_counter()
    for episode in range(64 // copies):
        vector.reset(seed=list(range(copies)))
        for _ in range(200):
            vector.step(np.zeros((copies, 1)))
    vector_alone.append(64 * 200 / (time.perf_counter() - t))
print(f"Pendulum-v1 through bps.search: single env {statistics.median(single_rate):8.0f} "
      f"steps/s, SyncVectorEnv of {copies} {statistics.median(vector_rate):8.0f} steps/s "
      f"(its step calls alone from Python: {statistics.median(vector_alone):8.0f} steps/s)")
