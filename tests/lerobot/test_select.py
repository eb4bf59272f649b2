"""Episode selection (`amc_jax.lerobot.select_episodes`): the one implementation every room calls."""

from __future__ import annotations

import json

import numpy as np
import pytest

from amc_jax.lerobot import EpisodeData
from amc_jax.lerobot import LeRobotDataset
from amc_jax.lerobot import episode_family
from amc_jax.lerobot import select_episodes
from amc_jax.lerobot import write_dataset

# (split, family, frames): grouped by split, as the writer requires
EPISODES = [("train", "fruit", 4), ("train", "plug", 3), ("train", "fruit", 5), ("ood", "fruit", 2), ("ood", "vase", 3)]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("select") / "ds"
    eps = [
        EpisodeData(
            frames={"observation.state": np.full((n, 16), i, np.float32)},
            task=f"{fam} task",
            split=split,
            meta={"family": fam, "layout": {"family": fam, "seed": i}},
        )
        for i, (split, fam, n) in enumerate(EPISODES)
    ]
    write_dataset(root, eps)
    return LeRobotDataset(root)


def _brute(splits, families):
    return [i for i, (s, f, _) in enumerate(EPISODES) if (splits is None or s in splits)
            and (families is None or f in families)]  # fmt: skip


@pytest.mark.parametrize("splits", [("train",), ("ood",), ("train", "ood"), None, ("test",)])
@pytest.mark.parametrize("families", [None, ("fruit",), ("plug", "vase"), ("kiwi",)])
def test_selection_matches_brute_force(dataset, splits, families):
    assert select_episodes(dataset, splits=splits, families=families) == _brute(splits, families)


def test_default_is_the_train_split_and_candidates_keep_their_order(dataset):
    assert select_episodes(dataset) == [0, 1, 2]
    assert select_episodes(dataset, splits=None, episodes=[4, 0, 3, 1]) == [4, 0, 3, 1]
    assert select_episodes(dataset, splits=("ood",), episodes=[4, 0, 3, 1]) == [4, 3]
    with pytest.raises(IndexError, match="out of range"):
        select_episodes(dataset, episodes=[7])


class _Meta:
    """The reader interface select_episodes needs, with metadata written by hand."""

    def __init__(self, metas):
        self.metas = metas
        self.num_episodes = len(metas)

    def episode_meta(self, ep):
        return self.metas[ep]


def test_family_from_the_layout_json_and_clear_errors():
    ds = _Meta([{"split": "train", "layout": json.dumps({"family": "plug"})}, {"split": "ood", "family": "vase"}])
    assert episode_family(ds.episode_meta(0), 0) == "plug"
    assert select_episodes(ds, splits=None, families=("plug",)) == [0]
    with pytest.raises(KeyError, match="episode 0 meta has no 'family'"):
        select_episodes(_Meta([{"split": "train"}]), families=("plug",))
    with pytest.raises(KeyError, match="episode 0 meta has no 'split'"):
        select_episodes(_Meta([{"family": "plug"}]))
    with pytest.raises(TypeError, match="sequences of names"):
        select_episodes(ds, splits="train")  # a bare string would match by substring
