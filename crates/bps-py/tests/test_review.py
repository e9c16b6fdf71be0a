"""The reliability review's cases (issue 25, item 6) in Python: no PanicException, arguments
named in their messages, sizes out of reach refused before allocating, state dicts checked key
by key, Ctrl-C honoured during a run, one environment object per search, and step() results
and spaces checked with messages that name the problem."""

import os
import signal
import threading
import time

import numpy as np
import pytest

import bps
from conftest import PyGridworld


@pytest.fixture(scope="module")
def pi1():
    return bps.load_policy("pi1", domain="gridworld")


def test_a_step_size_with_a_natural_radius_is_a_bps_error(pi1):
    for radius in [{"kappa": 0.1}, {"kl_radius": 0.01}]:
        # BpsError is a ValueError, so `except Exception` catches it (PanicException is not).
        with pytest.raises(bps.BpsError, match="step_size= is sgd's and"):
            bps.search("gridworld", "pi1", iterations=2, step_size=1e-2, **radius)
        with pytest.raises(bps.BpsError):
            bps.search(PyGridworld(), pi1, iterations=2, horizon=100, step_size=1e-2, **radius)


@pytest.mark.parametrize(
    "call, name",
    [
        (lambda: bps.search("gridworld", "pi1", iterations=-1), "iterations"),
        (lambda: bps.search("gridworld", "pi1", batch=-5), "batch"),
        (lambda: bps.search("gridworld", "pi1", seed=-1), "seed"),
        (lambda: bps.search(PyGridworld(), "pi1", horizon=-3), "horizon"),
        (lambda: bps.GaussianMlp(-3, 1), "obs_dim"),
        (lambda: bps.GaussianMlp(3, -1), "action_dim"),
        (lambda: bps.GaussianMlp(3, 1, hidden=[4, -1]), r"hidden\[1\]"),
        (lambda: bps.GaussianMlp(3, 1, seed=-2), "seed"),
        (lambda: bps.SoftmaxTable(np.zeros((2, 3))).prob(-1, 0), "state"),
        (lambda: bps.SoftmaxTable(np.zeros((2, 3))).log_prob(0, -1), "action"),
        (lambda: bps.best_behavior("gridworld", "pi1", max_iterations=-1), "max_iterations"),
    ],
)
def test_negative_whole_numbers_name_their_argument(call, name):
    with pytest.raises(ValueError, match=f"^{name} must be a whole number of at least 0, got -"):
        call()


def test_whole_numbers_of_other_types():
    with pytest.raises(TypeError, match="iterations must be an integer, got str"):
        bps.search("gridworld", "pi1", iterations="2")
    with pytest.raises(TypeError, match="batch must be an integer, got float"):
        bps.search("gridworld", "pi1", batch=10.0)
    with pytest.raises(TypeError, match="iterations must be an integer, got bool"):
        bps.search("gridworld", "pi1", iterations=True)
    with pytest.raises(ValueError, match="seed = 18446744073709551616 is too large"):
        bps.search("gridworld", "pi1", seed=2**64)
    # NumPy integers are whole numbers.
    run = bps.search("gridworld", "pi1", iterations=np.int32(1), batch=np.int64(4))
    assert run["n_trajectories"] == 4


def test_sizes_out_of_reach_are_refused_naming_them(pi1):
    with pytest.raises(bps.BpsError, match="a batch of 1000000000 trajectories .batch=. of up"):
        bps.search("gridworld", "pi1", iterations=1, batch=10**9)
    with pytest.raises(bps.BpsError, match="a batch of 1000000000 trajectories"):
        bps.search(PyGridworld(), pi1, iterations=1, batch=10**9, horizon=100)
    with pytest.raises(bps.BpsError, match=r"a run of 10000000000000 iterations"):
        bps.search("gridworld", "pi1", iterations=10**13)
    # (3 + 1)·10⁶ + (10⁶ + 1)·10⁶ + (10⁶ + 1)·1 + 1 ≈ 1.0e12 parameters, 8 TB.
    with pytest.raises(bps.BpsError, match=r"1\.000e12 parameters\) needs at least 8\.0 TB"):
        bps.GaussianMlp(3, 1, hidden=[10**6, 10**6])


