"""The README's Python example runs as written (from the checkout's root, as a user would)."""

import os
import re
import subprocess
import sys

from conftest import ROOT


def test_the_readme_python_example_runs(tmp_path):
    readme = (ROOT / "README.md").read_text()
    section = readme.split("\n## Python\n", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```python\n(.*?)```", section, re.S)
    assert len(blocks) == 1
    script = tmp_path / "example.py"
    script.write_text(blocks[0])
    done = subprocess.run([sys.executable, str(script)], cwd=ROOT, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    assert lines[0].startswith("{'estimator': 'pdis'")
    # The corridor's value is 1 whenever the policy reaches cell 4 within 10 steps.
    estimate = float(lines[1].split()[0])
    assert 0.0 < estimate <= 1.5


def test_the_python_readme_example_runs(tmp_path):
    """crates/bps-py/README.md's FrozenLake example prints the issue's 0.941 and 0.942."""
    import pytest

    pytest.importorskip("gymnasium")
    readme = (ROOT / "crates" / "bps-py" / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", readme, re.S)
    assert len(blocks) == 1
    script = tmp_path / "design.py"
    script.write_text(blocks[0])
    done = subprocess.run([sys.executable, str(script)], cwd=ROOT, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    design, stationary = (float(x) for x in lines[0].split())
    assert (round(design, 3), round(stationary, 3)) == (0.941, 0.942)
    # exact_mse of the behavior returned: 0.941 of MC's ρ(1 − ρ), ρ = 0.307.
    assert float(lines[1]) == pytest.approx(design * 0.307 * (1 - 0.307), rel=2e-3)
