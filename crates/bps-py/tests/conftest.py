"""Shared helpers: the `bps` command line to compare with, and a pure-Python gridworld."""

import json
import os
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[3]
LOGS = ROOT / "data" / "examples" / "logs.jsonl"


def bps_command():
    """The installed `bps` binary: $BPS_BIN (set by .ci/run), else `bps` on the PATH."""
    command = os.environ.get("BPS_BIN") or shutil.which("bps")
    if command is None:
        pytest.skip("no bps binary: set BPS_BIN or install crates/bps-cli")
    return command


def run_cli(*args):
    """Runs the command line; returns (exit code, stdout, stderr)."""
    done = subprocess.run([bps_command(), *args], capture_output=True, text=True)
    return done.returncode, done.stdout, done.stderr


def cli_json(*args):
    code, out, err = run_cli(*args, "--json")
    assert code == 0, err
    return json.loads(out)


class PyGridworld:
    """The deterministic 4x4 gridworld of ope-envs (crates/ope-envs/src/gridworld.rs) in plain
    Python with gymnasium's API: state x + 4y, start (0, 0), terminal (3, 3) paying +10, -10 for
    entering (1, 1), +1 for (1, 3), -1 elsewhere; actions north (y+1), south, west, east; a move
    into a wall stays and pays the cell's reward again."""

    WIDTH = HEIGHT = 4
    TERMINAL = (3, 3)
    REWARDS = {(1, 1): -10.0, (1, 3): 1.0, (3, 3): 10.0}

    def __init__(self):
        self.cell = (0, 0)
        self.seeds = []

    def reset(self, *, seed=None, options=None):
        self.seeds.append(seed)
        self.cell = (0, 0)
        return 0, {}

    def step(self, action):
        x, y = self.cell
        if action == 0 and y + 1 < self.HEIGHT:
            y += 1
        elif action == 1 and y > 0:
            y -= 1
        elif action == 2 and x > 0:
            x -= 1
        elif action == 3 and x + 1 < self.WIDTH:
            x += 1
        self.cell = (x, y)
        reward = self.REWARDS.get(self.cell, -1.0)
        return x + self.WIDTH * y, reward, self.cell == self.TERMINAL, False, {}
