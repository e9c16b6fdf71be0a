"""The binding's share of a Python environment's step in instructions, which a loaded machine
does not change: python callgrind_step_cost.py (needs valgrind and gymnasium; about two
minutes). Not a test: docs/PERFORMANCE.md quotes its output.

Each case runs under `valgrind --tool=callgrind` at two batch sizes, through bps.search (Monte
Carlo) and as the plain Python loop of bench_step_cost.py; the difference of the total
instruction counts over the difference of the steps is the cost of one step without the start-up
(imports, the module's set-up), and the binding's share is bps.search's minus the loop's."""
import os
import re
import subprocess
import sys
import tempfile
import warnings

CASES = {"integer env": (100, 300, 200), "float env": (100, 300, 200), "Pendulum-v1": (5, 25, 200)}


def run_case(case, how, episodes):
    """The body run under valgrind: `case` through bps.search or the loop, `episodes` x 200."""
    warnings.filterwarnings("ignore")
    import numpy as np

    import bps

    class Constant:
        def reset(self, *, seed=None):
            return 0, {}

        def step(self, action):
            return 0, 0.0, False, False, {}

    class ConstantVec:
        def __init__(self):
            self.o = np.zeros(3)

        def reset(self, *, seed=None):
            return self.o, {}

        def step(self, action):
            return self.o, 0.0, False, False, {}

    if case == "integer env":
        env, policy, action = Constant(), bps.SoftmaxTable(np.zeros((1, 4))), lambda: 0
    elif case == "float env":
        env, policy, action = ConstantVec(), bps.GaussianMlp(3, 1, hidden=[8]), lambda: np.array([0.0])
    else:
        import gymnasium

        env, policy = gymnasium.make("Pendulum-v1"), bps.GaussianMlp(3, 1, hidden=[8])
        action = lambda: np.array([0.0])  # noqa: E731
    if how == "bps":
        bps.search(env, policy, method="mc", iterations=1, batch=episodes, horizon=200)
    else:
        for episode in range(episodes):
            env.reset(seed=episode)
            for _ in range(200):
                env.step(action())


def instructions(case, how, episodes):
    with tempfile.NamedTemporaryFile(suffix=".out") as out:
        done = subprocess.run(
            ["valgrind", "--tool=callgrind", f"--callgrind-out-file={out.name}", sys.executable,
             __file__, case, how, str(episodes)],
            capture_output=True, text=True, check=True,
            # A fixed hash seed: dict and set layouts, and so the counts, repeat from run to run.
            env={**os.environ, "PYTHONHASHSEED": "0"},
        )
    return int(re.search(r"Collected : (\d+)", done.stderr).group(1))


if __name__ == "__main__":
    if len(sys.argv) == 4:
        run_case(sys.argv[1], sys.argv[2], int(sys.argv[3]))
        sys.exit(0)
    for case, (small, large, horizon) in CASES.items():
        per_step = {}
        for how in ("bps", "loop"):
            steps = (large - small) * horizon
            per_step[how] = (instructions(case, how, large) - instructions(case, how, small)) / steps
        print(f"{case:<12} bps.search {per_step['bps']:8.0f} instructions/step, Python loop "
              f"{per_step['loop']:8.0f}, binding's share {per_step['bps'] - per_step['loop']:6.0f}")
