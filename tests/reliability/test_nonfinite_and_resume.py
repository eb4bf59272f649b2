"""A blown-up step is never saved; a resume under a changed config is refused, or allowed and reported.

The non-finite runs are the toy B1 run of `_toy_train.py` in this process (the project's loop and checkpointer
around a one-layer predictor): a learning rate of 1e30 takes the parameters past float32's norm range in one step.
"""

from __future__ import annotations

import json
import logging
import shutil

import jax
import pytest

from amc_jax.config import config_to_dict
from amc_jax.config import load_config
from amc_jax.data import make_dataset
from amc_jax.training import losses
from amc_jax.training import optim
from amc_jax.training import preflight
from amc_jax.training import sharding as shd
from amc_jax.training.loop import LoopConfig
from amc_jax.training.loop import NonFiniteError
from amc_jax.training.loop import run_stage

from . import _toy_train as toy


def _run(workdir, steps, lr, save_interval=1, log_interval=4):
    loop = LoopConfig(num_steps=steps, batch_size=8, log_interval=log_interval, save_interval=save_interval, keep=5,
                      async_save=True, xla_opt_level=0)  # fmt: skip
    return run_stage(
        loop, policy=toy.ToyForcePolicy(), init_params=toy.init_params(1), mask={"w": True, "b": True, "ballast": True},
        loss_cfg=losses.LossConfig(stage="b1"), schedule=optim.ScheduleConfig(lr, lr / 10, 1, steps),
        data_iter=iter(make_dataset(toy.DATA, split="train", seed=0, global_batch=8)), workdir=workdir,
        mesh=shd.make_mesh(1, devices=jax.devices()[:1]), progress=False, tensorboard=False,
    )  # fmt: skip


def _steps(workdir):
    return sorted(int(p.name) for p in (workdir / "checkpoints").iterdir() if p.name.isdigit())


def test_a_blown_up_first_step_is_never_saved(tmp_path):
    """The issue's case: save every step, log every 2; step 1's parameters overflow, checkpoint 1 must not exist."""
    with pytest.raises(NonFiniteError) as e:
        _run(tmp_path, steps=6, lr=1e30, save_interval=1, log_interval=2)
    msg = str(e.value)
    assert "at step 1 " in msg and "param_norm is inf" in msg and "no checkpoint was written" in msg, msg
    assert _steps(tmp_path) == []


def test_a_later_blow_up_names_the_last_good_checkpoint(tmp_path):
    _run(tmp_path, steps=2, lr=1e-2)
    assert _steps(tmp_path) == [1, 2]
    with pytest.raises(NonFiniteError) as e:  # resume: step 3 explodes (checked at the save of step 3)
        _run(tmp_path, steps=12, lr=1e30, save_interval=1, log_interval=4)
    msg = str(e.value)
    assert "at step 3 " in msg and f"last good checkpoint is step 2 in {tmp_path / 'checkpoints'}" in msg, msg
    assert _steps(tmp_path) == [1, 2]


def test_resume_under_another_config_is_refused_or_reported(tmp_path, caplog):
    from amc_jax.config import save_config
    from amc_jax.training.checkpoints import Checkpointer

    _run(tmp_path, steps=2, lr=1e-2)  # a committed step, without a config asset: config.json is the record
    cfg = load_config("configs/b1.py:tiny")
    save_config(cfg, tmp_path)
    assert preflight.check_resume(cfg, tmp_path) == {}
    # run-neutral fields may change freely
    same = load_config("configs/b1.py:tiny", ["log_interval=7", "progress=false", "save_interval=3"])
    assert preflight.check_resume(same, tmp_path) == {}
    other = load_config("configs/b1.py:tiny", ["batch_size=16", "peak_lr=1e-3", "loss.b1_beta=0.5"])
    with pytest.raises(preflight.ConfigChangeError) as e:
        preflight.check_resume(other, tmp_path)
    msg = str(e.value)
    for part in ("at step 2", "batch_size: 8 -> 16", "peak_lr: 0.003 -> 0.001", "loss.b1_beta: 1.0 -> 0.5",
                 "--allow-config-change"):  # fmt: skip
        assert part in msg, msg
    with caplog.at_level(logging.WARNING, logger="amc_jax"):
        diff = preflight.check_resume(other, tmp_path, allow_change=True)
    assert set(diff) == {"batch_size", "peak_lr", "loss.b1_beta"}
    assert "batch_size: 8 -> 16" in caplog.text
    # the checkpoint's own config asset wins over config.json (which the refused run must not have overwritten)
    assert json.loads((tmp_path / "config.json").read_text())["batch_size"] == 8
    moved = tmp_path.parent / "moved"
    shutil.copytree(tmp_path, moved)
    (moved / "config.json").unlink()
    assert preflight.check_resume(other, moved) == {}  # no record of the config: nothing to compare
    ck = Checkpointer(moved / "checkpoints")
    assert ck.read_assets() is None
    ck.close()


def test_a_float_equal_to_rounding_is_the_same_run():
    """3e-3 / 10 (a config's min_lr = lr / 10) and the literal 3e-4 differ in the last bit; resuming is not a change."""
    cfg = load_config("configs/b1.py:tiny", ["peak_lr=3e-3", "min_lr=0.00030000000000000003"])
    stored = config_to_dict(load_config("configs/b1.py:tiny", ["peak_lr=3e-3", "min_lr=3e-4"]))
    assert preflight.config_differences(cfg, stored) == {}
    stored["min_lr"] = 3.1e-4
    assert set(preflight.config_differences(cfg, stored)) == {"min_lr"}
    stored["min_lr"], stored["batch_size"] = 3e-4, 9
    assert set(preflight.config_differences(cfg, stored)) == {"batch_size"}  # ints stay exact
