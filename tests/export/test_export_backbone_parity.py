"""Plain pi0.5 backbone (Pi05, no AMC / force route, no cross-attention) exported and sampled in torch == JAX."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

pytestmark = [pytest.mark.torch, pytest.mark.slow]


def test_pi05_backbone_parity(tmp_path):
    import jax
    import jax.numpy as jnp

    import amc_torch
    from amc_jax.export import export
    from amc_jax.nn.config import get_variant
    from amc_jax.nn.pi05 import Observation
    from amc_jax.nn.pi05 import Pi05
    from amc_jax.nn.pi05 import param_shapes
    from amc_jax.paths import flatten
    from amc_jax.paths import unflatten

    model = Pi05(get_variant("tiny", dtype="float32"))
    c = model.config
    rng = np.random.default_rng(2)
    flat = {k: (0.1 * rng.standard_normal(s.shape)).astype(np.float32) for k, s in flatten(param_shapes(model)).items()}
    assert not any(k.startswith(("amc/", "force/")) or "amc_xattn" in k for k in flat)
    summary = export(flat, tmp_path, model_config=c)
    assert summary["dropped"] == [] and summary["torch_params"] == summary["jax_params"]

    b = 2
    imgs = {k: rng.uniform(-1, 1, (b, c.image_size, c.image_size, 3)).astype(np.float32) for k in c.camera_names}
    masks = {k: np.array([i != 2, True]) for i, k in enumerate(c.camera_names)}
    tok = rng.integers(0, c.vocab_size, (b, c.max_token_len)).astype(np.int32)
    tmask = np.arange(c.max_token_len)[None] < np.array([[7], [50]])
    noise = rng.standard_normal((b, c.action_horizon, c.action_dim)).astype(np.float32)
    obs = Observation(imgs, masks, jnp.zeros((b, 32)), tok, tmask)
    p = jax.tree.map(jnp.asarray, unflatten(flat))

    def run(p):
        tokens, pmask, par = model.apply({"params": p}, obs, method=Pi05.embed_prefix)
        kv = model.apply({"params": p}, tokens, pmask, par, method=Pi05.prefix_kv)
        return kv, model.apply({"params": p}, None, obs, num_steps=3, noise=noise, method=Pi05.sample_actions)

    (k_j, v_j), a_j = jax.jit(run)(p)
    tm = amc_torch.load(tmp_path)
    assert tm.amc is None and tm.force is None
    T = torch.from_numpy
    ti, tmk = {k: T(v) for k, v in imgs.items()}, {k: T(v) for k, v in masks.items()}
    a_t, inter = tm.sample_actions(ti, tmk, T(tok), T(tmask), T(noise), num_steps=3, return_intermediates=True)
    k_t = np.stack([k.numpy() for k, _ in inter["prefix"].kv_cache])
    v_t = np.stack([v.numpy() for _, v in inter["prefix"].kv_cache])
    for name, a, t in (("K", k_j, k_t), ("V", v_j, v_t), ("actions", a_j, a_t.numpy()), ("flow", a_j - noise,
                       a_t.numpy() - noise)):  # fmt: skip
        err = float(np.abs(np.asarray(a) - t).max() / np.abs(np.asarray(a)).max())
        print(f"backbone parity {name}: max rel err {err:.2e}")
        # the KV cache to 1e-5 (observed < 1e-6); the integrated flow to 5e-5 (three Euler steps of that rounding:
        # observed 1.5e-5 with the 128-wide tiny action expert), as in test_export_parity.py
        assert err < (1e-5 if name in ("K", "V") else 5e-5), (name, err)
