"""The jitted train step compiles once per stage, z_M's sub-phases included: the step count, the rng, the lr schedule
position, a phase switch and new batches of the same shapes never retrace it (chex.assert_max_traces around
`step.train_step`); the traced phase gives the loss and gradients of the per-phase (static) programs.

The loop (`run_stage`) runs the stand-in policy of helpers.py over fake batches, so the test is fast; the real tiny
AMCPolicy gets the same guard in test_loss_falls.py, around every stage of its chain on simulated data.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from amc_jax.training import losses
from amc_jax.training import optim
from amc_jax.training import sharding as shd
from amc_jax.training import step as step_mod
from amc_jax.training.loop import LoopConfig
from amc_jax.training.loop import run_stage
from amc_jax.training.metrics import read_jsonl

from . import helpers as h

SCHEDULE = optim.ScheduleConfig(1e-2, 1e-3, 2, 8)


@pytest.fixture
def count_traces(monkeypatch):
    """Wrap the pure step so that tracing it more than `n` times raises; returns a setter for `n`."""
    chex.clear_trace_counter()
    original = step_mod.train_step

    def install(n: int):
        monkeypatch.setattr(step_mod, "train_step", chex.assert_max_traces(original, n=n))

    yield install
    chex.clear_trace_counter()


def _data(batches: list[dict]):
    return iter(batches)


def _run(tmp_path, stage, num_steps, batches, *, stop_after=None, cf_from=None, stabilize_from=None):
    params0 = h.init_params(jax.random.key(0))
    loop = LoopConfig(
        num_steps=num_steps, batch_size=8, log_interval=1, save_interval=2, seed=1, ema_decay=0.9,
        cf_from=cf_from, stabilize_from=stabilize_from, xla_opt_level=0,
    )  # fmt: skip
    return run_stage(
        loop,
        policy=h.make_policy(),
        init_params=h.init_params,
        mask=h.stage_mask(params0, stage),
        loss_cfg=losses.LossConfig(stage=stage),
        schedule=SCHEDULE,
        data_iter=_data(batches),
        workdir=tmp_path,
        mesh=shd.make_mesh(1, devices=jax.devices()[:1]),
        progress=False,
        tensorboard=False,
        stop_after=stop_after,
    )


@pytest.mark.slow
def test_zt_step_compiles_once_across_steps_and_a_resume(tmp_path, count_traces):
    """Six z_T updates, killed after the third and resumed: one compile in each run, although the step count, the
    folded rng and the lr moved at every step; the restored checkpoint has the dtypes and shardings the step returns."""
    batches = [h.make_batch(i) for i in range(6)]
    count_traces(1)
    first = _run(tmp_path, "zt", 6, batches[:3], stop_after=3)  # killed after step 3: the last checkpoint is step 2
    assert first.step == 3
    chex.clear_trace_counter()  # a resumed run is a new process in practice: it compiles again, once
    res = _run(tmp_path, "zt", 6, batches[2:])
    assert res.resumed_from == 2 and res.step == 6
    recs = {r["step"]: r["lr"] for r in read_jsonl(tmp_path / "metrics.jsonl")}
    assert sorted(recs) == list(range(1, 7))
    assert len(set(recs.values())) == 6, recs  # the schedule moved at every step, inside the one compile


@pytest.mark.slow
def test_zm_compiles_once_across_its_sub_phases(tmp_path, count_traces):
    """z_M's main phase, final continuation and stabilization are one jitted function (issue 28: a phase switch
    compiled a second program): 1 compile for 3 phases of several steps each; the timing is reported."""
    count_traces(1)
    res = _run(tmp_path, "zm", 8, [h.make_batch(i) for i in range(8)], cf_from=3, stabilize_from=6)
    assert res.step == 8
    recs = read_jsonl(tmp_path / "metrics.jsonl")
    assert "cf" not in recs[2] and "cf" in recs[3]  # the phases did switch (L_cf logged from cf_from on)
    assert len({r["lr"] for r in recs}) == 8
    assert res.first_step_s > 0 and res.steps_per_s > 0


@pytest.mark.parametrize("cf, stabilize", [(False, False), (True, False), (False, True), (True, True)])
def test_traced_phase_gives_the_static_phase_loss_and_gradients(cf, stabilize):
    """On a fixed batch, the one program with the phase as a traced value computes the loss, every metric and the
    gradients of the per-phase program it replaces (L_cf reported as 0 where the final continuation is off)."""
    policy, params, batch = h.make_policy(), h.init_params(jax.random.key(0)), h.make_batch(0, 8)
    cfg, rng = losses.LossConfig(stage="zm"), jax.random.key(5)

    def loss(p, b, phase):
        return losses.zm_loss(policy, p, b, rng, cfg, phase)

    static = jax.jit(jax.value_and_grad(lambda p, b: loss(p, b, losses.Phase(cf, stabilize)), has_aux=True))
    traced = jax.jit(jax.value_and_grad(lambda p, b, c, s: loss(p, b, losses.Phase(c, s)), has_aux=True))
    (l_s, m_s), g_s = static(params, batch)
    (l_t, m_t), g_t = traced(params, batch, jnp.asarray(cf), jnp.asarray(stabilize))
    np.testing.assert_allclose(float(l_t), float(l_s), rtol=1e-6, atol=1e-7)
    for k, v in m_s.items():
        np.testing.assert_allclose(float(m_t[k]), float(v), rtol=1e-6, atol=1e-7, err_msg=k)
    if not cf:
        assert set(m_t) - set(m_s) == set(losses.CF_METRICS) and float(m_t["cf"]) == 0.0
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7), g_t, g_s)


def test_a_changed_batch_dtype_is_caught(tmp_path, count_traces):
    """The guard can fail: a batch whose dtype drifts between steps retraces the step, and the second trace raises."""
    count_traces(1)
    batches = [h.make_batch(i) for i in range(3)]
    batches[1] = {**batches[1], "state": batches[1]["state"].astype(np.float16)}
    with pytest.raises(AssertionError, match="traced > 1 times"):
        _run(tmp_path, "zt", 3, batches)
