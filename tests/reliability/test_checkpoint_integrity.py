"""Nothing corrupt is loaded: every committed step carries a checksum manifest; resume falls back past a corrupt
newest step (kept, set aside), and `load_params` (init_from, eval, serve, export) refuses a corrupt step in one line
naming the file. The runs are the toy B1 run of `_toy_train.py` in this process."""

from __future__ import annotations

import json
import logging

import jax
import pytest

from amc_jax import entry
from amc_jax.data import make_dataset
from amc_jax.training import losses
from amc_jax.training import optim
from amc_jax.training import sharding as shd
from amc_jax.training.checkpoints import MANIFEST
from amc_jax.training.checkpoints import CheckpointError
from amc_jax.training.checkpoints import load_params
from amc_jax.training.loop import LoopConfig
from amc_jax.training.loop import run_stage

from . import _toy_train as toy


def _run(workdir, steps, *, width=1):
    loop = LoopConfig(num_steps=steps, batch_size=8, log_interval=1, save_interval=1, keep=5, async_save=True,
                      xla_opt_level=0)  # fmt: skip
    return run_stage(
        loop, policy=toy.ToyForcePolicy(), init_params=toy.init_params(width),
        mask={"w": True, "b": True, "ballast": True}, loss_cfg=losses.LossConfig(stage="b1"),
        schedule=optim.ScheduleConfig(1e-2, 1e-3, 1, steps),
        data_iter=iter(make_dataset(toy.DATA, split="train", seed=0, global_batch=8)), workdir=workdir,
        mesh=shd.make_mesh(1, devices=jax.devices()[:1]), progress=False, tensorboard=False,
    )  # fmt: skip


def _steps(workdir):
    return sorted(int(p.name) for p in (workdir / "checkpoints").iterdir() if p.name.isdigit())


def _biggest(step_dir):
    return max((p for p in step_dir.rglob("*") if p.is_file() and p.name != MANIFEST), key=lambda p: p.stat().st_size)


def _rot(path, n=16):
    """Overwrite n bytes in the middle of a file (bit rot), keeping its size."""
    data = bytearray(path.read_bytes())
    mid = len(data) // 2
    data[mid : mid + n] = bytes(255 - b for b in data[mid : mid + n])
    path.write_bytes(bytes(data))


@pytest.fixture(scope="module")
def three_steps(tmp_path_factory):
    work = tmp_path_factory.mktemp("run")
    _run(work, 3, width=8)
    return work


def test_every_committed_step_has_a_manifest_of_its_files(three_steps):
    assert _steps(three_steps) == [1, 2, 3]
    for s in (1, 2, 3):
        d = three_steps / "checkpoints" / str(s)
        man = json.loads((d / MANIFEST).read_text())
        files = {p.relative_to(d).as_posix() for p in d.rglob("*") if p.is_file() and p.name != MANIFEST}
        assert set(man["files"]) == files and any(k.startswith("params/") for k in files)


def test_a_corrupt_newest_step_is_set_aside_and_resume_falls_back(three_steps, tmp_path, caplog):
    import shutil

    work = tmp_path / "run"
    shutil.copytree(three_steps, work)
    bad = _biggest(work / "checkpoints" / "3")
    _rot(bad)
    with caplog.at_level(logging.WARNING, logger="amc_jax"):
        res = _run(work, 4, width=8)
    assert res.resumed_from == 2
    lines = [r.getMessage() for r in caplog.records if "corrupt" in r.getMessage()]
    assert len(lines) == 1 and "step 3 is corrupt" in lines[0] and bad.name in lines[0] and "step 2" in lines[0]
    kept = work / "checkpoints.corrupt" / "3"
    assert kept.is_dir() and str(kept) in lines[0]  # kept, not deleted
    assert _steps(work) == [1, 2, 3, 4]  # step 3 saved again, from the good state


def test_load_params_refuses_a_corrupt_step_in_one_line_naming_the_file(three_steps, tmp_path, capsys):
    import shutil

    work = tmp_path / "run"
    shutil.copytree(three_steps, work)
    params, _ = load_params(work)  # intact
    assert set(params) == {"w", "b", "ballast"}
    bad = _biggest(work / "checkpoints" / "3")
    _rot(bad)
    with pytest.raises(CheckpointError, match="corrupt") as e:
        load_params(work)
    assert str(bad) in str(e.value) and "\n" not in str(e.value)

    def main(argv=None):  # what init_from / eval / serve print: one line through entry.run
        load_params(work / "checkpoints" / "3")
        return 0

    assert entry.run(main, prog="load") == 1
    err = capsys.readouterr().err
    assert "Traceback" not in err and str(bad) in err


def test_a_truncated_file_is_named_with_its_size(three_steps, tmp_path):
    import shutil

    work = tmp_path / "run"
    shutil.copytree(three_steps, work)
    bad = _biggest(work / "checkpoints" / "3")
    bad.write_bytes(bad.read_bytes()[:100])
    with pytest.raises(CheckpointError, match="is 100 bytes"):
        load_params(work)


def test_all_steps_corrupt_is_an_error_not_a_fresh_start(three_steps, tmp_path):
    import shutil

    work = tmp_path / "run"
    shutil.copytree(three_steps, work)
    for s in (1, 2, 3):
        _rot(_biggest(work / "checkpoints" / str(s)))
    with pytest.raises(CheckpointError, match="every checkpoint .* is corrupt"):
        _run(work, 4, width=8)
    assert _steps(work) == [1, 2, 3]  # nothing moved, nothing overwritten


def test_a_step_without_manifest_loads_with_a_warning(three_steps, tmp_path, caplog):
    import shutil

    work = tmp_path / "run"
    shutil.copytree(three_steps, work)
    (work / "checkpoints" / "3" / MANIFEST).unlink()  # as written before manifests
    with caplog.at_level(logging.WARNING, logger="amc_jax"):
        load_params(work)
    assert any("no checksum manifest" in r.getMessage() for r in caplog.records)