def state_dict(mlp):
    """The PyTorch-style dict of a one-hidden-layer network (see from_state_dict)."""
    params = mlp.get_params()
    n_in, n_hidden, n_out = mlp.obs_dim, mlp.hidden[0], mlp.action_dim
    w0 = params[: n_in * n_hidden].reshape(n_in, n_hidden).T
    b0 = params[n_in * n_hidden : n_in * n_hidden + n_hidden]
    start = n_in * n_hidden + n_hidden
    w1 = params[start : start + n_hidden * n_out].reshape(n_hidden, n_out).T
    b1 = params[start + n_hidden * n_out : start + n_hidden * n_out + n_out]
    return {
        "layers.0.weight": w0,
        "layers.0.bias": b0,
        "layers.1.weight": w1,
        "layers.1.bias": b1,
        "log_std": params[-n_out:],
    }


def test_a_state_dict_with_unknown_or_missing_keys_is_refused_naming_them():
    mlp = bps.GaussianMlp(3, 1, hidden=[4], seed=1)
    good = state_dict(mlp)
    assert np.array_equal(bps.GaussianMlp.from_state_dict(good).get_params(), mlp.get_params())
    misspelt = dict(good)
    misspelt["layers.1.weigth"] = misspelt.pop("layers.1.weight")
    with pytest.raises(KeyError, match='"layers.1.bias" but no "layers.1.weight".*weigth'):
        bps.GaussianMlp.from_state_dict(misspelt)
    extra = dict(good, optimizer_step=3)
    with pytest.raises(KeyError, match='unknown key "optimizer_step"'):
        bps.GaussianMlp.from_state_dict(extra)
    missing = {k: v for k, v in good.items() if k != "log_std"}
    with pytest.raises(KeyError, match='no "log_std"'):
        bps.GaussianMlp.from_state_dict(missing)
    no_bias = {k: v for k, v in good.items() if k != "layers.0.bias"}
    with pytest.raises(KeyError, match='no "layers.0.bias"'):
        bps.GaussianMlp.from_state_dict(no_bias)


class Slow(PyGridworld):
    """A gridworld whose steps take a millisecond, so that a run lasts long enough."""

    def step(self, action):
        time.sleep(0.001)
        return super().step(action)


@pytest.mark.skipif(
    threading.current_thread() is not threading.main_thread(), reason="signals need the main thread"
)
@pytest.mark.parametrize("where", ["built-in", "python"])
def test_ctrl_c_during_a_search_raises_keyboard_interrupt_promptly(pi1, where):
    # A run of 10⁶ iterations takes hours; SIGINT after 0.5 s must end it within 5 s (the
    # built-in domain checks between batches of 100 trajectories, about 1 ms each; the
    # Python environment at its next step).
    # Python's own SIGINT handler for the test: a process started in the background by a
    # non-interactive shell inherits SIGINT ignored, and Python then installs none, so the
    # signal would never become a KeyboardInterrupt and the search would run for hours.
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    timer = threading.Timer(0.5, lambda: os.kill(os.getpid(), signal.SIGINT))
    start = time.monotonic()
    timer.start()
    try:
        with pytest.raises(KeyboardInterrupt):
            if where == "built-in":
                bps.search("gridworld", "pi1", iterations=10**6)
            else:
                bps.search(Slow(), pi1, iterations=10**6, horizon=100)
    finally:
        timer.cancel()
        signal.signal(signal.SIGINT, previous)
    assert time.monotonic() - start < 5.5


