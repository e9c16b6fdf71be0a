"""from_state_dict reads the names PyTorch gives a stack of nn.Linear layers: an nn.ModuleList
(`layers.0.weight`), an nn.Sequential with activations between the layers (`0.weight`,
`2.weight`: the activations have no parameters, so their indices are skipped) and a Sequential
under an attribute (`net.0.weight`). The expected outputs are computed here with NumPy, with
PyTorch's convention y = W x + b for W of shape (out, in)."""

import numpy as np
import pytest

import bps


def layers(rng, widths):
    return [(rng.normal(size=(n_out, n_in)), rng.normal(size=n_out))
            for n_in, n_out in zip(widths, widths[1:])]


def named(stack, prefix, indices):
    state = {}
    for (w, b), i in zip(stack, indices):
        state[f"{prefix}{i}.weight"] = w
        state[f"{prefix}{i}.bias"] = b
    return state


def forward(stack, obs):
    x = obs
    for l, (w, b) in enumerate(stack):
        x = w @ x + b
        if l < len(stack) - 1:
            x = np.tanh(x)
    return x


@pytest.mark.parametrize("prefix,indices", [("", (0, 2, 4)), ("net.", (0, 2, 4)),
                                            ("policy.layers.", (0, 1, 2))])
def test_a_sequential_state_dict_gives_the_networks_probabilities(prefix, indices):
    rng = np.random.default_rng(5)
    stack = layers(rng, [4, 6, 5, 3])
    policy = bps.CategoricalMlp.from_state_dict(named(stack, prefix, indices))
    assert (policy.obs_dim, policy.n_actions, policy.hidden) == (4, 3, [6, 5])
    obs = rng.normal(size=4)
    logits = forward(stack, obs)
    expected = np.exp(logits - logits.max())
    expected /= expected.sum()
    assert np.allclose(policy.probs(obs), expected, rtol=1e-12, atol=0)


def test_a_sequential_gaussian_state_dict_gives_the_networks_mean():
    rng = np.random.default_rng(6)
    stack = layers(rng, [3, 5, 2])
    state = dict(named(stack, "", (0, 2)), log_std=np.array([-0.3, 0.1]))
    policy = bps.GaussianMlp.from_state_dict(state)
    assert (policy.obs_dim, policy.action_dim, policy.hidden) == (3, 2, [5])
    obs = rng.normal(size=3)
    assert np.allclose(policy.mean(obs), forward(stack, obs), rtol=1e-12, atol=1e-14)


def test_state_dicts_that_are_not_one_linear_stack_are_refused_naming_the_keys():
    rng = np.random.default_rng(7)
    stack = layers(rng, [4, 3, 2])
    good = named(stack, "", (0, 2))
    # Two stacks (an actor and a critic in one module): which one is meant is not guessed.
    both = dict(good, **named(stack, "critic.", (0, 2)))
    with pytest.raises(KeyError, match=r'layers under 2 prefixes, "" and "critic\."'):
        bps.CategoricalMlp.from_state_dict(both)
    # A LayerNorm between the layers has a 1-D weight: only nn.Linear layers are read.
    norm = dict(good, **{"1.weight": np.ones(3), "1.bias": np.zeros(3)})
    with pytest.raises(ValueError, match=r"1\.weight must be a non-empty 2-D array.*nn\.Linear"):
        bps.CategoricalMlp.from_state_dict(norm)
    # Shapes that do not chain name both layers.
    unchained = dict(good, **{"2.weight": np.zeros((2, 5))})
    with pytest.raises(ValueError, match=r"2\.weight has 5 inputs, but layer 0 has 3 outputs \(0\.weight\)"):
        bps.CategoricalMlp.from_state_dict(unchained)
    # A bias-free layer (nn.Linear(..., bias=False)) is missing its bias.
    no_bias = {k: v for k, v in good.items() if k != "2.bias"}
    with pytest.raises(KeyError, match=r'no "2\.bias"'):
        bps.CategoricalMlp.from_state_dict(no_bias)
    # Unknown keys list what was expected.
    with pytest.raises(KeyError, match=r'unknown key "running_mean": expected 0, 2 \(weight and bias\)'):
        bps.CategoricalMlp.from_state_dict(dict(good, running_mean=np.zeros(3)))
    # A weight that is not finite says so.
    bad = dict(good, **{"0.weight": np.full((3, 4), np.nan)})
    with pytest.raises(ValueError, match=r"0\.weight\[0\] is not finite"):
        bps.CategoricalMlp.from_state_dict(bad)
