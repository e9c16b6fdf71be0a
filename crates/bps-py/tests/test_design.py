"""A user's tabular MDP and the closed-form design (issue 26, items 7 and 8): gymnasium's
FrozenLake-v1 (slippery) from env.unwrapped.P, with πe = softmax(Q*/0.05) built here by value
iteration. bps.optimal_behavior is checked against an independent NumPy computation of the same
optimum (a backward recursion of the second moment written here), against `bps design` on the
same MDP written as a file, and against the best stationary softmax; CliffWalking and Taxi
convert and validate, with their terminal states worked out by hand."""

import json
import sys

import numpy as np
import pytest

import bps
from conftest import ROOT, run_cli

gym = pytest.importorskip("gymnasium")
sys.path.insert(0, str(ROOT / "crates" / "bps-py"))
from frozen_lake import optimal_action_values  # noqa: E402

# The temperature and the Q* discount of the issue's FrozenLake example: γ = 0.99 is the one of
# 0.9, 0.95, 0.98, 0.99, 0.995 and 1 (finite horizon) whose softmax gives ρ = 0.307.
TEMPERATURE = 0.05
Q_DISCOUNT = 0.99


@pytest.fixture(scope="module")
def frozen_lake():
    return bps.mdp_from_gymnasium(gym.make("FrozenLake-v1"))


def terminal_mask(mdp):
    mask = np.zeros(mdp["n_states"], bool)
    mask[list(mdp["terminal_states"])] = True
    return mask


def q_star(mdp, gamma):
    """Discounted Q* by value iteration (10,000 sweeps: γ^10000 is 0 in f64)."""
    P, R, term = mdp["transitions"], mdp["reward_mean"], terminal_mask(mdp)
    v = np.zeros(mdp["n_states"])
    for _ in range(10_000):
        q = (P * (R + gamma * v)).sum(axis=2)
        v = q.max(axis=1)
        v[term] = 0.0
    return q


@pytest.fixture(scope="module")
def policy(frozen_lake):
    return bps.SoftmaxTable(q_star(frozen_lake, Q_DISCOUNT), temperature=TEMPERATURE)


def probabilities(table):
    return np.array([table.probs(s) for s in range(table.n_states)])


def finite_horizon_values(mdp, pi):
    """v_k, q_k of π for k = 0..L steps left (the exact model of DR)."""
    P, R, term = mdp["transitions"], mdp["reward_mean"], terminal_mask(mdp)
    L, S, A = mdp["horizon"], mdp["n_states"], mdp["n_actions"]
    v, q = np.zeros((L + 1, S)), np.zeros((L + 1, S, A))
    for k in range(1, L + 1):
        q[k] = (P * (R + v[k - 1])).sum(axis=2)
        q[k][term] = 0.0
        v[k] = (pi * q[k]).sum(axis=1)
    return v, q


def second_moment(mdp, pi, behavior, model=None):
    """E[D_0²] of PDIS (model None) or DR (model = (v, q) by steps left) under the behavior μ_t,
    `behavior(t, U)` giving μ_t from U_t, by the backward recursion of E[D_t | s] and
    E[D_t² | s] with D_t = v̂_t + ρ_t (R_t + γ D_{t+1} − q̂_t), γ = 1 and fixed rewards:
    E[(R + D' − q̂)² | s, a] = Σ P [R² + 2 R m' + M'] − 2 q̂ Σ P (R + m') + q̂²."""
    P, R, term = mdp["transitions"], mdp["reward_mean"], terminal_mask(mdp)
    L, S, A = mdp["horizon"], mdp["n_states"], mdp["n_actions"]
    m_next, M_next = np.zeros(S), np.zeros(S)
    layers = []
    for t in reversed(range(L)):
        v_hat = model[0][L - t] if model else np.zeros(S)
        q_hat = model[1][L - t] if model else np.zeros((S, A))
        f = (P * (R + m_next)).sum(axis=2)
        U = (P * (R**2 + 2 * R * m_next + M_next)).sum(axis=2) - 2 * q_hat * f + q_hat**2
        U = np.maximum(U, 0.0)
        mu = behavior(t, U)
        layers.append(mu)
        c = (pi * (f - q_hat)).sum(axis=1)
        weighted = np.where(pi > 0, pi**2 * U / np.where(mu > 0, mu, 1.0), 0.0).sum(axis=1)
        m, M = v_hat + c, v_hat**2 + 2 * v_hat * c + weighted
        m[term], M[term] = 0.0, 0.0
        m_next, M_next = m, M
    return mdp["start_distribution"] @ M_next, np.array(layers[::-1])


