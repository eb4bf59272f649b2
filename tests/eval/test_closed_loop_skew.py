"""Training / deployment skew (issue 26, item 0): what the closed loop feeds and executes is what training saw.

One recorded fruit episode (PNG frames, so pixels are exact) is read three ways and compared:
- the training pipeline's example for frame f (`make_source` + `SampleTransform`, no augmentation) against the
  inference policy's input assembly (`observation_batch`) of the same raw frame: images after resize, image masks
  (camera slots), normalized state, prompt tokens and their mask, bit for bit;
- the environment reset to the episode's layout (family, seed, split from the episode table) against frame 0: state
  and images;
- actions: the training target of frame f mapped back through the inference output path (`output_actions`: delta
  decoding, un-normalization) equals the recorded absolute targets; the recorded actions executed through
  `SimEnv.step_action` reproduce the recorded states; and `run_episode` driven by a runner that serves the recorded
  chunks executes exactly actions [anchor, anchor + H) of each horizon (RTC updates included) and reaches the
  demonstration's full progress. A skew in any of them (absolute vs delta, units, gripper, rate, the executed steps
  of a chunk) fails here.
"""

from __future__ import annotations

import jax
import numpy as np
import pytest

from amc_jax.data import DataConfig
from amc_jax.data import make_source
from amc_jax.data import transforms as tf
from amc_jax.data.norm import compute_norm_stats
from amc_jax.eval import closed_loop as cl
from amc_jax.eval.policy import observation_batch
from amc_jax.lerobot import LeRobotDataset
from amc_jax.sim import generate
from amc_jax.sim.env import SimEnv
from amc_jax.tokenizer import PaligemmaTokenizer

H = 50
IMAGE = 32  # the tiny model's input side


@pytest.fixture(scope="module")
def episode(tmp_path_factory):
    root = tmp_path_factory.mktemp("skew") / "data"
    generate.main(["--task", "fruit", "--episodes", "1", "--out", str(root), "--workers", "1", "--image-mode", "png",
                   "--quiet"])  # fmt: skip
    ds = LeRobotDataset(root)
    stats = compute_norm_stats(ds)
    stats.save(root / "amc_norm_stats.json")
    return root, ds, stats


def _camera_images(frame: dict) -> dict:
    return {k.removeprefix("observation.images."): v for k, v in frame.items() if k.startswith("observation.images.")}


def test_observation_of_a_recorded_frame_equals_the_training_example(episode):
    root, ds, stats = episode
    cfg = DataConfig(dataset=str(root), image_size=(IMAGE, IMAGE), max_token_len=96, augment=False, flow_mask="all")
    src = make_source(cfg, split="train")
    tok = PaligemmaTokenizer(max_len=96)
    transform = tf.SampleTransform(stats=stats, tokenizer=tok, state_dim=16, image_size=(IMAGE, IMAGE),
                                   max_token_len=96, flow_mask="all", layout=src.layout)  # fmt: skip
    for i in (0, 137, len(src) - 1):
        f = int(src.frames[i])
        ex = transform(src[i], np.random.default_rng(0))
        frame = ds.frame(f)
        batch, raw = observation_batch([{"state": frame["observation.state"], "images": _camera_images(frame)}],
                                       [frame["subtask"]], stats=stats, tokenizer=tok, state_dim=16, action_dim=32,
                                       image_size=IMAGE)  # fmt: skip
        assert src.prompt(i) == frame["subtask"]
        assert sorted(batch["image"]) == sorted(ex["image"])
        for slot in ex["image"]:
            np.testing.assert_array_equal(
                batch["image"][slot][0], ex["image"][slot], err_msg=f"image {slot}, frame {f}"
            )
            assert bool(batch["image_mask"][slot][0]) == bool(ex["image_mask"][slot]) is True
        np.testing.assert_allclose(batch["state"][0], ex["state"], atol=1e-6, err_msg=f"state, frame {f}")
        np.testing.assert_array_equal(batch["tokenized_prompt"][0], ex["tokenized_prompt"])
        np.testing.assert_array_equal(batch["tokenized_prompt_mask"][0], ex["tokenized_prompt_mask"])
        np.testing.assert_array_equal(raw[0, :16], frame["observation.state"])


def test_training_targets_decode_to_the_recorded_actions(episode):
    """The normalized delta target of frame f, mapped through the inference output path, is the recorded chunk."""
    root, ds, stats = episode
    cfg = DataConfig(dataset=str(root), image_size=(IMAGE, IMAGE), max_token_len=96, vision=False, flow_mask="all")
    src = make_source(cfg, split="train")
    norm = tf.Normalize(stats, 16, False)
    recorded = np.stack([ds.frame(j, keys=["action"])["action"] for j in range(ds.num_frames)])
    for i in (0, 200, len(src) - H):
        f = int(src.frames[i])
        ex = norm(src[i])
        out = tf.output_actions(ex["actions"][None], src[i]["state"][None], stats, "delta", 16, src.layout)[0]
        np.testing.assert_allclose(out[:, :16], recorded[f : f + H, :16], atol=2e-6, err_msg=f"frame {f}")


