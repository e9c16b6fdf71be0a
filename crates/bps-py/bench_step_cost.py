"""What one step of a Python environment costs through bps.search: python bench_step_cost.py
(needs gymnasium). Not a test: the README quotes its output."""
import time, bps, numpy as np
class Constant:
    """The cheapest environment: one Python call per step that does nothing."""
    def reset(self, *, seed=None): return 0, {}
    def step(self, action): return 0, 0.0, False, False, {}
class ConstantVec:
    def __init__(self): self.o = np.zeros(3)
    def reset(self, *, seed=None): return self.o, {}
    def step(self, action): return self.o, 0.0, False, False, {}
table = bps.SoftmaxTable(np.zeros((1, 4)))
mlp = bps.GaussianMlp(3, 1, hidden=[8])
for name, env, pol in [("table", Constant(), table), ("mlp", ConstantVec(), mlp)]:
    for _ in range(2):
        t = time.perf_counter(); r = bps.search(env, pol, method="mc", iterations=1, batch=1000, horizon=200); dt = time.perf_counter() - t
    # Rust alone: the built-in gridworld's steps for comparison are far below a microsecond.
    print(name, f"{dt / r['n_steps'] * 1e6:.2f} us per step over {r['n_steps']} steps")
import gymnasium, warnings
warnings.filterwarnings("ignore")
env = gymnasium.make("Pendulum-v1")
t = time.perf_counter(); r = bps.search(env, mlp, method="mc", iterations=1, batch=200, horizon=200); dt = time.perf_counter() - t
env.reset(seed=0); a = np.zeros(1, dtype=np.float32)
t2 = time.perf_counter()
for _ in range(40000): env.step(a)
dt2 = time.perf_counter() - t2
print(f"pendulum via bps: {dt / r['n_steps'] * 1e6:.2f} us per step; env.step alone from a Python loop: {dt2 / 40000 * 1e6:.2f} us")
