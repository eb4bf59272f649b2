"""Nothing used against the wrong data: one dataset fingerprint, recorded in the label sidecar, the norm stats, the z_M
teacher table and the checkpoint assets; a resume on a changed dataset is refused naming what changed, a label sidecar
of other data is refused, a teacher table of other data recomputed (issue 31.1)."""

from __future__ import annotations

import logging
import shutil

import jax
import numpy as np
import pytest

from amc_jax.data import make_dataset
from amc_jax.lerobot import LeRobotDataset
from amc_jax.lerobot.fingerprint import FINGERPRINT_KEY
from amc_jax.lerobot.fingerprint import dataset_fingerprint
from amc_jax.lerobot.fingerprint import differences
from amc_jax.training import losses
from amc_jax.training import optim
from amc_jax.training import preflight
from amc_jax.training import sharding as shd
from amc_jax.training.loop import LoopConfig
from amc_jax.training.loop import run_stage

from . import _toy_train as toy
from .conftest import write_tiny_dataset


def _copy(src, dst):
    shutil.copytree(src, dst)
    return dst


def test_fingerprint_names_episodes_frames_and_content(tiny_dataset, tmp_path):
    fp = dataset_fingerprint(tiny_dataset)
    assert (fp["episodes"], fp["frames"]) == (3, 120) and len(fp["content"]) == 16
    assert dataset_fingerprint(_copy(tiny_dataset, tmp_path / "copy")) == fp  # a moved dataset is the same data
    fewer = dataset_fingerprint(write_tiny_dataset(tmp_path / "fewer", episodes=2))
    changes = differences(fp, fewer)
    assert changes[:2] == ["episodes 3 -> 2", "frames 120 -> 80"] and changes[2].startswith("content hash ")

    def nudge(e, fr):
        if e == 1:
            fr["observation.state"][5, 0] += 1e-3

    one_value = dataset_fingerprint(write_tiny_dataset(tmp_path / "nudged", nudge))
    assert [c.split()[0] for c in differences(fp, one_value)] == ["content"]
    # derived files inside the dataset root do not change it
    side = tmp_path / "copy" / "amc_labels"
    side.mkdir()
    (side / "meta.json").write_text("{}")
    assert dataset_fingerprint(tmp_path / "copy") == fp


def test_norm_stats_record_the_fingerprint_and_warn_on_other_data(tiny_dataset, tmp_path, caplog):
    from amc_jax.data.norm import STATS_FILENAME
    from amc_jax.data.norm import NormStats

    stats = NormStats.load(tiny_dataset / STATS_FILENAME)
    assert stats.meta[FINGERPRINT_KEY] == dataset_fingerprint(tiny_dataset)

    def nudge(e, fr):
        fr["observation.state"][3, 2] += 1e-3

    other = write_tiny_dataset(tmp_path / "other", nudge)
    shutil.copy(tiny_dataset / STATS_FILENAME, other / STATS_FILENAME)
    cfg = toy.DATA.replace(fake=False, dataset=str(other), action_horizon=8, vision=False, future_samples=0)
    with caplog.at_level(logging.WARNING, logger="amc_jax"):
        make_dataset(cfg, split="train", global_batch=2)
    warn = [r.getMessage() for r in caplog.records if "other data" in r.getMessage()]
    assert len(warn) == 1 and "content hash" in warn[0] and "compute_norm_stats" in warn[0]


def _sidecar(root, fingerprint):
    from amc_jax.labels.sidecar import empty_fields
    from amc_jax.labels.sidecar import write_sidecar

    n = LeRobotDataset(root).num_frames
    arrays = {**empty_fields(n), "index": np.arange(n), "episode_index": np.zeros(n, np.int64),
              "frame_index": np.arange(n)}  # fmt: skip
    meta = {"dataset": {"root": str(root)} | ({FINGERPRINT_KEY: fingerprint} if fingerprint else {})}
    write_sidecar(root / "amc_labels", arrays, meta)