def test_env_reset_is_frame_zero_and_recorded_actions_replay(episode):
    root, ds, _ = episode
    meta = ds.episode_meta(0)
    a, b = ds.episode_bounds(0)
    with SimEnv.make(meta["family"], meta["seed"], meta["split"], image_size=(96, 96)) as env:
        obs = env.observe()
        frame = ds.frame(a)
        np.testing.assert_allclose(obs["state"], frame["observation.state"], atol=1e-6)
        for cam, img in _camera_images(frame).items():
            diff = np.abs(obs["images"][cam].astype(int) - img.astype(int))
            assert diff.mean() < 1.0, f"camera {cam}: rendered start differs from frame 0 by {diff.mean():.2f} levels"
        for j in range(a, a + 120):
            obs = env.step_action(ds.frame(j, keys=["action"])["action"], render=False)
            np.testing.assert_allclose(obs["state"], ds.frame(j + 1, keys=["observation.state"])["observation.state"],
                                       atol=1e-5, err_msg=f"state after executing action {j}")  # fmt: skip


class RecordedRunner:
    """An `EpisodeRunner` that serves the recorded chunk of the anchor frame (the frame `start` is called on)."""

    def __init__(self, actions: np.ndarray, env):
        self.actions, self.env = actions, env
        self.policy = type("P", (), {"horizon": H, "noise": staticmethod(lambda rng, b: None)})()
        self.offsets = (0, 10, 20, 30, 40)
        self.anchors, self.updates = [], []

    def new_history(self):
        from amc_jax.eval.policy import WrenchHistory

        return WrenchHistory()

    def _chunk(self):
        a = self.anchors[-1]
        idx = np.minimum(np.arange(a, a + H), len(self.actions) - 1)
        return self.actions[idx, :16]

    def start(self, obs_dict, prompt, history=None, *, noise=None, rng=None):
        assert len(history) - 1 == self.env.steps, "the anchor is the newest frame of the history"
        self.anchors.append(self.env.steps)
        return self._chunk()

    def update(self, offset, history=None):
        self.updates.append((self.anchors[-1], offset, self.env.steps))
        return self._chunk()


def test_run_episode_executes_each_chunk_from_its_anchor(episode):
    root, ds, _ = episode
    meta = ds.episode_meta(0)
    a, b = ds.episode_bounds(0)
    actions = np.stack([ds.frame(j, keys=["action"])["action"] for j in range(a, b)])
    src = cl.expert_oracle(meta["family"], meta["seed"], meta["split"])
    with SimEnv.make(meta["family"], meta["seed"], meta["split"], image_size=(32, 32)) as env:
        runner = RecordedRunner(actions, env)
        r = cl.run_episode(runner, env, src, jax.random.key(0), primary="final")
    assert runner.anchors[:3] == [0, H, 2 * H]
    # the update at offset i comes after i actions of its horizon were executed
    assert all(steps == anchor + off for anchor, off, steps in runner.updates)
    assert r["progress"] == pytest.approx(meta["progress"]) and r["success"]


def test_replay_trials_take_the_recorded_layouts(episode):
    root, ds, _ = episode
    meta = ds.episode_meta(0)
    specs = cl.trial_specs(cl.ClosedLoopConfig(tasks=("fruit",), trials=1, layouts="replay"), dataset=str(root))
    assert [(s.family, s.seed, s.split, s.episode_index) for s in specs] == [("fruit", meta["seed"], "train", 0)]
    held = cl.trial_specs(cl.ClosedLoopConfig(tasks=("fruit",), trials=2))
    assert [s.seed for s in held] == [1_000_000, 1_000_001] and all(s.episode_index is None for s in held)
    # more trials than recorded layouts: the trials cycle through them (each draws its own policy noise)
    two = cl.trial_specs(cl.ClosedLoopConfig(tasks=("fruit",), trials=2, layouts="replay"), dataset=str(root))
    assert [(s.trial, s.seed, s.episode_index) for s in two] == [(0, meta["seed"], 0), (1, meta["seed"], 0)]
    with pytest.raises(ValueError, match="needs recorded 'plug' episodes"):
        cl.trial_specs(cl.ClosedLoopConfig(tasks=("plug",), trials=1, layouts="replay"), dataset=str(root))
    with pytest.raises(ValueError, match="pass --dataset"):
        cl.trial_specs(cl.ClosedLoopConfig(tasks=("fruit",), trials=1, layouts="replay"))
    for bad in ({"layouts": "train"}, {"workers": 0}, {"replan_steps": 0}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            cl.ClosedLoopConfig(**bad)
