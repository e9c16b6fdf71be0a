"""Behavior policy search for off-policy evaluation (Hanna et al., ICML 2017), from Rust.

Every Rust error is raised as :class:`BpsError` (a ``ValueError``) with the Rust message; an
exception raised by a Python environment or callback propagates as itself, with its traceback.
"""

import os
from typing import Any, Callable, Literal, Mapping, Optional, Protocol, Sequence, TypedDict, Union, overload

import numpy as np
import numpy.typing as npt

__version__: str

class BpsError(ValueError):
    """An error of the Rust library (bad data, a policy that does not fit, invalid settings)."""

ArrayLike = Union[npt.ArrayLike, Sequence[float]]
Estimator = Literal["mc", "is", "pdis", "wis", "wpdis", "dr", "wdr"]
Domain = Literal["gridworld", "stochastic-gridworld", "cartpole-swingup", "acrobot"]
Method = Literal["mc", "dr", "bpg", "pdis-bpg", "dr-bpg", "oracle-cem", "design", "dr-design", "design-exact"]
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
    @overload
    def prob(self, state: int, action: int) -> float: ...
    @overload
    def prob(self, state: ArrayLike, action: ArrayLike) -> npt.NDArray[np.float64]:
        """π(a|s); with arrays of n states and n actions, the n values π(a_i|s_i)."""
    @overload
    def log_prob(self, state: int, action: int) -> float: ...
    @overload
    def log_prob(self, state: ArrayLike, action: ArrayLike) -> npt.NDArray[np.float64]:
        """log π(a|s); batched as prob."""
    def probs(self, state: Union[int, ArrayLike]) -> npt.NDArray[np.float64]:
        """π(·|s), shape (n_actions,); with an array of n states, shape (n, n_actions)."""
    @property
    def parameters(self) -> npt.NDArray[np.float64]:
        """θ as a float64 array (the layout of get_params); assigning an array replaces it
        (as set_params, with the same checks)."""
    @parameters.setter
    def parameters(self, params: ArrayLike) -> None: ...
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
        """Glorot-uniform weights drawn from seed, zero biases, log σ = log_std. A network
        whose parameters would not fit in this machine's memory is refused before anything is
        allocated (a ``BpsError`` naming the widths and the size)."""
    @staticmethod
    def from_state_dict(
        state_dict: Mapping[str, ArrayLike], activation: Literal["tanh", "relu"] = "tanh"
    ) -> "GaussianMlp":
        """A network from arrays named as a PyTorch module's state_dict():
        ``layers.{l}.weight`` (out, in) and ``layers.{l}.bias`` (out,) for l = 0, 1, ... from
        the observation side (an ``nn.ModuleList``), or ``0.weight``, ``2.weight``, ... (an
        ``nn.Sequential`` with activations between its ``nn.Linear`` layers; any one prefix,
        such as ``net.``), and ``log_std`` (action_dim,). Convert tensors with
        ``.detach().numpy()``. Any other key (a misspelt ``layers.1.weigth``, an optimiser's
        entry) and a bias without its weight are a ``KeyError`` naming them."""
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
        """μ(o), shape (action_dim,); with a 2-D array of n observations, shape (n, action_dim)."""
    def log_prob(self, obs: ArrayLike, action: ArrayLike) -> Union[float, npt.NDArray[np.float64]]:
        """log π(a|o), a log-density; with 2-D arrays of n observations and n actions, an array
        of n."""
    def prob(self, obs: ArrayLike, action: ArrayLike) -> Union[float, npt.NDArray[np.float64]]:
        """π(a|o), a density; batched as log_prob."""
    @property
    def parameters(self) -> npt.NDArray[np.float64]:
        """θ as a float64 array (the layout of get_params); assigning an array replaces it
        (as set_params, with the same checks)."""
    @parameters.setter
    def parameters(self, params: ArrayLike) -> None: ...

