"""openpi checkpoint loading: synthetic orbax checkpoints in openpi's exact layout, path diffs, partial loads."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from amc_jax.nn import Pi05
from amc_jax.nn import get_variant
from amc_jax.nn import param_shapes
from amc_jax.paths import flatten
from amc_jax.paths import unflatten
from amc_jax.weights import CheckpointMismatchError
from amc_jax.weights import load_params
from amc_jax.weights import restore_checkpoint
from amc_jax.weights import save_openpi_checkpoint
from amc_jax.weights import tree_diff


@pytest.fixture(scope="module")
def shapes():
    """Backbone shapes (openpi tree) and the same model with the AMC cross-attention (extra keys)."""
    cfg = get_variant("tiny", action_horizon=4, max_token_len=8)
    return param_shapes(Pi05(cfg)), param_shapes(Pi05(cfg.replace(amc_xattn=True)))


def _values(shapes, seed=0):
    rs = np.random.RandomState(seed)
    return jax.tree.map(lambda s: rs.normal(size=s.shape).astype(np.float32), shapes)


def test_flatten_roundtrip_and_errors():
    tree = {"a": {"b": 1, "c": {"d": 2}}, "e": 3}
    flat = flatten(tree)
    assert flat == {"a/b": 1, "a/c/d": 2, "e": 3}
    assert unflatten(flat) == tree
    with pytest.raises(ValueError, match="separator"):
        flatten({"a/b": 1})
    with pytest.raises(ValueError, match="under the leaf"):
        unflatten({"a": 1, "a/b": 2})


@pytest.mark.parametrize("nnx_values", [False, True])
def test_openpi_layout_checkpoint_loads(tmp_path, shapes, nnx_values):
    base, _ = shapes
    vals = _values(base)
    save_openpi_checkpoint(tmp_path / "params", vals, nnx_values=nnx_values)
    if nnx_values:  # really written with trailing "value" leaves, as nnx.State checkpoints are
        import orbax.checkpoint as ocp

        raw = ocp.PyTreeCheckpointer().restore((tmp_path / "params").resolve())
        assert "value" in raw["params"]["action_in_proj"]["kernel"]
    target = jax.tree.map(lambda s: jax.ShapeDtypeStruct(s.shape, jnp.bfloat16), base)
    loaded = load_params(tmp_path / "params", target)
    fl, fv = flatten(loaded), flatten(vals)
    assert fl.keys() == fv.keys()
    for k in fv:
        assert fl[k].dtype == jnp.bfloat16
        np.testing.assert_allclose(np.asarray(fl[k], np.float32), fv[k], rtol=1e-2, atol=1e-2)
    flat = restore_checkpoint(tmp_path)  # the step directory holding params/ works too
    np.testing.assert_array_equal(flat["PaliGemma/llm/layers/mlp/linear"], fv["PaliGemma/llm/layers/mlp/linear"])


def test_wrong_shape_and_missing_key_name_the_path(tmp_path, shapes):
    base, _ = shapes
    flat = flatten(_values(base))
    flat["PaliGemma/llm/layers/attn/q_einsum/w"] = flat["PaliGemma/llm/layers/attn/q_einsum/w"][:, :1]
    del flat["time_mlp_out/bias"]
    flat["extra/thing"] = np.zeros(3, np.float32)
    save_openpi_checkpoint(tmp_path / "params", unflatten(flat))
    with pytest.raises(CheckpointMismatchError) as err:
        load_params(tmp_path / "params", base)
    msg = str(err.value)
    assert "shape      PaliGemma/llm/layers/attn/q_einsum/w" in msg
    assert "missing    time_mlp_out/bias" in msg
    assert "unexpected extra/thing" in msg
    assert "3 problems" in msg


def test_partial_load_takes_missing_keys_from_init(shapes):
    base, with_x = shapes
    ckpt = _values(base, seed=1)
    init = _values(with_x, seed=2)
    with pytest.raises(CheckpointMismatchError, match="missing    PaliGemma/llm/layers/amc_xattn/q/kernel"):
        load_params(ckpt, with_x)
    loaded = flatten(load_params(ckpt, with_x, missing="init", init_params=init))
    fc, fi = flatten(ckpt), flatten(init)
    for k, v in loaded.items():
        np.testing.assert_array_equal(np.asarray(v), fc[k] if k in fc else fi[k])
    assert any("amc_xattn" in k for k in loaded) and not any("amc_xattn" in k for k in fc)
    with pytest.raises(ValueError, match="no init_params"):
        load_params(ckpt, with_x, missing="init")


def test_dtype_kind_mismatch_and_tree_diff(shapes):
    base, with_x = shapes
    vals = flatten(_values(base))
    vals["action_in_proj/bias"] = vals["action_in_proj/bias"].astype(np.int32)
    with pytest.raises(CheckpointMismatchError, match="dtype      action_in_proj/bias"):
        load_params(vals, base)
    diff = tree_diff(_values(base), with_x)
    assert any(line.startswith("missing    PaliGemma/llm/layers/amc_xattn/") for line in diff)
    assert tree_diff(_values(base), base) == []


def test_missing_directory():
    with pytest.raises(FileNotFoundError, match="checkpoint directory not found"):
        restore_checkpoint("/nonexistent/ckpt/params")
