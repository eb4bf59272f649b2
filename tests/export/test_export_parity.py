"""JAX vs torch parity of the tiny AMCPolicy (all parameters randomized, float32 compute, same inputs and noise).

Checkpoints along the graph (prefix KV cache, query hidden states, d / c / basis / r / z_M per arm, z_F / z_exec,
the action chunk with force + RTC, and without either) so that a mismatch can be located. Observed relative errors
(max |jax - torch| / max |jax|) are printed (pytest -s) and asserted below 1e-5 for every module output (observed
< 1e-6) and below 5e-5 for the sampled chunks, which integrate ten Euler steps of that rounding (observed 1.1e-5, the
flow part 1.8e-5, with the 128-wide tiny action expert).
"""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

pytestmark = [pytest.mark.torch, pytest.mark.slow]
TOL = 1e-5
CHUNK_TOL = 5e-5  # the action chunks: ten integrated velocity evaluations (module docstring)
B = 2


def rel(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    assert a.shape == b.shape, (a.shape, b.shape)
    return float(np.abs(a - b).max() / max(np.abs(a).max(), 1e-30))


@pytest.fixture(scope="module")
def inputs(tiny_policy):
    from amc_jax.nn.force import fast_valid_mask

    model = tiny_policy[0]
    c, fc = model.config, model.force_config
    rng = np.random.default_rng(1)
    off = np.array([10, 30], np.int32)
    fv = np.broadcast_to(np.asarray(fast_valid_mask(off))[:, None], (B, 2, fc.fast_samples)).copy()
    off2 = np.array([20, 40], np.int32)
    fv2 = np.broadcast_to(np.asarray(fast_valid_mask(off2))[:, None], (B, 2, fc.fast_samples)).copy()
    return {
        "images": {
            k: rng.uniform(-1, 1, (B, c.image_size, c.image_size, 3)).astype(np.float32) for k in c.camera_names
        },
        # camera 1 of example 1 is masked out, prompts have different lengths: the masks are exercised
        "image_masks": {k: np.array([True, i != 1]) for i, k in enumerate(c.camera_names)},
        "tokens": rng.integers(0, c.vocab_size, (B, c.max_token_len)).astype(np.int32),
        "token_mask": np.arange(c.max_token_len)[None] < np.array([[20], [35]]),
        "slow": rng.standard_normal((B, 2, fc.slow_samples, fc.channels)).astype(np.float32),
        "fast": rng.standard_normal((B, 2, fc.fast_samples, fc.channels)).astype(np.float32),
        "fast_valid": fv,
        "offset": off,
        "fast_valid2": fv2,
        "offset2": off2,
        "noise": rng.standard_normal((B, c.action_horizon, c.action_dim)).astype(np.float32),
        "rtc_prefix": rng.standard_normal((B, c.action_horizon, c.action_dim)).astype(np.float32),
    }


@pytest.fixture(scope="module")
def jax_out(tiny_policy, inputs):
    import jax
    import jax.numpy as jnp

    from amc_jax.nn.pi05 import Observation
    from amc_jax.nn.policy import AMCPolicy
    from amc_jax.nn.policy import ForceInputs

    model, params, _ = tiny_policy
    x = inputs

    def run(params):
        v = {"params": params}
        obs = Observation(
            images=x["images"],
            image_masks=x["image_masks"],
            state=jnp.zeros((B, 32)),
            tokenized_prompt=x["tokens"],
            tokenized_prompt_mask=x["token_mask"],
        )
        pre = model.apply(v, obs, method=AMCPolicy.encode)
        co = model.apply(v, pre, method=AMCPolicy.coordinates)
        z_f, z_exec = model.apply(
            v, co.z_M, x["slow"], x["fast"], x["fast_valid"], x["offset"], method=AMCPolicy.force_correct
        )
        force = ForceInputs(x["slow"], x["fast"], x["fast_valid"])
        kw = dict(noise=x["noise"], method=AMCPolicy.sample_actions)
        a_rtc = model.apply(
            v, None, obs, force=force, rtc_prefix=x["rtc_prefix"], rtc_offset=x["offset"], num_steps=4, **kw
        )
        a_plain = model.apply(v, None, obs, num_steps=4, **kw)
        # RTC serving: the same prefix, a later offset, z_exec recomputed at it, the denoise loop alone
        _, z_exec2 = model.apply(
            v, co.z_M, x["slow"], x["fast"], x["fast_valid2"], x["offset2"], method=AMCPolicy.force_correct
        )
        a_later = model.apply(
            v, pre, z_exec2, x["noise"], num_steps=3, rtc_prefix=a_rtc, rtc_offset=x["offset2"],
            method=AMCPolicy.denoise,
        )  # fmt: skip
        return pre, co, z_f, z_exec, a_rtc, a_plain, z_exec2, a_later

    pre, co, z_f, z_exec, a_rtc, a_plain, z_exec2, a_later = jax.jit(run)(params)
    return {
        "k": np.asarray(pre.kv_cache[0]),
        "v": np.asarray(pre.kv_cache[1]),
        "query_hidden": np.asarray(pre.query_hidden),
        **{n: np.asarray(getattr(co, n)) for n in ("d", "c", "basis", "r", "z_M")},
        "z_F": np.asarray(z_f),
        "z_exec": np.asarray(z_exec),
        "actions_rtc": np.asarray(a_rtc),
        "actions_plain": np.asarray(a_plain),
        "z_exec_later": np.asarray(z_exec2),
        "actions_later": np.asarray(a_later),
    }


@pytest.fixture(scope="module")
def torch_out(exported, inputs):
    import amc_torch

    model = amc_torch.load(exported[0])
    t = {k: torch.from_numpy(np.asarray(v)) if not isinstance(v, dict) else v for k, v in inputs.items()}
    imgs = {k: torch.from_numpy(v) for k, v in inputs["images"].items()}
    masks = {k: torch.from_numpy(v) for k, v in inputs["image_masks"].items()}
    force = {"wrench_slow": t["slow"], "wrench_fast": t["fast"], "fast_valid": t["fast_valid"]}
    a_rtc, inter = model.sample_actions(
        imgs, masks, t["tokens"], t["token_mask"], t["noise"], num_steps=4, force=force,
        rtc_prefix=t["rtc_prefix"], rtc_offset=t["offset"], return_intermediates=True,
    )  # fmt: skip
    a_plain = model.sample_actions(imgs, masks, t["tokens"], t["token_mask"], t["noise"], num_steps=4)
    pre = inter["prefix"]
    _, z2 = model.force.correct(inter["coords"]["z_M"], t["slow"], t["fast"], t["fast_valid2"], t["offset2"])
    a_later = model.denoise(pre, z2, t["noise"], num_steps=3, rtc_prefix=a_rtc, rtc_offset=t["offset2"])
    return {
        "k": np.stack([k.numpy() for k, _ in pre.kv_cache]),
        "v": np.stack([v.numpy() for _, v in pre.kv_cache]),
        "query_hidden": pre.query_hidden.numpy(),
        **{n: inter["coords"][n].numpy() for n in ("d", "c", "basis", "r", "z_M")},
        "z_F": inter["z_F"].numpy(),
        "z_exec": inter["z_exec"].numpy(),
        "actions_rtc": a_rtc.numpy(),
        "actions_plain": a_plain.numpy(),
        "z_exec_later": z2.numpy(),
        "actions_later": a_later.numpy(),
    }


@pytest.mark.parametrize(
    "name",
    [
        "k",
        "v",
        "query_hidden",
        "d",
        "c",
        "basis",
        "r",
        "z_M",
        "z_F",
        "z_exec",
        "actions_rtc",
        "actions_plain",
        "z_exec_later",
        "actions_later",
    ],
)
def test_checkpoint_agrees(jax_out, torch_out, name):
    err = rel(jax_out[name], torch_out[name])
    print(f"parity {name}: max rel err {err:.2e}")
    tol = CHUNK_TOL if name.startswith("actions") else TOL
    assert err < tol, f"{name}: relative error {err:.3e} exceeds {tol}"


def test_flow_part_agrees(jax_out, torch_out, inputs):
    """The integrated flow (actions - noise), not only the noise-dominated chunk, agrees."""
    err = rel(jax_out["actions_plain"] - inputs["noise"], torch_out["actions_plain"] - inputs["noise"])
    print(f"parity flow (actions - noise): max rel err {err:.2e}")
    assert err < CHUNK_TOL
    # the parameters matter: the flow moved the chunk away from the noise by a non-trivial amount
    assert np.abs(jax_out["actions_plain"] - inputs["noise"]).max() > 1e-2


def test_paths_are_exercised(jax_out, inputs):
    """Randomized zero-init layers: force correction moves z, RTC clamps the prefix, z_M is off the codebook d."""
    assert np.abs(jax_out["z_F"]).max() > 1e-3
    assert np.abs(jax_out["z_exec"] - jax_out["z_M"]).max() > 1e-4
    assert np.abs(jax_out["z_M"] - jax_out["d"]).max() > 1e-4
    for b, i in enumerate(inputs["offset"]):
        np.testing.assert_array_equal(jax_out["actions_rtc"][b, :i], inputs["rtc_prefix"][b, :i])
    assert np.abs(jax_out["actions_rtc"] - jax_out["actions_plain"]).max() > 1e-3
    for b, i in enumerate(inputs["offset2"]):
        np.testing.assert_array_equal(jax_out["actions_later"][b, :i], jax_out["actions_rtc"][b, :i])
