"""DR's value model on the continuous domains from Python: `model=` chooses it as `--model`
does, the record equals `bps bpg --json` to the last bit, and bad combinations are refused with
the command line's message in keyword form."""

import pytest

import bps
from conftest import cli_json

SMALL = dict(iterations=2, batch=30, seed=3)


@pytest.mark.parametrize("model", ["state", "action"])
def test_model_equals_the_command_line(model):
    result = bps.search("cartpole-swingup", "pie", method="dr-bpg", model=model, **SMALL)
    expected = cli_json(
        "bpg", "--domain", "cartpole-swingup", "--policy", "pie", "--method", "dr-bpg",
        "--model", model, "--iterations", "2", "--batch", "30", "--seed", "3",
    )
    assert isinstance(result.pop("behavior"), bps.GaussianMlp)
    assert result == expected
    assert result["model"] == model
    # No model before the first refit; the second batch records its model's held-out R².
    assert result["iterations"][0]["model_r_squared"] is None
    assert isinstance(result["iterations"][1]["model_r_squared"], float)


def test_the_action_value_model_is_the_default_on_the_continuous_domains():
    default = bps.search("acrobot", "pie", method="dr", **SMALL)
    action = bps.search("acrobot", "pie", method="dr", model="action", **SMALL)
    state = bps.search("acrobot", "pie", method="dr", model="state", **SMALL)
    assert default == action
    assert default["iterations"][1]["batch_mean"] != state["iterations"][1]["batch_mean"]


def test_model_is_refused_where_it_means_nothing():
    with pytest.raises(bps.BpsError, match="model= has no effect on method= bpg"):
        bps.search("cartpole-swingup", "pie", method="bpg", model="action", **SMALL)
    with pytest.raises(bps.BpsError, match="model= is for the continuous domains"):
        bps.search("gridworld", "pi1", method="dr", model="action", **SMALL)
    with pytest.raises(ValueError, match="unknown model"):
        bps.search("cartpole-swingup", "pie", method="dr", model="q", **SMALL)