def floored_optimum(pi, epsilon):
    """μ_t = (1 − ε) μ*_t + ε π with μ*_t ∝ π √U_t (π where every U is 0)."""

    def behavior(t, U):
        weights = pi * np.sqrt(U)
        total = weights.sum(axis=1, keepdims=True)
        optimum = np.where(total > 0, weights / np.where(total > 0, total, 1.0), pi)
        return (1 - epsilon) * optimum + epsilon * pi

    return behavior


def test_frozen_lake_converts_with_its_slips_merged(frozen_lake):
    mdp = frozen_lake
    assert (mdp["n_states"], mdp["n_actions"], mdp["horizon"]) == (16, 4, 100)
    # Holes (5, 7, 11, 12) and the goal (15) end an episode.
    assert list(mdp["terminal_states"]) == [5, 7, 11, 12, 15]
    # From the start, "left" slips left (a wall: stay), down or up (a wall: stay): 2/3 stay.
    assert mdp["transitions"][0, 0, 0] == pytest.approx(2 / 3, abs=1e-15)
    assert mdp["transitions"][0, 0, 4] == pytest.approx(1 / 3, abs=1e-15)
    # Entering the goal pays 1; nothing else pays.
    assert mdp["reward_mean"][14, 2, 15] == 1.0
    assert mdp["reward_mean"].sum() == mdp["reward_mean"][:, :, 15].sum()
    assert "reward_second_moment" not in mdp
    # Q* on the converted arrays is Q* read from env.unwrapped.P directly (frozen_lake.py),
    # which stops when a sweep changes v by under 1e-13: within 1e-13/(1 − γ) = 1e-11.
    env = gym.make("FrozenLake-v1")
    direct = optimal_action_values(env.unwrapped.P, 16, 4, Q_DISCOUNT)
    np.testing.assert_allclose(q_star(mdp, Q_DISCOUNT), direct, rtol=0, atol=1e-10)


def test_the_policy_has_the_issue_s_value_and_mc_its_bernoulli_variance(frozen_lake, policy):
    pi = probabilities(policy)
    v, _ = finite_horizon_values(frozen_lake, pi)
    rho = v[frozen_lake["horizon"]][0]
    assert round(rho, 3) == 0.307
    result = bps.exact_mse(frozen_lake, policy, policy, estimator="pdis")
    assert result["value"] == pytest.approx(rho, rel=1e-12)
    # Returns are 0 or 1, so MC's per-trajectory MSE is ρ(1 − ρ).
    assert result["mse_per_trajectory"] == pytest.approx(rho * (1 - rho), rel=1e-9)


@pytest.mark.parametrize("estimator, issue_ratio", [("pdis", 0.941), ("dr", 0.909)])
def test_optimal_behavior_is_the_numpy_optimum(frozen_lake, policy, estimator, issue_ratio):
    pi = probabilities(policy)
    model = finite_horizon_values(frozen_lake, pi) if estimator == "dr" else None
    result = bps.optimal_behavior(frozen_lake, policy, estimator=estimator)
    rho = result["value"]
    epsilon = result["epsilon"]
    assert epsilon == 1e-3
    behavior = result["behavior"]
    assert behavior.shape == (100, 16, 4)
    np.testing.assert_allclose(behavior.sum(axis=2), 1.0, atol=1e-12)
    # The behavior returned, evaluated here: the MSE reported.
    given, _ = second_moment(frozen_lake, pi, lambda t, U: behavior[t], model)
    assert given - rho**2 == pytest.approx(result["design_mse_per_trajectory"], rel=1e-9)
    # The optimum computed here from scratch: the same behavior and MSE.
    optimum, layers = second_moment(frozen_lake, pi, floored_optimum(pi, epsilon), model)
    assert optimum - rho**2 == pytest.approx(result["design_mse_per_trajectory"], rel=1e-6)
    live = ~terminal_mask(frozen_lake)
    np.testing.assert_allclose(behavior[:, live], layers[:, live], atol=1e-6)
    # On-policy (μ = π) and MC, here and reported.
    on_policy, _ = second_moment(frozen_lake, pi, lambda t, U: pi, model)
    assert on_policy - rho**2 == pytest.approx(result["on_policy_mse_per_trajectory"], rel=1e-9)
    assert result["mc_mse_per_trajectory"] == pytest.approx(rho * (1 - rho), rel=1e-9)
    # No worse than the best stationary softmax, and the issue's prototype's ratio to MC.
    assert result["design_mse_per_trajectory"] <= result["best_stationary_mse_per_trajectory"]
    assert round(result["design_ratio"], 3) == issue_ratio
    # exact_mse takes the behavior as an array and agrees.
    check = bps.exact_mse(frozen_lake, policy, behavior, estimator=estimator)
    assert check["mse_per_trajectory"] == pytest.approx(
        result["design_mse_per_trajectory"], rel=1e-12
    )
    assert check["gradient_norm"] is None


