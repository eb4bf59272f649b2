"""amc_torch.ops.euler_integrate, the torch twin of amc_jax.ops.flow.euler_integrate: the same samples on random
velocity fields (the same field written in each framework), with and without the RTC clamp, and the same errors."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import jax.numpy as jnp  # noqa: E402

from amc_jax.ops import flow  # noqa: E402
from amc_torch import ops  # noqa: E402

pytestmark = pytest.mark.torch

B, H, A = 3, 16, 5


def _fields(seed):
    """v(x, t) = tanh(x W + t c) * s + 0.2 x^2 - b: nonlinear in x and t, one per framework, float32 weights."""
    rng = np.random.default_rng(seed)
    w = (rng.normal(size=(A, A)) / np.sqrt(A)).astype(np.float32)
    c, s, b = (rng.normal(size=(A,)).astype(np.float32) for _ in range(3))

    def jax_v(x, t):
        return jnp.tanh(x @ w + t[..., None] * c) * s + 0.2 * x * x - b

    tw, tc, ts, tb = (torch.from_numpy(a) for a in (w, c, s, b))

    def torch_v(x, t):
        return torch.tanh(x @ tw + t[..., None] * tc) * ts + 0.2 * x * x - tb

    return jax_v, torch_v


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize(("num_steps", "offset"), [(1, None), (4, 0), (10, 5), (10, (0, 7, 16))])
def test_twins_agree(seed, num_steps, offset):
    jax_v, torch_v = _fields(seed)
    rng = np.random.default_rng(100 + seed)
    noise = rng.normal(size=(B, H, A)).astype(np.float32)
    prefix = rng.normal(size=(B, H, A)).astype(np.float32)
    if offset is None:
        got_j = flow.euler_integrate(jax_v, jnp.asarray(noise), num_steps)
        got_t = ops.euler_integrate(torch_v, torch.from_numpy(noise), num_steps)
    else:
        got_j = flow.euler_integrate(
            jax_v, jnp.asarray(noise), num_steps, rtc_prefix=jnp.asarray(prefix), rtc_offset=jnp.asarray(offset)
        )
        got_t = ops.euler_integrate(
            torch_v,
            torch.from_numpy(noise),
            num_steps,
            rtc_prefix=torch.from_numpy(prefix),
            rtc_offset=torch.as_tensor(offset),
        )
    got_j, got_t = np.asarray(got_j), got_t.numpy()
    assert got_t.dtype == np.float32
    np.testing.assert_allclose(got_t, got_j, atol=1e-5, rtol=1e-5)
    if offset is not None:
        for r, o in enumerate(np.broadcast_to(offset, (B,))):
            np.testing.assert_array_equal(got_t[r, :o], prefix[r, :o])  # both hold the committed prefix exactly
            np.testing.assert_array_equal(got_j[r, :o], prefix[r, :o])
    assert np.max(np.abs(got_t - noise)) > 0.1  # the field moves the sample, so agreement is not trivial


def test_twins_refuse_the_same_inputs():
    x_t, x_j = torch.zeros(B, H, A), jnp.zeros((B, H, A))
    for fn, x in ((ops.euler_integrate, x_t), (flow.euler_integrate, x_j)):
        with pytest.raises(ValueError, match="num_steps"):
            fn(lambda x, t: x, x, 0)
        with pytest.raises(ValueError, match="go together"):
            fn(lambda x, t: x, x, 2, rtc_prefix=x)
    np.testing.assert_array_equal(
        ops.rtc_clamp_mask(torch.tensor([0, 2, 5]), 3, 4).numpy(),
        np.asarray(flow.rtc_clamp_mask(jnp.array([0, 2, 5]), 3, 4)),
    )
