"""Fixtures for the data-pipeline tests: a tiny in-memory dataset with the LeRobotDataset reader interface.

Values are chosen so that tests can tell exactly which frame / sample a number came from: wrench[f, k, arm, c] =
1000 f + 100 k + 10 arm + c, images have every pixel equal to (f mod 251, slot code, 7).
"""

from __future__ import annotations

import numpy as np
import pytest

from amc_jax.atoms import NUM_ATOMS

IMAGE_KEYS = ("observation.images.base", "observation.images.left_wrist", "observation.images.right_wrist")


class MemoryDataset:
    """Read-only dataset with the `amc_jax.lerobot.LeRobotDataset` interface, held in numpy arrays."""

    def __init__(self, lengths, splits, families, *, seed=0, image_hw=(12, 16), image_keys=IMAGE_KEYS,
                 state_dim=16, ood_scale=None):  # fmt: skip
        rng = np.random.default_rng(seed)
        self.lengths = list(lengths)
        self._bounds = np.cumsum([0, *self.lengths])
        n = int(self._bounds[-1])
        self.num_frames, self.num_episodes, self.fps = n, len(self.lengths), 30
        self._splits, self._families = list(splits), list(families)
        state = np.cumsum(rng.normal(0, 0.05, size=(n, state_dim)), axis=0).astype(np.float32)
        for ep, (a, b) in enumerate(zip(self._bounds[:-1], self._bounds[1:])):
            state[a:b] -= state[a]  # each episode starts near zero
            state[a:b] += rng.normal(0, 0.3, size=state_dim)
            if ood_scale is not None and self._splits[ep] == "ood":
                state[a:b] *= ood_scale
        j = state_dim // 2 - 1
        grip = [j, 2 * j + 1]
        state[:, grip] = rng.uniform(0, 1, size=(n, 2))
        action = np.zeros((n, 32), np.float32)
        action[:, :state_dim] = state + rng.normal(0, 0.02, size=state.shape)
        self._cols = {
            "observation.state": state,
            "action": action,
            "observation.wrench": _wrench_codes(n),
            "subtask_index": np.array([(f // 5) % 3 for f in range(n)], np.int64),
            "task_index": np.repeat(np.arange(self.num_episodes), self.lengths),
        }
        self._subtask_names = ["pick up the apple with the right arm", "open the drawer", ""]
        self.subtasks = list(self._subtask_names)
        self.image_hw = image_hw
        self.image_keys = tuple(image_keys)
        self.features = {
            "observation.state": {"dtype": "float32", "shape": [state_dim]},
            "action": {"dtype": "float32", "shape": [32]},
            "observation.wrench": {"dtype": "float32", "shape": [4, 2, 6]},
            "subtask_index": {"dtype": "int64", "shape": [1]},
            "task_index": {"dtype": "int64", "shape": [1]},
            **{k: {"dtype": "video", "shape": [*image_hw, 3]} for k in self.image_keys},
        }
        self.info = {"fps": 30, "features": self.features}
        self.image_reads = 0

    def episode_bounds(self, ep):
        return int(self._bounds[ep]), int(self._bounds[ep + 1])

    def episode_meta(self, ep):
        return {"tasks": [f"task of episode {ep}"], "split": self._splits[ep], "family": self._families[ep],
                "length": self.lengths[ep]}  # fmt: skip

    def column(self, key):
        if key not in self._cols:
            raise KeyError(key)
        return self._cols[key]

    def images(self, key, indices):
        if key not in self.image_keys:
            raise KeyError(key)
        self.image_reads += 1
        code = self.image_keys.index(key) * 40 + 20
        out = np.zeros((len(indices), *self.image_hw, 3), np.uint8)
        for i, f in enumerate(indices):
            out[i, ..., 0] = f % 251
            out[i, ..., 1] = code
            out[i, ..., 2] = 7
        return out

    def frame(self, i, keys=None):
        ep = int(np.searchsorted(self._bounds, i, side="right") - 1)
        out = {"task": f"task of episode {ep}", "subtask": self._subtask_names[int(self._cols["subtask_index"][i])]}
        return out if keys is None else {k: out[k] for k in keys}


def _wrench_codes(n):
    f, k, arm, c = np.meshgrid(np.arange(n), np.arange(4), np.arange(2), np.arange(6), indexing="ij")
    return (1000.0 * f + 100 * k + 10 * arm + c).astype(np.float32)


def random_labels(n, seed=0):
    rng = np.random.default_rng(seed)
    kind = rng.integers(0, 5, size=(n, 2)).astype(np.int32)
    w = rng.random((n, 2, NUM_ATOMS)).astype(np.float32)
    w = w / w.sum(-1, keepdims=True) * (kind > 0)[..., None]
    return {"label_kind": kind, "label_weights": w.astype(np.float32)}


class FakeTokenizer:
    """Deterministic stand-in: bytes of the prompt then one token per state dim (256 bins over [-1, 1])."""

    def __init__(self, max_len=48):
        self.max_len = max_len
        self.calls = []

    def tokenize(self, prompt, state=None):
        self.calls.append((prompt, None if state is None else np.array(state)))
        toks = [1] + [b + 3 for b in prompt.encode()]
        if state is not None:
            bins = np.clip(np.digitize(state, np.linspace(-1, 1, 257)[:-1]) - 1, 0, 255)
            toks += [300 + int(b) for b in bins]
        toks = toks[: self.max_len]
        mask = np.zeros(self.max_len, bool)
        mask[: len(toks)] = True
        out = np.zeros(self.max_len, np.int32)
        out[: len(toks)] = toks
        return out, mask


@pytest.fixture
def dataset():
    return MemoryDataset(
        lengths=[12, 60, 7, 30, 25],
        splits=["train", "train", "train", "ood", "train"],
        families=["atomic", "fruit", "atomic", "plug", "vase"],
    )


@pytest.fixture
def tokenizer():
    return FakeTokenizer()