def write_mdp(path, mdp):
    path.write_text(
        json.dumps({k: v.tolist() if hasattr(v, "tolist") else v for k, v in mdp.items()})
    )


@pytest.mark.parametrize("estimator", ["pdis", "dr"])
def test_the_command_line_gives_the_same_design_from_the_mdp_file(
    tmp_path, frozen_lake, policy, estimator
):
    mdp_file, policy_file, out = tmp_path / "lake.json", tmp_path / "pi.json", tmp_path / "mu.json"
    write_mdp(mdp_file, frozen_lake)
    policy_file.write_text(policy.to_json())
    code, stdout, stderr = run_cli(
        "design", "--mdp", str(mdp_file), "--eval", str(policy_file), "--estimator", estimator,
        "--out", str(out), "--json",
    )
    assert code == 0, stderr
    cli = json.loads(stdout)
    python = bps.optimal_behavior(frozen_lake, policy, estimator=estimator)
    for field in [
        "value", "mc_mse_per_trajectory", "on_policy_mse_per_trajectory",
        "best_stationary_mse_per_trajectory", "design_mse_per_trajectory", "design_ratio",
    ]:
        assert cli[field] == pytest.approx(python[field], rel=1e-12), field
    written = json.loads(out.read_text())
    assert written["kind"] == "time-dependent-table" and written["n_steps"] == 100
    # The file holds logits ln μ: its softmax is the behavior returned.
    theta = np.array(written["theta"])
    mu = np.exp(theta - theta.max(axis=2, keepdims=True))
    mu /= mu.sum(axis=2, keepdims=True)
    np.testing.assert_allclose(mu, python["behavior"], atol=1e-12)
    # The same MDP by path in Python.
    by_path = bps.optimal_behavior(str(mdp_file), policy, estimator=estimator)
    assert by_path["design_mse_per_trajectory"] == python["design_mse_per_trajectory"]


def test_cliff_walking_and_taxi_convert_and_validate():
    cliff = gym.make("CliffWalking-v1")
    with pytest.raises(ValueError, match="horizon= is required"):
        bps.mdp_from_gymnasium(cliff)
    mdp = bps.mdp_from_gymnasium(cliff, horizon=50)
    # 4 × 12 cells; the goal (3, 11) = 47 is the only terminal state; start (3, 0) = 36.
    assert (mdp["n_states"], mdp["n_actions"], mdp["horizon"]) == (48, 4, 50)
    assert list(mdp["terminal_states"]) == [47]
    assert mdp["start_distribution"][36] == 1.0
    # Stepping into the cliff returns to the start and pays −100.
    assert mdp["transitions"][36, 1, 36] == 1.0 and mdp["reward_mean"][36, 1, 36] == -100.0
    # Actions 0 up, 1 right, 2 down, 3 left. Up from the start, right along row 2 and down
    # into the goal: 13 steps of −1. Always up: stuck in the top row, 50 steps of −1.
    never = -800.0  # softmax probability exactly 0
    safe = np.full((48, 4), never)
    safe[:, 0] = 0.0
    safe[24:35] = [never, 0.0, never, never]
    safe[35] = [never, never, 0.0, never]
    up = np.full((48, 4), never)
    up[:, 0] = 0.0
    for logits, value in [(safe, -13.0), (up, -50.0)]:
        table = bps.SoftmaxTable(logits)
        result = bps.exact_mse(mdp, table, table, estimator="pdis")
        assert result["value"] == pytest.approx(value, abs=1e-12)
        assert result["mse_per_trajectory"] == pytest.approx(0.0, abs=1e-9)
    taxi = bps.mdp_from_gymnasium(gym.make("Taxi-v4"))
    assert (taxi["n_states"], taxi["n_actions"], taxi["horizon"]) == (500, 6, 200)
    # A passenger delivered: the taxi at its destination's stand (R (0,0), G (0,4), Y (4,0),
    # B (4,3)) with the passenger there, state ((row·5 + col)·5 + passenger)·4 + destination.
    stands = [(0, 0), (0, 4), (4, 0), (4, 3)]
    delivered = sorted(((r * 5 + c) * 5 + d) * 4 + d for d, (r, c) in enumerate(stands))
    assert list(taxi["terminal_states"]) == delivered == [0, 85, 410, 475]
    # Episodes start with the passenger at a stand other than the destination: 25·4·3 states.
    start = taxi["start_distribution"]
    assert np.count_nonzero(start) == 300
    np.testing.assert_allclose(start[start > 0], 1 / 300)
    assert bps.exact_mse(taxi, "uniform", "uniform", estimator="pdis")["value"] < 0