def test_one_environment_object_in_two_searches_at_once_is_refused(pi1):
    env = Slow()
    errors = []
    started = threading.Event()

    def first():
        started.set()
        bps.search(env, pi1, iterations=20, batch=20, horizon=100)

    thread = threading.Thread(target=first)
    thread.start()
    started.wait()
    time.sleep(0.2)
    try:
        bps.search(env, pi1, iterations=1, batch=2, horizon=100)
    except RuntimeError as error:
        errors.append(str(error))
    thread.join()
    assert errors and "already in use by another bps.search" in errors[0]
    # Once the first search has ended, the object is free again; two objects run at once.
    bps.search(env, pi1, iterations=1, batch=2, horizon=100)
    results = []
    threads = [
        threading.Thread(
            target=lambda: results.append(
                bps.search(PyGridworld(), pi1, iterations=2, batch=10, horizon=100)["estimate"]
            )
        )
        for _ in range(2)
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    # Same seed, same environment class: the same numbers in both threads.
    assert len(results) == 2 and results[0] == results[1]


class Returns:
    """A gridworld whose step returns `result(observation, reward, terminated, truncated)`."""

    def __init__(self, result):
        self.inner = PyGridworld()
        self.result = result

    def reset(self, *, seed=None, options=None):
        return self.inner.reset(seed=seed)

    def step(self, action):
        return self.result(*self.inner.step(action)[:4])


@pytest.mark.parametrize(
    "result, message",
    [
        (lambda o, r, t, tr: (o, r, t, {}), "got a tuple of 4 .*old gym API"),
        (lambda o, r, t, tr: (o, r, t, tr, {}, 0), "got a tuple of 6"),
        (lambda o, r, t, tr: [o, r, t, tr, {}], "got a list of 5 values"),
        (lambda o, r, t, tr: (o, str(r), t, tr, {}), r"reward \(element 1\) '-1.0' \(str\)"),
        (lambda o, r, t, tr: (o, r, int(t), tr, {}), r"terminated \(element 2\) 0 \(int\)"),
        (lambda o, r, t, tr: (o, r, t, None, {}), r"truncated \(element 3\) None"),
    ],
)
def test_a_wrong_step_result_is_named_by_its_length_or_element(pi1, result, message):
    with pytest.raises(TypeError, match=message):
        bps.search(Returns(result), pi1, iterations=1, batch=2, horizon=10)


def test_huge_rewards_say_to_rescale(pi1):
    huge = Returns(lambda o, r, t, tr: (o, 1e308 if r > 0 else r, t, tr, {}))
    with pytest.raises(bps.BpsError, match="rescale the rewards"):
        bps.search(huge, pi1, method="bpg", iterations=2, batch=10, horizon=100)


def test_a_nan_in_a_dict_names_the_field():
    steps = [{"reward": float("nan"), "behavior_prob": 0.5, "target_prob": 0.5}]
    with pytest.raises(bps.BpsError, match='field "reward" is NaN.*finite'):
        bps.estimate([{"steps": steps}])


class Spaces(PyGridworld):
    """The gridworld declaring gymnasium-like spaces (attributes n, start, shape)."""

    class Discrete:
        def __init__(self, n, start=0):
            self.n, self.start = n, start

        def __repr__(self):
            return f"Discrete({self.n})" if self.start == 0 else f"Discrete({self.n}, start={self.start})"

    class Box:
        def __init__(self, shape):
            self.shape = shape

        def __repr__(self):
            return f"Box({self.shape})"

    def __init__(self, actions, observations):
        super().__init__()
        self.action_space, self.observation_space = actions, observations


def test_a_policy_that_does_not_fit_the_declared_spaces_is_refused_before_the_first_step():
    D, B = Spaces.Discrete, Spaces.Box
    cases = [
        (Spaces(D(4), D(16)), bps.SoftmaxTable(np.zeros((16, 5))), "the policy has 5 actions, but env.action_space is Discrete\\(4\\)"),
        (Spaces(D(4, start=1), D(16)), bps.SoftmaxTable(np.zeros((16, 4))), "actions start at 1"),
        (Spaces(D(4), D(20)), bps.SoftmaxTable(np.zeros((16, 4))), "observation_space is Discrete\\(20\\), but the policy has states 0..16"),
        (Spaces(B((1,)), D(16)), bps.SoftmaxTable(np.zeros((16, 4))), "not Discrete"),
        (Spaces(B((2,)), B((3,))), bps.GaussianMlp(3, 1), "action_dim is 1, but env.action_space is Box\\(\\(2,\\)\\) \\(2 values\\)"),
        (Spaces(B((1,)), B((4,))), bps.GaussianMlp(3, 1), "obs_dim is 3, but env.observation_space"),
        (Spaces(D(4), B((3,))), bps.GaussianMlp(3, 1), "action_space is Discrete\\(4\\), which is discrete"),
    ]
    for env, policy, message in cases:
        with pytest.raises(ValueError, match=message):
            bps.search(env, policy, iterations=1, batch=2, horizon=10)
        assert env.seeds == [], "refused before the first reset"
    # Spaces that fit run as before.
    run = bps.search(Spaces(D(4), D(16)), bps.SoftmaxTable(np.zeros((16, 4))), iterations=1, batch=2, horizon=100)
    assert run["n_trajectories"] == 2
