"""Behavior policy search for off-policy evaluation (Hanna et al., ICML 2017), from Rust.

Every Rust error is raised as :class:`BpsError` (a ``ValueError``) with the Rust message; an
exception raised by a Python environment or callback propagates as itself, with its traceback.
"""

import os
from typing import Any, Callable, Literal, Mapping, Optional, Protocol, Sequence, Union

import numpy as np
import numpy.typing as npt

__version__: str

class BpsError(ValueError):
    """An error of the Rust library (bad data, a policy that does not fit, invalid settings)."""

ArrayLike = Union[npt.ArrayLike, Sequence[float]]
Estimator = Literal["mc", "is", "pdis", "wis", "wpdis", "dr", "wdr"]
Domain = Literal["gridworld", "stochastic-gridworld", "cartpole-swingup", "acrobot"]
Method = Literal["mc", "dr", "bpg", "pdis-bpg", "dr-bpg", "oracle-cem"]
Interval = Literal["normal", "t", "bootstrap", "bernstein", "betting", "betting-cs"]

class SoftmaxTable:
    """π(a|s) = softmax(θ_s / τ)_a over integer states and actions."""

    def __init__(self, theta: ArrayLike, temperature: float = 1.0) -> None:
        """A table from logits θ of shape (n_states, n_actions) and a temperature τ > 0."""
    @property
    def n_states(self) -> int: ...
    @property
    def n_actions(self) -> int: ...
    @property
    def temperature(self) -> float: ...
    def prob(self, state: int, action: int) -> float:
        """π(a|s)."""
    def log_prob(self, state: int, action: int) -> float:
        """log π(a|s)."""
    def probs(self, state: int) -> npt.NDArray[np.float64]:
        """π(·|s)."""
    def get_params(self) -> npt.NDArray[np.float64]:
        """θ flattened state-major: θ[s·n_actions + a]."""
    def set_params(self, params: ArrayLike) -> None:
        """Replaces θ by n_states·n_actions logits in the layout of get_params."""
    def to_json(self) -> str:
        """The policy-file JSON that load_policy reads back."""

class GaussianMlp:
    """a ~ N(μ(o), diag(σ²)): μ a multilayer perceptron, log σ a learned vector.

    log π(a|o) = Σ_j [−½((a_j − μ_j(o))/σ_j)² − log σ_j − ½ ln 2π].
    """

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        hidden: Sequence[int] = (32, 32),
        seed: int = 0,
        activation: Literal["tanh", "relu"] = "tanh",
        log_std: float = 0.0,
    ) -> None:
        """Glorot-uniform weights drawn from seed, zero biases, log σ = log_std."""
    @staticmethod
    def from_state_dict(
        state_dict: Mapping[str, ArrayLike], activation: Literal["tanh", "relu"] = "tanh"
    ) -> "GaussianMlp":
        """A network from arrays named as a PyTorch module's state_dict():
        ``layers.{l}.weight`` (out, in) and ``layers.{l}.bias`` (out,) for l = 0, 1, ... from
        the observation side, and ``log_std`` (action_dim,). Convert tensors with
        ``.detach().numpy()``."""
    @property
    def obs_dim(self) -> int: ...
    @property
    def action_dim(self) -> int: ...
    @property
    def hidden(self) -> list[int]: ...
    @property
    def n_params(self) -> int: ...
    def get_params(self) -> npt.NDArray[np.float64]:
        """θ = [W_0, b_0, W_1, b_1, ..., log σ]; W_l input-major (W_l[i·out + j] is the weight
        from input i to output j, PyTorch's weight[j][i])."""
    def set_params(self, params: ArrayLike) -> None:
        """Replaces θ (layout of get_params)."""
    def mean(self, obs: ArrayLike) -> npt.NDArray[np.float64]:
        """μ(o)."""
    def log_prob(self, obs: ArrayLike, action: ArrayLike) -> float:
        """log π(a|o), a log-density."""
    def prob(self, obs: ArrayLike, action: ArrayLike) -> float:
        """π(a|o), a density."""

Policy = Union[SoftmaxTable, GaussianMlp]

class GymEnv(Protocol):
    """gymnasium's API: what a Python environment must have."""

    def reset(self, *, seed: Optional[int] = ...) -> tuple[Any, Any]: ...
    def step(self, action: Any) -> tuple[Any, float, bool, bool, Any]: ...

def estimate(
    trajectories: Union[str, os.PathLike[str], Sequence[Mapping[str, Any]]],
    estimator: Estimator = "is",
    gamma: float = 1.0,
    *,
    ci: Optional[Interval] = None,
    lower_bound: Optional[float] = None,
    value_range: Optional[tuple[float, float]] = None,
    seed: int = 0,
) -> dict[str, Any]:
    """An estimate of the target policy's value from logged trajectories, as
    ``bps estimate --json``: {estimator, estimate, std_error, ci95, ci_method, lower_bound,
    n_trajectories}.

    ``trajectories`` is the path of a JSON Lines file or a list of ``{"steps": [...]}`` dicts
    in the same schema (the n-th dict is "line n" in messages). std_error, ci95, ci_method and
    lower_bound are None for self-normalised estimators and for a single trajectory.

    ``ci`` chooses how ci95 is computed (default "bootstrap", the studentized bootstrap with
    ``seed``); "bernstein", "betting" and "betting-cs" need ``value_range=(lo, hi)``, bounds
    on every per-trajectory value known in advance (for mc, the smallest and largest possible
    return). ``lower_bound=0.95`` adds {"level": 0.95, "value": b}: the value is at least b
    with probability 0.95 (one-sided, by the ``ci`` method).
    """

