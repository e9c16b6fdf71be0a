"""bps.estimate equals `bps estimate --json` to the last bit, from a file or from dicts."""

import json
import math
import struct

import numpy as np
import pytest

import bps
from conftest import LOGS, cli_json, run_cli

ESTIMATORS = ["mc", "is", "pdis", "wis", "wpdis", "dr", "wdr"]


def bits(x):
    return None if x is None else struct.pack("<d", x)


def same_bits(a, b):
    assert a.keys() == b.keys()
    for key in a:
        if isinstance(a[key], float):
            assert bits(a[key]) == bits(b[key]), key
        elif isinstance(a[key], list):
            assert [bits(v) for v in a[key]] == [bits(v) for v in b[key]], key
        else:
            assert a[key] == b[key], key


@pytest.mark.parametrize("estimator", ESTIMATORS)
@pytest.mark.parametrize("gamma", [1.0, 0.9])
def test_estimate_equals_the_command_line_bit_for_bit(estimator, gamma):
    expected = cli_json("estimate", "--data", str(LOGS), "--estimator", estimator, "--gamma", str(gamma))
    same_bits(bps.estimate(str(LOGS), estimator, gamma), expected)
    same_bits(bps.estimate(LOGS, estimator=estimator, gamma=gamma), expected)
    trajectories = [json.loads(line) for line in LOGS.read_text().splitlines() if line.strip()]
    same_bits(bps.estimate(trajectories, estimator, gamma), expected)


@pytest.mark.parametrize(
    "ci, lower, extra",
    [
        ("normal", 0.9, {}),
        ("t", None, {}),
        ("bootstrap", 0.95, {"seed": 3}),
        ("betting", 0.95, {"value_range": (-550.0, 101.0)}),
    ],
)
def test_the_interval_arguments_equal_the_command_line_flags(ci, lower, extra):
    flags = ["--ci", ci]
    if lower is not None:
        flags += ["--lower-bound", str(lower)]
    if "seed" in extra:
        flags += ["--seed", str(extra["seed"])]
    if "value_range" in extra:
        flags += ["--value-range", "{},{}".format(*extra["value_range"])]
    expected = cli_json("estimate", "--data", str(LOGS), "--estimator", "mc", *flags)
    result = bps.estimate(LOGS, "mc", ci=ci, lower_bound=lower, **extra)
    same_bits(result, expected)
    assert result["ci_method"] == ci
    assert (result["lower_bound"] is None) == (lower is None)


def test_interval_arguments_that_cannot_apply_are_refused():
    with pytest.raises(bps.BpsError, match="needs value_range= LO,HI"):
        bps.estimate(LOGS, "mc", ci="bernstein")
    with pytest.raises(bps.BpsError, match="wis is self-normalised"):
        bps.estimate(LOGS, "wis", ci="normal")
    with pytest.raises(bps.BpsError, match="lower_bound= must lie strictly between 0 and 1"):
        bps.estimate(LOGS, "is", lower_bound=1.5)
    with pytest.raises(ValueError, match="unknown ci"):
        bps.estimate(LOGS, "is", ci="wald")
    with pytest.raises(ValueError, match="value_range must be"):
        bps.estimate(LOGS, "mc", ci="betting", value_range=(1.0, 0.0))


def test_numpy_values_in_dicts_are_read_as_their_numbers():
    trajectories = [json.loads(line) for line in LOGS.read_text().splitlines() if line.strip()]
    for trajectory in trajectories:
        for step in trajectory["steps"]:
            step["reward"] = np.float64(step["reward"])
            step["state"] = np.int64(step["state"])
    same_bits(bps.estimate(trajectories, "pdis"), cli_json("estimate", "--data", str(LOGS), "--estimator", "pdis"))


def test_is_by_hand_on_two_trajectories():
    # IS = mean of w·G with w = exp(Σ target − behavior log-probabilities).
    steps = lambda r, b, t: {"steps": [{"state": 0, "action": 0, "reward": r, "behavior_log_prob": b, "target_log_prob": t}]}
    data = [steps(1.0, math.log(0.5), math.log(0.25)), steps(3.0, math.log(0.25), math.log(0.5))]
    result = bps.estimate(data, "is")
    assert result["estimate"] == pytest.approx((0.5 * 1.0 + 2.0 * 3.0) / 2, rel=1e-14)
    assert result["n_trajectories"] == 2


@pytest.mark.parametrize(
    "line",
    [
        '{"steps": [{"state": 0, "action": 0, "behavior_log_prob": -1.0, "target_log_prob": -1.0}]}',
        '{"steps": [{"state": 0, "action": 0, "reward": NaN, "behavior_log_prob": -1.0, "target_log_prob": -1.0}]}',
        'not json',
        '{"stops": []}',
    ],
)
def test_bad_data_has_the_command_lines_message(tmp_path, line):
    path = tmp_path / "bad.jsonl"
    path.write_text(line + "\n")
    code, _, err = run_cli("estimate", "--data", str(path), "--estimator", "is")
    assert code != 0
    with pytest.raises(bps.BpsError) as raised:
        bps.estimate(str(path), "is")
    assert "error: " + str(raised.value) == err.strip()
    if "NaN" not in line and line.startswith("{"):
        # The same data as a dict: the same message (the dict is line 1).
        with pytest.raises(bps.BpsError) as from_dicts:
            bps.estimate([json.loads(line)], "is")
        assert str(from_dicts.value) == str(raised.value).replace(str(path), "the input")


def test_bad_arguments():
    with pytest.raises(ValueError, match="unknown estimator"):
        bps.estimate(str(LOGS), "nope")
    with pytest.raises(bps.BpsError, match=r"gamma= must lie in \[0, 1\]"):
        bps.estimate(str(LOGS), "is", gamma=1.5)
    with pytest.raises(TypeError, match="list of"):
        bps.estimate(42)
    with pytest.raises(bps.BpsError, match="missing.jsonl"):
        bps.estimate("missing.jsonl")
