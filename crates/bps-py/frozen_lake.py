"""BPG on gymnasium's FrozenLake-v1 as a new user runs it: python frozen_lake.py [SEEDS]
(needs gymnasium). Not a test: SPEC §3.4 quotes its output.

πe = softmax(Q*/0.05), Q* by value iteration with discount 0.99 on env.unwrapped.P; its value
over gymnasium's 100-step episodes is ρ = 0.307. Each update rule runs SEEDS seeds (default 12)
× 40 iterations × 100 trajectories, beside Monte Carlo on the same seeds, and prints the
per-trajectory MSE / MC with a 95% interval (delta method on the log-ratio over paired seeds,
as cargo xtask reproduce does; SPEC §7.6)."""
import math
import sys
import warnings

import bps
import gymnasium
import numpy as np

warnings.filterwarnings("ignore")


def optimal_action_values(P, n_states, n_actions, gamma):
    """Q* of gymnasium's transition table P[s][a] = [(probability, next, reward, done), ...]."""
    v = np.zeros(n_states)
    while True:
        q = np.array([[sum(p * (r + (0.0 if done else gamma * v[s2])) for p, s2, r, done in P[s][a])
                       for a in range(n_actions)] for s in range(n_states)])
        change = np.max(np.abs(q.max(axis=1) - v))
        v = q.max(axis=1)
        if change < 1e-13:
            return q


def value(P, table, horizon):
    """ρ(πe) over `horizon` steps, undiscounted, from state 0, by dynamic programming."""
    n_states, n_actions = table.shape
    v = np.zeros(n_states)
    for _ in range(horizon):
        q = np.array([[sum(p * (r + (0.0 if done else v[s2])) for p, s2, r, done in P[s][a])
                       for a in range(n_actions)] for s in range(n_states)])
        v = (table * q).sum(axis=1)
    return v[0]


def per_trajectory_squared_error(result, rho):
    """(1/N) Σ_h (OPE_h − ρ)² from each batch's mean and uncentered variance."""
    total, previous = 0.0, 0
    for record in result["iterations"]:
        k = record["n_trajectories"] - previous
        previous = record["n_trajectories"]
        total += k * (record["uncentered_variance"] - 2 * rho * record["batch_mean"] + rho * rho)
    return total / previous


def ratio_interval(a, b):
    """mean(a)/mean(b) with the delta method's 95% interval on the log-ratio (paired)."""
    a, b = np.asarray(a), np.asarray(b)
    n = len(a)
    ma, mb = a.mean(), b.mean()
    var = (a.var(ddof=1) / ma**2 + b.var(ddof=1) / mb**2
           - 2 * np.cov(a, b)[0, 1] / (ma * mb)) / n
    half = 1.96 * math.sqrt(max(var, 0.0))
    r = ma / mb
    return r, r * math.exp(-half), r * math.exp(half)


def main():
    seeds = int(sys.argv[1]) if len(sys.argv) > 1 else 12
    env = gymnasium.make("FrozenLake-v1")
    P = env.unwrapped.P
    n_states, n_actions = env.observation_space.n, env.action_space.n
    theta = optimal_action_values(P, n_states, n_actions, 0.99) / 0.05
    policy = bps.SoftmaxTable(theta)
    probs = np.array([policy.probs(s) for s in range(n_states)])
    rho = value(P, probs, env.spec.max_episode_steps)
    print(f"rho = {rho:.6f}; MC's per-trajectory MSE rho(1 - rho) = {rho * (1 - rho):.6f}")
    rules = [
        ("default", {}),
        ("sgd, step_size=1e-4", {"update": "sgd", "step_size": 1e-4}),
        ("sgd, step_size=0.1", {"update": "sgd", "step_size": 0.1}),
        ("sgd, step_size=1", {"update": "sgd", "step_size": 1.0}),
        ("natural, kappa=0.01", {"kappa": 0.01}),
    ]
    mc = [per_trajectory_squared_error(
        bps.search(env, policy, method="mc", iterations=40, batch=100, seed=seed), rho)
        for seed in range(seeds)]
    for name, flags in rules:
        runs = [bps.search(env, policy, method="bpg", iterations=40, batch=100, seed=seed,
                           **flags) for seed in range(seeds)]
        errors = [per_trajectory_squared_error(r, rho) for r in runs]
        r, lo, hi = ratio_interval(errors, mc)
        flagged = sum(not r["diagnostics"]["reliable"] for r in runs)
        rule = runs[0]["update"]
        rule = (f"natural(κ={rule['radius']['kappa']})" if rule["rule"] == "natural"
                else f"sgd(α={rule['step_size']:g})")
        print(f"{name:22} {rule:18} per-trajectory MSE / MC {r:.3f} [{lo:.3f}, {hi:.3f}], "
              f"{flagged} of {seeds} flagged")


if __name__ == "__main__":
    main()
