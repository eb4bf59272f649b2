"""Checkpoints: kill-and-resume equals the uninterrupted run exactly; interrupted saves ignored; clear errors."""

from __future__ import annotations

import shutil

import grain
import jax
import numpy as np
import pytest

from amc_jax.paths import flatten
from amc_jax.training import checkpoints as ck
from amc_jax.training import losses
from amc_jax.training import optim
from amc_jax.training import sharding as shd
from amc_jax.training.loop import LoopConfig
from amc_jax.training.loop import run_stage
from amc_jax.training.state import abstract_train_state

from . import helpers as h

N = 6
SCHEDULE = optim.ScheduleConfig(1e-2, 1e-3, 2, 10)


def data_iter():
    return iter(grain.MapDataset.range(10_000).map(lambda i: h.make_batch(int(i), 8)).to_iter_dataset())


def run(workdir, stop_after=None, num_steps=N, mesh=None):
    params0 = h.init_params(jax.random.key(0))
    loop = LoopConfig(
        num_steps=num_steps, batch_size=8, log_interval=1, save_interval=2, seed=3, ema_decay=0.9, xla_opt_level=0
    )
    return run_stage(
        loop,
        policy=h.make_policy(),
        init_params=h.init_params,
        mask=h.stage_mask(params0, "b1"),
        loss_cfg=losses.LossConfig(stage="b1"),
        schedule=SCHEDULE,
        data_iter=data_iter(),
        workdir=workdir,
        mesh=mesh or shd.make_mesh(1, devices=jax.devices()[:1]),
        assets={"norm_stats": {"q01": [0.0]}, "robot_hash": "abc"},
        progress=False,
        tensorboard=False,
        stop_after=stop_after,
    )


def host(tree):
    return jax.tree.map(np.asarray, tree)


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    d = tmp_path_factory.mktemp("full")
    res = run(d)
    return d, host(res.state.params), host(res.state.ema_params), res


@pytest.mark.slow
def test_kill_and_resume_equals_uninterrupted(uninterrupted, tmp_path):
    _, p_full, e_full, res_full = uninterrupted
    assert res_full.step == N and res_full.plot is not None and res_full.plot.exists()
    killed = run(tmp_path, stop_after=5)  # saved at 2 and 4, killed after 5
    assert killed.step == 5
    del killed  # drop everything but the files
    resumed = run(tmp_path)
    assert resumed.resumed_from == 4 and resumed.step == N
    for a, b in zip(jax.tree.leaves(p_full), jax.tree.leaves(host(resumed.state.params))):
        np.testing.assert_array_equal(a, b)
    for a, b in zip(jax.tree.leaves(e_full), jax.tree.leaves(host(resumed.state.ema_params))):
        np.testing.assert_array_equal(a, b)
    # The params item holds the EMA (inference / next stage's init_from), with the assets.
    loaded, assets = ck.load_params(tmp_path)
    assert assets["robot_hash"] == "abc"
    for k, v in flatten(loaded).items():
        np.testing.assert_array_equal(v, flatten(e_full)[k])


@pytest.mark.slow
def test_interrupted_save_is_ignored_and_errors_are_clear(uninterrupted, tmp_path):
    d0, _, _, _ = uninterrupted
    d = tmp_path / "run"
    shutil.copytree(d0, d)
    # A save killed mid-write leaves orbax's temporary directory; it is not a checkpoint.
    tmp = d / "checkpoints" / f"{N + 2}.orbax-checkpoint-tmp-1234567"
    (tmp / "params").mkdir(parents=True)
    (tmp / "params" / "partial").write_bytes(b"\0" * 10)
    c = ck.Checkpointer(d / "checkpoints")
    assert c.latest_step() == N
    params0 = h.init_params(jax.random.key(0))
    mesh = shd.make_mesh(1, devices=jax.devices()[:1])
    # An optimizer of another structure (constant lr: no schedule counter) is refused, naming the leaf.
    other, _ = abstract_train_state(h.init_params, optim.make_optimizer(1e-3, h.stage_mask(params0, "b1")), mesh)
    with pytest.raises(ck.CheckpointError, match=r"train_state: structure differs.*count"):
        c.restore(other.replace(ema_decay=0.9, ema_params=other.params), None)
    tx = optim.make_optimizer(optim.make_schedule(SCHEDULE), h.stage_mask(params0, "b1"))
    like, sharding = abstract_train_state(h.init_params, tx, mesh, ema_decay=0.9)
    state, assets = c.restore(like, sharding)
    assert int(state.step) == N and assets["norm_stats"] == {"q01": [0.0]}

    bad = like.replace(
        params={**like.params, "expert_in": {**like.params["expert_in"], "kernel": jax.ShapeDtypeStruct((3, 3), "f4")}}
    )
    with pytest.raises(ck.CheckpointError, match=r"expert_in/kernel.*\(32, 32\).*\(3, 3\)"):
        c.restore(bad, None)
    empty = ck.Checkpointer(tmp_path / "empty")
    with pytest.raises(ck.CheckpointError, match="no checkpoint"):
        empty.restore(like, sharding)
    empty.close()
    c.close()
    # Corrupt the stored arrays: the error names the checkpoint path.
    for f in (d / "checkpoints" / str(N) / "train_state").rglob("*"):
        if f.is_file() and "METADATA" not in f.name:
            f.write_bytes(b"garbage")
    corrupt = ck.Checkpointer(d / "checkpoints")
    with pytest.raises(ck.CheckpointError, match=str(d / "checkpoints" / str(N))):
        corrupt.restore(like, sharding)
    corrupt.close()
