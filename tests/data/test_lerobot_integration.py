"""End to end on a real LeRobot v3.0 folder written by amc_jax.lerobot: stats CLI, pipeline, tokenizer."""

from __future__ import annotations

import json

import numpy as np
import pytest

from amc_jax.data import DataConfig
from amc_jax.data import image
from amc_jax.data import make_dataset
from amc_jax.data import norm
from amc_jax.data import spec as spec_lib

lerobot = pytest.importorskip("amc_jax.lerobot")

CAMS = ("observation.images.base", "observation.images.left_wrist", "observation.images.right_wrist")


def _episode(rng, n, split, family, subtask):
    state = np.cumsum(rng.normal(0, 0.05, (n, 16)), 0).astype(np.float32)
    frames = {
        "observation.state": state,
        "action": np.pad(state + 0.01, ((0, 0), (0, 16))).astype(np.float32),
        "observation.wrench": rng.normal(0, 1, (n, 4, 2, 6)).astype(np.float32),
        **{k: rng.integers(0, 256, (n, 12, 16, 3), dtype=np.uint8) for k in CAMS},
    }
    if split == "ood":
        frames["observation.state"] = frames["observation.state"] * 100
    return lerobot.EpisodeData(frames=frames, task=f"{family} task", subtasks=[subtask] * n, split=split,
                               meta={"family": family})  # fmt: skip


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    rng = np.random.default_rng(0)
    root = tmp_path_factory.mktemp("lerobot") / "ds"
    eps = [
        _episode(rng, 20, "train", "atomic", "move the right arm up"),
        _episode(rng, 15, "train", "fruit", "pick up the apple with the right arm"),
        _episode(rng, 10, "ood", "fruit", "pick up the kiwi with the left arm"),
    ]
    # random-walk states are no joint configuration of the built-in robot (joint 4 would pass 0): name no robot, so
    # the reader does not hold them to its joint limits
    lerobot.write_dataset(root, eps, image_mode="png", robot_type=None)
    return root


def test_stats_cli_writes_train_split_stats(root, capsys):
    import tools.compute_norm_stats as cli

    out = cli.main(["--dataset", str(root), "--no-progress"])
    assert out == str(root / norm.STATS_FILENAME)
    st = norm.NormStats.load(root)
    assert st.meta["num_frames"] == 35 and st.meta["action_mode"] == "delta"
    ds = lerobot.LeRobotDataset(root)
    s = ds.column("observation.state")[:35].astype(np.float64)
    np.testing.assert_allclose(st["state"].q99, np.quantile(s, 0.99, axis=0), rtol=1e-6)
    assert json.loads((root / norm.STATS_FILENAME).read_text())["norm_stats"]["wrench"]["q01"]
    assert "wrote" in capsys.readouterr().out


def test_pipeline_on_written_dataset(root):
    import tools.compute_norm_stats as cli

    cli.main(["--dataset", str(root), "--no-progress"])
    cfg = DataConfig(dataset=str(root), image_size=(16, 16), max_token_len=64, read_threads=1, read_buffer=2)
    it = iter(make_dataset(cfg, seed=0, global_batch=5, shard_index=0, shard_count=1, train=False, num_epochs=1))
    batches = list(it)
    assert len(batches) == 7  # 35 train frames
    b = batches[0]
    spec_lib.check_batch(b, cfg.spec(), 5)
    ds = lerobot.LeRobotDataset(root)
    f = int(b["frame_index"][0])
    np.testing.assert_array_equal(
        b["image"]["left_wrist_0_rgb"][0], image.resize_with_pad(ds.images("observation.images.left_wrist", [f])[0],
                                                                 (16, 16))
    )  # fmt: skip
    from amc_jax.tokenizer import PaligemmaTokenizer

    tok = PaligemmaTokenizer(max_len=64)
    text = tok.decode(b["tokenized_prompt"][0][b["tokenized_prompt_mask"][0]])
    want = "move the right arm up" if f < 20 else "pick up the apple with the right arm"
    assert want in text and "State:" in text
    frames = np.concatenate([x["frame_index"] for x in batches])
    assert sorted(frames.tolist()) == list(range(35))


def test_renamed_cameras_through_reader_aliases(root):
    """A reader opened with image_keys aliases: the camera map may name the alias."""
    ds = lerobot.LeRobotDataset(root, image_keys={"top": "observation.images.base"})
    from amc_jax.data.source import LeRobotSource

    src = LeRobotSource(ds, camera_map=(("base_0_rgb", "top"),))
    x = src[3]
    assert x["image_mask"] == {"base_0_rgb": True, "left_wrist_0_rgb": False, "right_wrist_0_rgb": False}
    np.testing.assert_array_equal(x["image"]["base_0_rgb"], ds.images("top", [3])[0])
