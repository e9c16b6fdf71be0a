"""A pure-Python copy of the 4x4 gridworld agrees with the built-in one within Monte Carlo
error, for MC and BPG. Each check is a z-test at |z| < 4.5 (two-sided p ≈ 7e-6), with fixed
seeds, against ρ(π1) computed exactly by dynamic programming (bps.exact_mse)."""

import math

import pytest

import bps
from conftest import PyGridworld

Z = 4.5


@pytest.fixture(scope="module")
def pi1():
    return bps.load_policy("pi1", domain="gridworld")


@pytest.fixture(scope="module")
def truth(pi1):
    return bps.exact_mse("gridworld", pi1, pi1)["value"]


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_monte_carlo_on_the_python_gridworld_finds_the_exact_value(pi1, truth, seed):
    result = bps.search(PyGridworld(), pi1, method="mc", iterations=1, batch=2000, seed=seed, horizon=100)
    assert result["n_trajectories"] == 2000
    assert abs(result["estimate"] - truth) < Z * result["std_error"]


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_bpg_on_the_python_gridworld_agrees_with_the_built_in_one(pi1, truth, seed):
    python = bps.search(PyGridworld(), pi1, method="bpg", iterations=10, batch=100, seed=seed, horizon=100)
    built_in = bps.search("gridworld", pi1, method="bpg", iterations=10, batch=100, seed=seed)
    assert python.keys() == built_in.keys()
    assert python["update"] == built_in["update"]
    assert python["n_trajectories"] == built_in["n_trajectories"] == 1000
    for run in (python, built_in):
        assert abs(run["estimate"] - truth) < Z * run["std_error"]
    spread = math.hypot(python["std_error"], built_in["std_error"])
    assert abs(python["estimate"] - built_in["estimate"]) < Z * spread


def test_the_interval_arguments_of_search_equal_the_command_line_flags():
    from conftest import cli_json

    args = ["--domain", "gridworld", "--policy", "pi1", "--iterations", "3", "--batch", "20"]
    for method, ci in [("bpg", "t"), ("mc", "betting")]:
        expected = cli_json("bpg", *args, "--method", method, "--ci", ci, "--lower-bound", "0.9")
        result = bps.search("gridworld", "pi1", method=method, iterations=3, batch=20, ci=ci, lower_bound=0.9)
        # The command line writes the behavior to --out instead.
        assert isinstance(result.pop("behavior"), bps.SoftmaxTable)
        assert result == expected
        assert result["ci_method"] == ci and result["lower_bound"]["level"] == 0.9
    with pytest.raises(bps.BpsError, match="ci= bernstein needs bounds"):
        bps.search("gridworld", "pi1", iterations=2, batch=20, ci="bernstein")


def test_a_python_run_is_deterministic_for_its_seed_and_seeds_each_reset(pi1):
    records = []
    env = PyGridworld()
    first = bps.search(env, pi1, iterations=3, batch=20, seed=7, horizon=100, callback=records.append)
    again = bps.search(PyGridworld(), pi1, iterations=3, batch=20, seed=7, horizon=100)
    other = bps.search(PyGridworld(), pi1, iterations=3, batch=20, seed=8, horizon=100)
    assert first == again
    assert first["estimate"] != other["estimate"]
    assert records == first["iterations"]
    assert len(env.seeds) == 60 and len(set(env.seeds)) == 60
    assert all(isinstance(s, int) and s >= 0 for s in env.seeds)


def test_horizon_caps_the_episodes(pi1):
    # Two moves from (0, 0) never reach the terminal cell (6 moves away): each pays -1, or -10
    # for entering (1, 1), so every return is -2 or -11.
    result = bps.search(PyGridworld(), pi1, method="mc", iterations=1, batch=50, horizon=2)
    assert result["n_steps"] == 100
    assert -11.0 <= result["estimate"] <= -2.0
