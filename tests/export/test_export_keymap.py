"""The declarative key map: round trip, paper-variant coverage without allocation, serializability, op inverses."""

from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from amc_jax.export import keymap  # noqa: E402

pytestmark = pytest.mark.torch


def test_round_trip_through_safetensors(tiny_policy, exported):
    """export -> torch keys (read back by safetensors.torch) -> inverse map -> the identical JAX tree."""
    from safetensors.torch import load_file

    from amc_jax.export import import_tensors

    _, _, flat = tiny_policy
    out, summary = exported
    tensors = {k: v.numpy() for k, v in load_file(str(out / "model.safetensors")).items()}
    back = import_tensors(tensors, out)
    dropped = set(summary["dropped"])
    assert dropped == {k for k in flat if k.startswith("force/predictor/")}, "only B1's predictor is training-only"
    assert set(back) == set(flat) - dropped
    for k, v in back.items():
        assert v.dtype == flat[k].dtype and v.shape == flat[k].shape, k
        np.testing.assert_array_equal(v, flat[k], err_msg=k)
    assert summary["jax_params"] == summary["torch_params"] + summary["dropped_params"]


def test_keymap_json_lists_every_leaf(tiny_policy, exported):
    _, _, flat = tiny_policy
    km = json.loads((exported[0] / "keymap.json").read_text())
    assert set(km["entries"]) == set(flat)
    assert km["rules"] == keymap.RULES  # the rules are stored verbatim (plain JSON data)
    e = km["entries"]["PaliGemma/llm/layers/attn/kv_einsum/w"]
    assert [t["key"] for t in e["targets"]] == [f"llm.layers.{i}.attn.{p}.weight" for i in range(2) for p in "kv"]
    assert e["ops"] and e["split"] == ["k", "v"] and e["stacked"]


def _shapes(variant: str):
    from amc_jax.nn.config import get_variant
    from amc_jax.nn.policy import model_from_config
    from amc_jax.nn.policy import policy_param_shapes
    from amc_jax.paths import flatten

    model = model_from_config(get_variant(variant))
    return model, {k: tuple(v.shape) for k, v in flatten(policy_param_shapes(model)).items()}


@pytest.mark.parametrize("variant", ["paper", "small"])
def test_variant_fully_covered(variant):
    """Every paper- (and small-) variant leaf (eval_shape, nothing allocated) maps, and the torch module built on the
    meta device has exactly the mapped keys with the mapped shapes: no leaf unmapped, no torch parameter left
    uninitialized."""
    import amc_torch
    from amc_jax.export import config_dict

    model, shapes = _shapes(variant)
    plan = keymap.plan(shapes)
    assert set(plan) == set(shapes)
    mapped = {t["key"]: tuple(t["shape"]) for e in plan.values() for t in e["targets"]}
    module = amc_torch.build(config_dict(model.config, model.amc_config, model.force_config), "meta")
    state = {k: tuple(v.shape) for k, v in module.state_dict().items()}
    assert all(v.is_meta for v in module.state_dict().values())
    assert sorted(state.keys() - mapped.keys()) == [], "torch parameters no JAX leaf initializes"
    assert sorted(mapped.keys() - state.keys()) == [], "mapped keys the torch module does not have"
    wrong = {k: (mapped[k], state[k]) for k in state if mapped[k] != state[k]}
    assert wrong == {}
    n_jax = sum(int(np.prod(s)) for k, s in shapes.items() if not plan[k]["drop"])
    assert n_jax == sum(p.numel() for p in module.parameters())
    if variant == "paper":
        assert n_jax > 3_300_000_000  # the 3.35B backbone plus the AMC and force routes


def test_unmapped_leaf_is_an_error_naming_it():
    shapes = {"PaliGemma/llm/embedder/input_embedding": (8, 4), "amc/new_head/kernel": (3, 2)}
    with pytest.raises(keymap.KeyMapError, match="amc/new_head/kernel"):
        keymap.plan(shapes)


def test_duplicate_torch_key_is_an_error():
    rules = [keymap._rule(r"a/(x|y)", "same.key")]
    with pytest.raises(keymap.KeyMapError, match="same.key"):
        keymap.plan({"a/x": (2,), "a/y": (2,)}, rules)


def test_bad_split_and_squeeze_are_errors():
    with pytest.raises(keymap.KeyMapError, match="split"):
        keymap.plan({"PaliGemma/llm/layers/attn/kv_einsum/w": (2, 3, 1, 8, 4)})
    with pytest.raises(keymap.KeyMapError, match="squeeze"):
        keymap.plan({"PaliGemma/img/pos_embedding": (2, 16, 8)})


@pytest.mark.parametrize("seed", range(5))
def test_ops_invert_exactly(seed):
    """Random stacked/split rules with random op chains: invert(apply(x)) == x, shapes predicted by plan()."""
    rng = np.random.default_rng(seed)
    shape = tuple(int(s) for s in rng.integers(1, 4, size=4))
    ops = [
        {"op": "transpose", "axes": [int(a) for a in rng.permutation(2)]},
        {"op": "merge", "start": 0, "stop": 2},
    ]
    rules = [keymap._rule(r"w", "m.layers.{i}.{part}", ops, stacked=True, split=[f"p{j}" for j in range(shape[1])])]
    x = rng.standard_normal(shape).astype(np.float32)
    out, plan = keymap.apply({"w": x}, rules)
    assert len(out) == shape[0] * shape[1]
    for t in plan["w"]["targets"]:
        assert list(out[t["key"]].shape) == t["shape"]
    np.testing.assert_array_equal(
        out["m.layers.0.p0"], x[0, 0].T.reshape(-1) if ops[0]["axes"] == [1, 0] else x[0, 0].reshape(-1)
    )
    np.testing.assert_array_equal(keymap.invert(out, plan, rules)["w"], x)


def test_dense_transpose_matches_torch_linear():
    """The flax Dense convention (x @ kernel) equals torch Linear (x @ weight.T) after the map's transpose."""
    rng = np.random.default_rng(0)
    k, b = rng.standard_normal((5, 3)).astype(np.float32), rng.standard_normal(3).astype(np.float32)
    out, _ = keymap.apply({"action_in_proj/kernel": k, "action_in_proj/bias": b})
    lin = torch.nn.Linear(5, 3)
    lin.load_state_dict({"weight": torch.from_numpy(out["action_in_proj.weight"]), "bias": torch.from_numpy(b)})
    x = rng.standard_normal((2, 5)).astype(np.float32)
    np.testing.assert_allclose(lin(torch.from_numpy(x)).detach().numpy(), x @ k + b, rtol=1e-6, atol=1e-6)
