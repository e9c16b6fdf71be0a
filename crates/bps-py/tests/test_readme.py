"""The READMEs' Python examples run as written (from the checkout's root, as a user would)."""

import math
import re
import subprocess
import sys

import pytest

from conftest import ROOT


def python_block(readme, heading=None):
    """The one ```python block of a README, or of its section under `heading`."""
    text = readme.read_text()
    if heading is not None:
        text = text.split(f"\n## {heading}\n", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```python\n(.*?)```", text, re.S)
    assert len(blocks) == 1
    return blocks[0]


def run(block, tmp_path):
    script = tmp_path / "example.py"
    script.write_text(block)
    done = subprocess.run([sys.executable, str(script)], cwd=ROOT, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    return done.stdout.splitlines()


def test_the_workspace_readme_python_example_runs(tmp_path):
    lines = run(python_block(ROOT / "README.md", "Install"), tmp_path)
    estimate, lo, hi, reliable = lines[0].replace("[", " ").replace("]", " ").replace(",", " ").split()
    # ρ(π1) = 10.870021 by dynamic programming; 50 × 100 trajectories of the default BPG.
    assert float(lo) < float(estimate) < float(hi)
    assert abs(float(estimate) - 10.870021) < 1.0
    assert reliable == "True"


def test_the_python_readme_environment_example_runs(tmp_path):
    block = python_block(ROOT / "crates" / "bps-py" / "README.md",
                         "Evaluating a policy in your own environment")
    lines = run(block, tmp_path)
    assert lines[0].startswith("{'estimator': 'pdis'")
    # The corridor's value is 1 whenever the policy reaches cell 4 within 10 steps.
    estimate = float(lines[1].split()[0])
    assert 0.0 < estimate <= 1.5


def test_the_python_readme_frozen_lake_example_runs(tmp_path):
    """crates/bps-py/README.md's FrozenLake example prints the issue's 0.941 and 0.942."""
    pytest.importorskip("gymnasium")
    block = python_block(ROOT / "crates" / "bps-py" / "README.md",
                         "A tabular MDP of your own, and the best behavior policy for it")
    lines = run(block, tmp_path)
    design, stationary = (float(x) for x in lines[0].split())
    assert (round(design, 3), round(stationary, 3)) == (0.941, 0.942)
    # exact_mse of the behavior returned: 0.941 of MC's ρ(1 − ρ), ρ = 0.307.
    assert float(lines[1]) == pytest.approx(design * 0.307 * (1 - 0.307), rel=2e-3)


def test_the_python_readme_vector_environment_example_runs(tmp_path):
    """crates/bps-py/README.md's vector environment example: 2 batches of 128 Pendulum-v1
    episodes of 200 steps, each reward in [−(π² + 0.1·8² + 0.001·2²), 0] = [−16.27, 0]."""
    pytest.importorskip("gymnasium")
    block = python_block(ROOT / "crates" / "bps-py" / "README.md", "Vector environments")
    n_steps, estimate = run(block, tmp_path)[0].split()
    assert int(n_steps) == 2 * 128 * 200
    assert -16.28 * 200 < float(estimate) < 0.0


def test_the_python_readme_cartpole_example_runs(tmp_path):
    pytest.importorskip("gymnasium")
    block = python_block(ROOT / "crates" / "bps-py" / "README.md",
                         "Discrete actions from continuous observations: CartPole-v1")
    lines = run(block, tmp_path)
    left, right = (float(x) for x in lines[0].strip("[]").split())
    # logits (0, 3·0.05) = (0, 0.15): π(right) = 1 / (1 + e^−0.15), printed to 8 digits.
    assert right == pytest.approx(1 / (1 + math.exp(-0.15)), rel=1e-7)
    assert left + right == pytest.approx(1.0, rel=1e-7)
    # ρ ≈ 68.2 (crates/bps-py/cartpole.py); 500 trajectories give a standard error of about 2.
    assert abs(float(lines[1].split()[0]) - 68.2) < 15


def test_the_python_readme_columnar_example_runs(tmp_path):
    block = python_block(ROOT / "crates" / "bps-py" / "README.md", "Logged data as NumPy columns")
    estimate, n = run(block, tmp_path)[0].split()
    # PDIS by hand, ratios 1.6 (action 1) and 0.4 (action 0): episode 0: 1·1.6 + 0·(1.6·0.4)
    # = 1.6; episode 1: 2·1.6 = 3.2; episode 2: 0.5·1.6 + 0.5·1.6² + 1·1.6²·0.4 = 3.104.
    assert float(estimate) == pytest.approx((1.6 + 3.2 + 3.104) / 3, abs=1e-12)
    assert n == "3"
