"""The training CLI end to end on the tiny model: 2 steps, then the same command resumes to 4 (openpi's train_test).

Uses the B1 stage (its step touches only the force route, so it compiles quickly) on fake data.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from amc_jax import train
from amc_jax.paths import flatten
from amc_jax.tokenizer import tokenizer_asset
from amc_jax.training import checkpoints as ck
from amc_jax.training.metrics import read_jsonl


@pytest.mark.slow
def test_cli_two_steps_then_resume_to_four(tmp_path):
    wd = tmp_path / "b1"
    common = ["--config", "configs/b1.py:tiny", "--workdir", str(wd), "--set", "log_interval=1"]
    common += ["--set", "progress=false", "--set", "batch_size=8", "--set", "warmup_steps=1"]
    assert train.main([*common, "--set", "num_steps=2", "--set", "save_interval=2"]) == 0
    assert ck.Checkpointer(wd / "checkpoints").all_steps() == [2]
    p2, assets = ck.load_params(wd)
    assert len(assets["robot_model_sha256"]) == 64 and assets["config"]["stage"] == "b1"
    assert assets["tokenizer"] == tokenizer_asset(None)  # the checkpoint carries its (simulation) tokenizer
    # more steps change the cosine schedule: a run-changing field, so the resume must say it is meant
    assert train.main([*common, "--set", "num_steps=4", "--set", "save_interval=2", "--allow-config-change"]) == 0
    steps = ck.Checkpointer(wd / "checkpoints").all_steps()
    assert steps == [2, 4]
    p4, assets4 = ck.load_params(wd)
    # the fresh start recorded the drawn codebook (B1 never trains it); the resumed run carried the record on
    np.testing.assert_array_equal(np.asarray(assets["codebook_init"], np.float32), p2["amc"]["codebook"])
    assert assets4["codebook_init"] == assets["codebook_init"]
    f2, f4 = flatten(p2), flatten(p4)
    moved = {k for k in f4 if not np.array_equal(f4[k], f2[k])}
    assert moved and all(k.startswith(("force/encoder", "force/predictor")) for k in moved)  # only B1's groups
    recs = read_jsonl(wd / "metrics.jsonl")
    assert [r["step"] for r in recs] == [1, 2, 3, 4] and all(np.isfinite(r["loss"]) for r in recs)
    assert (wd / "loss_curves.png").stat().st_size > 0
    assert json.loads((wd / "config.json").read_text())["num_steps"] == 4
    assert any((wd / "tb").iterdir())