def load_policy(path: Union[str, os.PathLike[str]], domain: Optional[Domain] = None) -> Policy:
    """A policy file (softmax-table or Gaussian-MLP JSON, or a .bin checkpoint). With domain,
    also a shipped policy by name (uniform, pi1, pi2 for the gridworlds, pie otherwise)."""

def search(
    env: Union[Domain, GymEnv],
    policy: Union[Policy, str],
    method: Method = "bpg",
    iterations: int = 100,
    batch: Optional[int] = None,
    seed: int = 0,
    *,
    horizon: Optional[int] = None,
    gamma: Optional[float] = None,
    callback: Optional[Callable[[dict[str, Any]], None]] = None,
    update: Optional[Literal["sgd", "natural"]] = None,
    step_size: Optional[float] = None,
    kl_radius: Optional[float] = None,
    kappa: Optional[float] = None,
    ci: Optional[Interval] = None,
    lower_bound: Optional[float] = None,
) -> dict[str, Any]:
    """One behavior-policy-search run evaluating ``policy``; the dict of ``bps bpg --json``
    (method, domain, policy, update, initial_state_draws, seed, batch_size, estimate,
    std_error, ci95, ci_method, lower_bound, n_trajectories, n_steps, termination, diagnostics,
    iterations). Deterministic for a seed.

    ``env`` is a built-in domain by name, or any object with gymnasium's ``reset(seed=...)``
    and ``step(action)``: integer observations and actions for a SoftmaxTable, float arrays
    for a GaussianMlp. Rust drives the episode and calls Python once per step (the GIL is held
    only for the call; trajectories run one at a time); each episode's ``reset`` seed is drawn
    from that trajectory's own random stream. ``horizon`` caps an episode (default
    ``env.spec.max_episode_steps``), ``gamma`` is the discount (default 1); a truncated episode
    ends like a terminated one. ``batch`` defaults to 100 (500 on the continuous built-in
    domains). ``callback`` receives each iteration's record (an element of "iterations"); an
    exception it raises is raised when the run ends, and it is not called again. An exception
    raised by the environment stops the run at that step and propagates with its traceback.

    The update rule of the BPG methods: ``update="sgd"`` with ``step_size`` (α), or
    ``update="natural"`` with ``kl_radius`` (a fixed δ) or ``kappa`` (the automatic radius);
    the defaults are ``bps bpg``'s (sgd on tables, natural with κ = 0.005 on MLPs).
    ``dr`` and ``dr-bpg`` need a built-in domain (its model: the gridworlds' maximum-likelihood
    MDP, the continuous domains' ridge value model with the start-state control variate over
    ``bps bpg``'s default number of initial states).

    ``ci`` chooses how ci95 is computed (default "bootstrap": the studentized bootstrap
    resampling within each batch, seeded by the run's seed); the bounded methods apply to
    ``mc`` on a built-in domain only (the range of its returns). ``lower_bound=0.95`` adds a
    one-sided lower bound. diagnostics holds the mean importance weight over the run with its
    standard error (a significant shortfall below 1 makes the run unreliable) and the Pareto
    k̂ of the weights (None on-policy; over 0.5 the interval may be too narrow, over 0.7 far
    too narrow).
    """

def exact_mse(
    domain: Literal["gridworld", "stochastic-gridworld"],
    evaluation: Union[SoftmaxTable, str],
    behavior: Union[SoftmaxTable, str],
    estimator: Literal["is", "pdis", "dr"] = "is",
    model: Optional[Literal["exact", "zero"]] = None,
) -> dict[str, Any]:
    """The exact per-trajectory MSE of an estimator under a behavior policy, as
    ``bps exact-mse --json``: {estimator, value, second_moment, mse_per_trajectory,
    gradient_norm}. ``model`` is DR's (default exact)."""

def best_behavior(
    domain: Literal["gridworld", "stochastic-gridworld"],
    evaluation: Union[SoftmaxTable, str],
    estimator: Literal["is", "pdis", "dr"] = "is",
    model: Optional[Literal["exact", "zero"]] = None,
    max_iterations: Optional[int] = None,
) -> dict[str, Any]:
    """The best softmax behavior policy by L-BFGS on the exact MSE, as
    ``bps best-behavior --json`` without "out": {estimator, value,
    on_policy_mse_per_trajectory, best_mse_per_trajectory, ratio, importance_sampling_floor,
    iterations, converged, seconds}, plus "policy", the SoftmaxTable found."""
