"""The data pipeline on a dataset of the user's own robot (issue 18), written with our LeRobot writer: the spec's
layout (not the width) decides the columns, no wrench stream needs no settings, the frame rate is read and warned
about, and a missing subtask table / unknown task index / empty prompts are never silent."""

from __future__ import annotations

import logging
import os

import numpy as np
import pytest

from amc_jax.data import DataConfig
from amc_jax.data import compute_norm_stats
from amc_jax.data import make_dataset
from amc_jax.data import make_source
from amc_jax.data import robot_layout
from amc_jax.data.norm import STATS_FILENAME
from amc_jax.lerobot import EpisodeData
from amc_jax.lerobot import LeRobotDataset
from amc_jax.lerobot import write_dataset
from tests.data.conftest import FakeTokenizer
from tests.kinematics.third_party import spec_path

PANDA = str(spec_path("panda"))


def _panda_dataset(root, *, fps=30, task="reach", subtasks=True, n_eps=2, length=60, with_wrench=False):
    rng = np.random.default_rng(0)
    eps = []
    for k in range(n_eps):
        s = np.cumsum(rng.normal(0, 0.01, (length, 8)), axis=0).astype(np.float32)
        s[:, 7] = 0.5
        a = np.concatenate([s[1:], s[-1:]])
        sub = [f"step {k}"] * length if subtasks else None
        frames = {"observation.state": s, "action": a}
        if with_wrench:
            frames["observation.wrench"] = rng.normal(0, 1, (length, 4, 2, 6)).astype(np.float32)
        eps.append(EpisodeData(frames=frames, task=task, subtasks=sub))
    write_dataset(root, eps, fps=fps, image_mode="png", robot_type="panda_like")
    return root


def _cfg(root, **kw) -> DataConfig:
    base = dict(dataset=str(root), robot=PANDA, labels=None, vision=False, flow_mask="action_dims", max_token_len=48)
    return DataConfig(**{**base, **kw})


def test_the_spec_decides_the_layout_not_the_width(tmp_path, caplog):
    root = _panda_dataset(tmp_path / "ds")
    src = make_source(_cfg(root))
    assert src.layout.present == (True, False)  # one 7-DoF arm in the right slot, no left arm
    assert src.delta_mask.tolist() == [True] * 7 + [False]
    # without a spec the 8-D state is read as the width guess (two 3-DoF arms): never silently
    with caplog.at_level(logging.WARNING):
        guess = make_source(_cfg(root, robot=None))
    assert guess.layout.joints_per_arm == 3 and "guessing two 3-DoF arms" in caplog.text


def test_no_wrench_stream_needs_no_settings_and_b1_says_it_needs_one(tmp_path):
    root = _panda_dataset(tmp_path / "ds")
    ds = LeRobotDataset(root)
    stats = compute_norm_stats(ds, layout=robot_layout.spec_layout(PANDA))  # the default wrench key: absent, skipped
    assert "wrench" not in stats and stats.meta["layout"]["arm_joints"]["left"] == []
    stats.save(os.path.join(root, STATS_FILENAME))
    cfg = _cfg(root)  # wrench_key / wrench_channels at their defaults
    batch = next(iter(make_dataset(cfg, global_batch=4, tokenizer=FakeTokenizer(), shard_index=0, shard_count=1)))
    assert batch["wrench_slow"].shape == (4, 2, 120, cfg.wrench_channels) and not batch["slow_valid"].any()
    assert not batch["fast_valid"].any() and not batch["wrench_slow"].any()
    with pytest.raises(robot_layout.NoWrenchError, match="B1 forecasts the wrench .* need one"):
        make_source(_cfg(root, future_samples=200))
    # a wrench key named on purpose must exist
    with pytest.raises(KeyError, match="observation.ft"):
        make_source(_cfg(root, wrench_key="observation.ft"))


def test_training_config_fits_the_dataset(tmp_path):
    from amc_jax.config import load_config
    from amc_jax.training.dataset_fit import fit_to_dataset

    root = _panda_dataset(tmp_path / "ds")
    zm = load_config(f"configs/zm.py:tiny,dataset={root}", [f"data.robot={PANDA}"])
    fit = fit_to_dataset(zm)
    assert fit.data.wrench_key is None and fit.loss.state_dim == 8
    assert fit.loss.arm_joints == (tuple(range(7)), ()) and fit.loss.arms_present == (True, False)
    b2 = load_config(f"configs/b2.py:tiny,dataset={root}", [f"data.robot={PANDA}"])
    with pytest.raises(robot_layout.NoWrenchError, match="stage b2 needs a wrench stream"):
        fit_to_dataset(b2)
    # the built-in 16-D layout leaves the config untouched (old runs resume as they were)
    builtin = load_config("configs/zm.py:tiny")
    assert fit_to_dataset(builtin) == builtin