def test_a_label_sidecar_of_other_data_is_refused(tiny_dataset, tmp_path, caplog):
    from amc_jax.data.loader import check_labels_fingerprint

    root = _copy(tiny_dataset, tmp_path / "d")
    _sidecar(root, dataset_fingerprint(root))
    ds = LeRobotDataset(root)
    check_labels_fingerprint(str(root / "amc_labels"), ds)  # its own data: accepted

    _sidecar(root, dataset_fingerprint(write_tiny_dataset(tmp_path / "regenerated", episodes=2, frames=60)))
    with pytest.raises(ValueError, match="other data") as e:
        check_labels_fingerprint(str(root / "amc_labels"), ds)
    assert "episodes 2 -> 3" in str(e.value) and "python -m amc_jax.labels" in str(e.value)

    _sidecar(root, None)  # written before fingerprints: accepted, warned once
    with caplog.at_level(logging.WARNING, logger="amc_jax"):
        check_labels_fingerprint(str(root / "amc_labels"), ds)
        check_labels_fingerprint(str(root / "amc_labels"), ds)
    assert sum("no dataset fingerprint" in r.getMessage() for r in caplog.records) == 1


@pytest.mark.slow
def test_the_labels_cli_records_the_fingerprint(tiny_dataset, tmp_path):
    from amc_jax.labels.cli import main
    from amc_jax.labels.sidecar import load_sidecar_meta

    root = _copy(tiny_dataset, tmp_path / "d")
    assert main(["--dataset", str(root), "--robot", "builtin", "--no-progress"]) == 0
    assert load_sidecar_meta(root / "amc_labels")["dataset"][FINGERPRINT_KEY] == dataset_fingerprint(root)


def _toy_run(workdir, steps, assets):
    loop = LoopConfig(num_steps=steps, batch_size=8, log_interval=1, save_interval=1, keep=3, async_save=False,
                      xla_opt_level=0)  # fmt: skip
    return run_stage(
        loop, policy=toy.ToyForcePolicy(), init_params=toy.init_params(1),
        mask={"w": True, "b": True, "ballast": True}, loss_cfg=losses.LossConfig(stage="b1"),
        schedule=optim.ScheduleConfig(1e-2, 1e-3, 1, steps),
        data_iter=iter(make_dataset(toy.DATA, split="train", seed=0, global_batch=8)), workdir=workdir,
        mesh=shd.make_mesh(1, devices=jax.devices()[:1]), progress=False, tensorboard=False, assets=assets,
    )  # fmt: skip


def test_resume_on_a_changed_dataset_is_refused_naming_what_changed(tiny_dataset, tmp_path, caplog):
    from amc_jax.config import load_config
    from amc_jax.config import save_config

    fp = dataset_fingerprint(tiny_dataset)
    _toy_run(tmp_path, 2, {FINGERPRINT_KEY: fp})
    cfg = load_config("configs/b1.py:tiny")
    save_config(cfg, tmp_path)
    assert preflight.check_resume(cfg, tmp_path, fingerprint=fp) == {}
    regenerated = dataset_fingerprint(write_tiny_dataset(tmp_path / "regen", episodes=2, frames=35))
    with pytest.raises(preflight.ConfigChangeError) as e:
        preflight.check_resume(cfg, tmp_path, fingerprint=regenerated)
    msg = str(e.value)
    for part in ("at step 2", "other data", "episodes 3 -> 2", "frames 120 -> 70", "content hash",
                 "--allow-config-change"):  # fmt: skip
        assert part in msg, msg
    with caplog.at_level(logging.WARNING, logger="amc_jax"):
        diff = preflight.check_resume(cfg, tmp_path, allow_change=True, fingerprint=regenerated)
    assert "dataset" in diff and any("changed dataset" in r.getMessage() for r in caplog.records)


def test_resume_of_a_checkpoint_without_fingerprint_is_accepted_with_a_warning(tmp_path, caplog):
    _toy_run(tmp_path, 2, {"config": None})
    with caplog.at_level(logging.WARNING, logger="amc_jax"):
        assert preflight.check_resume(None, tmp_path, fingerprint={"episodes": 1, "frames": 2, "content": "x"}) == {}
    assert any("no dataset fingerprint" in r.getMessage() for r in caplog.records)


# ------------------------------------------------------------------ the z_M teacher table
def _zm_cfg(root, init_from):
    from amc_jax.config import load_config

    return load_config("configs/zm.py:tiny", [f"data.dataset={root}", f"init_from={init_from}", "data.fake=false"])


def _fake_teacher(calls):
    from amc_jax.training import teacher as teacher_lib

    def compute(policy, params, data, *, num_frames, meta, **kw):
        calls.append(meta)
        return teacher_lib.TeacherTable(np.zeros((num_frames, 2, 4)), np.zeros((num_frames, 2), bool),
                                        {**meta, "rows": num_frames})  # fmt: skip

    return compute