class ToyText:
    """A toy-text environment from its P: state 0 starts; state 2 is terminal."""

    def __init__(self, P, initial=(1.0, 0.0, 0.0)):
        class Space:
            def __init__(self, n):
                self.n = n

        self.unwrapped = self
        self.P = P
        self.observation_space = Space(3)
        self.action_space = Space(2)
        self.initial_state_distrib = np.array(initial)
        self.spec = None


def test_random_rewards_and_inconsistent_terminal_flags():
    # Action 1 from state 0 reaches state 2 twice with rewards 0 and 4: one outcome of reward
    # mean 2 and second moment (0 + 16)/2 = 8.
    P = {
        0: {0: [(1.0, 1, 1.0, False)], 1: [(0.5, 2, 0.0, True), (0.5, 2, 4.0, True)]},
        1: {0: [(1.0, 0, 0.0, False)], 1: [(1.0, 2, -1.0, True)]},
        2: {0: [(1.0, 2, 0.0, True)], 1: [(1.0, 2, 0.0, True)]},
    }
    mdp = bps.mdp_from_gymnasium(ToyText(P), horizon=2)
    assert list(mdp["terminal_states"]) == [2]
    assert mdp["reward_mean"][0, 1, 2] == 2.0
    assert mdp["reward_second_moment"][0, 1, 2] == 8.0
    # Always action 1: one step, reward 0 or 4: ρ = 2 and MC's MSE is Var = 4.
    always = bps.SoftmaxTable([[-800.0, 0.0]] * 3)
    result = bps.exact_mse(mdp, always, always, estimator="pdis")
    assert result["value"] == pytest.approx(2.0, abs=1e-12)
    assert result["mse_per_trajectory"] == pytest.approx(4.0, abs=1e-12)
    # State 1 is entered with and without termination from the start: refused.
    P[0][0] = [(1.0, 1, 1.0, True)]
    P[0][1] = [(1.0, 1, 0.0, False)]
    with pytest.raises(ValueError, match=r"P\[0\]\[1\]\[0\] enters state 1 without terminating"):
        bps.mdp_from_gymnasium(ToyText(P), horizon=2)
    with pytest.raises(TypeError, match="has no P"):
        bps.mdp_from_gymnasium(object(), horizon=2)


def test_bad_mdp_dicts_and_settings_name_the_field(frozen_lake, policy):
    def broken(**changes):
        mdp = {k: (v.copy() if hasattr(v, "copy") else v) for k, v in frozen_lake.items()}
        mdp.update(changes)
        return mdp

    transitions = frozen_lake["transitions"].copy()
    transitions[3, 1, :] *= 0.5
    with pytest.raises(
        bps.BpsError,
        match=r"transitions\[3\]\[1\] \(state 3, action 1\): the probabilities sum to 0\.5",
    ):
        bps.optimal_behavior(broken(transitions=transitions), policy)
    with pytest.raises(bps.BpsError, match=r"reward_mean has shape \(16, 4, 3\)"):
        bps.exact_mse(broken(reward_mean=np.zeros((16, 4, 3))), policy, policy)
    with pytest.raises(bps.BpsError, match="horizon is missing"):
        mdp = broken()
        del mdp["horizon"]
        bps.best_behavior(mdp, policy)
    with pytest.raises(bps.BpsError, match="rewards is not a key of an MDP dict"):
        bps.optimal_behavior(broken(rewards=0), policy)
    with pytest.raises(bps.BpsError, match=r"expected 16 states × 4 actions, the table has 3 × 4"):
        bps.optimal_behavior(frozen_lake, bps.SoftmaxTable(np.zeros((3, 4))))
    with pytest.raises(bps.BpsError, match=r"epsilon= must lie in \(0, 1\], got 0"):
        bps.optimal_behavior(frozen_lake, policy, epsilon=0.0)
    with pytest.raises(bps.BpsError, match="model= zero applies to estimator= dr only"):
        bps.optimal_behavior(frozen_lake, policy, model="zero")
    with pytest.raises(ValueError, match="unknown estimator \"is\"; expected one of pdis, dr"):
        bps.optimal_behavior(frozen_lake, policy, estimator="is")
    with pytest.raises(bps.BpsError, match="pi1 is a shipped policy of the built-in domains"):
        bps.optimal_behavior(frozen_lake, "pi1")
    with pytest.raises(bps.BpsError, match="unknown domain \"frozenlake\""):
        bps.optimal_behavior("frozenlake", policy)
    # The built-in gridworlds by name, as before.
    assert bps.optimal_behavior("gridworld", "pi1")["design_ratio"] < 0.11