class CategoricalMlp:
    """π(·|o) = softmax(ℓ(o)) over n_actions actions: the logits ℓ a multilayer perceptron of a
    continuous observation, for gymnasium environments with a Box observation space and a
    Discrete action space (CartPole-v1). Hand-written backpropagation, the exact Fisher-vector
    product and KL of the softmax (SPEC §5.3)."""

    def __init__(
        self,
        obs_dim: int,
        n_actions: int,
        hidden: Sequence[int] = (32, 32),
        seed: int = 0,
        activation: Literal["tanh", "relu"] = "tanh",
    ) -> None:
        """Glorot-uniform weights drawn from seed, zero biases; ``hidden=[]`` is a linear
        softmax policy. A network that would not fit in memory is refused before anything is
        allocated."""
    @staticmethod
    def from_state_dict(
        state_dict: Mapping[str, ArrayLike], activation: Literal["tanh", "relu"] = "tanh"
    ) -> "CategoricalMlp":
        """A network from arrays named as the state_dict() of a PyTorch module with
        ``layers = nn.ModuleList([nn.Linear, ...])``: ``layers.{l}.weight`` (out, in) and
        ``layers.{l}.bias`` (out,) from the observation side, or ``0.weight``, ``2.weight``,
        ... of an ``nn.Sequential`` of linear layers and activations (any one prefix, such as
        ``net.``), the last layer's out being n_actions. Shapes that do not chain and a layer
        that is not ``nn.Linear`` are a ``ValueError``; any other key, two prefixes and a bias
        without its weight a ``KeyError``, naming them."""
    @property
    def obs_dim(self) -> int: ...
    @property
    def n_actions(self) -> int: ...
    @property
    def hidden(self) -> list[int]: ...
    @property
    def n_params(self) -> int: ...
    def get_params(self) -> npt.NDArray[np.float64]:
        """θ = [W_0, b_0, W_1, b_1, ...]; W_l input-major (PyTorch's weight[j][i] at i·out + j)."""
    def set_params(self, params: ArrayLike) -> None:
        """Replaces θ (layout of get_params); a wrong length or a non-finite value is an error."""
    def probs(self, obs: ArrayLike) -> npt.NDArray[np.float64]:
        """π(·|o), n_actions probabilities summing to 1; with a 2-D array of n observations,
        shape (n, n_actions)."""
    @overload
    def log_prob(self, obs: ArrayLike, action: int) -> float: ...
    @overload
    def log_prob(self, obs: ArrayLike, action: ArrayLike) -> npt.NDArray[np.float64]:
        """log π(a|o); an action outside 0..n_actions is a ValueError. With a 2-D array of n
        observations and an array of n actions, an array of n."""
    def prob(self, obs: ArrayLike, action: Union[int, ArrayLike]) -> Union[float, npt.NDArray[np.float64]]:
        """π(a|o); batched as log_prob."""
    @property
    def parameters(self) -> npt.NDArray[np.float64]:
        """θ as a float64 array (the layout of get_params); assigning an array replaces it
        (as set_params, with the same checks)."""
    @parameters.setter
    def parameters(self, params: ArrayLike) -> None: ...
    def to_json(self) -> str:
        """The serde form: {"kind": "categorical-mlp", "config": ..., "parameters": ...}."""

Policy = Union[SoftmaxTable, GaussianMlp, CategoricalMlp]

class GymEnv(Protocol):
    """gymnasium's API: what a Python environment must have."""

    def reset(self, *, seed: Optional[int] = ...) -> tuple[Any, Any]: ...
    def step(self, action: Any) -> tuple[Any, float, bool, bool, Any]: ...

