"""bps.estimate on columnar arrays (a dict of equal-length arrays, one row per step) equals the
JSON Lines path to the last bit, for every estimator and interval, and refuses malformed
columns with a message naming the column and the row."""

import json

import numpy as np
import pytest

import bps
from test_estimate import ESTIMATORS, same_bits

UNBIASED = ["mc", "is", "pdis", "dr"]


def generated_columns(seed=0, episodes=40):
    """Episodes of 1 to 6 steps: 2-D continuous states, three discrete actions, rewards in
    [-1, 1], behavior probabilities in [0.2, 0.6] and target ones in [0.1, 0.9] (so every
    per-step ratio is at most 4.5), and a made-up v̂, q̂."""
    rng = np.random.default_rng(seed)
    lengths = rng.integers(1, 7, size=episodes)
    rows = int(lengths.sum())
    # Ids in no particular order: only contiguity matters.
    ids = rng.permutation(1000)[:episodes]
    return {
        "episode": np.repeat(ids, lengths),
        "reward": rng.uniform(-1, 1, rows),
        "behavior_log_prob": np.log(rng.uniform(0.2, 0.6, rows)),
        "target_log_prob": np.log(rng.uniform(0.1, 0.9, rows)),
        "v_hat": rng.normal(0, 1, rows),
        "q_hat": rng.normal(0, 1, rows),
        "state": rng.normal(0, 1, (rows, 2)),
        "action": rng.integers(0, 3, rows),
    }


def as_dicts(columns):
    """The same steps in the `{"steps": [...]}` schema, one dict per episode, as Python floats
    (json.dumps writes their shortest round-trip repr, so the bits survive)."""
    trajectories = []
    previous = None
    for row in range(len(columns["episode"])):
        if columns["episode"][row] != previous:
            trajectories.append({"steps": []})
            previous = columns["episode"][row]
        step = {name: float(columns[name][row]) for name in
                ["reward", "behavior_log_prob", "target_log_prob", "v_hat", "q_hat"]}
        step["state"] = [float(x) for x in columns["state"][row]]
        step["action"] = int(columns["action"][row])
        trajectories[-1]["steps"].append(step)
    return trajectories


COLUMNS = generated_columns()
DICTS = as_dicts(COLUMNS)


@pytest.fixture(scope="module")
def jsonl(tmp_path_factory):
    path = tmp_path_factory.mktemp("columnar") / "logs.jsonl"
    path.write_text("".join(json.dumps(t) + "\n" for t in DICTS))
    return path


def test_the_generated_data_has_the_episodes_it_was_made_with():
    assert len(DICTS) == 40
    assert sum(len(t["steps"]) for t in DICTS) == len(COLUMNS["reward"])
    # MC by hand: the mean of the episodes' summed rewards.
    returns = [sum(s["reward"] for s in t["steps"]) for t in DICTS]
    assert bps.estimate(COLUMNS, "mc")["estimate"] == pytest.approx(np.mean(returns), abs=1e-12)


@pytest.mark.parametrize("estimator", ESTIMATORS)
@pytest.mark.parametrize("gamma", [1.0, 0.95])
def test_columnar_equals_the_json_lines_path_bit_for_bit(estimator, gamma, jsonl):
    expected = bps.estimate(jsonl, estimator, gamma)
    same_bits(bps.estimate(COLUMNS, estimator, gamma), expected)
    same_bits(bps.estimate(DICTS, estimator, gamma), expected)


# Per-trajectory values: |return| <= 6 for mc; the weight is at most 4.5^6 < 1e4, so
# |IS, PDIS, DR values| < 1e4 * (6 + 6 * |v̂, q̂| terms) well inside 1e7.
RANGES = {"mc": (-6.0, 6.0), "is": (-1e7, 1e7), "pdis": (-1e7, 1e7), "dr": (-1e7, 1e7)}


@pytest.mark.parametrize("estimator", UNBIASED)
@pytest.mark.parametrize("ci", ["normal", "t", "bootstrap", "bernstein", "betting", "betting-cs"])
def test_columnar_intervals_equal_the_json_lines_path_bit_for_bit(estimator, ci, jsonl):
    kwargs = {"ci": ci, "lower_bound": 0.9, "seed": 5}
    if ci in ("bernstein", "betting", "betting-cs"):
        kwargs["value_range"] = RANGES[estimator]
    expected = bps.estimate(jsonl, estimator, **kwargs)
    assert expected["ci_method"] is not None
    same_bits(bps.estimate(COLUMNS, estimator, **kwargs), expected)


