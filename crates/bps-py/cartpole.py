"""gymnasium's CartPole-v1 with a categorical policy: a vectorised NumPy copy of its dynamics
for the Monte Carlo truth, the test's evaluation policy, and (run as a script) the measurement
of BPG's mean squared error against Monte Carlo's over seeds.

    python crates/bps-py/cartpole.py [--seeds 100] [--iterations 10] [--batch 100]

CartPole-v1 (gymnasium 1.x, classic_control/cartpole.py): Euler steps of τ = 0.02 s, reward 1
per step including the one that ends the episode, termination when |x| > 2.4 or
|θ| > 12°, truncation after 500 steps, the start state uniform on [−0.05, 0.05]⁴; the
policy sees the state rounded to float32, as the environment returns it.
"""

import argparse
import math
import time

import numpy as np

GRAVITY, MASSCART, MASSPOLE, LENGTH, FORCE_MAG, TAU = 9.8, 1.0, 0.1, 0.5, 10.0, 0.02
TOTAL_MASS = MASSPOLE + MASSCART
POLEMASS_LENGTH = MASSPOLE * LENGTH
THETA_THRESHOLD = 12 * 2 * math.pi / 360
X_THRESHOLD = 2.4
HORIZON = 500

# The evaluation policy: a linear softmax over the two pushes, logits = W·o + b with W of
# PyTorch's shape (out, in). Pushing right is likelier when the pole leans or turns right;
# episodes last about 68 steps (the uniform policy's about 22).
WEIGHT = np.array([[0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 3.0, 1.0]])
BIAS = np.zeros(2)


def state_dict():
    """The evaluation policy as the state dict of a one-layer PyTorch `nn.ModuleList`."""
    return {"layers.0.weight": WEIGHT, "layers.0.bias": BIAS}


def step(state, action):
    """CartPole-v1's Euler step on states of shape (4, n) and actions of shape (n,);
    returns the new states and which episodes terminated."""
    x, x_dot, theta, theta_dot = state
    force = np.where(action == 1, FORCE_MAG, -FORCE_MAG)
    costheta, sintheta = np.cos(theta), np.sin(theta)
    temp = (force + POLEMASS_LENGTH * np.square(theta_dot) * sintheta) / TOTAL_MASS
    thetaacc = (GRAVITY * sintheta - costheta * temp) / (
        LENGTH * (4.0 / 3.0 - MASSPOLE * np.square(costheta) / TOTAL_MASS)
    )
    xacc = temp - POLEMASS_LENGTH * thetaacc * costheta / TOTAL_MASS
    new = np.stack(
        (x + TAU * x_dot, x_dot + TAU * xacc, theta + TAU * theta_dot, theta_dot + TAU * thetaacc)
    )
    terminated = (
        (new[0] < -X_THRESHOLD)
        | (new[0] > X_THRESHOLD)
        | (new[2] < -THETA_THRESHOLD)
        | (new[2] > THETA_THRESHOLD)
    )
    return new, terminated


def push_right_probability(state):
    """π(push right|o) of the evaluation policy for states of shape (4, n): the logistic
    function of the difference of the two logits."""
    observation = state.astype(np.float32).astype(np.float64)
    logits = WEIGHT @ observation + BIAS[:, None]
    return 1.0 / (1.0 + np.exp(logits[0] - logits[1]))


def monte_carlo_returns(n_episodes, seed):
    """The returns (episode lengths) of n_episodes episodes of the evaluation policy, all
    stepped at once."""
    rng = np.random.default_rng(seed)
    state = rng.uniform(-0.05, 0.05, size=(4, n_episodes))
    returns = np.zeros(n_episodes)
    active = np.arange(n_episodes)
    for _ in range(HORIZON):
        push_right = rng.random(active.size) < push_right_probability(state)
        state, terminated = step(state, push_right.astype(np.int64))
        returns[active] += 1.0
        keep = ~terminated
        active, state = active[keep], state[:, keep]
        if active.size == 0:
            break
    return returns


def main():
    import gymnasium

    import bps

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=100)
    parser.add_argument("--iterations", type=int, default=10)
    parser.add_argument("--batch", type=int, default=100)
    parser.add_argument("--truth-episodes", type=int, default=1_000_000)
    args = parser.parse_args()
    returns = monte_carlo_returns(args.truth_episodes, seed=2024)
    rho = returns.mean()
    print(f"ρ = {rho:.4f} ± {returns.std() / math.sqrt(returns.size):.4f} "
          f"({returns.size} episodes; per-episode variance {returns.var():.1f})")
    env = gymnasium.make("CartPole-v1")
    policy = bps.CategoricalMlp.from_state_dict(state_dict())
    errors = {}
    for method in ("mc", "bpg"):
        start = time.time()
        estimates = np.array([
            bps.search(env, policy, method=method, iterations=args.iterations,
                       batch=args.batch, seed=seed)["estimate"]
            for seed in range(args.seeds)
        ])
        errors[method] = (estimates - rho) ** 2
        n = args.iterations * args.batch
        print(f"{method}: mean {estimates.mean():.3f}, per-trajectory MSE "
              f"{n * errors[method].mean():.1f} ({time.time() - start:.0f} s)")
    # The ratio of mean squared errors with a 95% percentile bootstrap over seeds (pairs
    # resampled together: the same seeds in both columns).
    ratio = errors["bpg"].mean() / errors["mc"].mean()
    rng = np.random.default_rng(0)
    draws = rng.integers(0, args.seeds, size=(10_000, args.seeds))
    boot = errors["bpg"][draws].mean(axis=1) / errors["mc"][draws].mean(axis=1)
    low, high = np.percentile(boot, [2.5, 97.5])
    print(f"MSE(BPG) / MSE(MC) = {ratio:.3f} [{low:.3f}, {high:.3f}] over {args.seeds} seeds "
          f"of {args.iterations} × {args.batch} trajectories")


if __name__ == "__main__":
    main()
