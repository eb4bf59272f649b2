"""Closed-loop replay (issue 26, item 0): a policy trained on one fruit episode redoes it in the closed loop.

Everything between training and deployment is exercised at once: the recorded layout (family, seed, split from the
episode table) is rebuilt, the policy sees the live cameras and state through the inference path, its chunks are
executed by the RTC runner with the subtask planner on the live task state, and progress is scored from physics.
`tests/eval/test_closed_loop_skew.py` checks each of those pieces alone; this is the end-to-end check that would fail
if any of them disagreed with what training saw (a policy that fits its demonstration but cannot replay it).

The recipe is the one that first left the floor (experiments/closed_loop): plain pi0.5 tiny, absolute joint targets
(a delta policy compounds each chunk's error into the next chunk, experiments/closed_loop "tolerance"), the
continuous state token, an EMA of the parameters, no augmentation (one episode, fitted). Marked `long` (minutes of
training): CI runs it in its second stage.
"""

from __future__ import annotations

import numpy as np
import pytest

STEPS = 6000  # updates of batch 8 on the one episode
# The 75%. At 6000 updates this recipe fits its demonstration to 7-8 mm TCP RMS and replays its layout at 100,
# 100 and 92% of 8 trials on training seeds 0, 1, 2; at 3000 updates (14 mm) at 83, 50 and 42%, which is why an
# earlier version of this test asked only for one fruit of three (experiments/closed_loop, "replay on three training
# seeds"; one H100). The delta-target recipe replays at 0%.
MIN_PROGRESS = 0.75


@pytest.mark.long
def test_policy_replays_its_training_layout(tmp_path, monkeypatch):
    import jax

    from amc_jax.config import load_config
    from amc_jax.data.norm import STATS_FILENAME
    from amc_jax.data.norm import compute_norm_stats
    from amc_jax.eval import cli as eval_cli
    from amc_jax.eval.records import read_records
    from amc_jax.lerobot import LeRobotDataset
    from amc_jax.sim import generate
    from amc_jax.train import train
    from amc_jax.training import sharding

    data = tmp_path / "data"
    generate.main(["--task", "fruit", "--episodes", "1", "--out", str(data), "--workers", "1", "--image-mode", "png",
                   "--quiet"])  # fmt: skip
    ds = LeRobotDataset(str(data))
    compute_norm_stats(ds, action_mode="absolute", progress=False).save(data / STATS_FILENAME)
    over = ["progress=false", "tensorboard=false", "async_save=false", f"save_interval={STEPS}", "log_interval=100",
            "data.num_workers=0", "data.augment=false", "data.action_mode=absolute", "model.state_token=true",
            "ema_decay=0.99"]  # fmt: skip
    cfg = load_config(f"baseline_pi05.py:tiny,dataset={data},steps={STEPS}", over)
    # one device (see tests/eval/test_imitation.py: the suite's fake CPU devices on 2 cores)
    one = sharding.make_mesh
    monkeypatch.setattr(
        sharding, "make_mesh", lambda fsdp=1, data=None, devices=None: one(fsdp, data, jax.devices()[:1])
    )
    train(cfg, tmp_path / "pi05")
    out = tmp_path / "replay"
    rc = eval_cli.main(["--protocol", "closed_loop", "--checkpoint", str(tmp_path / "pi05"), "--dataset", str(data),
                        "--out", str(out), "--set", "closed_loop.tasks=fruit,", "--set", "closed_loop.trials=4",
                        "--set", "closed_loop.layouts=replay", "--set", "closed_loop.replan_steps=10"])  # fmt: skip
    assert rc == 0
    _, recs = read_records(out / "records.jsonl.gz", protocol="closed_loop")
    assert len(recs) == 4 and {r["seed"] for r in recs} == {int(ds.episode_meta(0)["seed"])}
    progress = [r[f"progress_{r['primary']}"] for r in recs]
    assert np.mean(progress) >= MIN_PROGRESS, f"replay progress per trial {progress}"