@pytest.fixture
def zm_setup(tiny_dataset, tmp_path, monkeypatch):
    import amc_jax.train as train_mod

    calls: list = []
    monkeypatch.setattr(train_mod.teacher_lib, "compute_teacher", _fake_teacher(calls))
    monkeypatch.setattr(
        train_mod, "_teacher_source", lambda cfg: {"init_from": str(cfg.init_from), "init_from_step": 7}
    )
    zt = tmp_path / "zt"
    zt.mkdir()
    cfg = _zm_cfg(tiny_dataset, zt)
    work = tmp_path / "zm"
    init = {"w": np.zeros(2, np.float32)}
    monkeypatch.setattr(train_mod, "_init_from", lambda cfg: (init, None))  # the z_T parameters, loaded

    def teacher(has_ckpt=False, fingerprint=None, init_from=init):
        fp = dataset_fingerprint(tiny_dataset) if fingerprint is None else fingerprint
        return train_mod._zm_teacher(cfg, work, None, lambda k: {"w": jax.numpy.zeros(2)}, init_from, has_ckpt, fp)

    return teacher, calls, work, tiny_dataset


def test_the_teacher_table_records_its_data_and_z_t_step_and_is_reused(zm_setup):
    teacher, calls, work, root = zm_setup
    table = teacher()
    assert len(calls) == 1 and table.meta[FINGERPRINT_KEY] == dataset_fingerprint(root)
    assert table.meta["init_from_step"] == 7 and (work / "zt_teacher.npz").is_file()
    assert teacher().meta == table.meta and len(calls) == 1  # the same data: read back, not recomputed


def test_a_teacher_table_of_other_data_is_recomputed_with_one_warning(zm_setup, caplog, tmp_path):
    teacher, calls, work, root = zm_setup
    other = dataset_fingerprint(write_tiny_dataset(tmp_path / "regen", episodes=2))
    teacher(fingerprint=other)  # the crashed run's table, made on the data before regeneration
    with caplog.at_level(logging.WARNING, logger="amc_jax"):
        table = teacher(has_ckpt=True, init_from=None, fingerprint=None)  # resume on the regenerated dataset
    assert len(calls) == 2 and table.meta[FINGERPRINT_KEY] == dataset_fingerprint(root)
    warn = [r.getMessage() for r in caplog.records if "teacher" in r.getMessage() and r.levelno >= logging.WARNING]
    assert len(warn) == 1 and "stale" in warn[0] and "episodes 2 -> 3" in warn[0] and "recomputing" in warn[0]


def test_a_teacher_table_of_an_older_z_t_checkpoint_is_recomputed_before_the_first_save(zm_setup, monkeypatch):
    import amc_jax.train as train_mod

    teacher, calls, _, _ = zm_setup
    teacher()
    monkeypatch.setattr(
        train_mod, "_teacher_source", lambda cfg: {"init_from": str(cfg.init_from), "init_from_step": 9}
    )
    assert teacher().meta["init_from_step"] == 9 and len(calls) == 2


def test_the_train_cli_refuses_to_resume_on_a_regenerated_dataset(tiny_dataset, tmp_path, capsys):
    """The issue's case through `python -m amc_jax.train`'s main: the check runs before any data or model work."""
    from amc_jax import entry
    from amc_jax.data.norm import STATS_FILENAME
    from amc_jax.train import main

    _toy_run(tmp_path / "wd", 2, {FINGERPRINT_KEY: dataset_fingerprint(tiny_dataset)})
    regen = write_tiny_dataset(tmp_path / "regen", episodes=2)
    shutil.copy(tiny_dataset / STATS_FILENAME, regen / STATS_FILENAME)
    argv = ["--config", "configs/b1.py:tiny", "--workdir", str(tmp_path / "wd"), "--set", "data.fake=false",
            "--set", f"data.dataset={regen}", "--set", "progress=false"]  # fmt: skip
    root, pkg = logging.getLogger(), logging.getLogger("amc_jax")
    saved = root.handlers[:], root.level, pkg.level
    try:
        assert entry.run(main, argv, prog="train") == 2
    finally:  # entry.run's logging setup undone (pytest's handlers)
        root.handlers[:] = saved[0]
        root.setLevel(saved[1])
        pkg.setLevel(saved[2])
    err = capsys.readouterr().err
    line = next(ln for ln in err.splitlines() if ": error: " in ln)
    assert "trained on other data" in line and "episodes 3 -> 2" in line and "--allow-config-change" in line, line
    assert not (tmp_path / "wd" / "config.json").exists()  # refused before anything was written
