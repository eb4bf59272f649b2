"""The torch backend (the exported amc_torch port) behind the same host: a real `--backend torch` server returns the
same actions as the JAX backend (float32) for the same requests, a fresh chunk and RTC suffix regenerations with
wrench, within the export parity test's tolerance."""

from __future__ import annotations

import numpy as np
import pytest

from amc_jax.serve.client import PolicyClient
from tests.serve.conftest import running_server
from tests.serve.conftest import sim_like_obs

torch = pytest.importorskip("torch")

pytestmark = [pytest.mark.torch, pytest.mark.slow]
TOL = 1e-5  # tests/export/test_export_parity.py


def rel(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.abs(a - b).max() / max(np.abs(a).max(), 1e-30))


@pytest.fixture(scope="module")
def torch_server(amc_checkpoint):
    with running_server(amc_checkpoint, backend="torch") as s:
        yield s


def requests(seed=0):
    rng = np.random.default_rng(seed)
    w = rng.normal(0, 8, (4 * 41, 2, 6)).astype(np.float32)
    obs = {**sim_like_obs(rng), "noise": rng.standard_normal((50, 32)).astype(np.float32), "reset": True,
           "observation.wrench": w[:4]}  # fmt: skip
    return [obs] + [{"rtc_offset": off, "observation.wrench": w[4 + 40 * j : 4 + 40 * (j + 1)]}
                    for j, off in enumerate((10, 20))]  # fmt: skip


def test_torch_server_matches_the_jax_backend(torch_server, amc_checkpoint):
    from amc_jax.serve.host import Session
    from amc_jax.serve.server import ServeConfig
    from amc_jax.serve.server import build

    with PolicyClient(torch_server.uri) as c:
        assert c.metadata["backend"] == "torch"
        got = [c.infer(r)["actions"] for r in requests()]
    spec, backend, stats, tok = build(str(amc_checkpoint), ServeConfig(num_steps=2, dtype="float32", xla_opt_level=0))
    s = Session(spec, backend, stats, tok)
    want = [s.handle(r)["actions"] for r in requests()]
    for i, (g, w) in enumerate(zip(got, want)):
        err = rel(w, g)
        print(f"torch vs jax serve, request {i}: max rel err {err:.2e}")
        assert err < TOL
    # the comparison is not vacuous: the updates moved the suffix, and the parameters moved the chunk off the noise
    assert np.abs(want[1][10:] - want[0][10:]).max() > 1e-6
    np.testing.assert_array_equal(got[1][:10], got[0][:10])


def test_torch_backend_refuses_routes_without_a_port():
    from amc_jax.serve.backend_torch import _check_route

    for route, guided in (("forcevla", False), ("none", True)):
        with pytest.raises(ValueError, match="no torch port: serve it with --backend jax"):
            _check_route(route, guided)