def test_other_dtypes_strides_and_lists_give_the_same_bits():
    """int32 ids, a strided float view, a Fortran-ordered state and plain lists are each
    converted once, to the same numbers."""
    expected = bps.estimate(COLUMNS, "dr", ci="t")
    doubled = np.repeat(COLUMNS["reward"], 2)
    other = dict(COLUMNS)
    other["episode"] = COLUMNS["episode"].astype(np.int32)
    other["reward"] = doubled[::2]
    other["state"] = np.asfortranarray(COLUMNS["state"])
    other["action"] = COLUMNS["action"].astype(np.uint8)
    other["v_hat"] = COLUMNS["v_hat"].tolist()
    assert not other["reward"].flags.c_contiguous
    same_bits(bps.estimate(other, "dr", ci="t"), expected)
    # The caller's arrays are read, never written.
    assert np.array_equal(other["reward"], COLUMNS["reward"])


def test_a_one_dimensional_float_state_is_continuous_of_dimension_one():
    columns = {"episode": [0, 0, 1], "reward": [1.0, 2.0, 4.0], "state": [0.5, 1.5, 2.0]}
    assert bps.estimate(columns, "mc")["estimate"] == 3.5
    columns["state"] = [0.5, float("nan"), 2.0]
    with pytest.raises(bps.BpsError, match=r'^row 1 \(episode 0, step 1\): column "state" has a '
                                           r"coordinate that is not finite"):
        bps.estimate(columns, "mc")


BASE = {"episode": np.array([3, 3, 8]), "reward": np.array([1.0, 2.0, 3.0])}


@pytest.mark.parametrize(
    "change, message",
    [
        ({"reward": np.array([1.0, 2.0])},
         r'^column "reward" has 2 rows, but column "episode" has 3: every column has one row'),
        ({"reward": None}, r'^column "reward" is missing'),
        ({"reward": np.array([1.0, np.inf, 3.0])},
         r'^row 1 \(episode 3, step 1\): column "reward" is not finite \(inf\)'),
        ({"reward": np.array(["a", "b", "c"])},
         r'^column "reward" has dtype <U1, which cannot be converted: it must hold numbers'),
        ({"reward": np.array([1.0, None, 3.0])},
         r'^column "reward" has dtype object, which cannot be converted'),
        ({"episode": np.array([3.0, 3.0, 8.0])},
         r'^column "episode" has dtype float64, which cannot be converted: it must hold integers'),
        ({"reward": np.ones((3, 2))},
         r'^column "reward" is 2-D \(shape \(3, 2\)\): it must be a 1-D array'),
        ({"reward": np.float64(1.0)}, r'^column "reward" is 0-D'),
        ({"episode": np.array([3, 8, 3])},
         r'^column "episode" has episode 3 again at row 2, but its rows ended at row 0: the rows '
         r"of an episode must be contiguous"),
        ({"action": np.array([0, -1, 2])},
         r'^row 1 \(episode 3, step 1\): column "action" is -1, a negative number'),
        # Above 0 is refused for a discrete action only (a density may exceed 1).
        ({"behavior_log_prob": np.array([-0.1, 0.2, -0.3]), "target_log_prob": np.zeros(3),
          "action": np.array([0, 1, 0])},
         r'^row 1 \(episode 3, step 1\): column "behavior_log_prob" is 0.2, above 0'),
        ({"behavior_log_prob": np.array([-0.1, np.nan, -0.3]), "target_log_prob": np.zeros(3)},
         r'^row 1 \(episode 3, step 1\): column "behavior_log_prob" is not finite \(NaN\)'),
        ({"target_log_prob": np.zeros(3)}, r'^column "behavior_log_prob" is missing, and IS needs it'),
        ({"colour": np.zeros(3)}, r'^unknown column "colour" \(columnar data holds only "episode"'),
        ({"episode": np.array([], dtype=int), "reward": np.array([])},
         r'^column "episode" has no rows'),
    ],
)
def test_malformed_columns_are_refused_naming_column_and_row(change, message):
    columns = {**BASE, **change}
    columns = {k: v for k, v in columns.items() if v is not None}
    with pytest.raises(bps.BpsError, match=message):
        bps.estimate(columns, "is" if "target_log_prob" in change else "mc")


def test_an_empty_dict_is_refused():
    with pytest.raises(bps.BpsError, match=r"^trajectories is an empty dict: columnar data needs "
                                           r'at least the columns "episode" and "reward"'):
        bps.estimate({}, "mc")


def test_dr_names_the_model_column_it_lacks():
    columns = {k: v for k, v in COLUMNS.items() if k != "q_hat"}
    bps.estimate(columns, "pdis")
    with pytest.raises(bps.BpsError, match=r'^column "q_hat" is missing, and DR needs it'):
        bps.estimate(columns, "dr")
