"""SigLIP ViT against a float64 numpy reference; config validation and parameter counts of the variants."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import test_backbone_reference as ref

from amc_jax.nn import Pi05
from amc_jax.nn import get_variant
from amc_jax.nn import num_params
from amc_jax.nn import param_shapes
from amc_jax.nn.config import SIGLIP_VARIANTS
from amc_jax.nn.config import GemmaConfig
from amc_jax.nn.config import SiglipConfig
from amc_jax.nn.siglip import SigLIP
from amc_jax.paths import flatten
from amc_jax.typing import unchecked


def test_siglip_matches_numpy_reference():
    cfg = SiglipConfig(width=16, depth=2, mlp_dim=24, num_heads=2, patch_size=4, image_size=8)
    mod = SigLIP(cfg, out_dim=12, dtype="float32")
    img = jax.random.uniform(jax.random.key(0), (2, 8, 8, 3), minval=-1, maxval=1)
    shapes = jax.eval_shape(lambda: mod.init(jax.random.key(0, impl="rbg"), img))["params"]
    rs = np.random.RandomState(0)
    params = jax.tree.map(lambda s: jnp.asarray(rs.normal(0, 0.3, s.shape), s.dtype), shapes)
    flat = flatten(params)
    assert flat["Transformer/encoderblock/MultiHeadDotProductAttention_0/query/kernel"].shape == (2, 16, 2, 8)
    assert flat["pos_embedding"].shape == (1, 4, 16) and flat["embedding/kernel"].shape == (4, 4, 3, 16)
    out = jax.jit(lambda p: mod.apply({"params": p}, img))(params)
    assert out.shape == (2, 4, 12)
    np.testing.assert_allclose(np.asarray(out), ref.siglip_forward(flat, np.asarray(img), 2), atol=2e-4, rtol=1e-4)
    with pytest.raises(ValueError, match="expects images"):
        mod.apply({"params": params}, jnp.zeros((1, 16, 16, 3)))


def test_paper_variant_parameter_count():
    n = num_params(param_shapes(Pi05(get_variant("paper"))))
    assert abs(n - 3.353e9) / 3.353e9 < 1e-3, n
    assert get_variant("paper").prefix_len == 968
    assert SIGLIP_VARIANTS["So400m/14"].num_patches == 256


def test_small_and_tiny_variants():
    small = num_params(param_shapes(Pi05(get_variant("small"))))
    assert 50e6 < small < 150e6, small
    from amc_jax.tokenizer import PaligemmaTokenizer

    vocab = PaligemmaTokenizer().vocab_size
    assert get_variant("tiny").vocab_size == vocab and get_variant("small").vocab_size == vocab


def test_config_validation():
    with pytest.raises(ValueError, match="share head_dim"):
        get_variant("tiny").replace(expert=GemmaConfig(32, 2, 64, 2, 1, 8))
    with pytest.raises(ValueError, match="not divisible"):
        SiglipConfig(width=30, depth=1, mlp_dim=8, num_heads=4, patch_size=8, image_size=32)
    with unchecked(), pytest.raises(ValueError, match="remat_policy"):
        get_variant("tiny", remat_policy="everything")
    with pytest.raises(KeyError, match="unknown model variant"):
        get_variant("huge")