def test_frame_rate_is_read_and_warned_about(tmp_path, caplog):
    root = _panda_dataset(tmp_path / "ds", fps=50)
    with caplog.at_level(logging.WARNING):
        make_source(_cfg(root))
    assert "records 50 fps, not the 30 Hz" in caplog.text and "covers 1.00 s (not 1.67 s)" in caplog.text


def test_missing_subtask_table_unknown_task_and_empty_prompts(tmp_path, caplog):
    root = _panda_dataset(tmp_path / "ds")
    os.remove(root / "meta" / "subtasks.parquet")  # as LeRobot's aggregate_datasets leaves it
    with caplog.at_level(logging.WARNING):
        src = make_source(_cfg(root))
    assert f"{root}/meta/subtasks.parquet is missing" in caplog.text
    assert src.prompt(0) == "reach"  # the fallback it announced
    caplog.clear()
    empty = _panda_dataset(tmp_path / "empty", task="", subtasks=True)
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pq.read_table(empty / "meta" / "subtasks.parquet")
    blank = pa.array([""] * table.num_rows, table.schema.field("subtask").type)
    pq.write_table(table.set_column(table.schema.get_field_index("subtask"), "subtask", blank),
                   empty / "meta" / "subtasks.parquet")  # fmt: skip
    with caplog.at_level(logging.WARNING):
        make_source(_cfg(empty))
    assert "120 of 120 frames have an empty prompt" in caplog.text


def test_unknown_task_index_is_an_error(dataset):
    from amc_jax.data.source import LeRobotSource

    dataset.tasks = ["only one task"]  # the memory dataset's episodes 1.. point past it
    with pytest.raises(ValueError, match=r"has task_index 1, but .*meta/tasks.parquet holds 1 tasks"):
        LeRobotSource(dataset)


@pytest.mark.slow
def test_force_samples_and_encoder_follow_the_state_width(tmp_path):
    import jax

    from amc_jax.config import load_config
    from amc_jax.nn.force import ForceRoute
    from amc_jax.nn.routes import get_route
    from amc_jax.training.dataset_fit import fit_to_dataset

    root = _panda_dataset(tmp_path / "ds", with_wrench=True)
    ds = LeRobotDataset(root)
    compute_norm_stats(ds, layout=robot_layout.spec_layout(PANDA)).save(os.path.join(root, STATS_FILENAME))
    for stage in ("zt", "zm", "b1", "b2"):  # one width along the chain: the force encoder's params keep their shape
        cfg = fit_to_dataset(load_config(f"configs/{stage}.py:tiny,dataset={root}", [f"data.robot={PANDA}"]))
        assert cfg.data.wrench_key == "observation.wrench"
        assert cfg.data.wrench_channels == cfg.model.force_channels == 6 + 8, stage
    model = get_route(cfg.route).build(cfg.model_variant, options=cfg.model)  # as build_model builds it
    assert model.force_config.channels == 14
    data = cfg.data.replace(vision=False, labels=None, future_samples=0)
    tok = FakeTokenizer(max_len=data.max_token_len)
    batch = next(iter(make_dataset(data, global_batch=2, tokenizer=tok, shard_index=0, shard_count=1)))
    assert batch["wrench_slow"].shape[-1] == 14 and batch["wrench_fast"].shape[-1] == 14
    # the model's force route (its config, as built) takes those samples: B2's correction on this robot's windows
    route = ForceRoute(model.force_config)
    z = np.zeros((2, 2, model.force_config.latent_dim), np.float32)
    z[..., 0] = 1.0
    args = (z, batch["wrench_slow"], batch["wrench_fast"], batch["fast_valid"], np.zeros(2, np.int32))
    variables = route.init(jax.random.key(0), *args, method=ForceRoute.correct)
    z_f, z_exec = route.apply(variables, *args, method=ForceRoute.correct)
    assert z_exec.shape == z.shape and np.isfinite(np.asarray(z_exec)).all()
    # the built-in robot keeps the variant's width (and its configs stay as they were)
    builtin = load_config("configs/b1.py:tiny")
    assert fit_to_dataset(builtin).model.force_channels is None
