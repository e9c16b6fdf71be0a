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