def estimate(
    trajectories: Union[str, os.PathLike[str], Sequence[Mapping[str, Any]], Mapping[str, npt.ArrayLike]],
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
    in the same schema (the n-th dict is "line n" in messages), or a dict of equal-length
    arrays, one row per step: ``episode`` (integer ids, each episode's rows contiguous and in
    step order), ``reward``, ``behavior_log_prob`` and ``target_log_prob`` (all but mc),
    ``v_hat`` and ``q_hat`` (dr, wdr), optionally ``state`` and ``action`` (integers:
    discrete; floats or an (n, d) array: continuous). Columns get the JSON Lines checks and
    give the same estimate to the bit; messages name the row (from 0) and the column.
    Contiguous float64/int64 arrays are read in place, others converted once. std_error, ci95, ci_method and
    lower_bound are None for self-normalised estimators and for a single trajectory.

    ``ci`` chooses how ci95 is computed (default "bootstrap", the studentized bootstrap with
    ``seed``); "bernstein", "betting" and "betting-cs" need ``value_range=(lo, hi)``, bounds
    on every per-trajectory value known in advance (for mc, the smallest and largest possible
    return). ``lower_bound=0.95`` adds {"level": 0.95, "value": b}: the value is at least b
    with probability 0.95 (one-sided, by the ``ci`` method).
    """

def load_policy(
    path: Union[str, os.PathLike[str]], domain: Optional[Domain] = None
) -> Union[SoftmaxTable, GaussianMlp]:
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
    epsilon: Optional[float] = None,
    model: Optional[Literal["state", "action"]] = None,
    ci: Optional[Interval] = None,
    lower_bound: Optional[float] = None,
) -> dict[str, Any]:
    """One behavior-policy-search run evaluating ``policy``; the dict of ``bps bpg --json``
    (method, domain, policy, update, initial_state_draws, epsilon, model, seed, batch_size,
    estimate, std_error, ci95, ci_method, lower_bound, n_trajectories, n_steps, termination,
    diagnostics, iterations), and under "behavior" the behavior policy the run ended with (the
    parameters after its last update, which would collect the next batch): an object of
    ``policy``'s class (``policy`` itself for mc and dr), usable in a further search; for
    ``design`` and ``dr-design`` its probabilities as an array of shape (n_steps, n_states,
    n_actions), as :func:`optimal_behavior` gives them. Deterministic for a seed.

    ``env`` is a built-in domain by name, or any object with gymnasium's ``reset(seed=...)``
    and ``step(action)``: integer observations and actions for a SoftmaxTable, float arrays
    for a GaussianMlp, float observations and integer actions for a CategoricalMlp (Python
    environments only). Rust drives the episode and calls Python once per step (the GIL is held
    only for the call; trajectories run one at a time; the binding's own share of a step is
    about 0.3–2 µs: ``crates/bps-py/bench_step_cost.py``); each episode's ``reset`` seed is drawn
    from that trajectory's own random stream. ``horizon`` caps an episode (default
    ``env.spec.max_episode_steps``), ``gamma`` is the discount (default 1); a truncation at the
    horizon ends the episode without making its last state terminal, an earlier one ends it like
    a terminal state. ``batch`` defaults to 100 (500 on the continuous built-in
    domains). ``callback`` receives each iteration's record (an element of "iterations"); an
    exception it raises is raised when the run ends, and it is not called again. An exception
    raised by the environment stops the run at that step and propagates with its traceback.

    ``env`` may also be a gymnasium vector environment (``gymnasium.vector.SyncVectorEnv``,
    ``AsyncVectorEnv``, ``gymnasium.make_vec``, or any object with ``num_envs`` and
    ``single_action_space``): one ``step`` call with an array of ``num_envs`` actions advances
    a lock-step group of trajectories, one per copy (spaces are checked against
    ``single_observation_space``/``single_action_space``). Copy i of a group is reset with the
    seed its trajectory would get on a single environment (``reset(seed=[...])``), so the run
    has the single environment's trajectories (for an environment whose episode depends only
    on its reset seed and the actions) and is deterministic for ``seed`` whatever
    ``num_envs``. A batch is rolled out in 8 chunks, so a group holds at most ``batch / 8``
    trajectories: use ``batch >= 8 * num_envs``. A vector environment whose ``reset`` takes one
    integer seed (gymnasium's ``CartPoleVectorEnv``) gets the seed of the group's first
    trajectory: still deterministic, but not the single environment's trajectories. Only gymnasium's default next-step autoreset
    is accepted.

    The update rule of the BPG methods: ``update="sgd"`` with ``step_size`` (α), or
    ``update="natural"`` with ``kl_radius`` (a fixed δ) or ``kappa`` (the automatic radius);
    the default is ``bps bpg``'s: natural with the automatic radius κ = 0.005, which is
    scale-free (no step size to tune to the rewards), its Fisher matrix on every step of the
    batch for a SoftmaxTable and on 2,500 evenly spaced steps for a GaussianMlp or a
    CategoricalMlp.
    ``update="sgd"`` alone takes α = 1e-4 on a table (tuned to the gridworlds' rewards) and
    1e-8 on an MLP.
    ``dr`` and ``dr-bpg`` take their model from a built-in domain (the gridworlds'
    maximum-likelihood MDP, the continuous domains' ridge value model with the start-state
    control variate over ``bps bpg``'s default number of initial states) or, on a Python
    environment with a SoftmaxTable, the maximum-likelihood MDP of its states and actions.
    On the built-in continuous domains ``model`` chooses the value model as ``--model`` does:
    ``"action"`` (the default, q̂ with terms in the action, v̂ = E_πe q̂) or ``"state"`` (v̂
    only); each iteration's ``model_r_squared`` is the held-out R² of the model the batch was
    estimated with on its returns-to-go (None before the first refit). ``model`` with another
    method, on a gridworld or on a Python environment is an error.

    The design methods (SPEC §3.13) need a table: ``design`` (PDIS) and ``dr-design`` (DR)
    recompute the variance-optimal time-dependent behavior on the Dirichlet-posterior model of
    the earlier batches after every batch and collect with (1 − ε)·μ* + ε·πe, ``epsilon`` in
    (0, 1] (default 0.05), on a built-in gridworld or any Python environment with Discrete
    spaces; ``design-exact`` uses the true MDP and runs on the built-in gridworlds only.

    ``ci`` chooses how ci95 is computed (default "bootstrap": the studentized bootstrap
    resampling within each batch, seeded by the run's seed); the bounded methods apply to
    ``mc`` on a built-in domain only (the range of its returns). ``lower_bound=0.95`` adds a
    one-sided lower bound. diagnostics holds the mean importance weight over the run with its
    standard error (a significant shortfall below 1 makes the run unreliable) and the Pareto
    k̂ of the weights (None on-policy; over 0.5 the interval may be too narrow, over 0.7 far
    too narrow).

    Checked before the run: whole numbers (``iterations``, ``batch``, ``seed``, ``horizon``;
    NumPy integers too) are refused naming the argument when negative (``ValueError``) or not
    integers (``TypeError``); a ``batch`` or ``iterations`` whose memory is out of reach is a
    ``BpsError`` naming the size; a policy that does not fit the environment's declared
    ``action_space`` or ``observation_space`` (``Discrete(n, start)``, a ``Box`` shape) is a
    ``ValueError`` before the first ``reset``; ``step`` must return gymnasium's 5-tuple, and a
    wrong one is a ``TypeError`` naming its length or the wrong element. Ctrl-C (SIGINT) raises
    ``KeyboardInterrupt`` within a batch on a built-in domain and at the next step of a Python
    environment (the call runs on a worker thread while this one checks for signals). One
    environment object holds one episode, so a second ``search`` on an object that a search is
    still using (from another thread, or from a callback) raises ``RuntimeError``: give each
    concurrent search its own environment.
    """

class Generator:
    """The random stream ``bps.search`` gives one trajectory (``rng_for(seed, [0, batch, j])``):
    ``search.generator(j)``. Draw the episode's reset seed first, then each action."""

    def reset_seed(self) -> int:
        """The seed ``bps.search`` passes to ``env.reset(seed=...)``: the next 64 bits >> 1."""

class Behavior:
    """The policy a ``BehaviorSearch`` hands out for batch ``batch``."""

    @property
    def batch(self) -> int:
        """The batch it is to run, from 0."""
    def policy(self) -> Policy:
        """It as its class (SoftmaxTable, GaussianMlp or CategoricalMlp)."""
    def sample(self, obs: Any, generator: Generator) -> tuple[Any, float]:
        """An action for ``obs`` drawn with ``generator``, and its log-probability (an int for
        discrete actions, a float array for a GaussianMlp)."""
    def log_prob(self, obs: Any, action: Any) -> float:
        """log π(a|o): what ``tell`` checks each step's ``behavior_log_prob`` against."""
    def probs(self, obs: Any) -> npt.NDArray[np.float64]:
        """π(·|o), for discrete actions (a GaussianMlp raises TypeError)."""
    @property
    def parameters(self) -> npt.NDArray[np.float64]:
        """θ, in the layout of its class's parameters (read-only here)."""
    def get_params(self) -> npt.NDArray[np.float64]:
        """θ, in the layout of its class's get_params."""

class BehaviorSearch:
    """Ask/tell behavior search for batches run in your own system (SPEC §3.14): ``behavior()``
    is the policy to run, ``tell(batch)`` takes the batch as it was run, ``estimate()`` the
    estimate so far. Methods ``mc``, ``bpg`` and ``pdis-bpg``, and with a ``SoftmaxTable`` and a
    ``horizon`` also ``dr`` and ``dr-bpg`` (the maximum-likelihood model ``bps.search`` fits on a
    Discrete environment, refitted from the batches on ``load``; each trajectory must then carry
    its ``"final_state"``). Oracle-CEM and the designs need a simulator and are refused.
    ``bps.search``'s defaults for the update rule.

    A client that runs trajectory j of each batch with ``generator(j)`` (``reset_seed()``, then
    ``behavior.sample(obs, generator)`` for each action) on the environment ``bps.search`` would
    have run gets ``bps.search``'s result for the same seed to the bit; any other generator
    gives an equally valid (unbiased) search."""

    def __init__(
        self,
        policy: Policy,
        method: Literal["mc", "dr", "bpg", "pdis-bpg", "dr-bpg"] = "bpg",
        batch: int = 100,
        seed: int = 0,
        *,
        horizon: Optional[int] = None,
        gamma: float = 1.0,
        update: Optional[Literal["sgd", "natural"]] = None,
        step_size: Optional[float] = None,
        kl_radius: Optional[float] = None,
        kappa: Optional[float] = None,
    ) -> None:
        """``policy`` is πe; ``batch`` is k (BPG takes batches of exactly k, MC and DR of any
        size from 2); ``horizon`` the most steps a told episode may have (default: no limit;
        required by ``dr`` and ``dr-bpg``);
        ``gamma`` the discount; the update flags as in ``search``."""
    def behavior(self) -> Behavior:
        """The policy to run next; after the last batch, the behavior the search ended with."""
    def generator(self, j: int) -> Generator:
        """The generator ``bps.search`` gives trajectory ``j`` of the next batch."""
    @property
    def n_batches(self) -> int:
        """Batches told so far."""
    @property
    def batch(self) -> int:
        """k."""
    def tell(self, trajectories: list[dict[str, Any]]) -> dict[str, Any]:
        """Runs the method's iteration on the batch as it was run (``{"steps": [{"state",
        "action", "reward", "behavior_log_prob" or "behavior_prob"}, ...]}`` dicts, the
        ``estimate`` schema; NumPy values are accepted) and returns its record (an element of
        ``search``'s "iterations"). A ``BpsError`` names the trajectory (list index) and step
        of a log-probability that is not the handed-out behavior's (relative tolerance 1e-9,
        absolute below 1), a non-finite reward, a state or action outside the policy's spaces,
        or refuses an empty batch, a batch told before, or one of another size than the method
        takes; after any error the search is unchanged."""
    def estimate(self) -> dict[str, Any]:
        """The estimate so far, as ``search`` returns it (termination "open"), with
        ``"behavior"``: the policy to run next as its class."""
    def save(self, path: Union[str, os.PathLike[str]]) -> None:
        """Writes the state (JSON with a format version and a CRC-32 of its payload, every batch
        told included) to a temporary file beside ``path`` and renames it over ``path``."""
    @staticmethod
    def load(path: Union[str, os.PathLike[str]]) -> "BehaviorSearch":
        """A saved search, its batches told again (bit-identical); a damaged, truncated or
        other-version file is a ``BpsError``."""

class MdpDict(TypedDict, total=False):
    """A tabular MDP as arrays: the fields of the dense MDP file (SPEC §8.7).

    Required: transitions, reward_mean, start_distribution, horizon. n_states and n_actions
    are taken from transitions (checked when given); discount defaults to 1; terminal_states
    to none."""

    kind: Literal["tabular-mdp"]
    n_states: int
    n_actions: int
    horizon: int
    discount: float
    start_distribution: ArrayLike  # (S,)
    terminal_states: Union[Sequence[int], npt.ArrayLike]  # state indices, or a bool mask (S,)
    transitions: ArrayLike  # (S, A, S): P(s' | s, a)
    reward_mean: ArrayLike  # (S, A, S) or (S, A)
    reward_second_moment: ArrayLike  # optional, (S, A, S) or (S, A): E[R²], random rewards

Mdp = Union[Literal["gridworld", "stochastic-gridworld"], str, os.PathLike[str], MdpDict]
"""A built-in gridworld by name, the path of an MDP file (SPEC §8.7), or an MDP dict."""

def exact_mse(
    mdp: Mdp,
    evaluation: Union[SoftmaxTable, str],
    behavior: Union[SoftmaxTable, str, npt.ArrayLike],
    estimator: Literal["is", "pdis", "dr"] = "is",
    model: Optional[Literal["exact", "zero"]] = None,
) -> dict[str, Any]:
    """The exact per-trajectory MSE of an estimator under a behavior policy, as
    ``bps exact-mse --json``: {estimator, value, second_moment, mse_per_trajectory,
    gradient_norm}. ``model`` is DR's (default exact).

    ``evaluation`` is a SoftmaxTable of the MDP's shape or a name (uniform; pi1, pi2 on a
    built-in gridworld; a softmax-table file). ``behavior`` may also be a time-dependent-table
    file or an array of probabilities of shape (n_states, n_actions) or (n_steps, n_states,
    n_actions), such as ``optimal_behavior(...)["behavior"]`` (step t uses layer
    min(t, n_steps − 1)); gradient_norm is then None."""

def best_behavior(
    mdp: Mdp,
    evaluation: Union[SoftmaxTable, str],
    estimator: Literal["is", "pdis", "dr"] = "is",
    model: Optional[Literal["exact", "zero"]] = None,
    max_iterations: Optional[int] = None,
) -> dict[str, Any]:
    """The best softmax behavior policy by L-BFGS on the exact MSE, as
    ``bps best-behavior --json`` without "out": {estimator, value,
    on_policy_mse_per_trajectory, best_mse_per_trajectory, ratio, importance_sampling_floor,
    iterations, converged, seconds}, plus "policy", the SoftmaxTable found."""

def optimal_behavior(
    mdp: Mdp,
    policy: Union[SoftmaxTable, str],
    estimator: Literal["pdis", "dr"] = "pdis",
    model: Optional[Literal["exact", "zero"]] = None,
    epsilon: float = 1e-3,
    max_iterations: Optional[int] = None,
) -> dict[str, Any]:
    """The variance-optimal time-dependent behavior policy for PDIS or DR in closed form
    (SPEC §3.13): μ*_t(a|s) ∝ π(a|s) √U_t(s, a), returned as (1 − ε) μ* + ε π so that no ratio
    exceeds 1/ε. The dict of ``bps design --json`` without "out" — {estimator, model, epsilon,
    value, horizon, mc_mse_per_trajectory, on_policy_mse_per_trajectory,
    best_stationary_mse_per_trajectory, best_stationary_converged, design_mse_per_trajectory,
    on_policy_ratio, best_stationary_ratio, design_ratio, seconds}, every MSE exact and every
    ratio divided by on-policy Monte Carlo's (None when that is 0) — plus "behavior", μ_t(a|s)
    as a float64 array of shape (horizon, n_states, n_actions).

    ``model`` is DR's fixed model (default exact: v̂, q̂ of πe in the MDP); ``max_iterations``
    bounds the L-BFGS descent of the best stationary softmax compared with (default 500)."""

def mdp_from_gymnasium(
    env: Any,
    horizon: Optional[int] = None,
    discount: float = 1.0,
    start: Optional[npt.ArrayLike] = None,
) -> MdpDict:
    """The MDP of a gymnasium toy-text environment (FrozenLake, CliffWalking, Taxi) from
    ``env.unwrapped.P``, where ``P[s][a]`` lists (probability, next_state, reward, terminated),
    as an MDP dict of NumPy arrays (write it as an MDP file with
    ``json.dump({k: v.tolist() if hasattr(v, "tolist") else v for k, v in mdp.items()}, f)``).

    Outcomes of one pair reaching the same next state are merged (probabilities added, the
    reward's mean and second moment probability-weighted: different rewards become a random
    reward with "reward_second_moment"); every state entered with ``terminated`` true is
    terminal; the start distribution is ``env.unwrapped.initial_state_distrib`` unless
    ``start`` is given; the horizon is the TimeLimit's (``env.spec.max_episode_steps``) unless
    given, and required without one. A P in which a reachable state enters a terminal state
    without terminating is refused, naming the outcome."""
