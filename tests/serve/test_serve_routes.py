"""The baselines served through the host + JAX backend sample exactly what the in-process `RTCRunner` samples:
ForceVLA (force token at the horizon start, fusion refreshed at the RTC update) and RSS (guided over the prompt's and
the null prompt's prefixes), a chunk and an update with the same wrench, noise and observation."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from amc_jax.eval.checkpoint import PolicyOptions
from amc_jax.eval.checkpoint import load_policy
from amc_jax.eval.policy import RTCRunner
from amc_jax.eval.policy import WrenchHistory
from amc_jax.serve.host import Session
from amc_jax.serve.server import ServeConfig
from amc_jax.serve.server import build
from tests.serve.conftest import REPO
from tests.serve.conftest import sim_like_obs
from tests.serve.conftest import stats16
from tests.serve.conftest import write_checkpoint

pytestmark = pytest.mark.slow


@pytest.mark.parametrize("config, route, guided", [("baseline_forcevla.py:tiny", "forcevla", False),
                                                   ("baseline_rss.py:tiny", "plain", True)])  # fmt: skip
def test_served_baseline_equals_in_process(tmp_path, config, route, guided):
    from amc_jax.config import load_config
    from amc_jax.nn.routes import build_model
    from tests.nn.conftest import random_params

    cfg = load_config(str(REPO / "configs" / config))
    params = jax.tree.map(np.asarray, random_params(build_model(cfg)[2], seed=3))
    write_checkpoint(tmp_path, cfg, params, stats16())
    spec, backend, stats, tok = build(str(tmp_path), ServeConfig(xla_opt_level=0, num_steps=2))
    assert (spec.route, spec.guided, spec.use_force) == (route, guided, route == "forcevla")
    # the in-process policy of the same checkpoint and options (the server's JAX backend is its own instance)
    policy, _ = load_policy(str(tmp_path), PolicyOptions(xla_opt_level=0, num_steps=2))
    session, runner = Session(spec, backend, stats, tok), RTCRunner(policy)
    rng = np.random.default_rng(0)
    o = sim_like_obs(rng)
    noise = rng.standard_normal((50, 32)).astype(np.float32)
    w = rng.normal(0, 8, (11, 4, 2, 6)).astype(np.float32)
    st = rng.uniform(-0.5, 0.5, (11, 16)).astype(np.float32)
    hist = WrenchHistory()
    hist.append({"wrench": w[0], "state": st[0]})
    sim = {"state": o["observation.state"], "images": {k.split(".")[-1]: v for k, v in o.items() if "images" in k}}
    want = [runner.start(sim, o["prompt"], hist, noise=noise[None])]
    got = [session.handle({**o, "noise": noise, "observation.wrench": w[0], "wrench_state": np.repeat(st[:1], 4, 0)})]
    for j in range(1, 11):
        hist.append({"wrench": w[j], "state": st[j]})
    want.append(runner.update(10, hist))
    got.append(session.handle({"rtc_offset": 10, "observation.wrench": w[1:].reshape(-1, 2, 6),
                               "wrench_state": np.repeat(st[1:], 4, 0)}))  # fmt: skip
    for g, x in zip(got, want):
        np.testing.assert_array_equal(g["actions"], x)
    np.testing.assert_array_equal(got[1]["actions"][:10], got[0]["actions"][:10])
