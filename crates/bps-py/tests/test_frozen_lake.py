"""A new user's table: gymnasium's FrozenLake-v1 (slippery, rewards 0 and 1) with πe =
softmax(Q*/0.05), searched by bps.search with the defaults. The default rule (natural, with
the scale-free automatic radius) moves the behavior policy at once; plain descent at the step
size of the paper's rewards (α = 1e-4, the tables' old default) does not. Its estimates stay
unbiased: the mean over three seeds lies within 4.5 combined standard errors of ρ (two-sided
p ≈ 7e-6; fixed seeds), ρ by dynamic programming on env.unwrapped.P.

That the moved behavior lowers the MSE (to about 0.97 of MC's: SPEC §3.4, frozen_lake.py)
takes about 10⁴ trajectories to resolve, too many for a test of seconds; the Rust test
crates/bps/tests/default_rule.rs checks it with the exact MSE oracle."""

import math
import sys

import pytest

gymnasium = pytest.importorskip("gymnasium")

import bps
from conftest import ROOT

sys.path.insert(0, str(ROOT / "crates" / "bps-py"))
from frozen_lake import optimal_action_values, value  # noqa: E402

Z = 4.5
SEEDS = (1, 2, 3)


@pytest.fixture(scope="module")
def setup():
    env = gymnasium.make("FrozenLake-v1")
    P = env.unwrapped.P
    n_states, n_actions = env.observation_space.n, env.action_space.n
    policy = bps.SoftmaxTable(optimal_action_values(P, n_states, n_actions, 0.99) / 0.05)
    probs = [policy.probs(s) for s in range(n_states)]
    import numpy as np

    rho = value(P, np.array(probs), env.spec.max_episode_steps)
    return env, policy, rho


def mean_step_kl(result):
    steps = [r["kl_step"] for r in result["iterations"]]
    return sum(steps) / len(steps)


def test_the_issues_evaluation_policy(setup):
    # The issue's user reported ρ = 0.307 for this πe.
    _, _, rho = setup
    assert abs(rho - 0.307) < 5e-4


def test_the_default_moves_on_frozen_lake_and_stays_unbiased(setup):
    env, policy, rho = setup
    runs = [bps.search(env, policy, method="bpg", iterations=10, batch=100, seed=seed) for seed in SEEDS]
    for run in runs:
        assert run["update"]["rule"] == "natural"
        assert run["update"]["radius"] == {"kind": "automatic", "kappa": 0.005}
        assert run["diagnostics"]["reliable"]
        # Every step has a radius of about κ·Var/(2·E[IS²]·T̄) ≈ 0.005·0.7/(2·T̄), 1e-5 to 1e-4
        # for FrozenLake's episodes of tens of steps: 1e-6 is far below any of them.
        assert mean_step_kl(run) > 1e-6
        # Off-policy data: the weights are no longer all 1.
        assert run["iterations"][-1]["effective_sample_size"] < 100 - 1e-3
    mean = sum(r["estimate"] for r in runs) / len(runs)
    se = math.sqrt(sum(r["std_error"] ** 2 for r in runs)) / len(runs)
    assert abs(mean - rho) < Z * se


def test_the_old_default_step_size_does_not_move(setup):
    # α = 1e-4 on rewards of 0 and 1: steps of KL about 1e-11, the behavior policy stays at πe.
    env, policy, _ = setup
    run = bps.search(env, policy, method="bpg", iterations=10, batch=100, seed=SEEDS[0],
                     update="sgd", step_size=1e-4)
    assert mean_step_kl(run) < 1e-9
